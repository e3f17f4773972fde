"""Features of posed dataset frames (the baselines' map) through the runtime's sparse matcher.

The baselines keep the map images' keypoints and descriptors (extracted from the original frames), so a
match must name keypoint indices: `match_indices` recovers them from the matched positions, which the
sparse matcher copies bit for bit from the keypoint arrays.
"""

from __future__ import annotations

import numpy as np
from imloc.core.errors import InputError
from imloc.runtime.matching import FrameImageSource, Matches, SparseMatcher, build_matcher, matcher_class

# The baselines at their own best mutual-NN threshold, XFeat's 0.82: the product's strict 0.9 pairs cost the hloc-style
# map points and recall (docs/RESULTS.md "Matcher threshold")
BASELINE_MATCHING = {"min_cossim": 0.82, "strict_cossim": None}


def build_frame_matcher(name: str, load, frames: list, conf: dict | None = None) -> SparseMatcher:
    """The runtime's matcher pipeline `name` over dataset frames. Only sparse pipelines keep keypoints."""
    if matcher_class(name).dense:  # before any model is loaded
        raise InputError(f"the structure-based baselines need a sparse matcher (keypoints), not {name!r}")
    return build_matcher(name, load, FrameImageSource(frames), {**BASELINE_MATCHING, **(conf or {})},
                         "baseline.matching")


class KeypointIndex:
    """Position -> keypoint index of one image's keypoints (positions are exact float32 copies)."""

    def __init__(self, keypoints: np.ndarray):
        kp = np.ascontiguousarray(keypoints, dtype=np.float32)
        self._lookup = {row.tobytes(): i for i, row in enumerate(kp)}

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """Indices of the positions `xy [M, 2]`; -1 where a position is not a keypoint."""
        xy = np.ascontiguousarray(xy, dtype=np.float32)
        return np.array([self._lookup.get(row.tobytes(), -1) for row in xy], dtype=np.int64)


def match_indices(matcher: SparseMatcher, feats0: dict, index1: int, index0_lookup: KeypointIndex | None,
                  index1_lookup: KeypointIndex, max_size: int) -> tuple[np.ndarray, np.ndarray, object]:
    """Match features `feats0` (query-side dict of `SparseMatcher`) to map image `index1`.

    Returns (idx0 [M] or None, idx1 [M], Matches) with -1-free keypoint indices; idx0 is None when
    `index0_lookup` is None (a query, whose keypoints are not stored)."""
    m = matcher.match(feats0 | {"max_size": max_size}, index1)
    i1 = index1_lookup(m.map_xy)
    keep = i1 >= 0
    i0 = None
    if index0_lookup is not None:
        i0 = index0_lookup(m.query_xy)
        keep &= i0 >= 0
        i0 = i0[keep]
    kept = Matches(m.query_xy[keep], m.map_xy[keep], m.confidence[keep])
    return i0, i1[keep], kept
