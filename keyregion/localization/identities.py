"""Re-identification: which dictionary identity is each car of the frame (paper, section 3.3).

Two ways, one index:
- `match`: a car's `k` nearest dictionary descriptors vote; the probability of an identity is
  the share of the k that belong to it (scikit-learn's k-NN rule); matches at or over
  `prob_threshold` are kept, one car per identity (the most probable, then the most similar);
- `guided`: once the filter predicts where the camera is, each car's predicted ground point
  names the identities within reach, and of those the one whose views it resembles most.
  Where near-identical cars defeat the vote, position tells them apart.

`match` over the whole dictionary (a cold start, or a frame without a prediction) searches
`ViewSearch`: exact, a matrix product, up to `APPROXIMATE_FROM` views; beyond, faiss's inverted
lists (keyregion[scale]). A search restricted to the identities in reach is always exact.

A tile folder (keyregion/tiles.py) is searched through `RegionIndex`: the `IdentityIndex` of the
tiles around the prior (all of them without one), rebuilt only when that set of tiles changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..dictionary import IdentityDictionary
from ..errors import InputError
from ..tiles import TiledDictionary
from .config import LocateConfig


@dataclass(frozen=True)
class Match:
    """A detection re-identified as a dictionary identity, by its id (by appearance, or `guided`
    by the predicted position); `frames_ago` > 0: made in an earlier frame of a chain, `image_uv`
    carried into this frame's pixels (`chain.py`)."""

    detection: int
    identity: int
    probability: float
    image_uv: tuple[float, float]
    ground_en: tuple[float, float]
    guided: bool = False
    frames_ago: int = 0


# Measured with keyregion/bench/knn.py on 2 shared, loaded cores, 20 cars a frame: exact search takes ~4 ms a
# frame per 1000 views (0.4 s at 100 000), the index ~1/4 of that at 400 000 views with recall@5 1.0 on simulated
# views (0.998 at 4000, 0.999 at 40 000), but building it takes 4 s at 40 000 views and 59 s at 400 000, once per run.
APPROXIMATE_FROM = 100_000   # views
PROBE_SHARE = 0.05           # of the inverted lists searched per query


def exact_nearest(queries: np.ndarray, vectors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(views, similarities), q × k each, of every query's k most similar unit rows (in no order)."""
    sim = queries @ vectors.T
    nearest = np.argpartition(-sim, k - 1, axis=1)[:, :k]
    return nearest, np.take_along_axis(sim, nearest, axis=1)


class ViewSearch:
    """The k most similar dictionary views of each query, cosine on unit rows: exact below
    `approximate_from` views, else an inverted-file index (faiss `IndexIVFFlat`, inner product,
    √n spherical k-means lists, a seeded training sample) that searches `PROBE_SHARE` of its lists.
    Without faiss installed, exact at any size (`approximate` is then False)."""

    def __init__(self, vectors: np.ndarray, approximate_from: int | None = None, seed: int = 0) -> None:
        self.vectors = np.ascontiguousarray(vectors, np.float32)
        self.wants_approximate = len(vectors) >= (APPROXIMATE_FROM if approximate_from is None else approximate_from)
        self.index = _inverted_file(self.vectors, seed) if self.wants_approximate else None

    @property
    def approximate(self) -> bool:
        return self.index is not None

    def nearest(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(views, similarities), q × k each; an approximate search may find fewer than k (view -1)."""
        k = min(k, len(self.vectors))
        if self.index is None:
            return exact_nearest(queries, self.vectors, k)
        similarities, views = self.index.search(np.ascontiguousarray(queries, np.float32), k)
        return views, similarities


def _inverted_file(vectors: np.ndarray, seed: int):
    """faiss's IVF over the views, or None without faiss."""
    try:
        import faiss
    except ImportError:
        return None
    n, dim = vectors.shape
    lists = max(1, min(round(math.sqrt(n)), n // 39))   # faiss wants ≥ 39 training points a list
    index = faiss.IndexIVFFlat(faiss.IndexFlatIP(dim), dim, lists, faiss.METRIC_INNER_PRODUCT)
    index.cp.spherical, index.cp.seed = True, seed   # unit centroids: the nearest list by inner product
    sample = np.random.default_rng(seed).choice(n, min(n, 64 * lists), replace=False)
    index.train(vectors[np.sort(sample)])
    index.add(vectors)
    index.nprobe = max(1, math.ceil(PROBE_SHARE * lists))
    return index


class GroundViews:
    """Which identities lie near a ground point, and which views are theirs, in time that grows with
    the answer, not with the dictionary: a k-d tree of the identities' centres (local metres) and
    each identity's run of views (`owners`, the view → identity index, is sorted: a dictionary lists
    its views identity by identity). Once locked, this is all a frame asks of a city."""

    def __init__(self, centers: np.ndarray, owners: np.ndarray) -> None:
        self.tree = cKDTree(np.asarray(centers, np.float64).reshape(-1, 2))
        self.starts = np.searchsorted(owners, np.arange(len(centers) + 1))

    def near(self, en: tuple[float, float], radius_m: float) -> np.ndarray:
        """Indices (sorted) of the identities whose centre lies within `radius_m` of `en`."""
        return np.sort(np.asarray(self.tree.query_ball_point(np.asarray(en, np.float64), radius_m), np.int64))

    def views(self, identities: np.ndarray) -> np.ndarray:
        """The views of `identities` (sorted, unique indices), in view order."""
        lo, hi = self.starts[identities], self.starts[np.asarray(identities) + 1]
        if not len(lo):
            return np.zeros(0, np.int64)
        return np.repeat(hi - (hi - lo).cumsum(), hi - lo) + np.arange((hi - lo).sum())


class IdentityIndex:
    """A dictionary's encoded views (`vectors`, unit rows; `owners`, their identity's index) and its
    identities' ground centres (`centers`, local metres of the dictionary's frame) and `ids`.
    `region`: some tiles of a folder (`RegionIndex`), which may hold no views at all."""

    def __init__(self, dictionary: IdentityDictionary, config: LocateConfig = LocateConfig(),
                 region: bool = False) -> None:
        self.config = config
        self.frame = dictionary.local_frame()
        self.vectors, self.owners = dictionary.descriptors()
        if len(self.vectors) == 0 and not region:
            raise InputError("the dictionary has no encoded detections to match against")
        self.search = ViewSearch(self.vectors, seed=config.seed)
        lat, lon = dictionary.centers_latlon().T
        self.centers = np.column_stack(self.frame.to_enu(lat, lon)).reshape(-1, 2)
        self.ground = GroundViews(self.centers, self.owners)
        self.ids = np.array([i.id for i in dictionary.identities], np.int64)
        self.n_identities = len(dictionary.identities)

    @property
    def warnings(self) -> list[str]:
        """Settings under which most identities can never be matched (said before a flight runs for nothing):
        a sparse photo survey sees each car only once or twice, and 3 of 5 neighbours cannot agree; and a
        dictionary large enough for approximate search without faiss to do it."""
        if len(self.vectors) == 0:
            return []
        k = min(self.config.k, len(self.vectors))
        needed = math.ceil(self.config.prob_threshold * k - 1e-9)
        views = np.bincount(self.owners, minlength=self.n_identities)
        reachable = float(np.mean(views >= needed))
        said = []
        if self.search.wants_approximate and not self.search.approximate:
            said.append(f"{len(self.vectors)} dictionary views: k-NN is exact without faiss (a cold start searches "
                        "them all); pip install 'keyregion[scale]' for approximate search")
        if reachable < 0.5:
            said.append(f"--prob-threshold {self.config.prob_threshold} with --k {k} needs {needed} of {k} neighbours "
                        f"on one identity, but only {reachable:.0%} of the identities have {needed} encoded views: "
                        f"lower --k (e.g. --k {max(1, int(np.median(views)))}) or --prob-threshold, "
                        f"or map with more --views-per-identity")
        return said

    def near(self, en: tuple[float, float], radius_m: float) -> np.ndarray:
        """Indices (sorted) of the identities whose centre lies within `radius_m` of `en`."""
        return self.ground.near(en, radius_m)

    def match(self, descriptors: np.ndarray, candidates: np.ndarray | None = None) -> list[tuple[int, int, float]]:
        """(query, identity, probability) of the most probable identity of each query over the
        threshold; one query per identity. `candidates` restricts the search to some identities."""
        owners = self.owners
        if candidates is None:
            k = min(self.config.k, len(self.vectors))
            nearest, sims = self.search.nearest(descriptors, k)
        else:
            keep = self.ground.views(np.unique(candidates))
            vectors, owners = self.vectors[keep], owners[keep]
            if len(vectors) == 0:
                return []
            k = min(self.config.k, len(vectors))
            nearest, sims = exact_nearest(descriptors, vectors, k)
        best: dict[int, tuple[int, float, float]] = {}
        for q, (row, sim) in enumerate(zip(nearest, sims, strict=True)):
            found = row >= 0
            if not found.any():
                continue
            ids, votes = np.unique(owners[row[found]], return_counts=True)
            top = int(np.argmax(votes))  # ties: the lower identity index, deterministically
            prob = votes[top] / k
            ident = int(ids[top])
            score = (prob, float(sim[found].max()))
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
            views = self.ground.views(near)
            if not len(views):
                continue
            sim = self.vectors[views] @ descriptors[q]
            ident, value = int(self.owners[views][int(np.argmax(sim))]), float(sim.max())
            if ident not in best or value > best[ident][2]:
                best[ident] = (q, 1.0 / len(near), value)
        return sorted((q, ident, p) for ident, (q, p, _) in best.items())


class RegionIndex:
    """The `IdentityIndex` of a tile folder's tiles within a radius of a point (all of them for
    none), rebuilt only when that set of tiles changes; the folder keeps the tiles loaded."""

    def __init__(self, tiles: TiledDictionary, config: LocateConfig = LocateConfig()) -> None:
        if tiles.views == 0:
            raise InputError(f"{tiles.path}: the dictionary has no encoded detections to match against")
        self.tiles, self.config = tiles, config
        self.tile_ids: list[str] | None = None
        self.index: IdentityIndex | None = None
        self.rebuilds = 0

    def around(self, en: tuple[float, float] | None, radius_m: float | None) -> IdentityIndex:
        """The index of every identity within `radius_m` of `en` (and of the rest of their tiles)."""
        wanted = list(self.tiles.tiles) if en is None or radius_m is None else self.tiles.ids_near(en, radius_m)
        if wanted != self.tile_ids:
            self.index = IdentityIndex(self.tiles.region(wanted), self.config, region=True)
            self.tile_ids, self.rebuilds = wanted, self.rebuilds + 1
        return self.index
