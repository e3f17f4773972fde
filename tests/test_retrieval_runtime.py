"""Torch-free retrieval pieces: resize policy, cosine top-K with a pose prior, default model choice, metrics."""

import hashlib
import json

import numpy as np
import pytest
from imloc.core.errors import InputError, ModelError
from imloc.runtime.retrieval import Retriever, default_retrieval_name, policy_size, pose_prior_mask, retrieve
from imloc.tools.bench_retrieval import oracle_overlap, pose_distances, recall_at_k


def test_policy_size_longest_side_and_fixed():
    assert policy_size({"mode": "longest_side", "size": 640, "multiple": 32}, 640, 480) == (640, 480)
    assert policy_size({"mode": "longest_side", "size": 512, "multiple": 32}, 640, 480) == (512, 384)
    assert policy_size({"mode": "longest_side", "size": 512, "multiple": 14}, 1000, 300) == (518, 154)
    assert policy_size({"mode": "fixed", "size": [322, 322]}, 640, 480) == (322, 322)
    with pytest.raises(ModelError, match="resize mode"):
        policy_size({"mode": "crop"}, 10, 10)


def test_retrieve_orders_by_cosine_and_respects_candidates():
    rng = np.random.default_rng(0)
    maps = rng.normal(size=(20, 16)).astype(np.float32)
    q = maps[7] + 0.05 * rng.normal(size=16)
    idx, scores = retrieve(q, maps, 5)
    assert idx[0] == 7 and len(idx) == 5
    assert np.all(np.diff(scores) <= 0)
    full = (maps / np.linalg.norm(maps, axis=1, keepdims=True)) @ (q / np.linalg.norm(q))
    np.testing.assert_allclose(scores, np.sort(full)[::-1][:5], rtol=1e-5)
    mask = np.ones(20, bool)
    mask[7] = False
    idx2, _ = retrieve(q, maps, 30, candidates=mask)
    assert 7 not in idx2 and len(idx2) == 19
    # fp16 storage gives the same ranking
    idx16, _ = retrieve(q, maps.astype(np.float16), 5)
    assert idx16[0] == 7


def test_retrieve_rejects_bad_input():
    maps = np.ones((4, 8), np.float32)
    with pytest.raises(InputError, match="same retrieval model"):
        retrieve(np.ones(6), maps, 2)
    with pytest.raises(InputError, match="k must"):
        retrieve(np.ones(8), maps, 0)
    with pytest.raises(InputError, match="candidates mask"):
        retrieve(np.ones(8), maps, 2, candidates=np.ones(3, bool))


def test_pose_prior_mask():
    centers = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    assert pose_prior_mask(centers, [0.9, 0, 0], 1.0).tolist() == [True, True, False]
    with pytest.raises(InputError):
        pose_prior_mask(centers, [np.nan, 0, 0], 1.0)
    with pytest.raises(InputError):
        pose_prior_mask(centers, [0, 0, 0], 0.0)


def test_default_retrieval_name_rules():
    entry = {"kind": "retrieval", "config": {}}
    assert default_retrieval_name({"models": {"a": entry, "x": {"kind": "extractor"}}}) == "a"
    two = {"models": {"a": entry, "b": {"kind": "retrieval", "config": {"default": True}}}}
    assert default_retrieval_name(two) == "b"
    assert default_retrieval_name({**two, "defaults": {"retrieval": "a"}}) == "a"
    with pytest.raises(ModelError, match="several"):
        default_retrieval_name({"models": {"a": entry, "b": entry}})
    with pytest.raises(ModelError, match="none"):
        default_retrieval_name({"models": {"x": {"kind": "extractor"}}})


def test_retriever_errors_name_the_problem(tmp_path):
    with pytest.raises(ModelError, match="manifest"):
        Retriever(tmp_path)
    io = {"inputs": [{"name": "image", "shape": [1, 3, "H", "W"], "dtype": "float32"}],
          "outputs": [{"name": "descriptor", "shape": [1, 4], "dtype": "float32"}], "opset": 17}
    models = {"xfeat": {"kind": "extractor", "file": "x.onnx", "config": {}, "sha256": "", **io},
              "r": {"kind": "retrieval", "file": "r.onnx", "sha256": "",
                    "config": {"descriptor_dim": 4, "resize": {"mode": "fixed", "size": [8, 8]}}, **io}}
    for f in ("x.onnx", "r.onnx"):
        (tmp_path / f).write_bytes(b"")
    for entry in models.values():
        entry["sha256"] = hashlib.sha256(b"").hexdigest()
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "imloc-models", "version": 1, "models": models}))
    with pytest.raises(ModelError, match="not a retrieval model"):
        Retriever(tmp_path, "xfeat")
    with pytest.raises(ModelError, match="no model 'nope'"):
        Retriever(tmp_path, "nope")
    with pytest.raises(ModelError, match="cannot load"):  # an empty .onnx file
        Retriever(tmp_path)


def _pose(angle_deg, center):
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return R, -R @ np.asarray(center, float)


def test_pose_distance_and_recall_metrics():
    maps = [_pose(0, [0, 0, 0]), _pose(0, [1, 0, 0]), _pose(40, [0.1, 0, 0]), _pose(0, [3, 0, 0])]
    queries = [_pose(0, [0.05, 0, 0])]
    D = pose_distances(queries, maps)
    np.testing.assert_allclose(D[0], [0.05, 0.95, 0.05 + 0.025 * 40, 2.95], atol=1e-9)
    # nearest two: map 0 (0.05) and map 1 (0.95); map 2 is close in position but turned 40 degrees
    assert recall_at_k(np.array([[2, 3, 0]]), D, ks=(1, 2, 3)) == {"recall@1": 0.0, "recall@2": 0.0, "recall@3": 1.0}
    assert recall_at_k(np.array([[1, 0, 2]]), D, ks=(1,), nearest=1) == {"recall@1": 0.0}
    assert oracle_overlap(np.array([[0, 3, 1]]), D, k=2) == 0.5
