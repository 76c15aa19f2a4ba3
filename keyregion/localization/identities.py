"""Re-identification: which dictionary identity is each car of the frame (paper, section 3.3).

Two ways, one index:
- `match`: a car's `k` nearest dictionary descriptors vote; the probability of an identity is
  the share of the k that belong to it (scikit-learn's k-NN rule); matches at or over
  `prob_threshold` are kept, one car per identity (the most probable, then the most similar);
- `guided`: once the filter predicts where the camera is, each car's predicted ground point
  names the identities within reach, and of those the one whose views it resembles most.
  Where near-identical cars defeat the vote, position tells them apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..dictionary import IdentityDictionary
from ..errors import InputError
from .config import LocateConfig


@dataclass(frozen=True)
class Match:
    """A detection re-identified as a dictionary identity (by appearance, or `guided` by the
    predicted position); `frames_ago` > 0: made in an earlier frame of a chain, `image_uv`
    carried into this frame's pixels (`chain.py`)."""

    detection: int
    identity: int
    probability: float
    image_uv: tuple[float, float]
    ground_en: tuple[float, float]
    guided: bool = False
    frames_ago: int = 0


class IdentityIndex:
    """A dictionary's encoded views (`vectors`, unit rows; `owners`, their identity) and its
    identities' ground centres (`centers`, local metres of the dictionary's frame)."""

    def __init__(self, dictionary: IdentityDictionary, config: LocateConfig = LocateConfig()) -> None:
        self.config = config
        self.frame = dictionary.local_frame()
        self.vectors, self.owners = dictionary.descriptors()
        if len(self.vectors) == 0:
            raise InputError("the dictionary has no encoded detections to match against")
        lat, lon = dictionary.centers_latlon().T
        self.centers = np.column_stack(self.frame.to_enu(lat, lon))
        self.n_identities = len(dictionary.identities)

    @property
    def warnings(self) -> list[str]:
        """Settings under which most identities can never be matched (said before a flight runs for nothing):
        a sparse photo survey sees each car only once or twice, and 3 of 5 neighbours cannot agree."""
        k = min(self.config.k, len(self.vectors))
        needed = math.ceil(self.config.prob_threshold * k - 1e-9)
        views = np.bincount(self.owners, minlength=self.n_identities)
        reachable = float(np.mean(views >= needed))
        if reachable >= 0.5:
            return []
        return [f"--prob-threshold {self.config.prob_threshold} with --k {k} needs {needed} of {k} neighbours on "
                f"one identity, but only {reachable:.0%} of the identities have {needed} encoded views: "
                f"lower --k (e.g. --k {max(1, int(np.median(views)))}) or --prob-threshold, "
                f"or map with more --views-per-identity"]

    def near(self, en: tuple[float, float], radius_m: float) -> np.ndarray:
        """Indices of the identities whose centre lies within `radius_m` of `en`."""
        return np.flatnonzero(np.linalg.norm(self.centers - np.asarray(en), axis=1) <= radius_m)

    def match(self, descriptors: np.ndarray, candidates: np.ndarray | None = None) -> list[tuple[int, int, float]]:
        """(query, identity, probability) of the most probable identity of each query over the
        threshold; one query per identity. `candidates` restricts the search to some identities."""
        vectors, owners = self.vectors, self.owners
        if candidates is not None:
            keep = np.isin(owners, candidates)
            vectors, owners = vectors[keep], owners[keep]
        if len(vectors) == 0:
            return []
        k = min(self.config.k, len(vectors))
        sim = descriptors @ vectors.T
        nearest = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        best: dict[int, tuple[int, float, float]] = {}
        for q, row in enumerate(nearest):
            ids, votes = np.unique(owners[row], return_counts=True)
            top = int(np.argmax(votes))  # ties: the lower identity index, deterministically
            prob = votes[top] / k
            ident = int(ids[top])
            score = (prob, float(sim[q, row].max()))
            if prob >= self.config.prob_threshold and (ident not in best or score > best[ident][1:]):
                best[ident] = (q, *score)
        return sorted((q, ident, p) for ident, (q, p, _) in best.items())

    def guided(self, descriptors: np.ndarray, predicted_en: np.ndarray, sigma_m: float) -> list[tuple[int, int, float]]:
        """(query, identity, probability) from geometry: of the identities within
        `guide_margin_m` + 3 sigma of each query's predicted ground point, the one whose views
        it resembles most (probability 1 / the identities in reach); one query per identity,
        the most similar. RANSAC still has the last word."""
        reach = self.config.guide_margin_m + 3.0 * sigma_m
        best: dict[int, tuple[int, float, float]] = {}  # identity -> (query, probability, similarity)
        for q, point in enumerate(predicted_en):
            near = self.near(point, reach)
            views = np.isin(self.owners, near)
            if not views.any():
                continue
            sim = self.vectors[views] @ descriptors[q]
            ident, value = int(self.owners[views][int(np.argmax(sim))]), float(sim.max())
            if ident not in best or value > best[ident][2]:
                best[ident] = (q, 1.0 / len(near), value)
        return sorted((q, ident, p) for ident, (q, p, _) in best.items())
