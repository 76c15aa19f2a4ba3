"""The real-data checks of `kr-eval real`: one named entry each in CHECKS, so adding a check is one line.

A check names the folder it needs under the data root (the `kr-data` cache, or $KEYREGION_DATA);
a missing folder skips the check with a line saying how to fetch it.
Everything here is evaluation only: nothing is trained on these data sets.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..datasets import default_data_root
from .brighton import brighton_section
from .columbus import columbus_localization
from .crossline import brighton_keypoints, ilkeston_keypoints
from .ilkeston import ilkeston_section
from .runner import Steps
from .satellite import satellite_pairs_section
from .tables import Column, Table

Section = list  # Tables and/or Markdown lines, in page order


def default_data() -> Path:
    """Where the checks read their sets: the kr-data cache, where `kr-data fetch NAME` puts them."""
    return default_data_root()


@dataclass(frozen=True)
class Check:
    """A real-data check: its name, the data folder it reads, and what makes its part of the page."""

    name: str
    folder: str
    run: Callable[[Path, Path], Section]  # (its data folder, a work folder of its own) → section


def detection_rows(images: list[Path], labels: Callable[[Path], Path], classes: dict[str, set[int]]) -> list[list]:
    """Per class set: images, vehicles, AP50, precision and recall of the built-in CarNet at its confidence."""
    from PIL import Image

    from ..detection import SliceConfig, make_detection_model
    from ..detection.sliced import detect_images
    from ..evaluation import detection_scores, yolo_boxes

    config = SliceConfig()
    found = detect_images(make_detection_model("builtin"), images, config, progress=False)
    sizes = {}
    for p in images:
        with Image.open(p) as image:       # the header only: the detector has decoded each image already
            sizes[p.name] = image.size
    rows = []
    for name, keep in classes.items():
        truth = {p.name: yolo_boxes(labels(p), *sizes[p.name], keep) for p in images}
        s = detection_scores(found, truth, score_threshold=config.confidence)
        rows.append([name, s.images, s.true_positives + s.false_negatives, s.ap, s.precision, s.recall,
                     config.confidence])
    return rows


DETECTION_COLUMNS = [Column("truth"), Column("images"), Column("vehicles"), Column("AP50", ".3f"),
                     Column("precision", ".3f"), Column("recall", ".3f"), Column("confidence")]


def cats_vehicles(data: Path, work: Path) -> Section:
    """Detection precision/recall/AP50 of the built-in CarNet on real nadir crops (never trained on)."""
    images = sorted((data / "images").glob("*.jpg"))
    rows = detection_rows(images, lambda p: data / "labels" / f"{p.stem}.txt", {"vehicles": {0}})
    return [Table("cats_vehicles", "Real imagery: detection on cats-vehicles",
                  "kr-eval real OUT --only cats-vehicles", DETECTION_COLUMNS, rows,
                  notes=["Nadir 640×640 crops of Madison street traffic, IoU 0.5, precision and recall at the "
                         "default confidence; evaluation only (no licence to train on). Target (#13): AP50 ≥ 0.85."])]


def aerial_cars(data: Path, work: Path) -> Section:
    """Detection on the drone frames of aerial-cars (eval/, share-alike: evaluation only, never trained on)."""
    images = sorted((data / "eval").glob("*.jpg"))
    rows = detection_rows(images, lambda p: p.with_suffix(".txt"),
                          {"cars and minibuses": {0, 3}, "all vehicles (also trucks, buses)": {0, 1, 2, 3}})
    return [Table("aerial_cars", "Real imagery: detection on aerial-cars/eval",
                  "kr-eval real OUT --only aerial-cars", DETECTION_COLUMNS, rows,
                  notes=["1920×1080 DJI video frames of Minsk streets (nadir, ~0.06 m/px), IoU 0.5; cyclists are "
                         "not counted. Its README warns that some cars at the borders are unlabelled, so a few "
                         "false positives are real cars. The detector was fine-tuned on aerial-cars/train (KIT "
                         "AIS, Munich), never on these. Target (#13): AP50 ≥ 0.85."])]


def uas_columbus(data: Path, work: Path) -> Section:
    """Top-1 re-identification on the real uas-columbus tracks (gallery first frame, queries last frame),
    then localization of half of each sequence's frames from a dictionary of the other half."""
    from .reid import columbus_table

    rows = columbus_table(data)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return [Table("uas_columbus_reid", "Real imagery: re-identification on uas-columbus",
                  "kr-eval real OUT --only uas-columbus",
                  [Column(k, "" if k in ("gallery", "queries") else ".1%") for k in keys], [[r.get(k) for k in keys] for r in rows],
                  notes=["Queries as they are, turned 180° and turned by a seeded random angle; the Omni-Modeler "
                         "is fitted on the sequence's own boxes, unannotated (identities are not used)."]),
            *columbus_localization(data, work)]


CHECKS = [
    Check("cats-vehicles", "cats-vehicles", cats_vehicles),
    Check("aerial-cars", "aerial-cars", aerial_cars),
    Check("uas-columbus", "uas-columbus", uas_columbus),
    Check("ilkeston", "ilkeston", ilkeston_section),
    Check("ilkeston-keypoints", "ilkeston", ilkeston_keypoints),
    Check("brighton-beach", "brighton-beach", brighton_section),
    Check("brighton-beach-keypoints", "brighton-beach", brighton_keypoints),
    Check("uav-satellite-pairs", "uav-satellite-pairs", satellite_pairs_section),
]


def run_checks(data: Path, work: Path, names: list[str], steps: Steps,
               checks: list[Check] = CHECKS) -> tuple[Section, dict[str, str]]:
    """Every named check whose folder exists, in list order; returns the page parts and each check's status."""
    parts: Section = []
    status: dict[str, str] = {}
    for check in checks:
        if check.name not in names:
            continue
        folder = data / check.folder
        if not folder.is_dir():
            fetch = f"kr-data fetch {check.folder}" + ("" if data == default_data_root() else f" --dest {data}")
            parts += [f"(`{check.name}`: skipped, no data folder `{folder}` on this machine; `{fetch}` gets it.)", ""]
            status[check.name] = "skipped: no data folder"
            steps.echo(f"{check.name}: skipped, {folder} not found ({fetch} gets it)")
            continue
        with steps.step(f"{check.name}"):
            work_dir = work / check.name
            work_dir.mkdir(parents=True, exist_ok=True)
            parts += check.run(folder, work_dir)
        status[check.name] = "ran"
    return parts, status
