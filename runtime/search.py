"""Top-K cosine search over a map's global descriptors, exact or through an approximate index.

Small maps take the exact path of `imloc.runtime.retrieval.retrieve`, unchanged. From `min_images` descriptors
on (faster there, docs/RESULTS.md "Maps at city scale"), an HNSW index (USearch or FAISS, the optional
`scale` extra, imported lazily) answers the query and its hits are re-scored exactly; without the library the
search stays exact, chunked over the float16 descriptors (memory-mapped from the map) so no float32 copy of the
whole set is made. A position prior (`candidates`) always searches exactly among the candidates.
"""

from __future__ import annotations

import os
import threading

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError

default_conf = {
    "backend": "auto",  # auto: faiss, else usearch, else exact | faiss | usearch | exact
    "min_images": 20_000,  # index only from this many descriptors: below, exact float32 is a few ms (RESULTS, scale)
    "chunk": 8192,  # rows converted float16 -> float32 at a time by the exact search (bounds its memory)
    "connectivity": 16,  # HNSW graph degree (M)
    "expansion_add": 64,  # HNSW efConstruction
    "expansion_search": 64,  # HNSW efSearch: recall vs latency (docs/RESULTS.md "Maps at city scale")
    "oversample": 2,  # the index returns oversample x k hits, re-scored exactly, best k kept
    "threads": 0,  # index build threads; 0: all CPUs
}
BACKENDS = ("auto", "usearch", "faiss", "exact")


def available_backend(preferred: str = "auto") -> str:
    """The index library that will be used: `preferred` when importable ("exact" when it is not)."""
    # faiss first: it builds faster (RESULTS "Maps at city scale")
    for name in (("faiss", "usearch") if preferred == "auto" else (preferred,)):
        if name == "exact":
            return "exact"
        try:
            __import__("usearch.index" if name == "usearch" else name)
            return name
        except ImportError:
            continue
    return "exact"


def _normalise(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float32).reshape(-1)
    return q / max(float(np.linalg.norm(q)), 1e-12)


def exact_topk(query: np.ndarray, descriptors: np.ndarray, k: int, chunk: int = 8192,
               rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-`k` cosine over `descriptors` [N, D] (any float dtype, e.g. a float16 memory map), converted
    `chunk` rows at a time. `rows` (int [C], ascending): search only those. Returns (indices int64 [k'],
    scores float32 [k']), best first, ties by index."""
    q = _normalise(query)
    n = len(descriptors) if rows is None else len(rows)
    best_i, best_s = np.zeros(0, np.int64), np.zeros(0, np.float32)
    for start in range(0, n, chunk):
        idx = np.arange(start, min(start + chunk, n)) if rows is None else np.asarray(rows[start : start + chunk])
        m = np.asarray(descriptors[idx] if rows is not None else descriptors[start : start + chunk], np.float32)
        s = (m @ q) / np.maximum(np.linalg.norm(m, axis=1), 1e-12)
        if len(s) > k:
            top = np.argpartition(-s, k - 1)[:k]
            idx, s = idx[top], s[top]
        best_i, best_s = np.concatenate([best_i, idx.astype(np.int64)]), np.concatenate([best_s, s])
        order = np.lexsort((best_i, -best_s))[:k]
        best_i, best_s = best_i[order], best_s[order]
    return best_i, best_s.astype(np.float32)


class DescriptorSearch:
    """Top-K search over one map's descriptors [N, D] (float32, or float16 memory-mapped for large maps).

    `search(query [D], k, candidates=None) -> (indices int64 [k'], scores float32 [k'])`, best first. The index
    (when used) is built on the first query, or loaded from / saved to `index_path` (USearch only).
    """

    def __init__(self, descriptors: np.ndarray, conf: dict | None = None, index_path: str | os.PathLike | None = None):
        self.conf = merge_conf(default_conf, conf, "search", name="search")
        if self.conf["backend"] not in BACKENDS:
            raise InputError(f"search backend must be one of {', '.join(BACKENDS)}, got {self.conf['backend']!r}")
        if descriptors.ndim != 2:
            raise InputError(f"map descriptors must be [N, D], got shape {descriptors.shape}")
        self.descriptors = descriptors
        self.index_path = index_path
        large = len(descriptors) >= int(self.conf["min_images"])
        self.backend = available_backend(self.conf["backend"]) if large else "exact"
        self._index = None
        self._lock = threading.Lock()
        self.build_s = 0.0

    def __len__(self) -> int:
        return len(self.descriptors)

    def search(self, query: np.ndarray, k: int, candidates: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        from imloc.runtime.retrieval import retrieve

        if self.backend == "exact" and self.descriptors.dtype == np.float32 and len(self) < self.conf["min_images"]:
            return retrieve(query, self.descriptors, k, candidates)  # the small-map path, unchanged
        q = np.asarray(query, np.float32).reshape(-1)
        if q.shape[0] != self.descriptors.shape[1]:
            raise InputError(f"query descriptor has {q.shape[0]} dims but map descriptors are "
                             f"{self.descriptors.shape}: were they computed with the same retrieval model?")
        if k < 1:
            raise InputError(f"k must be at least 1, got {k}")
        if candidates is not None:
            candidates = np.asarray(candidates, dtype=bool).reshape(-1)
            if candidates.shape[0] != len(self):
                raise InputError(f"candidates mask has {candidates.shape[0]} entries for {len(self)} map images")
            return exact_topk(q, self.descriptors, k, self.conf["chunk"], np.nonzero(candidates)[0])
        if self.backend == "exact":
            return exact_topk(q, self.descriptors, k, self.conf["chunk"])
        hits = self._ann(q, min(len(self), k * max(1, int(self.conf["oversample"]))))
        return exact_topk(q, self.descriptors, k, self.conf["chunk"], np.sort(hits))  # re-scored exactly

    # -- the index ------------------------------------------------------------------------------------
    def index(self):
        with self._lock:
            if self._index is None:
                import time

                t0 = time.perf_counter()
                self._index = self._load_or_build()
                self.build_s = time.perf_counter() - t0
            return self._index

    def _threads(self) -> int:
        return int(self.conf["threads"]) or (os.cpu_count() or 1)

    def _load_or_build(self):
        c = self.conf
        if self.backend == "usearch":
            from usearch.index import Index

            if self.index_path is not None and os.path.isfile(self.index_path):
                index = Index.restore(os.fspath(self.index_path), view=True)  # memory-mapped, not loaded
                if index is not None and len(index) == len(self) and index.ndim == self.descriptors.shape[1]:
                    index.expansion_search = c["expansion_search"]
                    return index
            index = Index(ndim=self.descriptors.shape[1], metric="cos", dtype="f16",
                          connectivity=c["connectivity"], expansion_add=c["expansion_add"],
                          expansion_search=c["expansion_search"])
            for start in range(0, len(self), c["chunk"]):  # chunks: no float32 copy of the whole set
                block = np.asarray(self.descriptors[start : start + c["chunk"]], np.float16)
                index.add(np.arange(start, start + len(block)), block, threads=self._threads())
            if self.index_path is not None:
                index.save(os.fspath(self.index_path))
            return index
        import faiss

        faiss.omp_set_num_threads(self._threads())
        index = faiss.IndexHNSWSQ(self.descriptors.shape[1], faiss.ScalarQuantizer.QT_fp16, c["connectivity"],
                                  faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = c["expansion_add"]
        for start in range(0, len(self), c["chunk"]):
            block = np.asarray(self.descriptors[start : start + c["chunk"]], np.float32)
            block /= np.maximum(np.linalg.norm(block, axis=1, keepdims=True), 1e-12)
            if not index.is_trained:
                index.train(block)
            index.add(block)
        index.hnsw.efSearch = c["expansion_search"]
        return index

    def _ann(self, q: np.ndarray, k: int) -> np.ndarray:
        index = self.index()
        if self.backend == "usearch":
            keys = index.search(q, k, threads=1).keys
            return np.asarray(keys, np.int64)
        _, ids = index.search(_normalise(q)[None], k)
        return ids[0][ids[0] >= 0].astype(np.int64)
