"""`kr-dict`: look into, check, merge, convert and tile identity dictionaries (the JSON files kr-map writes,
or folders of tiles: DICT is either)."""

from __future__ import annotations

from pathlib import Path

import click

from keyregion.dictionary import VERSION, VERSIONS, DictionaryError, IdentityDictionary
from keyregion.dictionary import merge as merge_dictionaries
from keyregion.errors import InputError
from keyregion.geo import ReferenceMap
from keyregion.plots import draw_identities
from keyregion.text import printable
from keyregion.tiles import (CELL_M, TILE_VERSION, TILE_VERSIONS, TiledDictionary, check_tiles, load_dictionary,
                             merge_into_tiles, whole, write_tiles)

from ._common import entry_point, json_option, overwrite_option, report

_dict_argument = click.argument("path", metavar="DICT", type=click.Path(path_type=Path))


@click.group(help=__doc__)
def kr_dict() -> None:
    pass


@kr_dict.command()
@_dict_argument
@click.option("--png", type=click.Path(path_type=Path), help="Draw the identities (ground quads and ids) to this PNG.")
@click.option("--map", "map_path", type=click.Path(path_type=Path),
              help="Reference map to draw them over (GeoTIFF, or an image with its anchor JSON).")
@json_option
def info(path, png, map_path, as_json) -> None:
    """What DICT holds: identities, detections, encoder, area, size on disk (a tile folder: all its tiles)."""
    if map_path is not None and png is None:
        raise InputError("--map is the background of the picture: give --png OUT.png too")
    loaded = load_dictionary(path)
    dictionary = whole(loaded)
    s = dictionary.summary()
    text = {k: printable(v) for k, v in s.items() if isinstance(v, str)}  # the file's strings: no terminal escapes
    merged = f" + {s['flights'] - 1} merged" if s["flights"] > 1 else ""
    upgrade = f" (kr-dict convert writes version {VERSION}, a third of the size)" if s["version"] < VERSION else ""
    lines = [(f"{printable(path)}: {s['identities']} identities, {s['detections']} detections "
              f"({s['avg_detections']} per identity, at most {s['max_detections']}), descriptors of "
              f"{s['descriptor_dim']} numbers"),
             (f"flight {text['flight']}{merged}: {s['registered_frames']}/{s['frames']} frames registered by "
              f"{text['georef']}; created {text['created']}; format version {s['version']}{upgrade}"),
             (f"encoder {text['encoder']} on {printable(', '.join(s['encoder_layers']))}; detector {text['detector']}; "
              f"IoU threshold {s['iou_threshold']}")]
    if s["area_m2"] is not None:
        lines.append(f"area {s['area_m2']:.0f} m² ({s['extent_m'][0]:.0f} m east × {s['extent_m'][1]:.0f} m north); "
                     f"{s['bytes']} bytes, {s['bytes_per_identity']} per identity, "
                     f"{s['bytes_per_detection']} per detection")
    if isinstance(loaded, TiledDictionary):
        s.update(tiles=len(loaded.tiles), cell_m=loaded.cell_m)
        smaller = (f" (kr-dict tile --format-version {TILE_VERSION} writes them at about half the size)"
                   if loaded.dictionary_version < TILE_VERSION else "")
        lines.append(f"{len(loaded.tiles)} tiles of {loaded.cell_m:g} m, at most "
                     f"{max(t.identities for t in loaded.tiles.values())} identities in one; tiles of format "
                     f"version {loaded.dictionary_version}{smaller}")
    if png is not None:
        draw_identities(png, dictionary, ReferenceMap.open(map_path) if map_path is not None else None)
        s["png"] = str(png)
        lines.append(f"identities → {png}")
    report(s, as_json, lines)


@kr_dict.command()
@_dict_argument
@json_option
def validate(path, as_json) -> None:
    """Check DICT against the format (schema and consistency; a tile folder: its manifest and every tile, one at a
    time): exit 0 if valid, else 2 and the first problem."""
    try:
        dictionary = load_dictionary(path)
        if isinstance(dictionary, TiledDictionary):
            for _ in check_tiles(dictionary):
                pass
            s = dictionary.manifest()
        else:
            s = dictionary.summary()
    except DictionaryError as exc:
        if as_json:
            report({"valid": False, "path": str(path), "problem": str(exc)}, True)
        raise
    tiles = {"tiles": len(s["tiles"])} if "tiles" in s else {}
    report({"valid": True, "path": str(path), "identities": s["identities"], "detections": s["detections"], **tiles},
           as_json, [f"{printable(path)}: valid ({s['identities']} identities, {s['detections']} detections"
                     + (f", {tiles['tiles']} tiles)" if tiles else ")")])


@kr_dict.command()
@click.argument("first", metavar="A", type=click.Path(path_type=Path))
@click.argument("second", metavar="B", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Merged dictionary to write (a tile folder when A is one).")
@click.option("--distance-m", default=1.5, show_default=True, type=float,
              help="Identities whose ground centres are mutual nearest neighbours within this become one.")
@overwrite_option
@json_option
def merge(first, second, output, distance_m, overwrite, as_json) -> None:
    """Join two mapping flights' dictionaries (made with the same encoder) over overlapping ground. A tile folder
    A is merged tile by tile: only the tiles B's identities come near are read and rewritten."""
    a, b = load_dictionary(first), whole(load_dictionary(second))
    tiled = {}
    if isinstance(a, TiledDictionary):
        folder, merged, touched = merge_into_tiles(a, b, output, distance_m, overwrite)
        a_identities = sum(t.identities for t in a.tiles.values())
        joined = sum(a.tiles[t].identities for t in touched) + len(b.identities) - len(merged.identities)
        s = folder.manifest()
        s["flights"] = len(folder.sources)
        tiled = {"tiles": len(folder.tiles), "retiled": len(touched), "cell_m": folder.cell_m}
    else:
        merged = merge_dictionaries(a, b, distance_m)
        merged.save(output, overwrite=overwrite)
        a_identities = len(a.identities)
        joined = a_identities + len(b.identities) - len(merged.identities)
        s = merged.summary()
    warnings = []
    if a.detector != b.detector:
        warnings.append(f"{second} was detected with other settings; the merged dictionary records {first}'s")
    if a.association.get("iou_threshold") != b.association.get("iou_threshold"):
        warnings.append(f"{second} was associated at IoU {b.association.get('iou_threshold')}, {first} at "
                        f"{a.association.get('iou_threshold')}")
    summary = {"identities": s["identities"], "detections": s["detections"], "joined": joined,
               "a_identities": a_identities, "b_identities": len(b.identities), "flights": s["flights"],
               "distance_m": distance_m, "output": str(output), "warnings": warnings, **tiled}
    where = f" ({tiled['retiled']} of its tiles rewritten, {tiled['tiles']} now)" if tiled else ""
    line = (f"{a_identities} + {len(b.identities)} identities, {joined} seen in both (within {distance_m} m) "
            f"→ {s['identities']} identities, {s['detections']} detections → {output}{where}")
    report(summary, as_json, [line])


@kr_dict.command()
@_dict_argument
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="Dictionary to write.")
@click.option("--format-version", "version", type=click.IntRange(1, VERSIONS[-1]), default=VERSION,
              show_default=True,
              help="2: descriptors as float16; 3: product-quantized (a byte per 4 numbers and a ~0.5 MB codebook: the "
                   "smaller beyond a few thousand identities); 1: as decimal text, for keyregion releases that read "
                   "only version 1.")
@overwrite_option
@json_option
def convert(path, output, version, overwrite, as_json) -> None:
    """Rewrite DICT in another format version (by default the current one); identities and encoder unchanged."""
    dictionary = IdentityDictionary.load(path)
    dictionary.save(output, overwrite=overwrite, version=version)
    written = output.stat().st_size
    n = len(dictionary.identities)
    summary = {"path": str(path), "output": str(output), "from_version": dictionary.file_version, "version": version,
               "identities": n, "bytes_in": dictionary.file_bytes, "bytes": written,
               "bytes_per_identity": round(written / n) if n else None}
    per_identity = f", {summary['bytes_per_identity']} per identity" if n else ""
    line = (f"{printable(path)} (version {dictionary.file_version}, {dictionary.file_bytes} bytes) → "
            f"{printable(output)} (version {version}, {written} bytes{per_identity})")
    report(summary, as_json, [line])


@kr_dict.command()
@_dict_argument
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="Tile folder to write.")
@click.option("--cell-m", default=CELL_M, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Side of a tile's square of ground, metres of the dictionary's local frame.")
@click.option("--format-version", "version", type=click.Choice([str(v) for v in TILE_VERSIONS]),
              default=str(TILE_VERSION), show_default=True,
              help="The tiles' format: 3, product-quantized against one codebook in the manifest (~1.9 kB an "
                   "identity in the tiles); 2, float16 descriptors (about twice the folder).")
@overwrite_option
@json_option
def tile(path, output, cell_m, version, overwrite, as_json) -> None:
    """Split DICT into a folder of tiles by ground cell (manifest.json + tiles/), which kr-locate reads a few at a
    time; a tile folder DICT is re-tiled."""
    tiled = write_tiles(whole(load_dictionary(path)), output, cell_m, overwrite, version=int(version))
    s = tiled.manifest()
    most = max(t.identities for t in tiled.tiles.values())
    per_identity = round(tiled.bytes / s["identities"])
    summary = {"path": str(path), "output": str(output), "cell_m": cell_m, "version": int(version),
               "tiles": len(tiled.tiles), "identities": s["identities"], "detections": s["detections"],
               "views": s["views"], "max_tile_identities": most, "bytes": tiled.bytes,
               "bytes_per_identity": per_identity}
    line = (f"{printable(path)}: {s['identities']} identities → {len(tiled.tiles)} tiles of {cell_m:g} m (at most "
            f"{most} identities in one), version {version}, {tiled.bytes} bytes ({per_identity} an identity) → "
            f"{printable(output)}")
    report(summary, as_json, [line])


main = entry_point(kr_dict, "kr-dict")

if __name__ == "__main__":
    main()
