"""Car re-identification encoders: a VGG-11 backbone and the Omni-Modeler on top of it.

- `vgg.py`             VGG-11 features with torchvision's names (official weights load unchanged)
- `crops.py`           crops at a fixed ground resolution, long axis horizontal
- `colour.py`          HSV histograms (baseline, and a block of the sentence)
- `omni.py`            the Omni-Modeler: ICA letters, k-means words, word-histogram sentences
"""

from .crops import Crop, long_axis_deg, prepare_crop
from .omni import OmniModeler
from .vgg import VGG11, load_vgg11, random_vgg11

__all__ = ["Crop", "OmniModeler", "VGG11", "load_vgg11", "long_axis_deg", "prepare_crop", "random_vgg11"]
