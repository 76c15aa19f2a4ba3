"""The identity k-NN search: exact below a size, faiss's inverted lists beyond, exact again without faiss."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

from keyregion.localization import LocateConfig, identities
from keyregion.localization.identities import IdentityIndex, ViewSearch, exact_nearest
from tests.test_dictionary import make_dictionary


def clustered_views(n_clusters: int = 150, per_cluster: int = 20, dim: int = 32, seed: int = 0):
    """Unit rows around `n_clusters` directions (as views of cars around identities), and new queries near them."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((n_clusters, dim))

    def near(points: np.ndarray) -> np.ndarray:
        x = points + 0.3 * rng.standard_normal(points.shape)
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)

    return near(np.repeat(centres, per_cluster, axis=0)), near(centres[rng.integers(0, n_clusters, 200)])


def test_exact_search_finds_the_k_most_similar_views():
    views, queries = clustered_views(n_clusters=10)
    found, sims = exact_nearest(queries, views, 5)
    truth = np.argsort(-(queries @ views.T), axis=1)[:, :5]
    assert [set(r) for r in found] == [set(r) for r in truth]
    assert np.allclose(sims, np.take_along_axis(queries @ views.T, found, axis=1))
    assert not ViewSearch(views).approximate   # 200 views: far below APPROXIMATE_FROM


def test_approximate_search_finds_nearly_all_the_exact_neighbours():
    pytest.importorskip("faiss")
    views, queries = clustered_views()
    search = ViewSearch(views, approximate_from=0)
    assert search.approximate and search.index.nlist == 55 and search.index.nprobe == 3   # √3000, 5 % of it
    found, sims = search.nearest(queries, 5)
    exact, _ = exact_nearest(queries, views, 5)
    recall = np.mean([len(set(a) & set(e)) / 5 for a, e in zip(found, exact, strict=True)])
    assert recall >= 0.95
    assert np.allclose(sims, np.take_along_axis(queries @ views.T, found, axis=1), atol=1e-5)


def test_approximate_search_is_the_same_for_the_same_seed():
    pytest.importorskip("faiss")
    views, queries = clustered_views()
    a, b = (ViewSearch(views, approximate_from=0, seed=3).nearest(queries, 5)[0] for _ in range(2))
    assert np.array_equal(a, b)


def lot(n_identities: int = 60):
    """A dictionary whose identities' three views each lie near one direction of their own."""
    dictionary = make_dictionary(positions=[(6 * k, 0) for k in range(n_identities)], n_detections=3)
    views = iter(clustered_views(n_clusters=n_identities, per_cluster=3, dim=16)[0])
    dictionary.identities[:] = [replace(i, detections=[replace(d, descriptor=next(views)) for d in i.detections])
                                for i in dictionary.identities]
    return dictionary


def test_a_cold_start_match_through_the_index_probing_every_list_is_the_exact_match(monkeypatch):
    pytest.importorskip("faiss")
    dictionary = lot()
    exact = IdentityIndex(dictionary)
    monkeypatch.setattr(identities, "APPROXIMATE_FROM", 100)
    monkeypatch.setattr(identities, "PROBE_SHARE", 1.0)
    approximate = IdentityIndex(dictionary)
    assert approximate.search.approximate and not exact.search.approximate
    queries = dictionary.descriptors()[0][::3]   # every identity's first view: its own 3 views are nearest
    assert approximate.match(queries) == exact.match(queries) and len(exact.match(queries)) == 60
    candidates = np.arange(10)
    assert approximate.match(queries, candidates) == exact.match(queries, candidates)


def test_a_match_counts_only_the_views_the_probed_lists_hold(monkeypatch):
    pytest.importorskip("faiss")
    monkeypatch.setattr(identities, "APPROXIMATE_FROM", 100)
    index = IdentityIndex(lot(), LocateConfig(k=150, prob_threshold=0.01))   # 4 lists of ~45 views, 1 probed
    queries = lot().descriptors()[0][::3]
    found, _ = index.search.nearest(queries, 150)
    assert (found == -1).any() and (found >= 0).any(axis=1).all()
    matches = index.match(queries)
    assert matches and all(p == pytest.approx(np.sum(index.owners[found[q][found[q] >= 0]] == i) / 150)
                           for q, i, p in matches)


def test_without_faiss_a_large_dictionary_is_searched_exactly_and_says_so(monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)   # `import faiss` raises ImportError
    monkeypatch.setattr(identities, "APPROXIMATE_FROM", 10)
    index = IdentityIndex(lot())
    assert index.search.wants_approximate and not index.search.approximate
    assert any("pip install 'keyregion[scale]'" in w for w in index.warnings)
    queries = lot().descriptors()[0]
    monkeypatch.setattr(identities, "APPROXIMATE_FROM", 10 ** 9)
    assert index.match(queries) == IdentityIndex(lot()).match(queries)
