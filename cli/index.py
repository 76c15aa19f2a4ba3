"""`kr-index`: a reference map's keypoint index, built once (kr-map --georef keypoints and
kr-locate's keypoint modes read it with --index)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from keyregion.geo import ReferenceMap
from keyregion.mapindex import IndexConfig, MapIndex, index_engines
from keyregion.matchers import make_matcher, parse_engine_options

from ._common import engine_option, entry_point, json_option, overwrite_option, quiet_option, report

_defaults = IndexConfig()


@click.command(help=__doc__)
@click.argument("map_path", metavar="MAP", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="Index file to write (.npz).")
@click.option("--matcher", type=click.Choice(index_engines()), default="sift", show_default=True)
@click.option("--features-per-mpx", default=_defaults.features_per_mpx, show_default=True,
              help="Feature density cap per tile (scales the index with map area).")
@click.option("--nms-radius-px", default=_defaults.nms_radius_px, show_default=True,
              help="Keep one keypoint per radius: sets the reference size (the paper compared 1224 and 6115).")
@click.option("--levels", default=_defaults.levels, show_default=True,
              help="Pyramid levels (2 adds a half-resolution copy for frames coarser than the map).")
@click.option("--tile-px", default=_defaults.tile_px, show_default=True, help="Tile size the map is read in.")
@engine_option
@overwrite_option
@quiet_option
@json_option
def index(map_path, output, matcher, features_per_mpx, nms_radius_px, levels, tile_px, engine_options, overwrite,
          quiet, as_json) -> None:
    if output.exists() and not overwrite:
        raise click.UsageError(f"{output} already exists; choose another path or pass --overwrite")
    if output.suffix != ".npz":
        raise click.UsageError(f"{output}: a map index is saved as .npz")
    ref_map = ReferenceMap.open(map_path)
    config = IndexConfig(tile_px=tile_px, features_per_mpx=features_per_mpx, nms_radius_px=nms_radius_px,
                         levels=levels)
    start = time.perf_counter()
    engine = make_matcher(matcher, **parse_engine_options(matcher, engine_options))
    built = MapIndex.build(ref_map, engine, config, progress=not quiet)
    built.save(output)
    seconds = time.perf_counter() - start
    summary = {"map": str(map_path), "output": str(output), "matcher": matcher, "keypoints": len(built),
               "map_px": [ref_map.width, ref_map.height], "gsd_m": round(ref_map.gsd_m, 4),
               "seconds": round(seconds, 2), "bytes": output.stat().st_size}
    report(summary, as_json, [f"{len(built)} {matcher} keypoints of {ref_map.width}×{ref_map.height} px "
                              f"in {seconds:.1f} s → {output}"])


main = entry_point(index, "kr-index")

if __name__ == "__main__":
    main()
