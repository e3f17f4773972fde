"""Options of map depth by triangulation: `default_conf` and the strict `merge` every entry point uses."""

from __future__ import annotations

from imloc.core.config import merge_conf
from imloc.core.errors import InputError
from imloc.maps.depth import completion as completion_mod
from imloc.maps.depth import covisibility as covis_mod
from imloc.maps.depth import densify as densify_mod
from imloc.maps.depth import triangulation as tri_mod

default_conf = {
    "matcher": "xfeat+mnn",  # runtime matching pipeline (see imloc.runtime.matching.PIPELINES)
    # longest side map images are matched and triangulated at (bigger ones are decoded reduced, their cameras
    # scaled): every pixel threshold below holds at this size; None: as given
    "max_image_side": None,
    "matching": {},  # options of the matcher class; the confidence floor below is applied on top
    "min_confidence": 0.05,  # the method's certainty threshold
    "covisibility": dict(covis_mod.default_conf),
    "triangulation": dict(tri_mod.default_conf),
    "densify": dict(densify_mod.default_conf),
    # wide baselines: an image the matcher above triangulates fewer than `below` keypoints of is matched again with a
    # stronger (slower) matcher, and both matchers' keypoints go into its depth (estimator module doc); an image with
    # at most `few_views` covisible views (a few photos of a place: each keypoint rests on 1-4 other views) already
    # below `below_few_views`. Paired over 3 seeds: templeRing-sparse3 full 1.74 -> 1.02 cm, castle-sparse2 5.64 ->
    # 4.32 cm at 300; few views at 1000: templeRing-sparse3 1.02 -> 0.28 cm full, 2.22 -> 0.68 cm micro, castle-sparse2
    # and templeRing ties; 1000 for every image touches images with 20 views whose few keypoints are a texture
    # matter (7-Scenes s25: 2 queries +1-2 cm, none better; docs/RESULTS.md, "Sparse captures"). DISK + LightGlue for
    # every image loses on castle (+0.43 cm). None: off; skipped with a warning where the models folder lacks its
    # graphs
    "fallback": {"matcher": "disk+lightglue", "below": 300, "few_views": 4, "below_few_views": 1000, "matching": {}},
    # an image whose keypoints cover under `below_coverage` of the cells of a `grid` x `grid` partition (an object small
    # in the frame, on a plain background) is matched, with its covisible views, at `factor` x the working side: its
    # detector then finds the object's finer structure (the triangulation's pixel thresholds stay in the image's
    # pixels); the decision is cached with its matches and the map names the images. Coverage at the working side:
    # mic's renders 0.19-0.37, templeRing 0.42-0.82, castle (768 and 3072 px) 0.70-0.86, 7-Scenes 0.93-1.0, the room
    # 0.98-1.0. Paired, 2x: mic-sparse8 full 6.90 -> 5.34 cm (8 seeds), mic full 1.11 -> 1.23 cm median but -0.02
    # paired (24 better / 19 worse); at micro's 70 px depth it loses (mic 1.40 -> 1.77 cm, mic-sparse8 false accepts 0
    # -> 1.25), hence `min_depth_size`: maps whose depth is stored coarser never upsample (docs/RESULTS.md, "Small
    # objects matched larger"); below_coverage 0: off
    "upsample": {"below_coverage": 0.38, "grid": 16, "factor": 2.0, "min_depth_size": 560},
    # an image with few keypoints of its own (under 1500) takes depth from its covisible images' where they agree
    # (`completion`: its cells averaged with them, its holes filled where two agree); applied when the map is packed,
    # after the per-image results (so not part of their cache key); max_views 0: off
    "completion": dict(completion_mod.default_conf),
    "device": "cpu",
    "threads": 1,  # ONNX Runtime threads per worker process (the pool already uses the cores)
}

# min_score: let the matcher's own filter pass what min_confidence keeps; min_cossim: the mutual-NN threshold the
# triangulated and fused depths were measured with (XFeat's 0.82; the query-time default is stricter)
SPARSE_DEFAULTS = {"min_score": 0.05, "min_cossim": 0.82, "strict_cossim": None}
DENSE_DEFAULTS = {"min_certainty": 0.05, "max_matches": 10**9, "bidirectional": False}

# Sparse keypoints are matched in only some of the covisible views (dense pixels in all of them): most in one other
# view. Rules that need agreeing views keep few of them (the method's "more than 3 inliers" ~10 %, 2 views within
# 2 deg a quarter on templeRing); one view whose ray meets the keypoint's within 4 px keeps what the match supports
# (the two-view tracks the hloc-style baseline keeps too), and pixels follow keypoint noise at any focal length where
# the method's 2 deg is 18 px at 525 px and 53 px at 1520 px. Paired over seeds against 2 views within 2 deg: better
# on templeRing, castle and mic, full and micro, a tie on 7-Scenes; 2 and 3 px lost on castle micro
# (docs/RESULTS.md, "Two-view keypoints").
SPARSE_TRIANGULATION = {"min_inliers": 1, "inlier_threshold_px": 4.0}

# Options applied after the per-image estimates: left out of their cache keys
AFTER_ESTIMATES = ("completion",)

# Matches depend on fewer options than the depth: they are cached apart, so triangulation options re-use them.
MATCH_KEYS = ("matcher", "max_image_side", "matching", "min_confidence", "covisibility")


def fallback_match_conf(conf: dict) -> dict | None:
    """The MATCH_KEYS options of the fallback matcher's matches (cached apart from the first matcher's); None: off."""
    fb = conf["fallback"]
    if fb["matcher"] is None:
        return None
    return {**{k: conf[k] for k in MATCH_KEYS}, "matcher": fb["matcher"], "matching": fb["matching"]}


def fallback_threshold(fallback: dict, num_covisible: int) -> int:
    """Triangulated keypoints under which an image with `num_covisible` covisible views gets the fallback matcher."""
    if num_covisible <= fallback["few_views"]:
        return max(fallback["below"], fallback["below_few_views"])
    return fallback["below"]


def upsample_rule(conf: dict, depth_size: int) -> dict | None:
    """`conf["upsample"]` (merged options) where it applies to a map whose depth is stored at `depth_size`; None: no
    image of that map is upsampled (so its matches are cached under the same key as with the rule off)."""
    upsample = conf["upsample"]
    if float(upsample["below_coverage"]) <= 0 or int(depth_size) < int(upsample["min_depth_size"]):
        return None
    return upsample


def check_upsample(upsample: dict) -> None:
    """mapping.upsample's values, before any matching (an InputError naming the key)."""
    if not 0.0 <= float(upsample["below_coverage"]) <= 1.0:
        raise InputError(f"mapping.upsample.below_coverage must be in [0, 1], got {upsample['below_coverage']}")
    if int(upsample["grid"]) < 1:
        raise InputError(f"mapping.upsample.grid must be at least 1, got {upsample['grid']}")
    if not 1.0 <= float(upsample["factor"]) <= 4.0:
        raise InputError(f"mapping.upsample.factor must be in [1, 4], got {upsample['factor']}")


def merge(conf: dict | None) -> dict:
    """Options with defaults filled in (strict: `merge_conf`, key paths `mapping.*`); sparse matchers get
    SPARSE_TRIANGULATION unless the caller sets those keys (an angle, inlier_threshold_deg, given without a px
    threshold is used as given)."""
    from imloc.runtime.matching import DENSE_PIPELINES

    defaults = default_conf
    if (conf or {}).get("matcher", default_conf["matcher"]) not in DENSE_PIPELINES:
        sparse = dict(SPARSE_TRIANGULATION)
        user_tri = (conf or {}).get("triangulation") or {}
        if "inlier_threshold_deg" in user_tri and "inlier_threshold_px" not in user_tri:
            sparse.pop("inlier_threshold_px")
        defaults = {**default_conf, "triangulation": {**default_conf["triangulation"], **sparse}}
    merged = merge_conf(defaults, conf, "mapping", open_keys=("matching",), name="mapping")
    check_upsample(merged["upsample"])
    return merged
