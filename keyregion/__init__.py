"""keyregion: GPS-denied UAV localization from key-regions (parked cars) and keypoints."""

__version__ = "0.1.0"
