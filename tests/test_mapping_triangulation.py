"""1-DoF per-pixel triangulation: exact recovery, robustness to outliers, inlier rule, degenerate views."""

import cv2
import numpy as np
import pytest
from imloc.maps.depth.triangulation import closed_form_depth, relative_poses, triangulate_pixels


def _scene(rng, num_pixels=400, num_views=6, noise=0.0, outliers=0.0, baseline=0.3):
    def rot(scale):
        return cv2.Rodrigues(rng.normal(size=3) * scale)[0]

    R_ref, t_ref = rot(0.1), rng.normal(size=3) * 0.1
    Rs = np.stack([rot(0.1) for _ in range(num_views)])
    ts = rng.normal(size=(num_views, 3)) * baseline
    rays = np.c_[rng.uniform(-0.5, 0.5, (num_pixels, 2)), np.ones(num_pixels)]
    depth = rng.uniform(1, 5, num_pixels)
    R_rel, t_rel = relative_poses(R_ref, t_ref, Rs, ts)
    pixel = np.repeat(np.arange(num_pixels), num_views)
    view = np.tile(np.arange(num_views), num_pixels)
    X = np.einsum("mij,mj->mi", R_rel[view], rays[pixel] * depth[pixel, None]) + t_rel[view]
    u = X / np.linalg.norm(X, axis=1, keepdims=True) + rng.normal(size=X.shape) * noise
    bad = rng.random(len(u)) < outliers
    u[bad] = rng.normal(size=(bad.sum(), 3)) + [0, 0, 3]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    data = {"rays": rays, "pixel": pixel, "view": view, "R_rel": R_rel, "t_rel": t_rel, "bearing": u,
            "confidence": np.ones(len(u))}
    return data, depth


def test_relative_poses_compose_world_to_camera():
    rng = np.random.default_rng(0)
    R1, R2 = cv2.Rodrigues(rng.normal(size=3))[0], cv2.Rodrigues(rng.normal(size=3))[0]
    t1, t2 = rng.normal(size=3), rng.normal(size=3)
    X = rng.normal(size=3)
    R_rel, t_rel = relative_poses(R1, t1, R2[None], t2[None])
    np.testing.assert_allclose(R_rel[0] @ (R1 @ X + t1) + t_rel[0], R2 @ X + t2, atol=1e-12)


def test_closed_form_depth_is_exact_without_noise():
    data, depth = _scene(np.random.default_rng(1), num_views=1)
    a = np.einsum("mij,mj->mi", data["R_rel"][data["view"]], data["rays"][data["pixel"]])
    d = closed_form_depth(a, data["t_rel"][data["view"]], data["bearing"])
    np.testing.assert_allclose(d, depth, rtol=1e-8)


def test_noise_free_depths_recovered_exactly():
    data, depth = _scene(np.random.default_rng(2))
    out = triangulate_pixels(data)
    assert (out["depth"] > 0).all()
    np.testing.assert_allclose(out["depth"], depth, rtol=1e-7)
    # every usable observation is an inlier (a few random views have under 0.5 deg parallax: unused)
    np.testing.assert_array_equal(out["num_inliers"], out["num_observations"])
    assert np.mean(out["num_observations"] == 6) > 0.8


def test_outliers_and_noise_refinement_helps():
    data, depth = _scene(np.random.default_rng(3), num_pixels=1500, num_views=8, noise=0.002, outliers=0.3)
    out = triangulate_pixels(data)
    raw = triangulate_pixels(data, {"refine_iterations": 0})
    ok = out["depth"] > 0
    assert ok.mean() > 0.9
    err = np.abs(out["depth"][ok] - depth[ok]) / depth[ok]
    err_raw = np.abs(raw["depth"][ok] - depth[ok]) / depth[ok]
    assert np.median(err) < 0.01
    assert np.median(err) < 0.8 * np.median(err_raw)  # Gauss-Newton on the inliers beats the best single view


def test_more_than_three_inliers_needed():
    data, _ = _scene(np.random.default_rng(4), num_views=3)
    assert (triangulate_pixels(data)["depth"] == 0).all()  # 3 views: at most 3 inliers
    assert (triangulate_pixels(data, {"min_inliers": 3})["depth"] > 0).all()


def test_zero_baseline_views_give_no_depth():
    data, _ = _scene(np.random.default_rng(5), baseline=0.0)
    data["t_rel"] = data["t_rel"] * 0  # pure rotation: every ray is parallel to the pixel's
    out = triangulate_pixels(data)
    assert (out["depth"] == 0).all() and (out["num_observations"] == 0).all()


def test_chunking_gives_the_same_result():
    data, _ = _scene(np.random.default_rng(6), num_pixels=300, noise=0.003, outliers=0.2)
    a = triangulate_pixels(data)
    b = triangulate_pixels(data, {"max_pairs": 50})
    np.testing.assert_array_equal(a["depth"], b["depth"])


def test_uneven_observation_counts_and_empty_input():
    data, depth = _scene(np.random.default_rng(7), num_pixels=200, num_views=8)
    keep = np.random.default_rng(0).random(len(data["pixel"])) < 0.6  # pixels seen by 0..8 views
    sub = {k: (v[keep] if k in ("pixel", "view", "bearing", "confidence") else v) for k, v in data.items()}
    out = triangulate_pixels(sub)
    assert len(np.unique(out["num_observations"])) >= 5
    np.testing.assert_array_equal(out["depth"] > 0, out["num_observations"] >= 4)
    ok = out["depth"] > 0
    np.testing.assert_allclose(out["depth"][ok], depth[ok], rtol=1e-7)
    empty = {k: (v[:0] if k in ("pixel", "view", "bearing", "confidence") else v) for k, v in data.items()}
    assert (triangulate_pixels(empty)["depth"] == 0).all()


def test_points_behind_the_other_view_are_rejected():
    data, _ = _scene(np.random.default_rng(8), num_views=4)
    data["bearing"] = -data["bearing"]  # the match says "behind": no positive depth explains it
    assert (triangulate_pixels(data, {"min_inliers": 1})["depth"] == 0).all()


def test_pixel_threshold_is_the_angle_at_the_focal():
    data, _ = _scene(np.random.default_rng(9), num_pixels=600, noise=0.002, outliers=0.2)
    focal = 600.0
    by_px = triangulate_pixels({**data, "focal": focal}, {"inlier_threshold_px": 3.0})
    by_deg = triangulate_pixels(data, {"inlier_threshold_deg": float(np.degrees(np.arctan(3.0 / focal)))})
    np.testing.assert_array_equal(by_px["depth"], by_deg["depth"])
    np.testing.assert_array_equal(by_px["num_inliers"], by_deg["num_inliers"])
    # the same pixels at another focal length: the same px rule is another angle
    wide = triangulate_pixels({**data, "focal": 100.0}, {"inlier_threshold_px": 3.0})
    assert wide["num_inliers"].sum() > by_px["num_inliers"].sum()
    with pytest.raises(ValueError, match="inlier_threshold_px needs data\\['focal'\\]"):
        triangulate_pixels(data, {"inlier_threshold_px": 3.0})


def test_one_view_keeps_a_keypoint_only_within_the_pixel_threshold():
    data, depth = _scene(np.random.default_rng(10), num_pixels=200, num_views=1)
    focal = 500.0
    conf = {"min_inliers": 1, "inlier_threshold_px": 2.0}
    exact = triangulate_pixels({**data, "focal": focal}, conf)
    ok = exact["depth"] > 0
    assert ok.mean() > 0.9  # one view fixes the depth of every pixel it sees with parallax
    np.testing.assert_allclose(exact["depth"][ok], depth[ok], rtol=1e-7)
    # a match off the pixel's epipolar plane by 5 px (at this focal) fits no depth: rejected; 1 px: kept
    for px, kept in ((5.0, False), (1.0, True)):
        u = data["bearing"].copy()
        n = np.cross(np.einsum("mij,mj->mi", data["R_rel"][data["view"]], data["rays"][data["pixel"]]),
                     data["t_rel"][data["view"]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)  # the epipolar plane's normal in the view
        u = u + n * np.tan(px / focal)
        out = triangulate_pixels({**data, "bearing": u / np.linalg.norm(u, axis=1, keepdims=True), "focal": focal},
                                 conf)
        assert ((out["depth"] > 0)[ok] == kept).all()
