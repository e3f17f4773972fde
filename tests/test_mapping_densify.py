"""Keypoint depths -> depth grid: planar fill is exact, depth edges are not bridged, builder round trip."""

import numpy as np
import pytest
from imloc.core.errors import DatasetError
from imloc.core.geometry import Camera
from imloc.maps import codecs
from imloc.maps.depth import densify
from imloc.maps.depth.densify import cell_medians, keypoints_to_grid
from imloc.maps.depth.estimator import depth_grid_size
from imloc.maps.depth.fusion import grid_to_pixels
from imloc.runtime.mapfile.codecs import decode_depth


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
def test_grid_depth_is_stored_as_estimated(size):
    """The builder takes depth on the stored grid as is (invalid cells as 0), and fusion's spreading over the
    camera's pixels packs back to the same grid."""
    from imloc.maps.builder import GridDepth, encode_frame
    from imloc.maps.presets import MapSettings
    from imloc.maps.readers.base import Frame

    cam = Camera("PINHOLE", 640, 480, (525.0, 525.0, 320.0, 240.0))
    w, h = depth_grid_size(cam, size)
    rng = np.random.default_rng(size)
    grid = np.where(rng.random((h, w)) < 0.3, 0, rng.uniform(0.5, 5, (h, w))).astype(np.float32)
    grid[0, :3] = [np.nan, -1.0, np.inf]
    full = grid_to_pixels(grid, 640, 480)
    assert full.shape == (480, 640)
    clean = np.where(np.isfinite(grid) & (grid > 0), grid, 0)
    np.testing.assert_array_equal(codecs.resize_depth(full, w, h), clean)

    class Loader(GridDepth):
        depth_size = size

        def __call__(self):
            return grid

    frame = Frame("f", None, cam, np.eye(3), np.zeros(3), Loader())
    frame.load_image = lambda min_side=None: np.zeros((480, 640, 3), np.uint8)
    enc = encode_frame(frame, MapSettings(rgb_size=64, quality=50, depth_size=size))
    assert enc.depth_size == (w, h)
    stored = decode_depth(enc.depth, w, h, enc.depth_bits, enc.depth_range)
    np.testing.assert_array_equal(stored > 0, clean > 0)
    Loader.depth_size = size // 2  # a grid of another depth size is refused, not resampled silently
    with pytest.raises(DatasetError, match="stored grid"):
        encode_frame(frame, MapSettings(rgb_size=64, quality=50, depth_size=size))


def test_images_with_few_views_fill_longer_edges():
    """Keypoints 60 px apart: the default 48 px edge fills only their cells, an image with at most `few_views`
    covisible views and enough keypoints fills the triangles between them (96 px), one with more views keeps 48."""
    xy = np.array([[2.0, 2.0], [62.0, 2.0], [2.0, 62.0], [62.0, 62.0]])
    z = np.full(4, 2.0)

    def fill(conf: dict, num_covisible: int) -> np.ndarray:  # as the estimator calls it
        conf = densify.merge(conf)
        return keypoints_to_grid(xy, z, 64, 64, {**conf, "max_edge": densify.max_edge_for(conf, num_covisible, 4)})

    few = {"few_views_min_keypoints": 4}
    assert (fill(few, 4) > 0).sum() == 4
    assert (fill(few, 3) > 0).mean() > 0.8
    assert (fill({**few, "few_views": 5}, 4) > 0).mean() > 0.8
    # too few triangulated keypoints to bridge: the plain edge
    assert (fill({"few_views_min_keypoints": 5}, 3) > 0).sum() == 4
    assert (keypoints_to_grid(xy, z, 64, 64) > 0).sum() == 4  # the plain max_edge
