"""`kr-data`: the real data sets keyregion is checked on. `list` shows each set's licence and
use, `fetch` puts a copy checked file by file against the manifest's SHA-256 into the cache
(from the source repository at its pinned commit, or from an offline mirror with --from DIR),
`path` says where the cache is."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import click

from keyregion.datasets import check_fetchable, default_data_root, fetch as fetch_set, load_manifest, named_sets
from keyregion.errors import InputError

from ._common import entry_point, json_option, quiet_option, report

_ROOT_HELP = "$KEYREGION_DATA, else $XDG_CACHE_HOME/keyregion/data or ~/.cache/keyregion/data"


def _mb(size: int) -> str:
    return f"{size / 1e6:.1f} MB"


@click.group(help=__doc__)
def kr_data() -> None:
    pass


@kr_data.command(name="list")
@json_option
def list_sets(as_json) -> None:
    """The known sets: licence, use (training allowed or evaluation only), size, source and pinned commit."""
    root = default_data_root()
    lines, rows = [f"cache: {root}"], []
    for s in load_manifest().values():
        fetched = (root / s.name).is_dir()
        how = "mirror only: --from DIR" if s.mirror_only else "fetchable"
        lines += [f"{s.name} ({len(s.files)} files, {_mb(s.size)}; {how}{'; fetched' if fetched else ''}): "
                  f"{s.licence} — {s.use}",
                  f"    {s.description}; from {s.repo}@{s.commit[:7]}"]
        rows.append({"name": s.name, "licence": s.licence, "use": s.use, "training_allowed": s.training_allowed,
                     "parts": [asdict(p) for p in s.parts], "description": s.description, "files": len(s.files),
                     "bytes": s.size, "repo": s.repo, "commit": s.commit, "fetchable": s.mirror_only is None,
                     "fetched": fetched})
    report({"root": str(root), "sets": rows}, as_json, lines)


@kr_data.command()
@click.argument("names", nargs=-1, required=True, metavar="NAME...")
@click.option("--from", "mirror", type=click.Path(path_type=Path),
              help="Copy from an offline mirror laid out as DIR/NAME/... instead of downloading.")
@click.option("--dest", type=click.Path(path_type=Path), help=f"Where to put the sets [default: {_ROOT_HELP}].")
@click.option("--force", is_flag=True, help="Fetch a set again that is there already (the old copy stays until "
                                            "the new one has verified).")
@quiet_option
@json_option
def fetch(names, mirror, dest, force, quiet, as_json) -> None:
    """Fetch the named sets, each file checked against the manifest; a set is complete or absent, never half."""
    sets = named_sets(names)
    if mirror is not None and not mirror.is_dir():
        raise InputError(f"{mirror}: no such mirror folder (expected {mirror}/NAME/... for each set)")
    dest = dest or default_data_root()
    for s in sets:
        if force or not (dest / s.name).exists():
            check_fetchable(s, mirror)
    lines, done = [], {}
    for s in sets:
        got = fetch_set(s, dest, mirror, force, progress=not quiet)
        lines.append(f"{s.name}: {s.licence} — {s.use} ({s.terms})")  # with what was fetched: a refusal is one line
        if got.status == "present":
            lines.append(f"{s.name}: already in {got.folder} (--force fetches it again)")
        else:
            origin = f"{mirror / s.name}" if mirror is not None else f"{s.repo}@{s.commit[:7]}"
            left_out = f"; left out, only in a mirror: {', '.join(got.left_out)}" if got.left_out else ""
            lines.append(f"{s.name}: {got.files} files ({_mb(got.bytes)}) verified from {origin} → {got.folder}"
                         f"{left_out}")
        done[s.name] = {"status": got.status, "folder": str(got.folder), "files": got.files, "bytes": got.bytes,
                        "left_out": list(got.left_out), "licence": s.licence, "use": s.use}
    report({"dest": str(dest), "from": str(mirror) if mirror is not None else "source", "sets": done}, as_json, lines)


@kr_data.command()
@click.argument("name", required=False)
@json_option
def path(name, as_json) -> None:
    """Print where the cache is, or where set NAME is in it (on stdout, for $(kr-data path NAME))."""
    root = default_data_root()
    target = root / named_sets([name])[0].name if name else root
    click.echo(str(target))
    lines = [] if target.is_dir() else [f"{target}: not there yet; kr-data fetch {name or 'NAME'} puts it there"]
    report({"path": str(target), "exists": target.is_dir()}, as_json, lines)


main = entry_point(kr_data, "kr-data")

if __name__ == "__main__":
    main()
