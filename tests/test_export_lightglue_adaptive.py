"""Adaptive LightGlue / LighterGlue (early exit + point pruning) on ONNX Runtime vs upstream adaptive torch,
on a real 7-Scenes pair (frames 0 and 12, the extractors' ORT keypoints)."""

import functools

import numpy as np
import pytest
import torch
from imloc.core.errors import InputError, ModelError
from imloc.export.onnx_export import export_model
from imloc.export.parity import ReferenceMatcher, compare_matcher, load_rgb, to_input
from imloc.runtime.lightglue_adaptive import AdaptiveLightGlue, confidence_threshold
from imloc.runtime.manifest import read_manifest
from imloc.runtime.sessions import open_session

FRAMES = ("frame-000000", "frame-000012")
NAMES = {"lightglue_adaptive": ("lightglue", "disk"), "lighterglue_adaptive": ("lighterglue", "xfeat")}
TOL = 1e-4


@pytest.fixture(scope="module")
def adaptive_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("adaptive_models")
    for name in NAMES:
        export_model(name, folder, log=lambda m: None)
    return folder


@functools.cache
def features(models_dir, seven_scenes, extractor, top):
    """The strongest `top` keypoints of each frame from the exported extractor (None: all)."""
    session = open_session(models_dir, extractor)
    feats = []
    for f in FRAMES:
        k, s, d = session.run(None, {"image": to_input(load_rgb(seven_scenes / "frames" / f"{f}.color.jpg"))})
        keep = np.argsort(-s[0])[:top]
        keep = keep[s[0][keep] > 0]
        feats.append((k[:, keep], d[:, keep]))
    (k0, d0), (k1, d1) = feats
    size = np.array([[640.0, 480.0]], np.float32)
    return {"kpts0": k0, "kpts1": k1, "desc0": d0, "desc1": d1, "size0": size, "size1": size.copy()}


def upstream(reference: ReferenceMatcher, feeds: dict) -> tuple[np.ndarray, np.ndarray, int]:
    """Upstream's matches0, mscores0 (0 where unmatched) and `stop` (layers it ran), from one call."""
    t = {k: torch.from_numpy(v) for k, v in feeds.items()}
    with torch.no_grad():
        out = reference.call({"keypoints0": t["kpts0"], "keypoints1": t["kpts1"], "descriptors0": t["desc0"],
                              "descriptors1": t["desc1"], "image_size0": t["size0"], "image_size1": t["size1"]})
    m0 = out["matches0"][0].numpy()
    return m0, np.where(m0 > -1, out["matching_scores0"][0].double().numpy(), 0.0), int(out["stop"])


def check_adaptive(adaptive_dir, models_dir, seven_scenes, name, top):
    base, extractor = NAMES[name]
    feeds = features(models_dir, seven_scenes, extractor, top)
    matcher = AdaptiveLightGlue(adaptive_dir, name, device="cpu")
    out = matcher(**feeds)
    m = feeds["kpts0"].shape[1]
    assert out["matches0"].dtype == np.int64 and out["matches0"].shape == (1, m)
    assert out["mscores0"].shape == (1, m)
    *ref, stop = upstream(ReferenceMatcher(base, None, adaptive=True), feeds)
    result = compare_matcher([out["matches0"], out["mscores0"]], ref)
    assert result["num_matches"] > 200, result
    assert result["num_different_matches"] == 0, result
    assert matcher.last_stats["layers"] == stop, matcher.last_stats
    if result["max_abs_diff"] > TOL:
        # float32 rounding alone moves LightGlue's scores by ~1e-4 (see test_export_parity): then the graphs must be
        # as close to the float64 answer as upstream fp32 is
        args = [feeds[k] for k in ("kpts0", "kpts1", "desc0", "desc1", "size0", "size1")]
        exact = ReferenceMatcher(base, None, adaptive=True, dtype=torch.float64)(*args)
        result = compare_matcher([out["matches0"], out["mscores0"]], ref, exact)
        assert result["onnx_vs_float64"] <= max(TOL, 2 * result["torch_vs_float64"]), result
    assert result["max_abs_diff"] <= 1e-3, result
    return matcher.last_stats, feeds


@pytest.mark.parametrize("name", list(NAMES))
def test_adaptive_matches_upstream(adaptive_dir, models_dir, seven_scenes, name):
    """Same indices and layer count as upstream adaptive torch; pruning and (LightGlue) early exit happen."""
    stats, feeds = check_adaptive(adaptive_dir, models_dir, seven_scenes, name, top=1024)
    n_layers = read_manifest(adaptive_dir)["models"][name]["config"]["n_layers"]
    assert stats["points0"][-1] < feeds["kpts0"].shape[1] and stats["points1"][-1] < feeds["kpts1"].shape[1], stats
    if name == "lightglue_adaptive":  # upstream's XFeat LighterGlue has early exit off (depth_confidence -1)
        assert stats["stopped_early"] and stats["layers"] < n_layers, stats
    else:
        assert not stats["stopped_early"] and stats["layers"] == n_layers, stats


@pytest.mark.slow
@pytest.mark.parametrize("name", list(NAMES))
def test_adaptive_matches_upstream_all_keypoints(adaptive_dir, models_dir, seven_scenes, name):
    check_adaptive(adaptive_dir, models_dir, seven_scenes, name, top=None)


def test_manifest_parts(adaptive_dir):
    models = read_manifest(adaptive_dir)["models"]
    for name in NAMES:
        conf = models[name]["config"]
        n = conf["n_layers"]
        assert models[name]["kind"] == "matcher" and models[name]["file"] == f"{name}.json"
        layers = [f"{name}.layer{i}" for i in range(n)]
        expected = [f"{name}.encoder", *layers, *(f"{name}.assign{i}" for i in range(n))]
        assert conf["parts"] == expected
        assert all(models[p]["config"]["part_of"] == name for p in expected)
        assert set(conf["adaptive"]) == {"depth_confidence", "width_confidence", "pruning_min_kpts"}
        last = [o["name"] for o in models[f"{name}.layer{n - 1}"]["outputs"]]
        assert last == ["new_desc0", "new_desc1"]  # no decision after the last layer
        assert len(models[f"{name}.layer0"]["outputs"]) == 6


def test_confidence_threshold_rule():
    assert confidence_threshold(0, 9) == np.float32(0.9)
    assert np.isclose(confidence_threshold(4, 9), 0.8 + 0.1 * np.exp(-16 / 9))


def test_bad_and_empty_inputs(adaptive_dir):
    matcher = AdaptiveLightGlue(adaptive_dir, "lighterglue_adaptive", device="cpu")
    size = np.array([[640.0, 480.0]], np.float32)
    k = np.random.default_rng(0).uniform(0, 400, (1, 10, 2)).astype(np.float32)
    d = np.ones((1, 10, 64), np.float32) / 8
    with pytest.raises(InputError, match="desc0"):
        matcher(kpts0=k, kpts1=k, desc0=d[..., :32], desc1=d, size0=size, size1=size)
    with pytest.raises(InputError, match="size1"):
        matcher(kpts0=k, kpts1=k, desc0=d, desc1=d, size0=size, size1=np.zeros((1, 2), np.float32))
    out = matcher(kpts0=k, kpts1=k[:, :0], desc0=d, desc1=d[:, :0], size0=size, size1=size)
    assert (out["matches0"] == -1).all() and out["matches0"].shape == (1, 10)
    with pytest.raises(ModelError, match="multi-graph"):
        AdaptiveLightGlue(adaptive_dir, "lighterglue_adaptive.layer0")


def test_runtime_pipeline_uses_the_adaptive_matcher(adaptive_dir, models_dir, seven_scenes):
    """`xfeat+lighterglue_adaptive` through the runtime's loader and SparseMatcher on two real frames: the adaptive
    runner is picked from the manifest entry, it prunes, and its matches are (almost all) the fixed graph's."""
    from imloc.maps.readers import read_dataset
    from imloc.runtime.matching import FrameImageSource, build_matcher
    from imloc.runtime.models import load_model

    frames = read_dataset(seven_scenes, "7scenes", "s25").mapping[:2]  # frames 0 and 25

    def load(name):
        return load_model(adaptive_dir if name.endswith("_adaptive") else models_dir, name, device="cpu")

    conf = {"max_keypoints": 1024}
    adaptive = build_matcher("xfeat+lighterglue_adaptive", load, FrameImageSource(frames), conf)
    fixed = build_matcher("xfeat+lighterglue", load, FrameImageSource(frames), conf)
    assert isinstance(adaptive.matcher, AdaptiveLightGlue)
    image = frames[0].load_image()
    got = adaptive.match(adaptive.extract_query(image), 1)
    assert adaptive.matcher.last_stats["points0"][-1] < adaptive.matcher.last_stats["points0"][0]  # it pruned
    ref = fixed.match(fixed.extract_query(image), 1)
    assert len(got.query_xy) > 200
    pairs = {tuple(np.round(np.r_[q, m], 2)) for q, m in zip(ref.query_xy, ref.map_xy)}
    same = sum(tuple(np.round(np.r_[q, m], 2)) in pairs for q, m in zip(got.query_xy, got.map_xy))
    assert same >= 0.9 * len(ref.query_xy)
