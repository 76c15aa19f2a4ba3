"""`kr-import`: real drone data → a flight folder (frames, telemetry.csv, flight.json) that
kr-detect, kr-map and kr-locate read like a simulated flight."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import click

from keyregion.importers import (
    DEFAULT_HFOV_DEG,
    ImportSummary,
    import_params,
    import_photos,
    import_video,
)

from ._common import entry_point, json_option, overwrite_option, quiet_option, report

max_width_option = click.option(
    "--max-width", type=click.IntRange(min=16),
    help="Resize frames to at most this width (INTER_AREA), intrinsics scaled alike [default: keep size].")
fx_option = click.option("--fx", type=click.FloatRange(min=0, min_open=True),
                         help="Focal length in pixels of the source images; overrides the lens guess.")
hfov_option = click.option("--hfov-deg", type=float, help=f"Horizontal field of view of the frames "
                           f"[default: {DEFAULT_HFOV_DEG}, a 24 mm-equivalent DJI lens].")
path_argument = click.argument("out", type=click.Path(path_type=Path))


def output_options(command):
    """The options every import takes: frame size, and how OUT is written and reported."""
    for option in (json_option, quiet_option, overwrite_option, max_width_option):
        command = option(command)
    return command


def _report(summary: ImportSummary, as_json: bool) -> None:
    camera = summary.camera
    line = (f"{summary.out}: {summary.frames} frames ({summary.with_gps} with GPS), "
            f"{camera['width']}×{camera['height']} px, fx {camera['fx']:.1f}, {summary.fps:g} fps "
            f"from {summary.source} ({summary.seconds} s)")
    report(asdict(summary), as_json, [line])


@click.group(help=__doc__)
def import_() -> None:
    pass


@import_.command()
@click.argument("src", metavar="DIR", type=click.Path(path_type=Path))
@path_argument
@fx_option
@click.option("--sensor-width-mm", type=click.FloatRange(min=0, min_open=True),
              help="Sensor width for fx from the EXIF focal length (instead of the 35 mm equivalent).")
@click.option("--ground-alt-m", type=float, metavar="M",
              help="Photos without an XMP height: the ground's elevation, so alt_m = EXIF GPSAltitude - M "
                   "(M in GPSAltitude's datum).")
@click.option("--takeoff-alt-m", type=float, metavar="M",
              help="Photos without an XMP height: the take-off point's GPSAltitude, so alt_m = GPSAltitude - M "
                   "(height above take-off).")
@output_options
def photos(src, out, max_width, fx, sensor_width_mm, ground_alt_m, takeoff_alt_m, overwrite, quiet, as_json) -> None:
    """Drone photos in DIR (EXIF GPS, time, lens; XMP height, DJI XMP attitude) → flight folder OUT.

    fx comes from --fx, else the focal length over --sensor-width-mm, else the 35 mm
    equivalent (fx = f35 / 36 × width), else the sensor width of a known DJI model. The
    height is DJI's RelativeAltitude or the Pix4D-style Camera:AboveGroundAltitude (Parrot),
    else EXIF GPSAltitude less --ground-alt-m or --takeoff-alt-m; without an attitude the
    heading follows the GPS track and the camera is taken as nadir. For the car detector
    (~0.1 m/px) DJI Mini 2 photos at ~110 m (4000 px, 4 cm/px) want --max-width 1600.
    """
    _report(import_photos(src, out, max_width=max_width, fx=fx, sensor_width_mm=sensor_width_mm,
                          ground_alt_m=ground_alt_m, takeoff_alt_m=takeoff_alt_m, overwrite=overwrite,
                          progress=not quiet), as_json)


@import_.command()
@click.argument("file", type=click.Path(path_type=Path))
@path_argument
@click.option("--srt", type=click.Path(path_type=Path), help="DJI subtitle track (.SRT) with the GPS log.")
@click.option("--telemetry", type=click.Path(path_type=Path),
              help="CSV log: time_s,lat,lon,alt_m,heading_deg[,roll_deg,pitch_deg] (time_s from the video start).")
@click.option("--every", type=int, help="Keep every Nth video frame.")
@click.option("--fps", type=float, help="Keep about this many frames per second (instead of --every).")
@hfov_option
@fx_option
@output_options
def video(file, out, srt, telemetry, every, fps, hfov_deg, fx, max_width, overwrite, quiet, as_json) -> None:
    """Frames of a video FILE with its telemetry, interpolated to frame times → flight folder OUT."""
    _report(import_video(file, out, srt=srt, telemetry_csv=telemetry, every=every, fps=fps, hfov_deg=hfov_deg, fx=fx,
                         max_width=max_width, overwrite=overwrite, progress=not quiet), as_json)


@import_.command()
@click.argument("src", metavar="DIR", type=click.Path(path_type=Path))
@path_argument
@click.option("--params-dir", type=click.Path(path_type=Path),
              help="Where the <image stem>.txt files are [default: DIR/params, else beside the images].")
@click.option("--fps", default=1.0, show_default=True, help="Nominal frame rate (the files give no times).")
@hfov_option
@fx_option
@output_options
def params(src, out, params_dir, fps, hfov_deg, fx, max_width, overwrite, quiet, as_json) -> None:
    """Images in DIR (or DIR/images) with a `GPS = lat,lon` / `height = h` / `rotation = deg` text file
    each (as in uas-columbus) → flight folder OUT."""
    _report(import_params(src, out, params_dir=params_dir, fps=fps, hfov_deg=hfov_deg, fx=fx, max_width=max_width,
                          overwrite=overwrite, progress=not quiet), as_json)


main = entry_point(import_, "kr-import")

if __name__ == "__main__":
    main()
