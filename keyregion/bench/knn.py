"""Identity k-NN at city scale: approximate (faiss inverted lists) against exact search, on simulated views.

The views are simulated from a real dictionary's descriptors, so that they are as sparse and as
alike as real ones: each identity perturbs one real view multiplicatively (lognormal, sigma
`IDENTITY_SIGMA`), and each of its `views` views perturbs that (`VIEW_SIGMA`). On Flight Path #1's
dictionary that gives a median cosine of 0.93 between views of one identity, 0.89 to the nearest
other identity and 0.25 between any two views (the real views: 0.93, 0.90, 0.27). The queries
are new views of random identities, `frame_cars` to a frame as kr-locate searches them.
Per size: recall@5 (the share of the exact 5 nearest views the index finds), how often the k-NN
vote (identity and votes) is the exact one, the index's build time and the search time a frame.

`compact` is the city-scale path, which never holds the float views: they are simulated block by
block into faiss inverted lists of product-quantization codes (keyregion/pq.py's codebook, fitted
on the first blocks, as a version-3 dictionary holds it), and searched for a cold start; once
locked, a frame decodes and searches exactly only the views of the identities within `REACH_M`
of its position (`GroundViews`: identities scattered at the real dictionary's density). Exact
search, for recall, streams the blocks again, for a sample of the queries.

    python -m keyregion.bench.knn DICT.json [--identities 1000,10000,100000] [--queries 500]
    python -m keyregion.bench.knn DICT.json --compact 1000,1000000 [--probes 16]
"""

from __future__ import annotations

import argparse
import itertools
import math
import resource
import time
from collections.abc import Iterator, Sequence

import numpy as np

from ..dictionary import IdentityDictionary
from ..localization.identities import GroundViews, ViewSearch, exact_nearest
from ..pq import CENTROIDS, TRAIN_PER_CENTROID, ProductQuantizer

IDENTITY_SIGMA = 0.15
VIEW_SIGMA = 0.3
K = 5
BLOCK = 10_000       # identities simulated at once (bounded temporaries)
REACH_M = 80.0       # once locked, identities searched around the position: kr-locate's reach at 300 ft, about
EXACT_QUERIES = 200  # queries whose exact neighbours the compact path streams every view for
SHORT_CODE = 160     # bytes a view in the cold-start inverted lists: 320 slices of 3 numbers, 4 bits each
SHORTLIST = 500      # views a query shortlisted, then ranked by the file's 240-byte codes (see `compact`)


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def simulated_blocks(real: np.ndarray, identities: int, views: int = 4, queries: int = 500,
                     seed: int = 0) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Per block of `BLOCK` identities from `start`: (start, their views, which queries ask for one of
    them, those query views), unit float32 rows; each block seeded on its own, so a second pass
    gives the same views. The queries ask for `queries` random identities (`asked_identities`)."""
    asked = asked_identities(identities, queries, seed)
    for start in range(0, identities, BLOCK):
        rng = np.random.default_rng([seed, start])
        stop = min(start + BLOCK, identities)

        def jitter(x: np.ndarray, sigma: float) -> np.ndarray:
            return _unit(x * np.exp(sigma * rng.standard_normal(x.shape, dtype=np.float32)))

        prototypes = jitter(real[rng.integers(0, len(real), stop - start)], IDENTITY_SIGMA)
        mine = np.flatnonzero((asked >= start) & (asked < stop))
        yield start, jitter(np.repeat(prototypes, views, axis=0), VIEW_SIGMA), mine, \
            jitter(prototypes[asked[mine] - start], VIEW_SIGMA)


def asked_identities(identities: int, queries: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, identities, queries)


def simulated_views(real: np.ndarray, identities: int, views: int = 4, queries: int = 500,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(views, their identity, query views, their identity), unit float32 rows, all in memory."""
    out = np.empty((identities * views, real.shape[1]), np.float32)
    asked = np.empty((queries, real.shape[1]), np.float32)
    for start, block, mine, wanted in simulated_blocks(real, identities, views, queries, seed):
        out[start * views:start * views + len(block)], asked[mine] = block, wanted
    return out, np.repeat(np.arange(identities), views), asked, asked_identities(identities, queries, seed)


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


def compact(real: np.ndarray, identities: int, density_per_m2: float, queries: int = 500, frame_cars: int = 20,
            probes: Sequence[int] = (16,), views: int = 4, seed: int = 0) -> list[dict]:
    """The compact table's rows for `identities`, one per count of `probes`: no float view kept. A cold start
    shortlists `SHORTLIST` views a query from faiss inverted lists of `SHORT_CODE`-byte 4-bit PQ codes, scanned
    by faiss's SIMD "fast scan", and ranks them by their dictionary codes (keyregion/pq.py). At 10⁶ identities
    that is 33 ms a frame at recall@5 0.35; 8-bit codes of 60 bytes (`IndexIVFPQ`) and 200 views gave 52 ms
    and 0.42, 700 views 42 ms and 0.37, 240 slices of 4 bits and 600 views 43 ms and 0.33. A locked frame
    decodes and searches exactly the views of the identities
    within `REACH_M` (`GroundViews`). Recall against exact search on the float views; peak memory is the
    process's; faiss on one thread (the machine is shared). Besides recall, how often the k-NN vote names
    the query's own identity, exactly and compactly: many simulated identities share a real parent
    view, and the exact order among such near-twins is what any quantization shuffles."""
    import faiss

    faiss.omp_set_num_threads(1)
    n_views, dim = identities * views, real.shape[1]
    lists = max(1, min(round(math.sqrt(n_views) / 2), n_views // 39))
    start_time = time.perf_counter()
    blocks = simulated_blocks(real, identities, views, queries, seed)
    first = [next(blocks)]
    while sum(len(b[1]) for b in first) < max(TRAIN_PER_CENTROID * CENTROIDS, 32 * lists) and \
            first[-1][0] + BLOCK < identities:
        first.append(next(blocks))
    sample = np.concatenate([b[1] for b in first])
    pq = ProductQuantizer.fit(sample, seed=seed)
    index = faiss.IndexIVFPQFastScan(faiss.IndexFlatIP(dim), dim, lists, 2 * SHORT_CODE, 4, faiss.METRIC_INNER_PRODUCT)
    index.cp.spherical, index.cp.seed, index.cp.niter = True, seed, 10
    index.train(sample[np.random.default_rng(seed).choice(len(sample), min(len(sample), 32 * lists), False)])
    encoder = faiss.ProductQuantizer(dim, pq.subspaces, 8)   # pq.encode's codes, in faiss's C++: ~3× as fast
    faiss.copy_array_to_vector(pq.centroids.ravel(), encoder.centroids)
    codes = np.empty((n_views, pq.subspaces), np.uint8)   # the dictionary's own codes
    norms = np.empty(n_views, np.float32)                 # and their decoded norms (`ProductQuantizer.norms`)
    asked = np.empty((queries, dim), np.float32)
    for start, block, mine, wanted in itertools.chain(first, blocks):   # one block in memory at a time
        index.add(block)
        rows = slice(start * views, start * views + len(block))
        codes[rows] = encoder.compute_codes(block)
        norms[rows] = pq.norms(codes[rows])
        asked[mine] = wanted
    del first, sample
    build = time.perf_counter() - start_time

    sampled = min(EXACT_QUERIES, queries)
    exact = np.full((sampled, K), -1, np.int64), np.full((sampled, K), -np.inf, np.float32)
    for start, block, _, _ in simulated_blocks(real, identities, views, queries, seed):
        near, sims = exact_nearest(asked[:sampled], block, min(K, len(block)))
        pool_v = np.concatenate([exact[0], near + start * views], axis=1)
        pool_s = np.concatenate([exact[1], sims], axis=1)
        best = np.argsort(-pool_s, axis=1, kind="stable")[:, :K]
        exact = np.take_along_axis(pool_v, best, axis=1), np.take_along_axis(pool_s, best, axis=1)

    def cold_start(q: np.ndarray) -> np.ndarray:
        shortlist = index.search(q, SHORTLIST)[1]
        found = shortlist >= 0
        rows = np.maximum(shortlist, 0)
        sims = np.where(found, pq.cosines(q, codes[rows], norms[rows]), -np.inf)
        best = np.argsort(-sims, axis=1, kind="stable")[:, :K]
        return np.where(np.take_along_axis(found, best, axis=1), np.take_along_axis(shortlist, best, axis=1), -1)

    owners = np.repeat(np.arange(identities), views)
    truth = asked_identities(identities, queries, seed)[:sampled]
    exact_right = np.mean([v == t for (v, _), t in zip(_votes(owners, exact[0]), truth, strict=True)])
    measured = []
    for probe in probes:
        index.nprobe = min(probe, lists)
        cold, found = [], []
        for lo in range(0, queries, frame_cars):
            t = time.perf_counter()
            found.append(cold_start(asked[lo:lo + frame_cars]))
            cold.append(time.perf_counter() - t)
        approx = np.concatenate(found)[:sampled]
        votes = _votes(owners, approx)
        measured.append({
            "recall@5": round(float(np.mean([len(set(a) & set(e)) / K for a, e in zip(approx, exact[0], strict=True)])), 4),
            "same vote": round(float(np.mean([a == e for a, e in zip(votes, _votes(owners, exact[0]), strict=True)])), 4),
            "own identity (exact)": round(float(exact_right), 4),
            "own identity": round(float(np.mean([v == t for (v, _), t in zip(votes, truth, strict=True)])), 4),
            "lists": lists, "probed": index.nprobe,
            f"cold start ms/frame ({frame_cars} cars)": round(1000 * float(np.median(cold)), 2)})

    side = math.sqrt(identities / density_per_m2)   # a square city at the real dictionary's density
    rng = np.random.default_rng([seed, 1])
    ground = GroundViews(rng.uniform(0, side, (identities, 2)), owners)
    locked, candidates = [], []
    for lo in range(0, queries, frame_cars):
        at = rng.uniform(min(REACH_M, side / 2), max(side - REACH_M, side / 2), 2)
        t = time.perf_counter()
        rows = ground.views(ground.near(at, REACH_M))
        if len(rows):
            exact_nearest(asked[lo:lo + frame_cars], pq.decode(codes[rows]), min(K, len(rows)))
        locked.append(time.perf_counter() - t)
        candidates.append(len(rows))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20   # KiB → GiB
    return [{"identities": identities, "views": n_views, "bytes a view": pq.subspaces, **row,
             "build s": round(build, 1), "peak memory GiB": round(peak, 2),
             "locked views searched": int(np.median(candidates)),
             f"locked ms/frame ({frame_cars} cars)": round(1000 * float(np.median(locked)), 2)} for row in measured]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dictionary", help="a real dictionary whose descriptors the views are simulated from")
    parser.add_argument("--identities", default="1000,10000,100000")
    parser.add_argument("--compact", help="sizes for the compact table instead (e.g. 1000,1000000)")
    parser.add_argument("--probes", default="16", help="inverted lists searched a query, e.g. 8,16 (compact)")
    parser.add_argument("--queries", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    dictionary = IdentityDictionary.load(args.dictionary)
    real, _ = dictionary.descriptors()
    if args.compact:
        density = len(dictionary.identities) / dictionary.summary()["area_m2"]
        for n in (int(v) for v in args.compact.split(",")):
            for row in compact(real, n, density, args.queries, probes=[int(p) for p in args.probes.split(",")],
                               seed=args.seed):
                print(row, flush=True)
        return
    for n in (int(v) for v in args.identities.split(",")):
        print(compare(real, n, args.queries, seed=args.seed), flush=True)


if __name__ == "__main__":
    main()
