"""Localizer configuration, priors and results (no models needed)."""

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.runtime.localizer import default_conf, merge_conf
from imloc.runtime.result import Prior, Result


def test_merge_is_deep_and_strict():
    conf = merge_conf(default_conf, {"retrieval": {"topk": 7}, "ransac": {"max_reproj_error": 6}})
    assert conf["retrieval"] == {"model": None, "topk": 7}
    assert conf["ransac"]["max_reproj_error"] == 6 and conf["ransac"]["backend"] == "numpy"
    assert default_conf["retrieval"]["topk"] == 5 and default_conf["ransac"]["max_reproj_error"] is None  # untouched
    with pytest.raises(InputError, match=r"config\.retrieval\.top_k"):
        merge_conf(default_conf, {"retrieval": {"top_k": 5}})
    with pytest.raises(InputError, match=r"config\.min_inliers must be int"):
        merge_conf(default_conf, {"min_inliers": "many"})
    with pytest.raises(InputError, match="must be a mapping"):
        merge_conf(default_conf, {"lifting": True})
    with pytest.raises(InputError, match="must be bool"):
        merge_conf(default_conf, {"lifting": {"require_all_neighbours": 1}})
    # open sub-dicts take the matcher's options (checked by the Localizer against the matcher class)
    assert merge_conf(default_conf, {"matching": {"max_size": 320}}, open_keys=("matching",))["matching"] == {
        "max_size": 320}


def test_prior_validation():
    Prior((0.0, 1.0, 2.0), 0.5)
    with pytest.raises(InputError):
        Prior((0.0, np.nan, 2.0), 0.5)
    with pytest.raises(InputError):
        Prior((0.0, 1.0), 0.5)
    with pytest.raises(InputError):
        Prior((0.0, 1.0, 2.0), 0.0)


def test_result_dict_and_center():
    R, t = np.eye(3), np.array([1.0, 2.0, 3.0])
    r = Result("low_inlier_support", R=R, t=t, num_inliers=3, times={"total": 0.1})
    assert not r.success and np.allclose(r.center, -t)
    d = r.to_dict()
    assert d["status"] == "low_inlier_support" and d["center"] == [-1.0, -2.0, -3.0]
    assert Result("no_retrieval_match").to_dict()["R"] is None


def test_inlier_spread_flags_huddled_inliers():
    from imloc.runtime.result import inlier_spread

    rng = np.random.default_rng(0)
    spread_out = rng.uniform([0, 0], [640, 480], size=(500, 2))
    huddle = rng.normal([320, 240], 3.0, size=(500, 2))
    assert inlier_spread(spread_out, 640, 480) > 0.7
    assert inlier_spread(huddle, 640, 480) < 0.02
    assert inlier_spread(np.zeros((1, 2)), 640, 480) == 0.0
