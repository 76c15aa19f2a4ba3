"""Product quantization of unit descriptors: a few bytes a view instead of a float per number.

The descriptor is cut into `subspaces` consecutive slices; each slice of each view is stored as
the index (one byte) of the nearest of `2**bits` centroids that k-means found for that slice
over the dictionary's own views (Jégou et al., "Product quantization for nearest neighbor
search", TPAMI 2011). Decoding concatenates the centroids and renormalises the row. The
codebook (subspaces × centroids × slice width) is kept in float16, and views are encoded
against the float16 centroids, so decoding the file gives exactly what was measured before saving.

Pure numpy and seeded: the same views and seed give the same codebook and codes, with or without
faiss (keyregion/bench/knn.py hands this codebook to faiss for inverted lists over the codes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CODEBOOK_DTYPE = "<f2"
WIDTH = 4                # numbers a slice: 240 bytes a 960-number view; 8 lost 2 % of re-ID (docs/BENCHMARKS.md, scale)
CENTROIDS = 256          # one byte a slice
ITERATIONS = 10          # Lloyd iterations: 20 gave Flight Path #1's views the same re-ID, in twice the time
TRAIN_PER_CENTROID = 32  # training views a centroid at most (a seeded sample beyond: 8192 views fit in ~15 s)
_BLOCK = 1 << 23          # distance-matrix elements computed at once (~32 MB of float32)


@dataclass(frozen=True, eq=False)
class ProductQuantizer:
    """`centroids`: subspaces × K × width float32 (float16 values): slice s of a view is
    `centroids[s, code[s]]`. The descriptor has subspaces × width numbers."""

    centroids: np.ndarray

    @property
    def subspaces(self) -> int:
        return self.centroids.shape[0]

    @property
    def dim(self) -> int:
        return self.centroids.shape[0] * self.centroids.shape[2]

    @staticmethod
    def subspaces_for(dim: int) -> int:
        """Slices of `WIDTH` numbers, or of the widest fewer that divide `dim`."""
        return dim // next(w for w in range(WIDTH, 0, -1) if dim % w == 0)

    @classmethod
    def fit(cls, vectors: np.ndarray, seed: int = 0, iterations: int = ITERATIONS) -> ProductQuantizer:
        """k-means per slice over `vectors` (n × D unit rows), slices of `WIDTH` numbers (fewer where D
        is not a multiple), at most `CENTROIDS` centroids (fewer for fewer views: each can be its own)."""
        n, dim = vectors.shape
        if n == 0:
            raise ValueError("product quantization needs at least one view")
        subspaces = cls.subspaces_for(dim)
        rng = np.random.default_rng(seed)
        k = min(CENTROIDS, n)
        if n > TRAIN_PER_CENTROID * k:
            vectors = vectors[np.sort(rng.choice(n, TRAIN_PER_CENTROID * k, replace=False))]
        x = _slices(np.asarray(vectors, np.float32), subspaces)               # S × n × w
        centre = np.stack([_distinct_start(part, k, rng) for part in x])     # S × k × w
        for _ in range(iterations):
            codes = _nearest(x, centre)                                    # S × n
            for s in range(subspaces):
                counts = np.bincount(codes[s], minlength=k)
                sums = np.stack([np.bincount(codes[s], x[s, :, j], k) for j in range(x.shape[2])], axis=1)
                used = counts > 0   # an empty centroid stays where it was
                centre[s, used] = (sums[used] / counts[used, None]).astype(np.float32)
        return cls(centre.astype(CODEBOOK_DTYPE).astype(np.float32))

    def encode(self, vectors: np.ndarray) -> np.ndarray:
        """n × subspaces uint8 codes: each slice's nearest centroid."""
        return np.ascontiguousarray(_nearest(_slices(np.asarray(vectors, np.float32), self.subspaces),
                                             self.centroids).T.astype(np.uint8))

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """n × D float32 unit rows from n × subspaces codes."""
        n, (subspaces, k, width) = len(codes), self.centroids.shape
        slots = np.asarray(codes, np.intp) + np.arange(subspaces) * k   # np.take: 6× numpy's fancy indexing here
        rows = np.take(self.centroids.reshape(subspaces * k, width), slots, axis=0).reshape(n, self.dim)
        norms = np.linalg.norm(rows, axis=1, keepdims=True)
        return rows / np.where(norms > 0, norms, 1.0)


    def cosines(self, queries: np.ndarray, codes: np.ndarray, norms: np.ndarray | None = None) -> np.ndarray:
        """q × m: the cosine of each unit query (q × D) to the decoded views of its m codes (q × m × subspaces),
        from per-query tables of slice products and the views' norms (`norms`, q × m, as `norms` gives them,
        or computed here): no view is decoded."""
        q, (subspaces, k, width) = len(queries), self.centroids.shape
        slices = np.asarray(queries, np.float32).reshape(q, subspaces, width).transpose(1, 0, 2)
        products = np.matmul(slices, self.centroids.transpose(0, 2, 1)).transpose(1, 0, 2).ravel()   # q × S × K
        slots = self._slots(codes)
        dots = np.take(products, slots + (np.arange(q) * subspaces * k)[:, None, None]).sum(axis=2)
        norms = self._norms(slots) if norms is None else norms
        return dots / np.where(norms > 0, norms, 1.0)

    def norms(self, codes: np.ndarray) -> np.ndarray:
        """The norm of each code's decoded view before normalisation (slices are disjoint, so its square
        is the sum of the centroids' squared norms): kept beside the codes, `cosines` saves a fifth."""
        return self._norms(self._slots(codes))

    def _slots(self, codes: np.ndarray) -> np.ndarray:
        """Each code's index into the flattened S × K centroid tables."""
        subspaces, k, _ = self.centroids.shape
        return np.asarray(codes, np.int32) + np.arange(0, subspaces * k, k, dtype=np.int32)

    def _norms(self, slots: np.ndarray) -> np.ndarray:
        return np.sqrt(np.take(np.einsum("skw,skw->sk", self.centroids, self.centroids).ravel(), slots).sum(axis=-1))


def _distinct_start(part: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k starting centroids of one slice: distinct values (sparse descriptors repeat the zero slice, and
    twin centroids never part), every value where there are no more than k, the first repeated."""
    values = np.unique(part, axis=0)
    if len(values) > k:
        return values[np.sort(rng.choice(len(values), k, replace=False))]
    return np.concatenate([values, np.repeat(values[:1], k - len(values), axis=0)])


def _slices(vectors: np.ndarray, subspaces: int) -> np.ndarray:
    n, dim = vectors.shape
    return np.ascontiguousarray(vectors.reshape(n, subspaces, dim // subspaces).transpose(1, 0, 2))


def _nearest(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """S × n: per slice, the nearest centroid of each view (squared distance; ties to the lower index).
    One BLAS product a slice (numpy's batched matmul of small matrices took 3× as long)."""
    s, n, _ = x.shape
    out = np.empty((s, n), np.int64)
    rows = max(1, _BLOCK // max(1, centroids.shape[1]))
    for k in range(s):
        scaled, c2 = -2.0 * centroids[k].T, np.einsum("kw,kw->k", centroids[k], centroids[k])
        for lo in range(0, n, rows):
            d = x[k, lo:lo + rows] @ scaled
            d += c2
            out[k, lo:lo + rows] = np.argmin(d, axis=1)
    return out
