"""Car detection: every detector is a SAHI `DetectionModel` run through sliced inference.

- `carnet.py`    the built-in learned car detector (weights ship in `weights/`)
- `training.py`  how those weights are made, from the simulator alone
- `builtin.py`   CarNet as a SAHI model
- `backends.py`  picking a detector by name: builtin, or any backend SAHI supports
- `sliced.py`    Detection records and sliced inference over a frame
- `files.py`     the detections JSON that `kr-detect` writes and `--detections` reads
- `sources.py`   a pipeline's detections: a model run per frame, or a file
"""

from .backends import DETECTORS, make_detection_model
from .files import read_detections, write_detections
from .sliced import Detection, SliceConfig, detect
from .sources import FileDetections, ModelDetections

__all__ = ["DETECTORS", "Detection", "FileDetections", "ModelDetections", "SliceConfig", "detect", "make_detection_model", "read_detections",
           "write_detections"]
