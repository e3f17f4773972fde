"""Options of map depth by triangulation: `default_conf` and the strict `merge` every entry point uses."""

from __future__ import annotations

from imloc.core.config import merge_conf
from imloc.maps.depth import covisibility as covis_mod
from imloc.maps.depth import densify as densify_mod
from imloc.maps.depth import triangulation as tri_mod

default_conf = {
    "matcher": "xfeat+mnn",  # runtime matching pipeline (see imloc.runtime.matching.PIPELINES)
    "matching": {},  # options of the matcher class; the confidence floor below is applied on top
    "min_confidence": 0.05,  # the method's certainty threshold
    "covisibility": dict(covis_mod.default_conf),
    "triangulation": dict(tri_mod.default_conf),
    "densify": dict(densify_mod.default_conf),
    "device": "cpu",
    "threads": 1,  # ONNX Runtime threads per worker process (the pool already uses the cores)
}

# min_score: let the matcher's own filter pass what min_confidence keeps; min_cossim: the mutual-NN threshold the
# triangulated and fused depths were measured with (XFeat's 0.82; the query-time default is stricter)
SPARSE_DEFAULTS = {"min_score": 0.05, "min_cossim": 0.82, "strict_cossim": None}
DENSE_DEFAULTS = {"min_certainty": 0.05, "max_matches": 10**9, "bidirectional": False}

# Sparse keypoints are matched in only some of the covisible views (dense pixels in all of them), so the
# method's "more than 3 inliers" leaves ~10 % of the keypoints; 2 agreeing views (3 rays with the image's own)
# keep ~3x more and localize better on 7-Scenes s25 (docs/ARCHITECTURE.md, "Depth by triangulation").
SPARSE_TRIANGULATION = {"min_inliers": 2}

# Matches depend on fewer options than the depth: they are cached apart, so triangulation options re-use them.
MATCH_KEYS = ("matcher", "matching", "min_confidence", "covisibility")


def merge(conf: dict | None) -> dict:
    """Options with defaults filled in (strict: `merge_conf`, key paths `mapping.*`); sparse matchers get
    SPARSE_TRIANGULATION unless the caller sets those keys."""
    from imloc.runtime.matching import DENSE_PIPELINES

    defaults = default_conf
    if (conf or {}).get("matcher", default_conf["matcher"]) not in DENSE_PIPELINES:
        defaults = {**default_conf, "triangulation": {**default_conf["triangulation"], **SPARSE_TRIANGULATION}}
    return merge_conf(defaults, conf, "mapping", open_keys=("matching",), name="mapping")
