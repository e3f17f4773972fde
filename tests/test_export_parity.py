"""ONNX Runtime (CPU) vs the upstream torch implementations on real 7-Scenes frames (640x480)."""

import functools

import numpy as np
import pytest
import torch
from imloc.export.parity import (
    ReferenceDISK,
    ReferenceMatcher,
    ReferenceXFeat,
    compare_extractor,
    compare_matcher,
    load_rgb,
    to_input,
)
from imloc.runtime.manifest import read_manifest
from imloc.runtime.sessions import open_session

FRAMES = ("frame-000000", "frame-000012")
EXTRACTORS = {"xfeat": ReferenceXFeat, "disk": ReferenceDISK}
TOL = 1e-4


def frames(seven_scenes):
    return [to_input(load_rgb(seven_scenes / "frames" / f"{f}.color.jpg")) for f in FRAMES]


@functools.cache
def extracted(models_dir, seven_scenes, name):
    """ORT extractor outputs for both frames, computed once per session (the matcher tests reuse them)."""
    session = open_session(models_dir, name)
    return [session.run(None, {"image": image}) for image in frames(seven_scenes)]


@pytest.mark.parametrize("name", ["xfeat", "disk"])
def test_extractor_matches_torch(models_dir, seven_scenes, name):
    manifest = read_manifest(models_dir)
    conf = manifest["models"][name]["config"]
    reference = EXTRACTORS[name](None, conf["num_keypoints"])
    for image, out in zip(frames(seven_scenes)[:1], extracted(models_dir, seven_scenes, name)):
        assert out[0].shape == (1, conf["num_keypoints"], 2)
        assert out[2].shape == (1, conf["num_keypoints"], conf["descriptor_dim"])
        result = compare_extractor(out, reference(image))
        assert result["same_keypoints"], result
        assert result["max_abs_diff"] <= TOL, result  # keypoints and descriptors
        assert result["scores_max_rel_diff"] <= TOL, result
        norms = np.linalg.norm(out[2][0][out[1][0] > 0], axis=-1)
        np.testing.assert_allclose(norms, 1.0, atol=1e-5)


def check_matcher(models_dir, seven_scenes, name, top):
    manifest = read_manifest(models_dir)
    extractor = manifest["models"][name]["config"]["pairs_with"]
    feats = []
    for k, s, d in extracted(models_dir, seven_scenes, extractor):
        keep = np.argsort(-s[0])[:top]
        keep = keep[s[0][keep] > 0]
        feats.append((k[:, keep], d[:, keep]))
    (k0, d0), (k1, d1) = feats
    size = np.array([[640.0, 480.0]], np.float32)
    feeds = {"kpts0": k0, "kpts1": k1, "desc0": d0, "desc1": d1, "size0": size, "size1": size.copy()}
    out = open_session(models_dir, name, manifest).run(None, feeds)
    assert out[0].dtype == np.int64 and out[0].shape == (1, k0.shape[1])
    ref = ReferenceMatcher(name, None)(k0, k1, d0, d1, size, size)
    result = compare_matcher(out, ref)
    assert result["num_matches"] > 200, result  # nearby frames of one scene: plenty of matches
    assert result["num_different_matches"] == 0, result
    if result["max_abs_diff"] > TOL:
        # At thousands of keypoints float32 rounding alone moves LightGlue's scores by ~2e-4 (torch fp32 vs
        # fp64): then the graph must be as close to the float64 answer as torch fp32 is.
        exact = ReferenceMatcher(name, None, dtype=torch.float64)(k0, k1, d0, d1, size, size)
        result = compare_matcher(out, ref, exact)
        assert result["onnx_vs_float64"] <= max(TOL, 2 * result["torch_vs_float64"]), result
    assert result["max_abs_diff"] <= 1e-3, result


@pytest.mark.parametrize("name", ["lighterglue", "lightglue"])
def test_matcher_matches_torch(models_dir, seven_scenes, name):
    """The strongest 1024 keypoints of each frame (keeps the float64 reference fast)."""
    check_matcher(models_dir, seven_scenes, name, top=1024)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lighterglue", "lightglue"])
def test_matcher_matches_torch_all_keypoints(models_dir, seven_scenes, name):
    check_matcher(models_dir, seven_scenes, name, top=None)


@pytest.mark.parametrize("size", [(256, 352), (64, 64)])
def test_xfeat_dynamic_sizes(models_dir, seven_scenes, size):
    """H, W are dynamic axes: other multiples of 32 give the reference keypoints too (64x64 has fewer than K,
    so the rest is padding with score 0)."""
    session = open_session(models_dir, "xfeat")
    image = to_input(load_rgb(seven_scenes / "frames" / "frame-000100.color.jpg", size))
    out = session.run(None, {"image": image})
    result = compare_extractor(out, ReferenceXFeat(None, out[0].shape[1])(image))
    assert result["same_keypoints"] and result["max_abs_diff"] <= TOL, result
    if size == (64, 64):
        assert 0 < result["num_keypoints"] < out[0].shape[1]
        assert (out[1][0][result["num_keypoints"]:] == 0).all()
