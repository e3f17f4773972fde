"""The exact-pose development sets (`imloc.list`): read, named by folder, with the scene depth their READMEs state."""

import numpy as np
import pytest
from imloc.core.geometry import scene_depth_from_poses
from imloc.maps.readers import read_dataset
from imloc.maps.readers.protocols import SCENE_RELATIVE_THRESHOLDS

# Camera-to-scene distance per set README: templeRing ~0.52 m, mic 4.0311 units, castle depths 5-40 m.
SCENE_DEPTH = {"middlebury-templering": (0.45, 0.65), "nerf-synthetic-mic": (4.0, 4.06),
               "strecha-castle-p30": (5.0, 40.0)}


def test_exact_pose_set_reads_with_scene_relative_thresholds(exact_pose_set):
    ds = read_dataset(exact_pose_set, "list")
    assert ds.name == exact_pose_set.parent.name and ds.mapping and ds.queries
    assert all(f.has_pose and not f.camera.has_distortion for f in ds.mapping + ds.queries)
    depth = scene_depth_from_poses(np.array([f.R for f in ds.mapping]), np.array([f.t for f in ds.mapping]))
    lo, hi = SCENE_DEPTH[ds.name]
    assert lo < depth < hi
    assert ds.recall_thresholds == [(pytest.approx(f * depth, rel=5e-3), deg) for f, deg in SCENE_RELATIVE_THRESHOLDS]
