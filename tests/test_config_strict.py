"""One config policy: every stage merges its `default_conf` through `imloc.core.config.merge_conf`, so a typo
in any option is a one-line InputError naming the key path (no models or data needed)."""

import numpy as np
import pytest
from imloc.core.config import merge_conf
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.maps.depth import config, estimator
from imloc.maps.depth.covisibility import covisible_images
from imloc.maps.depth.densify import keypoints_to_grid
from imloc.maps.depth.triangulation import triangulate_pixels
from imloc.runtime import lifting
from imloc.runtime import localizer as localizer_mod
from imloc.runtime.matching import DenseMatcher, SparseMatcher
from imloc.tools import synthetic
from imloc.tools.baselines import structure, structureless
from imloc.tools.baselines.localizer import BaselineLocalizer

CAM = Camera("PINHOLE", 64, 48, (50.0, 50.0, 31.5, 23.5))


def test_one_home_re_exported_by_the_localizer():
    assert localizer_mod.merge_conf is merge_conf


def test_json_lists_stand_for_tuples():
    conf = merge_conf({"samples": (8, 6, 6)}, {"samples": [4, 3, 3]}, "covisibility")
    assert conf["samples"] == [4, 3, 3]
    assert merge_conf({"n": 1}, {"n": np.int64(3)})["n"] == 3  # numpy scalars are numbers
    with pytest.raises(InputError, match=r"config\.samples must be tuple"):
        merge_conf({"samples": (8, 6, 6)}, {"samples": 8})


@pytest.mark.parametrize("cls", [SparseMatcher, DenseMatcher])
def test_matcher_options_typo(cls):
    args = (None, None, None) if cls is SparseMatcher else (None, None)  # rejected before any model is touched
    with pytest.raises(InputError, match=r"unknown matching option matching\.min_scor\b"):
        cls(*args, {"min_scor": 0.2})
    with pytest.raises(InputError, match=r"option matching\.\w+ must be"):
        cls(*args, {next(k for k, v in cls.default_conf.items() if isinstance(v, bool)): "yes"})


def test_baseline_options_typo():
    with pytest.raises(InputError, match=r"unknown baseline option baseline\.top_k"):
        BaselineLocalizer([], "no-models", conf={"top_k": 3})
    with pytest.raises(InputError, match=r"unknown baseline option baseline\.structure\.max_eror_px"):
        BaselineLocalizer([], "no-models", conf={"structure": {"max_eror_px": 3.0}})
    with pytest.raises(InputError, match=r"baseline\.structureless\.min_inliers must be int"):
        BaselineLocalizer([], "no-models", conf={"structureless": {"min_inliers": "20"}})
    with pytest.raises(InputError, match=r"baseline\.structure\.num_neighbours"):
        structure.triangulate_map([], None, 640, {"num_neighbours": 5})
    with pytest.raises(InputError, match=r"baseline\.structureless\.ray_inlier"):
        structureless.interpolate_relative_poses([], {"ray_inlier": 5.0})


def test_mapping_stage_options_typo():
    with pytest.raises(InputError, match=r"unknown covisibility option covisibility\.max_covisble"):
        covisible_images([CAM], [(np.eye(3), np.zeros(3))], {"max_covisble": 5})
    with pytest.raises(InputError, match=r"unknown triangulation option triangulation\.min_inlier\b"):
        triangulate_pixels({"rays": np.zeros((0, 3)), "pixel": np.zeros(0, int)}, {"min_inlier": 2})
    with pytest.raises(InputError, match=r"unknown densify option densify\.max_edges"):
        keypoints_to_grid(np.zeros((3, 2)), np.ones(3), 4, 4, {"max_edges": 30.0})
    for key, sub in (("covisibility", "max_covisble"), ("triangulation", "min_inlier"), ("densify", "fil")):
        with pytest.raises(InputError, match=rf"unknown mapping option mapping\.{key}\.{sub}\b"):
            config.merge({key: {sub: 1}})
    with pytest.raises(InputError, match=r"mapping\.densify\.fill must be str"):
        config.merge({"densify": {"fill": 1}})
    with pytest.raises(InputError, match=r"unknown xfeat\+mnn matcher option mapping\.matching\.min_scor"):
        estimator.DepthEstimator([], None, config.merge({"matching": {"min_scor": 0.1}}), 70)
    # what the mapping pipeline set before stays as it was: sparse matchers' triangulation floor, dense ones' not
    assert config.merge(None)["triangulation"]["min_inliers"] == config.SPARSE_TRIANGULATION["min_inliers"]
    assert config.merge({"matcher": "roma"})["triangulation"]["min_inliers"] == 4
    assert config.merge({"triangulation": {"min_inliers": 3}})["triangulation"]["min_inliers"] == 3
    sparse = config.SPARSE_TRIANGULATION
    assert config.merge(None)["triangulation"]["inlier_threshold_px"] == sparse["inlier_threshold_px"]
    assert config.merge({"matcher": "roma"})["triangulation"]["inlier_threshold_px"] is None  # the method's 2 deg
    # an angle the caller gives is the rule, not overridden by the sparse px default
    by_deg = config.merge({"triangulation": {"inlier_threshold_deg": 0.5}})["triangulation"]
    assert by_deg["inlier_threshold_px"] is None and by_deg["inlier_threshold_deg"] == 0.5


def test_runtime_and_scene_options_typo():
    with pytest.raises(InputError, match=r"unknown lifting option lifting\.interp\b"):
        lifting.sample_depth(np.ones((4, 4), np.float32), np.zeros((1, 2)), {"interp": "nearest"})
    with pytest.raises(InputError, match=r"unknown synthetic scene option synthetic\.num_box\b"):
        synthetic.build_scene(0, {"num_box": 2})
    with pytest.raises(InputError, match=r"unknown .*option config\.matching\.min_scor"):
        localizer_mod.merge_conf(SparseMatcher.default_conf, {"min_scor": 1}, "config.matching")
