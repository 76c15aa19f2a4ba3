"""Car re-identification encoders: pluggable backbones and the Omni-Modeler on top of them.

- `backbones.py`       the feature extractors (vgg11, xfeat, aliked, disk): taps, strides, weights hash
- `vgg.py`             VGG-11 features with torchvision's names (official weights load unchanged)
- `crops.py`           crops at a fixed ground resolution, long axis horizontal
- `colour.py`          HSV histograms (baseline, and a block of the sentence)
- `omni.py`            the Omni-Modeler: ICA letters, k-means words, word-histogram sentences
"""

from .backbones import BACKBONES, DEFAULT_BACKBONE, Backbone, Tap, load_backbone
from .crops import Crop, long_axis_deg, prepare_crop
from .omni import OmniModeler
from .vgg import VGG11, load_vgg11, random_vgg11

__all__ = ["BACKBONES", "DEFAULT_BACKBONE", "Backbone", "Crop", "OmniModeler", "Tap", "VGG11", "load_backbone",
           "load_vgg11", "long_axis_deg", "prepare_crop", "random_vgg11"]
