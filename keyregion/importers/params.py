"""Images with one parameter file each (the uas-columbus form: `GPS = lat,lon`,
`height = h`, `rotation = deg`) → flight folder."""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

from ..errors import InputError
from ..fileio import atomic_folder
from ..flight import TelemetryRow
from .common import (
    FrameWriter,
    ImportSummary,
    TelemetryError,
    finish,
    image_folder,
    image_size,
    lens_camera,
    note_missing_gps,
    parse_number,
    progress_bar,
    scaled_camera,
)

PARAM_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_PARAM_LINE = re.compile(r"^\s*([A-Za-z_]+)\s*=\s*(.*?)\s*$")


def read_params(path: Path, frame: int, time_s: float) -> TelemetryRow:
    """`GPS = lat,lon`, `height = h`, `rotation = deg` (the uas-columbus form) → the frame's
    telemetry, camera assumed nadir (the files have no pitch/roll, nor a time).
    `rotation` is the clockwise turn that makes the frame north-up: the image top's heading."""
    values: dict[str, float] = {}
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as text ({exc})") from None
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        match = _PARAM_LINE.match(line)
        if match is None:
            raise TelemetryError(f"{where}: expected 'name = value', got {line.strip()!r}")
        key, raw = match.group(1).lower(), match.group(2)
        if key == "gps":
            parts = raw.split(",")
            if len(parts) != 2:
                raise TelemetryError(f"{where}: GPS {raw!r} is not 'lat,lon'")
            values["lat"] = parse_number(parts[0], "latitude", where)
            values["lon"] = parse_number(parts[1], "longitude", where)
        elif key in ("height", "rotation"):
            values[key] = parse_number(raw, key, where)
    rotation = values.get("rotation")
    heading = None if rotation is None else rotation % 360.0
    return TelemetryRow(frame, time_s, values.get("lat"), values.get("lon"), values.get("height"), heading, 0.0, 0.0)


def import_params(src_dir: str | Path, out: str | Path, *, params_dir: str | Path | None = None, fps: float = 1.0,
                  hfov_deg: float | None = None, fx: float | None = None, max_width: int | None = None,
                  overwrite: bool = False, progress: bool = False) -> ImportSummary:
    """Images (SRC/images or SRC itself) with one parameter file each (SRC/params/<stem>.txt or
    beside the image) → flight folder, frames in name order."""
    started = time.perf_counter()
    src_dir, out = Path(src_dir), Path(out)
    image_dir = image_folder(src_dir)
    params_dir = Path(params_dir) if params_dir else src_dir / "params" if (src_dir / "params").is_dir() else image_dir
    if not 0 < fps < math.inf:
        raise InputError(f"--fps {fps}: give a rate > 0")
    images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in PARAM_IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"{image_dir}: no images ({', '.join(PARAM_IMAGE_SUFFIXES)})")
    params = {p.stem: p for p in params_dir.glob("*.txt")}
    warnings = []
    orphans = sorted(set(params) - {p.stem for p in images})
    if orphans:
        warnings.append(f"{len(orphans)} parameter file(s) without an image skipped: {', '.join(orphans)}")
    sizes = {path: image_size(path) for path in images}
    if len(set(sizes.values())) > 1:
        raise InputError(f"{image_dir}: images of more than one size; import each camera into its own flight folder")
    rows = [read_params(params[path.stem], frame, frame / fps) if path.stem in params
            else TelemetryRow(frame, frame / fps) for frame, path in enumerate(images)]
    without = [p.name for p in images if p.stem not in params]
    if without:
        warnings.append(f"{len(without)} image(s) without a parameter file keep empty telemetry: {', '.join(without)}")
    note_missing_gps(rows, warnings, "images")
    w, h = sizes[images[0]]
    camera, lens = lens_camera(w, h, fx, hfov_deg)
    notes = [f"{len(images)} images of {image_dir} with parameter files from {params_dir}.",
             (f"The files give position (GPS), height and rotation only. Missing: capture times (time_s is the "
              f"frame number at a nominal {fps:g} fps), camera intrinsics ({lens}), height units and datum "
              "(taken as metres above ground), and camera pitch/roll (assumed nadir)."),
             ("heading_deg is the files' rotation (the clockwise turn that makes the frame north-up); "
              "its sign convention is not verified. Frame names may jump between sequences.")]
    with atomic_folder(out, overwrite) as root:
        writer = FrameWriter(root, max_width)
        for frame, path in enumerate(progress_bar(images, progress, "writing frames")):
            writer.write_file(frame, path, w, h)
        frames = [{"frame": i, "file": p.name, "params": params[p.stem].name if p.stem in params else None}
                  for i, p in enumerate(images)]
        return finish(root, out, scaled_camera(camera, *writer.size(w, h)), fps, f"params:{src_dir}", notes, rows,
                      frames, warnings, started)
