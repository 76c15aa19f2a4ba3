"""Detections on the ground → identities, by IoU of their ground boxes (paper, section 3.2).

Every detection of the mapping flight is a quadrilateral on the ground (its image box's four
corners projected). Two detections are the same car when their quadrilaterals overlap with
IoU ≥ `iou_threshold` (0.8, the paper's best map) and they come from different frames.

Algorithm (order-independent and deterministic):
1. candidate pairs: an STR-tree of the N quadrilaterals answers which ones intersect,
   O(N log N) plus the pairs found; a parked car overlaps only the few boxes of its own
   sightings and of its immediate neighbours, so E, the number of pairs, stays O(N);
2. exact polygon IoU of every candidate pair of different frames, vectorised (shapely);
3. pairs at or over the threshold, strongest first, join their two groups (union-find)
   unless the groups share a frame: two detections of one frame are never one identity.
   With union by size and a merge of the smaller frame set into the larger, the whole pass
   is O(E log E) for the sort plus O(N log N) for the sets.
Total O(N log N + E log E): tens of thousands of detections associate in well under a second.

Each identity's ground box is its medoid detection's quadrilateral (the member nearest the
median centre): a real sighting, not an average of boxes seen at different headings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from .errors import InputError


@dataclass(frozen=True)
class GroundDetection:
    """One detection with its place on the ground: the image box's corners in local metres."""

    frame: int
    bbox_xyxy: tuple[float, float, float, float]
    score: float
    quad_en: np.ndarray   # (4, 2) east/north metres, corners of the box TL, TR, BR, BL
    gsd_m: float          # ground metres per image pixel at the box centre

    @property
    def center_en(self) -> np.ndarray:
        return self.quad_en.mean(axis=0)


@dataclass(frozen=True)
class GroundIdentity:
    """A group of detections judged to be one parked car."""

    members: tuple[int, ...]   # indices into the detection list, in frame order
    center_en: np.ndarray      # median of the members' centres
    quad_en: np.ndarray        # the medoid member's quadrilateral
    length_m: float
    width_m: float
    heading_deg: float         # long axis of the box, clockwise from north, in [0, 180)


def ground_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two ground quadrilaterals (4, 2)."""
    return float(_pair_iou(shapely.polygons(a[None]), shapely.polygons(b[None]))[0])


def _pair_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = shapely.area(shapely.intersection(a, b))
    union = shapely.area(a) + shapely.area(b) - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def candidate_pairs(quads: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs (i < j) of intersecting quadrilaterals from different frames, with their IoU."""
    polys = shapely.polygons(quads)
    tree = shapely.STRtree(polys)
    i, j = tree.query(polys, predicate="intersects")
    keep = (i < j) & (frames[i] != frames[j])
    i, j = i[keep], j[keep]
    return i, j, _pair_iou(polys[i], polys[j])


class _Groups:
    """Union-find whose groups remember their frames, so a join never puts one frame twice."""

    def __init__(self, frames: np.ndarray) -> None:
        self.parent = list(range(len(frames)))
        self.frames: list[set[int] | None] = [{int(f)} for f in frames]

    def root(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def join(self, i: int, j: int) -> None:
        a, b = self.root(i), self.root(j)
        if a == b or not self.frames[a].isdisjoint(self.frames[b]):
            return
        if len(self.frames[a]) < len(self.frames[b]):
            a, b = b, a
        self.parent[b] = a
        self.frames[a] |= self.frames[b]
        self.frames[b] = None


def associate(detections: Sequence[GroundDetection], iou_threshold: float = 0.8) -> list[GroundIdentity]:
    """Group detections into identities (see the module docstring), ordered by first sighting."""
    if not 0.0 < iou_threshold <= 1.0:
        raise InputError(f"IoU threshold {iou_threshold} must be in (0, 1]")
    if not detections:
        return []
    quads = np.stack([d.quad_en for d in detections])
    frames = np.array([d.frame for d in detections])
    i, j, iou = candidate_pairs(quads, frames)
    strong = iou >= iou_threshold
    i, j, iou = i[strong], j[strong], iou[strong]
    order = np.lexsort((j, i, -iou))  # strongest first; ties by index, for determinism
    groups = _Groups(frames)
    for a, b in zip(i[order].tolist(), j[order].tolist()):
        groups.join(a, b)
    members: dict[int, list[int]] = {}
    for k in sorted(range(len(detections)), key=lambda k: (detections[k].frame, k)):
        members.setdefault(groups.root(k), []).append(k)
    return [_identity(tuple(m), quads) for m in members.values()]


def _identity(members: tuple[int, ...], quads: np.ndarray) -> GroundIdentity:
    centres = quads[list(members)].mean(axis=1)
    center = np.median(centres, axis=0)
    medoid = quads[members[int(np.argmin(np.linalg.norm(centres - center, axis=1)))]]
    length, width, heading = box_shape(medoid)
    return GroundIdentity(members, center, medoid.copy(), length, width, heading)


def box_shape(quad_en: np.ndarray) -> tuple[float, float, float]:
    """Length, width (m) and long-axis heading (degrees clockwise from north, [0, 180)) of a quad."""
    sides = np.roll(quad_en, -1, axis=0) - quad_en
    a = (np.linalg.norm(sides[0]) + np.linalg.norm(sides[2])) / 2
    b = (np.linalg.norm(sides[1]) + np.linalg.norm(sides[3])) / 2
    axis = sides[0] - sides[2] if a >= b else sides[1] - sides[3]  # opposite sides point opposite ways
    heading = math.degrees(math.atan2(axis[0], axis[1])) % 180.0
    return float(max(a, b)), float(min(a, b)), heading
