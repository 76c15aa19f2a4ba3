"""Product quantization (keyregion/pq.py): seeded codebooks, decoding, and cosines from codes that
agree with the decoded views' without decoding them."""

from __future__ import annotations

import numpy as np

from keyregion.pq import ProductQuantizer


def unit_rows(n: int, dim: int = 32, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_the_same_views_and_seed_give_the_same_codebook_and_codes():
    views = unit_rows(600)
    a, b = ProductQuantizer.fit(views, seed=3), ProductQuantizer.fit(views, seed=3)
    assert np.array_equal(a.centroids, b.centroids) and np.array_equal(a.encode(views), b.encode(views))
    assert not np.array_equal(a.centroids, ProductQuantizer.fit(views, seed=4).centroids)


def test_fewer_views_than_centroids_decode_to_themselves_but_for_float16():
    views = unit_rows(40)
    pq = ProductQuantizer.fit(views)
    assert pq.centroids.shape == (8, 40, 4)   # 32 numbers in slices of 4; one centroid a view
    np.testing.assert_allclose(pq.decode(pq.encode(views)), views, atol=2e-3)


def test_cosines_from_codes_are_the_decoded_views_cosines_with_or_without_their_norms():
    views, queries = unit_rows(2000), unit_rows(5, seed=1)
    pq = ProductQuantizer.fit(views)
    codes = pq.encode(views)
    shortlist = np.random.default_rng(2).integers(0, len(views), (5, 30))
    decoded = pq.decode(codes)
    expected = np.einsum("qd,qmd->qm", queries, decoded[shortlist])
    np.testing.assert_allclose(pq.cosines(queries, codes[shortlist]), expected, atol=1e-5)
    norms = pq.norms(codes)
    np.testing.assert_allclose(pq.cosines(queries, codes[shortlist], norms[shortlist]), expected, atol=1e-5)
    raw = np.linalg.norm(pq.centroids[np.arange(pq.subspaces), codes[:3].astype(int)].reshape(3, -1), axis=1)
    np.testing.assert_allclose(norms[:3], raw, rtol=1e-6)
    assert np.abs(expected - np.einsum("qd,qmd->qm", queries, views[shortlist])).max() < 0.2   # lossy, but close
