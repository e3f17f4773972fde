"""Descriptor search (imloc.runtime.search): small maps keep retrieve()'s exact path bit for bit, the chunked exact
search over float16 equals a brute-force ranking, an index (when installed) finds the exact top-10 with high recall
and re-scores its hits exactly, and without the library the search falls back to exact with no error."""

import sys

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.runtime import search
from imloc.runtime.retrieval import retrieve


def _clustered(n, dim=64, centres=50, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(centres, dim))
    x = c[rng.integers(0, centres, n)] + 0.3 * rng.normal(size=(n, dim))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float16)


def _brute(q, m, k, rows=None):
    m = m.astype(np.float32)
    q = q / np.linalg.norm(q)
    s = (m @ q) / np.linalg.norm(m, axis=1)
    idx = np.arange(len(m)) if rows is None else rows
    order = np.lexsort((idx, -s[idx]))[:k]
    return idx[order]


def test_small_maps_take_the_retrieve_path_unchanged():
    m = _clustered(500).astype(np.float32)
    q = m[3] + 0.01
    s = search.DescriptorSearch(m)
    assert s.backend == "exact"
    for cand in (None, np.arange(500) % 3 == 0):
        a, b = s.search(q, 7, cand), retrieve(q, m, 7, cand)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_chunked_exact_over_float16_equals_brute_force():
    m = _clustered(3000)
    m[10] = m[20]  # a tie: the lower index first
    q = m[10].astype(np.float32)
    idx, scores = search.exact_topk(q, m, 10, chunk=256)
    assert np.array_equal(idx, _brute(q, m, 10)) and list(idx[:2]) == [10, 20]
    assert np.all(np.diff(scores) <= 0)
    rows = np.arange(0, 3000, 7)
    assert np.array_equal(search.exact_topk(q, m, 10, 100, rows)[0], _brute(q, m, 10, rows))


@pytest.mark.parametrize("backend", ["faiss", "usearch"])
def test_index_recall_and_exact_rescoring(backend):
    pytest.importorskip("usearch.index" if backend == "usearch" else backend)
    m = _clustered(4000, seed=1)
    s = search.DescriptorSearch(m, {"backend": backend, "min_images": 1, "threads": 1})
    assert s.backend == backend
    rng = np.random.default_rng(2)  # queries near map places, as a photo of a mapped scene is
    queries = m[rng.integers(0, 4000, 30)].astype(np.float32) + 0.05 * rng.normal(size=(30, 64)).astype(np.float32)
    recall = []
    for q in queries:
        idx, scores = s.search(q, 10)
        truth = _brute(q, m, 10)
        recall.append(len(set(idx) & set(truth)) / 10)
        exact = search.exact_topk(q, m, 10, rows=np.sort(idx))
        # the same order; the cosines to the last float32 bit only as BLAS sums over the same rows
        assert np.array_equal(idx, exact[0]) and np.allclose(scores, exact[1], rtol=0, atol=1e-6)
    assert np.mean(recall) >= 0.9
    cand = np.zeros(4000, bool)
    cand[:100] = True  # a prior: exact among the candidates
    assert np.array_equal(s.search(queries[0], 5, cand)[0], _brute(queries[0], m, 5, np.arange(100)))


def test_without_the_library_the_search_is_exact(monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)  # import fails as if not installed
    monkeypatch.setitem(sys.modules, "usearch.index", None)
    monkeypatch.setitem(sys.modules, "usearch", None)
    m = _clustered(2000)
    s = search.DescriptorSearch(m, {"min_images": 1})
    assert s.backend == "exact"
    q = m[5].astype(np.float32)
    assert np.array_equal(s.search(q, 10)[0], _brute(q, m, 10))


def test_bad_search_input():
    with pytest.raises(InputError, match="backend"):
        search.DescriptorSearch(_clustered(10), {"backend": "annoy"})
    with pytest.raises(InputError, match="dims"):
        search.DescriptorSearch(_clustered(10), {"min_images": 1, "backend": "exact"}).search(np.ones(3), 2)
