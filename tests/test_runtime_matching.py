"""Matching pipelines with stand-in models: coordinate frames, filtering, caching, dense sampling."""

import re
import threading

import numpy as np
import onnx
import pytest
from imloc.core.errors import InputError, ModelError
from imloc.runtime.matching import (
    DenseMatcher,
    Matcher,
    SparseMatcher,
    build_matcher,
    rescale_xy,
    working_side,
    working_size,
)
from imloc.runtime.sessions import OnnxModel
from onnx import TensorProto, helper, numpy_helper

FRACTIONS = np.array([[0.1, 0.2], [0.5, 0.5], [0.8, 0.3], [0.3, 0.9]])


class Input:
    def __init__(self, shape):
        self.shape = shape


class FakeExtractor:
    """Keypoints at fixed fractions of the image area, descriptor i = e_i, plus one padding keypoint."""

    name, spec, output_names = "fake", {}, ["keypoints", "scores", "descriptors"]
    inputs = {"image": Input([1, 3, "H", "W"])}

    def __init__(self):
        self.calls = 0
        self.lock = threading.Lock()

    def input_shape(self, name):
        return self.inputs[name].shape

    def __call__(self, image):
        with self.lock:
            self.calls += 1
        h, w = image.shape[2:]
        kpts = FRACTIONS * [w, h] - 0.5
        kpts = np.concatenate([kpts, [[0.0, 0.0]]])[None].astype(np.float32)
        desc = np.eye(5, 8, dtype=np.float32)[None]
        return {"keypoints": kpts, "scores": np.array([[0.9, 0.8, 0.7, 0.6, 0.0]], np.float32), "descriptors": desc}


class FakeGlue:
    """Matches keypoint i to i with score 0.5, except 2 -> 0.05 (below the threshold)."""

    name, spec, output_names = "glue", {}, ["matches0", "mscores0"]
    inputs = {k: Input([1, "N", 2]) for k in ("kpts0", "kpts1", "desc0", "desc1", "size0", "size1")}

    def __call__(self, kpts0, kpts1, desc0, desc1, size0, size1):
        n = kpts0.shape[1]
        return {"matches0": np.arange(n)[None], "mscores0": np.array([[0.5, 0.5, 0.05, 0.5, 0.9]][:n], np.float32)}


class FakeMaps:
    """Stored map image 140 x 105 of an original 280 x 210 camera."""

    def __init__(self):
        self.reads = 0

    def __len__(self):
        return 3

    def size(self, i):
        return 140, 105

    def original_size(self, i):
        return 280, 210

    def rgb(self, i):
        self.reads += 1
        return np.zeros((105, 140, 3), np.uint8)


def test_working_size_and_rescale():
    assert working_size(640, 480, 320, 32) == (320, 256)
    assert working_size(280, 210, None, 1) == (280, 210)
    xy = np.array([[0.0, 0.0], [139.0, 104.0]])
    np.testing.assert_allclose(rescale_xy(rescale_xy(xy, (140, 105), (280, 210)), (280, 210), (140, 105)), xy,
                               atol=1e-5)
    np.testing.assert_allclose(rescale_xy([[-0.5, -0.5]], (140, 105), (280, 210)), [[-0.5, -0.5]])


@pytest.mark.parametrize("glue", [None, FakeGlue()])
def test_sparse_matches_in_query_and_stored_map_grids(glue):
    maps, ext = FakeMaps(), FakeExtractor()
    matcher = SparseMatcher(ext, glue, maps, {"size_multiple": 1, "min_cossim": 0.5})
    query = matcher.extract_query(np.zeros((420, 560, 3), np.uint8))  # query 2x the map's original size
    m = matcher.match(query, 0)
    keep = [0, 1, 3] if glue else [0, 1, 2, 3]  # the padding keypoint never matches
    np.testing.assert_allclose(m.query_xy, FRACTIONS[keep] * [560, 420] - 0.5, atol=1e-4)
    np.testing.assert_allclose(m.map_xy, FRACTIONS[keep] * [140, 105] - 0.5, atol=1e-4)
    assert m.confidence.shape == (len(keep),) and not m.on_map_grid.any()
    matcher.match(query, 0)
    assert maps.reads == 1 and ext.calls == 2  # map features cached: one map read, query + map extraction
    # both sides at the map images' working size, whatever the query's: one cache entry serves any query. A map image
    # stored at 140 px of a 280 px original is worked at most 1.83x its stored side (256), not at the original 280
    assert matcher.working_max_size == working_side(280, 140, 1) == 256
    assert matcher.is_cached(0) and matcher.cache_bytes() > 0
    matcher.match(matcher.extract_query(np.zeros((150, 200, 3), np.uint8)), 0)
    assert maps.reads == 1 and ext.calls == 3


def test_sparse_cache_is_thread_safe():
    maps, ext = FakeMaps(), FakeExtractor()
    matcher = SparseMatcher(ext, FakeGlue(), maps, {"size_multiple": 1})
    query = matcher.extract_query(np.zeros((210, 280, 3), np.uint8))
    out = []
    threads = [threading.Thread(target=lambda i=i: out.append(len(matcher.match(query, i % 3)))) for i in range(12)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert out == [3] * 12


def _dense_graph(path, h=6, w=8, shift=(0.25, -0.25)):
    """refs [B,3,H,W] -> certainty = channel mean of a refs pooled to (h, w); warp = query grid + shift."""
    ys, xs = np.meshgrid((np.arange(h) + 0.5) / h * 2 - 1, (np.arange(w) + 0.5) / w * 2 - 1, indexing="ij")
    warp = np.stack([xs, ys, xs + shift[0], ys + shift[1]], -1)[None].astype(np.float32)
    rev = np.stack([xs - shift[0], ys - shift[1], xs, ys], -1)[None].astype(np.float32)
    nodes = [
        helper.make_node("ReduceMean", ["refs"], ["mean"], axes=[1], keepdims=0),
        helper.make_node("Resize", ["mean4", "", "", "size"], ["pooled4"], mode="linear"),
        helper.make_node("Unsqueeze", ["mean", "one"], ["mean4"]),
        helper.make_node("Squeeze", ["pooled4", "one"], ["certainty"]),
        helper.make_node("Identity", ["certainty"], ["certainty_rev"]),
        helper.make_node("Shape", ["refs"], ["rshape"]),
        helper.make_node("Slice", ["rshape", "zero", "one"], ["batch"]),
        helper.make_node("Concat", ["batch", "hw4"], ["wshape"], axis=0),
        helper.make_node("Expand", ["warp0", "wshape"], ["warp"]),
        helper.make_node("Expand", ["rev0", "wshape"], ["warp_rev"]),
        helper.make_node("Concat", ["batch", "one3", "hw"], ["size"], axis=0),
        helper.make_node("ReduceMean", ["query"], ["unused"], keepdims=0),
    ]
    inits = [numpy_helper.from_array(a, n) for a, n in [
        (warp, "warp0"), (rev, "rev0"), (np.array([0]), "zero"), (np.array([1]), "one"),
        (np.array([h, w, 4]), "hw4"), (np.array([h, w]), "hw"), (np.array([1]), "one3")]]
    graph = helper.make_graph(
        nodes, "dense",
        [helper.make_tensor_value_info("query", TensorProto.FLOAT, [1, 3, 48, 64]),
         helper.make_tensor_value_info("refs", TensorProto.FLOAT, ["B", 3, 48, 64])],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in
         ("warp", "certainty", "warp_rev", "certainty_rev")], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, path)
    return path


class DenseMaps(FakeMaps):
    def __init__(self, values):
        super().__init__()
        self.values = values

    def size(self, i):
        return 8, 6  # stored at the warp's grid: reverse matches lie on map pixels

    def rgb(self, i):
        self.reads += 1
        return np.full((6, 8, 3), self.values[i], np.uint8)


def test_dense_sampling_bidirectional_and_certainty(tmp_path):
    model = OnnxModel(_dense_graph(tmp_path / "dense.onnx"), device="cpu")
    maps = DenseMaps({0: 200, 1: 5})  # certainty 200/255 passes, 5/255 < 0.05 fails
    matcher = DenseMatcher(model, maps, {"batch_size": 2})
    query = matcher.extract_query(np.zeros((60, 80, 3), np.uint8))
    good, bad = matcher.match_many(query, [0, 1])
    assert len(bad) == 0 and len(good) == 2 * 48
    fwd, rev = slice(0, 48), slice(48, 96)
    # forward: query positions on a 6x8 grid of an 80x60 query, map positions shifted by (+1, -0.75) px
    assert np.allclose(good.query_xy[fwd][:2], [[4.5, 4.5], [14.5, 4.5]])
    np.testing.assert_allclose(good.map_xy[fwd][:2], [[1.0, -0.75], [2.0, -0.75]], atol=1e-5)
    np.testing.assert_allclose(good.map_xy[rev][:2], [[0.0, 0.0], [1.0, 0.0]], atol=1e-5)
    assert not good.on_map_grid[fwd].any() and good.on_map_grid[rev].all()
    np.testing.assert_allclose(good.confidence, 200 / 255, atol=1e-5)
    assert maps.reads == 2 and matcher.is_cached(0)
    matcher.match(query, 0)
    assert maps.reads == 2


def test_dense_max_matches_subsamples(tmp_path):
    model = OnnxModel(_dense_graph(tmp_path / "dense.onnx"), device="cpu")
    matcher = DenseMatcher(model, DenseMaps({0: 255}), {"max_matches": 10, "bidirectional": False})
    m = matcher.match(matcher.extract_query(np.zeros((60, 80, 3), np.uint8)), 0)
    assert len(m) == 10 and len(np.unique(m.query_xy, axis=0)) == 10


def test_unknown_pipeline():
    with pytest.raises(ModelError, match="unknown matcher"):
        build_matcher("sift+nn", lambda n: None, FakeMaps())


class FakeDense(FakeExtractor):
    output_names = ["keypoints", "descriptors", "scales"]

    def __call__(self, image):
        out = super().__call__(image)
        return {"keypoints": out["keypoints"][:, :4], "descriptors": out["descriptors"][:, :4],
                "scales": np.ones((1, 4), np.float32)}


class FakeStarMatch:
    """i -> i, refined query keypoints shifted by +1 px in the working image; match 3 rejected."""

    name, spec, output_names = "star", {}, ["matches0", "mscores0", "kpts0_refined"]
    inputs = {k: Input([1, "N", 2]) for k in ("kpts0", "desc0", "desc1", "scales0")}

    def __call__(self, kpts0, desc0, desc1, scales0):
        return {"matches0": np.array([[0, 1, 2, -1]]), "mscores0": np.array([[0.9, 0.8, 0.7, 0.0]], np.float32),
                "kpts0_refined": kpts0 + 1.0}


def test_xfeat_star_uses_refined_query_keypoints():
    from imloc.runtime.matching import XFeatStarMatcher

    matcher = XFeatStarMatcher(FakeDense(), FakeStarMatch(), FakeMaps(), {"size_multiple": 1})
    m = matcher.match(matcher.extract_query(np.zeros((420, 560, 3), np.uint8)), 0)
    # +1 px in the working image (256 x 192: the 140 px stored map image at most 1.83x) is +560/256 px in the query
    np.testing.assert_allclose(m.query_xy, FRACTIONS[:3] * [560, 420] - 0.5 + 560 / 256, atol=1e-4)
    np.testing.assert_allclose(m.map_xy, FRACTIONS[:3] * [140, 105] - 0.5, atol=1e-4)


class TiltedExtractor(FakeExtractor):
    """As FakeExtractor, but the map image's (all-zero) descriptors are tilted away from the query's: cosine
    similarity of pair i is COS[i]."""

    COS = np.array([0.95, 0.95, 0.85, 0.85])

    def __call__(self, image):
        out = super().__call__(image)
        if image.max() == 0:  # the map image
            desc = out["descriptors"].copy()
            desc[0, :4] = np.eye(4, 8) * self.COS[:, None] + np.eye(8)[7] * np.sqrt(1 - self.COS[:, None] ** 2)
            out["descriptors"] = desc
        return out


@pytest.mark.parametrize(("strict", "min_strict", "kept"), [(0.9, 2, [0, 1]), (0.9, 3, [0, 1, 2, 3]),
                                                            (None, 2, [0, 1, 2, 3])])
def test_mutual_nn_strict_threshold_only_with_enough_strict_matches(strict, min_strict, kept):
    matcher = SparseMatcher(TiltedExtractor(), None, FakeMaps(), {
        "size_multiple": 1, "min_cossim": 0.82, "strict_cossim": strict, "min_strict_matches": min_strict})
    m = matcher.match(matcher.extract_query(np.ones((210, 280, 3), np.uint8)), 0)
    np.testing.assert_allclose(m.query_xy, FRACTIONS[kept] * [280, 210] - 0.5, atol=1e-4)
    np.testing.assert_allclose(m.confidence, TiltedExtractor.COS[kept], atol=1e-6)


@pytest.mark.parametrize(("name", "bad"), [("xfeat+mnn", "min_certainty"), ("roma", "min_cossim"),
                                           ("xfeat*", "batch_size")])
def test_build_matcher_checks_options_before_loading(name, bad):
    loaded = []
    with pytest.raises(InputError, match=rf"unknown {re.escape(name)} matcher option config\.matching\.{bad}\b"):
        build_matcher(name, loaded.append, FakeMaps(), {bad: 1}, "config.matching")
    assert loaded == []  # no model touched


def test_one_interface_prefetch_and_warm_up(tmp_path):
    """Sparse and dense matchers answer the same calls: after warm_up nothing is decoded again."""
    sparse_maps, dense_maps = FakeMaps(), DenseMaps({0: 200, 1: 200, 2: 200})
    matchers = [build_matcher("xfeat+mnn", lambda n: FakeExtractor(), sparse_maps, {"size_multiple": 1}),
                DenseMatcher(OnnxModel(_dense_graph(tmp_path / "dense.onnx"), device="cpu"), dense_maps)]
    for matcher, maps in zip(matchers, (sparse_maps, dense_maps)):
        assert isinstance(matcher, Matcher) and matcher.dense == isinstance(matcher, DenseMatcher)
        assert sorted(matcher.prefetch([0, 2])) == [0, 2] and maps.reads == 2
        matcher.warm_up([0, 1, 2])
        assert maps.reads == 5 and matcher.prefetch([0, 1, 2]) == {} and matcher.cache_bytes() > 0
        query = matcher.extract_query(np.zeros((60, 80, 3), np.uint8))
        many = matcher.match_many(query, [2, 0])
        one = [matcher.match(query, i) for i in (2, 0)]
        assert maps.reads == 5 and all(np.array_equal(a.map_xy, b.map_xy) for a, b in zip(many, one))
