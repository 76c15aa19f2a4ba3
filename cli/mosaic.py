"""`kr-mosaic`: a mapping flight → a georeferenced orthomosaic GeoTIFF (a reference map for kr-locate --map)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from keyregion.alignment import align_frames
from keyregion.calibration import CalibrationConfig
from keyregion.fileio import atomic_files, check_new
from keyregion.flight import Flight
from keyregion.geo import ReferenceMap
from keyregion.georeference import GEOREF_METHODS, flight_georeferencer
from keyregion.mosaic import MAX_MOSAIC_PIXELS, MosaicConfig, build_mosaic, georeference_frames
from keyregion.plots import save_png
from keyregion.registration import registrar_engines

from ._common import entry_point, json_option, overwrite_option, quiet_option, report
from .map import calibration_line


@click.command(help=__doc__)
@click.argument("flight_path", metavar="FLIGHT", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="GeoTIFF to write (MAP.tif).")
@click.option("--gsd", "gsd_m", type=float, help="Metres per output pixel [default: the frames' median].")
@click.option("--georef", type=click.Choice(GEOREF_METHODS), default="telemetry", show_default=True,
              help="Place frames from the logged GPS/height/heading, or by keypoints against --map.")
@click.option("--map", "map_path", type=click.Path(path_type=Path), help="Reference map; needed by --georef keypoints.")
@click.option("--engine", type=click.Choice(registrar_engines(indexed_only=True)), default="sift", show_default=True,
              help="--georef keypoints: the keypoint engine.")
@click.option("--index", "index_path", type=click.Path(path_type=Path),
              help="--georef keypoints: map index file (kr-index); built and saved here when missing.")
@click.option("--self-calibrate/--no-self-calibrate", default=True, show_default=True,
              help="--georef telemetry: refine the logged camera attitudes from overlapping frames first.")
@click.option("--align/--no-align", default=True, show_default=True,
              help="--georef telemetry: fit the frames to each other where they overlap (turns, shifts, one scale), "
                   "GPS as the prior, so that seams meet.")
@click.option("--max-pixels", type=click.IntRange(min=1), default=MAX_MOSAIC_PIXELS, show_default=True,
              help="Refuse a bigger mosaic (it is held in memory while frames are warped into it).")
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=90, show_default=True,
              help="GeoTIFF JPEG quality; 100 is near-lossless.")
@click.option("--png", type=click.Path(path_type=Path), help="Also write a downscaled preview PNG.")
@overwrite_option
@quiet_option
@json_option
def mosaic_command(flight_path, output, gsd_m, georef, map_path, engine, index_path, self_calibrate, align, max_pixels,
                   jpeg_quality, png, overwrite, quiet, as_json) -> None:
    if output.suffix.lower() not in (".tif", ".tiff"):
        raise click.BadParameter(f"{output}: a mosaic is a GeoTIFF; name it .tif", param_hint="-o")
    outputs = [output, *([png] if png else [])]
    check_new(outputs, overwrite)
    config = MosaicConfig(gsd_m=gsd_m, max_pixels=max_pixels, jpeg_quality=jpeg_quality)
    flight = Flight.open(flight_path)
    ref_map = ReferenceMap.open(map_path) if map_path else None
    calibrate = CalibrationConfig() if self_calibrate and georef == "telemetry" else None
    start = time.perf_counter()
    georeferencer = flight_georeferencer(georef, flight, ref_map, index_path, progress=not quiet,
                                         calibrate=calibrate, engine=engine)
    georefs = georeference_frames(flight, georeferencer, progress=not quiet)
    alignment = None
    if align and georef == "telemetry":  # from the self-calibration's matches, where it made them
        made = georeferencer.calibration.photo_matches if georeferencer.calibration else None
        alignment = align_frames(flight, georefs, flight.telemetry, progress=not quiet, matches=made)
    mosaic = build_mosaic(flight, alignment.georefs if alignment else georefs, georeferencer.frame, config,
                          progress=not quiet)
    with atomic_files(outputs, overwrite) as stage:
        mosaic.write(stage(output), config.jpeg_quality)
        if png:
            save_png(stage(png), mosaic.preview())
    summary = {**mosaic.summary(), "georef": georef, "output": str(output),
               "seconds": round(time.perf_counter() - start, 2), **({"png": str(png)} if png else {}),
               **({"alignment": alignment.summary()} if alignment else {})}
    calibration = georeferencer.calibration
    if calibrate is not None:
        summary["self_calibration"] = calibration.summary() if calibration else {"pairs": 0}
        summary["warnings"] = calibration.warnings if calibration else []
    lines = [calibration_line(calibration)] if calibrate is not None else []
    lines += [alignment.line()] if alignment else []
    report(summary, as_json, [*lines,
        f"{summary['placed_frames']}/{summary['frames']} frames placed ({georef}) → {summary['width']}×"
        f"{summary['height']} px at {summary['gsd_m']} m/px, {summary['crs']}, {summary['coverage']:.0%} covered, "
        f"in {summary['seconds']} s → {output}"])


main = entry_point(mosaic_command, "kr-mosaic")

if __name__ == "__main__":
    main()
