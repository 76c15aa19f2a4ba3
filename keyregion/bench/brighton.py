"""brighton-beach (real DJI Phantom 3 photos, nadir gimbal): the reverse line localized from the other two.

    kr-eval real OUT --only brighton-beach

Three lines over a beach parking area at ~40 m: DJI_0018–0023 and DJI_0030–0035 flown north-east,
DJI_0024–0029 south-west between them. The 4000×2250 photos (1.8 cm/px) are imported at the width
that puts the ground at 0.1 m/px like ilkeston's (computed from the EXIF focal length), the two
outer lines are mapped and the reverse line is localized GPS-denied (`flights.py`).

The IFD0 `DateTime` of the reverse line reads 19:24 (the others 16:32–16:34); `kr-import photos`
reads `DateTimeOriginal`, which is in order, and the lines are split by photo name and heading,
so nothing here leans on the clock across lines (within the localized line its times are consistent).
"""

from __future__ import annotations

from pathlib import Path

from .flights import CrossLine, cross_line, exif_max_width, import_flight

REVERSE_LINE = 2  # DJI_0024–0029, the second line in photo-name order


def brighton_parts(data: Path, work: Path) -> CrossLine:
    """The reverse line localized from the two outer lines."""
    work.mkdir(parents=True, exist_ok=True)
    width, how = exif_max_width(data)
    flight = import_flight(data, work / "flight", width)
    return cross_line("brighton-beach", "the reverse line localized from the other two", flight, work,
                      [f"Import width from the EXIF: {how}. The gimbal is logged (−90°, nadir); "
                       "`--level-from-overlaps` is used all the same, as the protocol does for every line.",
                       "Seen by hand when this check was written: the reverse line's photos are oriented like the "
                       "outer lines' (along it the scene moves up the image, and its photos match overlapping ones "
                       "of line 1 at a relative rotation of a few degrees, not ~180°), while their XMP gimbal and "
                       "flight yaw say south-west; kr-locate refuses a fit more than 30° from the logged heading. "
                       "The `(--no-compass)` row is kr-locate with the logged heading ignored."],
                      targets=(REVERSE_LINE,), no_compass=True)


def brighton_section(data: Path, work: Path) -> list:
    """The brighton-beach check of `kr-eval real`."""
    return [brighton_parts(data, work).table]
