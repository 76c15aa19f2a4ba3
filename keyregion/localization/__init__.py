"""kr-locate: where the camera is, frame by frame, without GPS. One module per stage:

- `config.py`      `LocateConfig`, every knob of the key-region fix
- `identities.py`  re-identification: `IdentityIndex` (k-NN vote, guided matching) → `Match`
- `pose.py`        `solve_ground_pose`: matches → `Fix` (IMU-rectified similarity or PnP)
- `chain.py`       `FrameChain`: the matches of consecutive frames behind one pose
- `localizers.py`  the `Localizer` protocol and its `Prior`; key-region, keypoint, fallback
- `factory.py`     `build_localizer(mode, ...)`: a localizer from what the user gave
- `loop.py`        `locate_flight` / `locate_frames`: frames → fixes → Kalman filter → track points
"""

from .chain import FrameChain
from .config import ChainConfig, LocateConfig
from .focus import FocusConfig
from .factory import FUSED, KEY_REGION, build_localizer, default_mode, keypoint_engine, localizer_modes
from .identities import IdentityIndex, Match
from .localizers import FallbackLocalizer, KeypointLocalizer, KeyRegionLocalizer, Localizer, Prior
from .loop import INIT_SIGMA_M, FrameResult, compass_warnings, locate_flight, locate_frames, stage_seconds
from .pose import Fix, choose_pose, level_pose, predicted_ground, rectified_offsets, solve_ground_pose, tilted_pose

__all__ = ["FUSED", "INIT_SIGMA_M", "KEY_REGION", "ChainConfig", "FallbackLocalizer", "FocusConfig", "Fix",
           "FrameChain", "FrameResult", "IdentityIndex", "KeyRegionLocalizer", "KeypointLocalizer", "LocateConfig",
           "Localizer", "Match", "Prior", "build_localizer", "choose_pose", "compass_warnings", "default_mode",
           "keypoint_engine", "level_pose", "locate_flight", "locate_frames", "localizer_modes", "predicted_ground",
           "rectified_offsets", "solve_ground_pose", "stage_seconds", "tilted_pose"]
