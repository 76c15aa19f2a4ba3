"""`kr-sim`: synthetic worlds and flights with ground truth (the benchmark and the embedded example)."""

from __future__ import annotations

from pathlib import Path

import click

from keyregion.sim.city import CityConfig, write_city
from keyregion.sim.fly import FEET, FlightConfig, simulate_flight
from keyregion.sim.paper import make_paper_setup
from keyregion.sim.paths import PATHS
from keyregion.sim.world import PAPER_SITE, WorldConfig, load_world, make_world, write_world

from ._common import entry_point, json_option, overwrite_option, quiet_option, report

_defaults = FlightConfig()


def world_options(command):
    """The options a world is rendered with (`kr-sim world`, and every district of `kr-sim city`), and the output's."""
    for option in reversed([
        click.option("--gsd", default=0.05, show_default=True,
                     help="Flight-day ground resolution (m/px); finer than any frame."),
        click.option("--map-gsd", default=0.15, show_default=True,
                     help="Reference map resolution (m/px), satellite-like."),
        click.option("--lat", default=PAPER_SITE[0], show_default=True, help="Latitude of the centre."),
        click.option("--lon", default=PAPER_SITE[1], show_default=True, help="Longitude of the centre."),
        overwrite_option, quiet_option, json_option]):
        command = option(command)
    return command


@click.group(help=__doc__)
def sim() -> None:
    pass


@sim.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Layout, cars and textures all follow from it.")
@click.option("--size-m", default=500.0, show_default=True, help="Side of the square world (m).")
@world_options
def world(out, seed, size_m, gsd, map_gsd, lat, lon, overwrite, quiet, as_json) -> None:
    """Write a world folder: OUT/world.json, OUT/ground.tif, OUT/map.tif (another day), previews."""
    config = WorldConfig(seed=seed, size_m=size_m, gsd_m=gsd, map_gsd_m=map_gsd, lat=lat, lon=lon)
    summary = write_world(make_world(config), out, overwrite=overwrite, progress=not quiet)
    report(summary, as_json, [f"world {out}: {summary['cars']} cars in {summary['lots']} lots, "
                              f"{size_m:.0f} m at {gsd} m/px, map at {map_gsd} m/px ({summary['seconds']} s)"])


@sim.command()
@click.argument("world_dir", metavar="WORLD", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--path", "path_kind", type=click.Choice(PATHS), default=_defaults.path, show_default=True)
@click.option("--altitude-ft", type=float, help="Height above ground in feet [default: 300].")
@click.option("--altitude-m", type=float, help="Height above ground in metres (instead of --altitude-ft).")
@click.option("--speed", default=_defaults.speed_mps, show_default=True, help="Ground speed (m/s).")
@click.option("--fps", default=_defaults.fps, show_default=True, help="Frame rate (frames per second).")
@click.option("--width", default=_defaults.width, show_default=True)
@click.option("--height", default=_defaults.height, show_default=True)
@click.option("--hfov", default=_defaults.hfov_deg, show_default=True, help="Horizontal field of view (deg).")
@click.option("--area-m", type=float, help="Side of the square flown over [default: as large as fits].")
@click.option("--camera-tilt-deg", default=0.0, show_default=True, help="Fixed forward mount tilt, not logged.")
@click.option("--attitude-jitter-deg", default=_defaults.attitude_jitter_deg, show_default=True)
@click.option("--blur", default=0, show_default=True, help="Gaussian blur kernel (0, 3, 5, 7 ...).")
@click.option("--noise", default=_defaults.noise_sigma, show_default=True, help="Sensor noise sigma (grey levels).")
@click.option("--jpeg-quality", default=_defaults.jpeg_quality, show_default=True)
@click.option("--exposure", default=1.0, show_default=True, help="Brightness factor (light change).")
@click.option("--moved", default=0.0, show_default=True, help="Share of cars moved to other stalls.")
@click.option("--removed", default=0.0, show_default=True, help="Share of cars gone.")
@click.option("--added", default=0.0, show_default=True, help="New cars, as a share of the parked ones.")
@click.option("--gps-sigma-m", default=_defaults.gps_sigma_m, show_default=True, help="Logged GPS drift (1 sigma).")
@click.option("--gps-denied", is_flag=True, help="Log no lat/lon at all.")
@click.option("--video", is_flag=True, help="Also write OUT/flight.mp4.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@overwrite_option
@quiet_option
@json_option
def flight(world_dir, out, path_kind, altitude_ft, altitude_m, speed, fps, width, height, hfov, area_m,
           camera_tilt_deg, attitude_jitter_deg, blur, noise, jpeg_quality, exposure, moved, removed, added,
           gps_sigma_m, gps_denied, video, seed, overwrite, quiet, as_json) -> None:
    """Fly over WORLD and write the flight folder OUT (frames, telemetry.csv, truth.csv)."""
    if altitude_ft is not None and altitude_m is not None:
        raise click.UsageError("give --altitude-ft or --altitude-m, not both")
    altitude = altitude_m if altitude_m is not None else (altitude_ft if altitude_ft is not None else 300.0) * FEET
    config = FlightConfig(
        path=path_kind, altitude_m=altitude, speed_mps=speed, fps=fps, width=width, height=height, hfov_deg=hfov,
        area_m=area_m, camera_tilt_deg=camera_tilt_deg, attitude_jitter_deg=attitude_jitter_deg, blur=blur,
        noise_sigma=noise, jpeg_quality=jpeg_quality, exposure=exposure, moved_fraction=moved,
        removed_fraction=removed, added_fraction=added, gps_sigma_m=gps_sigma_m, gps_denied=gps_denied,
        video=video, seed=seed,
    )
    config.validate()
    summary = simulate_flight(load_world(world_dir), config, out, overwrite=overwrite, progress=not quiet)
    report(summary, as_json, [f"flight {out}: {summary['frames']} frames, {summary['path']} "
                              f"{summary['length_m']:.0f} m at {summary['altitude_m']:.1f} m "
                              f"({summary['frame_gsd_m']} m/px, {summary['seconds']} s)"])


@sim.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--with-blur", is_flag=True, help="Also Flight Path #2 at 300 ft with blur 3, 5, 7 (Table 3).")
@overwrite_option
@quiet_option
@json_option
def paper(out, seed, with_blur, overwrite, quiet, as_json) -> None:
    """The paper's setup: OUT/world, OUT/fp1_300ft (mapping), OUT/fp2_200ft and OUT/fp2_300ft."""
    summary = make_paper_setup(out, seed=seed, with_blur=with_blur, overwrite=overwrite, progress=not quiet)
    lines = [f"paper setup {out} ({summary['seconds']} s):",
             f"  world: {summary['world']['cars']} cars, map {summary['world']['reference_cars']} other-day cars"]
    lines += [f"  {name}: {f['frames']} frames, {f['path']} at {f['altitude_m']:.1f} m" for name, f in summary["flights"].items()]
    report(summary, as_json, lines)


def _grid(ctx, param, value: str) -> tuple[int, int]:
    rows, sep, cols = value.lower().partition("x")
    if not (sep and rows.isdigit() and cols.isdigit()):
        raise click.BadParameter(f"{value!r} is not ROWSxCOLS, e.g. 4x4")
    return int(rows), int(cols)


@sim.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--districts", default="2x2", show_default=True, callback=_grid,
              help="ROWSxCOLS districts, each a world of --district-m with its own mapping flights.")
@click.option("--district-m", default=500.0, show_default=True, help="Side of a district (m).")
@click.option("--flights", "flights_per_district", type=click.IntRange(0, 10), default=1, show_default=True,
              help="Mapping flights a district (the same lawnmower, other sensor noise).")
@click.option("--fps", default=1.0, show_default=True, help="Mapping flights' frame rate (0.5: half the frames).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@world_options
def city(out, districts, district_m, flights_per_district, fps, seed, gsd, map_gsd, lat, lon, overwrite, quiet,
         as_json) -> None:
    """A city: OUT/city.json, OUT/preview.png, and a world with its mapping flights per district (OUT/rRcC/),
    written one district at a time (map them all with `kr-map OUT/*/map* --georef telemetry`)."""
    config = CityConfig(rows=districts[0], cols=districts[1], district_m=district_m,
                        flights_per_district=flights_per_district, fps=fps, seed=seed, gsd_m=gsd, map_gsd_m=map_gsd,
                        lat=lat, lon=lon)
    summary = write_city(config, out, overwrite=overwrite, progress=not quiet)
    report(summary, as_json, [f"city {out}: {summary['districts']} districts, {summary['area_km2']} km², "
                              f"{summary['cars']} cars, {len(summary['flights'])} mapping flights "
                              f"({summary['seconds']} s)"])


main = entry_point(sim, "kr-sim")

if __name__ == "__main__":
    main()
