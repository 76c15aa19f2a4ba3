"""Regenerate the data-set manifest `keyregion/data/datasets.json` (what `kr-data` fetches and checks).

    python benchmarks/make_data_manifest.py [--data ../shared/data/real] [--out keyregion/data/datasets.json]

For developers with the mirror at hand: it reads every file of DATA/NAME for its size and
SHA-256, and each set's README for the source repository and its pinned commit(s). Which
files are byte-identical to which repository path is written down below, from the READMEs;
a file no rule covers stops the script, so a new file has to be placed on purpose.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path

from keyregion.fileio import file_sha256
from keyregion.datasets import DataFile, DataSet, Part, manifest_json

REPO = Path(__file__).resolve().parents[1]
NO_LICENCE = "no licence file in the repository: do not redistribute it or train shipped models on it"


@dataclass(frozen=True)
class Copied:
    """Files under `local` in the set are byte-identical to the repository's under `source`."""

    local: str  # a folder prefix ("images/"), a file name, or "" for the rest
    source: str
    commit: int = 0  # which of the README's pinned commits, in the order it names them


@dataclass(frozen=True)
class Made:
    """Files matching `pattern` were made for the mirror (kind "derived" or "notes")."""

    pattern: str
    kind: str
    note: str  # {stem} is the file's stem


README = Made("README.md", "notes", "written for this copy: what the set is, its licence and its caveats")


@dataclass(frozen=True)
class Spec:
    """What the READMEs say of a set, beyond what its files and pinned commits show."""

    description: str
    licence: str
    terms: str
    training_allowed: bool
    copied: tuple[Copied, ...]
    made: tuple[Made, ...] = (README,)
    parts: tuple[Part, ...] = ()
    mirror_only: str | None = None


SPECS = {
    "aerial-cars": Spec(
        "Nadir aerial images of Munich (KIT AIS) and DJI drone frames of Minsk with YOLO vehicle boxes",
        "CC-BY-3.0 (train/), CC-BY-SA (eval/)",
        "train/: credit the KIT AIS Data Set (KIT IPF) in anything trained on it; eval/: share-alike, evaluation only",
        False, (Copied("train/", ""), Copied("eval/", ""), Copied("aerial.names", "aerial.names")),
        parts=(Part("train", "CC-BY-3.0 (KIT AIS Data Set)", True),
               Part("eval", "CC-BY-SA (Yauhen Kharuzhy and the Minsk OSM community)", False))),
    "brighton-beach": Spec(
        "18 nadir DJI Phantom 3 photos over a beach parking lot, with EXIF GPS and DJI XMP",
        "BSD-2-Clause", "keep the licence notice (LICENSE, Piero Toffanin) with the files", True,
        (Copied("images/", "images/"), Copied("LICENSE", "LICENSE"))),
    "cats-vehicles": Spec(
        "192 nadir 640x640 drone crops of street traffic with YOLO vehicle boxes",
        "no licence", NO_LICENCE, False, (Copied("images/", "images/"), Copied("labels/", "labels/"))),
    "ilkeston": Spec(
        "20 DJI Mini 2 mapping photos (camera tilted forward, not recorded), with EXIF GPS and DJI XMP",
        "MIT", "keep LICENSE with the files", True,
        (Copied("images/", "Test_Images/1_Standard/"), Copied("LICENSE", "LICENSE")),
        made=(README, Made("metadata.csv", "notes", "a table of the photos' EXIF and XMP written for this copy; "
                                                    "kr-import reads the photos themselves"))),
    "uas-columbus": Spec(
        "19 nadir UAS video frames over Columbus, Ohio, with per-frame telemetry and DeepSORT car tracks",
        "no licence", NO_LICENCE, False, (Copied("params/", "sampleData/params/"),),
        made=(README,
              Made("images/*.jpg", "derived", "re-encoded as JPEG (Pillow, quality 95) from sampleData/images/{stem}.png"),
              Made("tracks_json/*.json", "derived", "the pickle sampleData/cachedTracking/{stem} written out as JSON"),
              Made("tracks/*.json", "derived", "the boxes of tracks_json/{stem}.json, as bbox_xyxy in the image's pixels")),
        mirror_only=("its images are JPEGs re-encoded from the repository's PNGs and its tracks were converted from "
                     "the repository's pickle files, which keyregion never unpickles")),
    "uav-satellite-pairs": Spec(
        "UAV-to-satellite image pairs with keypoint correspondences (and one georeferenced satellite image)",
        "Apache-2.0; satellite images: Google / Esri terms",
        "sat_*.png and satellite.png are Google Satellite / ESRI World Imagery tiles under those providers' terms: "
        "evaluation only, do not redistribute them", False,
        (Copied("exampleOfData/", "exampleOfData/", commit=1), Copied("LICENSE", "LICENSE"),
         Copied("", "new_tool/tests/exp_data/"))),
}


def pinned(readme: Path) -> tuple[str, list[str]]:
    """The source repository and its pinned commits, in the order the README names them."""
    text = readme.read_text(encoding="utf-8")
    repos = set(re.findall(r"GitHub `([\w.-]+/[\w.-]+)`", text))
    commits = list(dict.fromkeys(re.findall(r"\b[0-9a-f]{40}\b", text)))
    if len(repos) != 1 or not commits:
        raise SystemExit(f"{readme}: expected one `owner/name` GitHub repository and a 40-digit commit")
    return repos.pop(), commits


def covered(rule: Copied, path: str) -> str | None:
    """The repository path of the set's `path` under `rule`, or None where the rule does not cover it."""
    if path == rule.local:
        return rule.source
    if (rule.local == "" or rule.local.endswith("/")) and path.startswith(rule.local):
        return rule.source + path[len(rule.local):]
    return None


def describe(path: str, folder: Path, spec: Spec, commits: list[str]) -> DataFile:
    size, digest = (folder / path).stat().st_size, file_sha256(folder / path)
    for made in spec.made:
        if fnmatch(path, made.pattern):
            return DataFile(path, size, digest, made.kind, note=made.note.format(stem=Path(path).stem))
    for rule in spec.copied:
        source = covered(rule, path)
        if source is not None:
            return DataFile(path, size, digest, "source", source=source,
                            commit=commits[rule.commit] if rule.commit else None)
    raise SystemExit(f"{folder / path}: no rule says where it comes from; add one to SPECS")


def make_set(name: str, folder: Path, spec: Spec) -> DataSet:
    repo, commits = pinned(folder / "README.md")
    paths = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    files = tuple(describe(p, folder, spec, commits) for p in paths)
    if (spec.mirror_only is not None) != any(f.kind == "derived" for f in files):
        raise SystemExit(f"{name}: a set is mirror-only exactly when it has derived files")
    return DataSet(name, spec.description, spec.licence, spec.terms, spec.training_allowed, repo, commits[0], files,
                   spec.parts, spec.mirror_only)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "real")
    parser.add_argument("--out", type=Path, default=REPO / "keyregion" / "data" / "datasets.json")
    args = parser.parse_args()
    folders = sorted(p.name for p in args.data.iterdir() if p.is_dir())
    if folders != sorted(SPECS):
        raise SystemExit(f"{args.data}: sets {folders}, SPECS knows {sorted(SPECS)}; make them agree")
    sets = [make_set(name, args.data / name, SPECS[name]) for name in folders]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(manifest_json(sets), encoding="utf-8")
    for s in sets:
        kinds = {k: sum(f.kind == k for f in s.files) for k in ("source", "derived", "notes")}
        print(f"{s.name}: {len(s.files)} files, {s.size / 1e6:.1f} MB ({kinds['source']} source, "
              f"{kinds['derived']} derived, {kinds['notes']} notes){', mirror only' if s.mirror_only else ''}")
    print(f"→ {args.out}")


if __name__ == "__main__":
    main()
