"""Car detection: every detector is a SAHI `DetectionModel` run through sliced inference.

- `carnet.py`    the built-in learned car detector (weights ship in `weights/`; how they are made,
                 from the simulator alone, is developer code: `keyregion.bench.training`)
- `builtin.py`   CarNet as a SAHI model
- `backends.py`  picking a detector by name: builtin, or any backend SAHI supports
- `sliced.py`    Detection records and sliced inference over a frame
- `files.py`     the detections JSON that `kr-detect` writes and `--detections` reads
- `sources.py`   a pipeline's detections: a model run per frame, or a file
"""

from .backends import DETECTORS, make_detection_model
from .files import read_detections, write_detections
from .sliced import Detection, SliceConfig, detect
from .sources import DetectorSpec, FileDetections, ModelDetections, detection_source

__all__ = ["DETECTORS", "Detection", "DetectorSpec", "FileDetections", "ModelDetections", "SliceConfig", "detect", "make_detection_model", "detection_source",
           "read_detections", "write_detections"]
