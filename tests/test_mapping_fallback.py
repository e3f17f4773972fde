"""mapping.fallback: an image the first matcher triangulates poorly is matched again with a stronger one, and both
matchers' keypoints go into its depth."""

import numpy as np
from imloc.maps.depth.config import fallback_threshold, merge
from imloc.maps.depth.estimator import DepthEstimator, merge_observations


def _obs(xy, pixel, view):
    n = len(pixel)
    return {"keypoints": np.array(xy, np.float32), "pixel": np.array(pixel, np.int64), "view": np.array(view, np.int64),
            "bearing": np.tile([0.0, 0.0, 1.0], (n, 1)), "confidence": np.full(n, 0.5, np.float32)}


def test_merged_observations_link_a_keypoint_both_matchers_found():
    a = _obs([[1, 1], [5, 5]], [0, 1, 1], [0, 0, 1])
    b = _obs([[5, 5], [9, 9]], [0, 1], [1, 1])  # (5, 5) is a's keypoint 1 too
    m = merge_observations(a, b)
    assert m["keypoints"].tolist() == [[1, 1], [5, 5], [9, 9]]
    assert m["pixel"].tolist() == [0, 1, 1, 1, 2]  # a's three observations, then b's two, on the merged keypoints
    assert m["view"].tolist() == [0, 0, 1, 1, 1] and len(m["bearing"]) == len(m["confidence"]) == 5


def test_images_with_few_covisible_views_fall_back_sooner():
    fb = merge(None)["fallback"]
    assert fb["few_views"] == 4 and fb["below"] == 300 and fb["below_few_views"] == 1000
    assert [fallback_threshold(fb, n) for n in (1, 4, 5, 20)] == [1000, 1000, 300, 300]
    # a user's `below` above the few-view one holds for every image
    assert fallback_threshold({**fb, "below": 2000}, 2) == 2000


def test_fallback_runs_below_its_threshold_only(models_dir, tmp_path):
    from imloc.maps.readers import read_dataset
    from imloc.tools.synthetic import make_synthetic_scene

    # an 80-frame room: 20 map images, 18 deg apart (the 32-frame room's 45 deg triangulate nothing at 320x240)
    listing = make_synthetic_scene(tmp_path / "scene", seed=0, num_frames=80, size=(320, 240), progress=False)
    frames = read_dataset(listing, "list").mapping[:4]
    # two covisible views are few: the few-view threshold decides
    conf = merge({"fallback": {"matcher": "disk+lightglue", "below": 0, "below_few_views": 10**9}})
    est = DepthEstimator(frames, models_dir, conf, 70)
    first, both = tmp_path / "first.npz", tmp_path / "fallback.npz"
    res = est.estimate(0, [1, 2], first, both)
    s = res["stats"]
    assert s["fallback"] and both.is_file()
    assert s["keypoints"] > s["triangulated_first"] > 0 and s["triangulated"] > s["triangulated_first"]
    # a rerun reads both matchers' matches from their files: no matching at all
    def no_matching(*args):
        raise AssertionError("matched again")

    est.observe = no_matching
    again = est.estimate(0, [1, 2], first, both)
    assert again["stats"]["matches_cached"] and again["stats"]["triangulated"] == s["triangulated"]
    # the merged keypoints are the result's: more depth than the first matcher's alone
    alone = DepthEstimator(frames, models_dir, merge({"fallback": {"matcher": None}}), 70).estimate(0, [1, 2], first)
    assert not alone["stats"]["fallback"] and alone["stats"]["triangulated"] == s["triangulated_first"]
    assert (res["depth"] > 0).sum() >= (alone["depth"] > 0).sum()
    # counted as many views (few_views 1), `below` 0 holds: nothing more runs, the result is the first matcher's
    never = DepthEstimator(frames, models_dir, merge({"fallback": {"matcher": "disk+lightglue", "below": 0,
                                                                  "few_views": 1, "below_few_views": 10**9}}), 70)
    kept = never.estimate(0, [1, 2], first, tmp_path / "unused.npz")
    assert not kept["stats"]["fallback"] and not (tmp_path / "unused.npz").exists()
    np.testing.assert_array_equal(kept["depth"], alone["depth"])
