"""Turn real drone data into flight folders: a folder of photos (`photos`), a video with its
telemetry (`video`), or images with per-image parameter files (`params`); see `flight.py`
for the folder contract and `common` for what the three share.

Every importer reads and checks all telemetry before it writes anything, then builds the
folder through `fileio.atomic_folder`, so bad input leaves no OUT behind. Problems with the
input raise `TelemetryError` (an `InputError`) with one line naming the file and, where
there is one, the line.
"""

from .common import (
    DEFAULT_HFOV_DEG,
    PHOTO_SUFFIXES,
    FrameWriter,
    ImportSummary,
    TelemetryError,
    camera_attitude,
    lens_camera,
    scaled_camera,
)
from .params import PARAM_IMAGE_SUFFIXES, import_params, read_params
from .photos import (
    HEIGHT_TAGS,
    SENSOR_WIDTH_MM,
    Photo,
    import_photos,
    photo_attitude,
    photo_camera,
    read_photo,
    track_headings,
    xmp_values,
)
from .video import CSV_COLUMNS, CSV_OPTIONAL, Telemetry, import_video, read_srt, read_telemetry_csv, resample

__all__ = [
    "CSV_COLUMNS", "CSV_OPTIONAL", "DEFAULT_HFOV_DEG", "HEIGHT_TAGS", "PARAM_IMAGE_SUFFIXES", "PHOTO_SUFFIXES",
    "SENSOR_WIDTH_MM", "FrameWriter", "ImportSummary", "Photo", "Telemetry", "TelemetryError",
    "camera_attitude", "import_params", "import_photos", "import_video", "lens_camera", "photo_attitude",
    "photo_camera", "read_params", "read_photo", "read_srt", "read_telemetry_csv", "resample", "scaled_camera",
    "track_headings", "xmp_values",
]
