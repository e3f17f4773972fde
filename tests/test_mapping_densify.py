"""Keypoint depths -> depth grid: planar fill is exact, depth edges are not bridged, builder round trip."""

import numpy as np
import pytest
from imloc.core.geometry import Camera
from imloc.maps import codecs
from imloc.maps.depth.densify import cell_medians, keypoints_to_grid
from imloc.maps.depth.pipeline import depth_grid_size, expand_to_camera


def _plane(xy):
    return 1.0 / (0.3 + 0.001 * xy[..., 0] + 0.0005 * xy[..., 1])  # inverse depth affine in the image: a plane


def test_mesh_fill_is_exact_on_a_plane():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, [160, 120], (800, 2))
    grid = keypoints_to_grid(xy, _plane(xy), 160, 120)
    yy, xx = np.mgrid[:120, :160]
    truth = _plane(np.stack([xx, yy], -1))
    filled = grid > 0
    assert filled.mean() > 0.9
    inside = filled & (xx > 10) & (xx < 150) & (yy > 10) & (yy < 110)
    np.testing.assert_allclose(grid[inside], truth[inside], rtol=1e-5)


def test_cells_fill_only_touches_keypoint_cells():
    xy = np.array([[3.2, 4.4], [3.4, 3.6], [3.0, 4.1], [10.0, 2.0]])
    z = np.array([1.0, 2.0, 4.0, 0.0])  # the last keypoint has no depth
    grid = keypoints_to_grid(xy, z, 16, 8, {"fill": "cells"})
    assert grid[4, 3] == 2.0  # median of the three keypoints in cell (x=3, y=4)
    assert (grid > 0).sum() == 1


def test_mesh_does_not_bridge_depth_edges():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, [100, 80], (600, 2))
    z = np.where(xy[:, 0] < 50, 1.0, 3.0)  # a wall edge at x = 50: 1 m in front of 3 m
    grid = keypoints_to_grid(xy, z, 100, 80, {"max_depth_ratio": 1.25})
    vals = grid[grid > 0]
    assert ((np.abs(vals - 1.0) < 1e-4) | (np.abs(vals - 3.0) < 1e-4)).all()  # no invented in-between surface
    assert (grid > 0).mean() > 0.8


def test_long_triangle_edges_are_not_filled():
    xy = np.array([[0.0, 0.0], [60.0, 0.0], [0.0, 60.0], [60.0, 60.0]])
    z = np.ones(4)
    assert (keypoints_to_grid(xy, z, 64, 64, {"max_edge": 30.0}) > 0).sum() == 4  # only the keypoint cells
    assert (keypoints_to_grid(xy, z, 64, 64, {"max_edge": 100.0}) > 0).mean() > 0.8
    # max_edge is in original-image pixels: the same keypoints on a grid 4x coarser than the image
    assert (keypoints_to_grid(xy, z, 64, 64, {"max_edge": 100.0}, scale=4.0) > 0).sum() == 4


def test_cell_medians_ignore_outside_and_invalid():
    grid = cell_medians(np.array([[-3.0, 0.0], [2.0, 9.0], [1.0, 1.0]]), np.array([1.0, 1.0, 0.0]), 4, 4)
    assert (grid == 0).all()


def test_unknown_fill_is_an_error():
    with pytest.raises(ValueError, match="fill"):
        keypoints_to_grid(np.zeros((3, 2)), np.ones(3), 4, 4, {"fill": "magic"})


@pytest.mark.parametrize("size", [70, 140, 560, 1000])
def test_expanded_grid_packs_back_exactly(size):
    """The builder downsizes the camera-grid depth to the preset size: it must give the estimate back."""
    cam = Camera("PINHOLE", 640, 480, (525.0, 525.0, 320.0, 240.0))
    w, h = depth_grid_size(cam, size)
    rng = np.random.default_rng(size)
    grid = np.where(rng.random((h, w)) < 0.3, 0, rng.uniform(0.5, 5, (h, w))).astype(np.float32)
    full = expand_to_camera(grid, 640, 480)
    assert full.shape == (480, 640)
    back = codecs.resize_depth(full, *codecs.stored_size(640, 480, size))
    np.testing.assert_array_equal(back, grid)
