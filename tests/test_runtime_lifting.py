"""Lifting map pixels to world points through stored (possibly smaller) depth maps."""

import numpy as np
import pytest
from imloc.core.geometry import Camera, qvec_to_rotmat
from imloc.runtime.lifting import lift, rgb_to_depth_grid, sample_depth, unproject

RGB_CAM = Camera("PINHOLE", 280, 210, (229.7, 229.7, 139.5, 104.5))


def _pose():
    R = qvec_to_rotmat(np.array([0.9, 0.1, -0.2, 0.3]))
    return R, np.array([0.3, -0.2, 1.5])


def _project(X, camera, R, t):
    x = X @ R.T + t
    return (x[:, :2] / x[:, 2:]) @ np.diag([camera.K[0, 0], camera.K[1, 1]]) + camera.K[:2, 2], x[:, 2]


def test_unproject_inverts_projection():
    R, t = _pose()
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3)) + R.T @ (np.array([0, 0, 4.0]) - t)
    xy, z = _project(X, RGB_CAM, R, t)
    np.testing.assert_allclose(unproject(xy, z, RGB_CAM, R, t), X, atol=1e-9)


def test_lift_through_smaller_depth_grid_planar_scene():
    """Fronto-parallel wall at 3 m, depth stored at 70 x 53: every lifted point lies on the wall."""
    R, t = _pose()
    depth_cam = RGB_CAM.scaled(70, 53)
    depth = np.full((53, 70), 3.0, np.float32)
    rng = np.random.default_rng(1)
    xy = rng.uniform([0, 0], [279, 209], size=(200, 2))
    pts, valid = lift(xy, depth, RGB_CAM, depth_cam, R, t)
    assert valid.all()
    cam = pts @ R.T + t
    np.testing.assert_allclose(cam[:, 2], 3.0, atol=1e-5)
    back, _ = _project(pts, RGB_CAM, R, t)
    np.testing.assert_allclose(back, xy, atol=1e-6)


def test_rgb_to_depth_grid_follows_pixel_centre_convention():
    depth_cam = RGB_CAM.scaled(70, 53)
    # the centre of RGB pixel block [0, 4) is at x = 1.5, which is depth pixel 0's centre
    out = rgb_to_depth_grid(np.array([[1.5, 1.5], [-0.5, -0.5]]), RGB_CAM, depth_cam)
    np.testing.assert_allclose(out[0], [0.0, (1.5 + 0.5) * 53 / 210 - 0.5], atol=1e-9)
    np.testing.assert_allclose(out[1], [-0.5, -0.5], atol=1e-9)


def test_bilinear_interpolation_and_four_neighbour_rule():
    depth = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 0.0]], np.float32)
    z, valid = sample_depth(depth, np.array([[0.5, 0.0], [0.25, 0.5], [1.5, 0.5], [1.2, 0.0], [2.0, 1.0]]))
    np.testing.assert_allclose(z[:2], [1.5, 1.25], atol=1e-6)
    assert valid.tolist() == [True, True, False, False, False]  # [3] touches the hole via its y+1 row
    z, valid = sample_depth(depth, np.array([[1.5, 0.5]]), {"require_all_neighbours": False})
    assert valid[0] and z[0] == pytest.approx((2 * 0.25 + 3 * 0.25 + 2 * 0.25) / 0.75)


def test_outside_and_non_finite_positions_are_dropped():
    depth = np.ones((4, 4), np.float32)
    z, valid = sample_depth(depth, np.array([[-0.6, 1], [3.6, 1], [1, np.nan], [-0.4, 3.4], [1e9, 1]]))
    assert valid.tolist() == [False, False, False, True, False]
    assert z[3] == 1.0


def test_nearest_reads_grid_values():
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    z, valid = sample_depth(depth, np.array([[1.2, 1.7], [0, 0]]), {"interpolation": "nearest"})
    assert z.tolist() == [9.0, 0.0] and valid.tolist() == [True, False]


def test_depth_edge_ratio_filter():
    depth = np.array([[1.0, 5.0], [1.0, 5.0]], np.float32)
    _, valid = sample_depth(depth, np.array([[0.5, 0.5]]), {"max_depth_ratio": 1.5})
    assert not valid[0]
