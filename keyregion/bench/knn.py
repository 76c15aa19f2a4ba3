"""Identity k-NN at city scale: approximate (faiss inverted lists) against exact search, on simulated views.

The views are simulated from a real dictionary's descriptors, so that they are as sparse and as
alike as real ones: each identity perturbs one real view multiplicatively (lognormal, sigma
`IDENTITY_SIGMA`), and each of its `views` views perturbs that (`VIEW_SIGMA`). On Flight Path #1's
dictionary that gives a median cosine of 0.93 between views of one identity, 0.89 to the nearest
other identity and 0.25 between any two views (the real views: 0.93, 0.90, 0.27). The queries
are new views of random identities, `frame_cars` to a frame as kr-locate searches them.
Per size: recall@5 (the share of the exact 5 nearest views the index finds), how often the k-NN
vote (identity and votes) is the exact one, the index's build time and the search time a frame.

    python -m keyregion.bench.knn DICT.json [--identities 1000,10000,100000] [--queries 500]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

from ..dictionary import IdentityDictionary
from ..localization.identities import ViewSearch

IDENTITY_SIGMA = 0.15
VIEW_SIGMA = 0.3
K = 5


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def simulated_views(real: np.ndarray, identities: int, views: int = 4, queries: int = 500,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(views, their identity, query views, their identity), unit float32 rows."""
    rng = np.random.default_rng(seed)
    dim = real.shape[1]

    def jitter(x: np.ndarray, sigma: float) -> np.ndarray:
        return _unit(x * np.exp(sigma * rng.standard_normal(x.shape, dtype=np.float32)))

    out = np.empty((identities * views, dim), np.float32)
    prototypes = np.empty((identities, dim), np.float32)
    for start in range(0, identities, 10_000):   # bounded temporaries
        stop = min(start + 10_000, identities)
        prototypes[start:stop] = jitter(real[rng.integers(0, len(real), stop - start)], IDENTITY_SIGMA)
        block = np.repeat(prototypes[start:stop], views, axis=0)
        out[start * views:stop * views] = jitter(block, VIEW_SIGMA)
    asked = rng.integers(0, identities, queries)
    return out, np.repeat(np.arange(identities), views), jitter(prototypes[asked], VIEW_SIGMA), asked


def _votes(owners: np.ndarray, nearest: np.ndarray) -> list[tuple[int, int]]:
    out = []
    for row in nearest:
        ids, votes = np.unique(owners[row[row >= 0]], return_counts=True)
        out.append((int(ids[np.argmax(votes)]), int(votes.max())) if len(ids) else (-1, 0))
    return out


def compare(real: np.ndarray, identities: int, queries: int = 500, frame_cars: int = 20, seed: int = 0) -> dict:
    """One row of the table: exact and approximate search over `identities` simulated identities."""
    views, owners, asked, _ = simulated_views(real, identities, queries=queries, seed=seed)
    exact_search = ViewSearch(views, approximate_from=len(views) + 1)
    start = time.perf_counter()
    approximate = ViewSearch(views, approximate_from=0, seed=seed)
    build = time.perf_counter() - start

    def per_frame(search: ViewSearch) -> tuple[np.ndarray, float]:
        found, seconds = [], []
        for lo in range(0, queries, frame_cars):
            t = time.perf_counter()
            found.append(search.nearest(asked[lo:lo + frame_cars], K)[0])
            seconds.append(time.perf_counter() - t)
        return np.concatenate(found), float(np.median(seconds))

    exact, exact_s = per_frame(exact_search)
    approx, approx_s = per_frame(approximate)
    recall = np.mean([len(set(a) & set(e)) / K for a, e in zip(approx, exact, strict=True)])
    same_vote = np.mean([a == e for a, e in zip(_votes(owners, approx), _votes(owners, exact), strict=True)])
    return {"identities": identities, "views": len(views), "recall@5": round(float(recall), 4),
            "same vote": round(float(same_vote), 4), "lists": approximate.index.nlist,
            "probed": approximate.index.nprobe, "build s": round(build, 2),
            f"exact ms/frame ({frame_cars} cars)": round(1000 * exact_s, 2),
            f"approximate ms/frame ({frame_cars} cars)": round(1000 * approx_s, 2)}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dictionary", help="a real dictionary whose descriptors the views are simulated from")
    parser.add_argument("--identities", default="1000,10000,100000")
    parser.add_argument("--queries", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    real, _ = IdentityDictionary.load(args.dictionary).descriptors()
    for n in (int(v) for v in args.identities.split(",")):
        print(compare(real, n, args.queries, seed=args.seed), flush=True)


if __name__ == "__main__":
    main()
