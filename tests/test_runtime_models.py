"""ONNX Runtime sessions: provider choice, clear errors, concurrent use."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from imloc.core.errors import ModelError
from imloc.runtime.sessions import OnnxModel, select_providers
from onnx import TensorProto, helper


def _scale_graph(path, factor=2.0):
    node = helper.make_node("Mul", ["x", "k"], ["y"])
    graph = helper.make_graph(
        [node], "scale",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, "N"])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, "N"])],
        [helper.make_tensor("k", TensorProto.FLOAT, [], [factor])],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    return path


def test_select_providers():
    assert select_providers("cpu", ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert select_providers("auto", ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert select_providers("auto", ["CUDAExecutionProvider", "CPUExecutionProvider"])[0] == "CUDAExecutionProvider"
    assert select_providers("openvino", ["OpenVINOExecutionProvider", "CPUExecutionProvider"]) == [
        "OpenVINOExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(ModelError, match="onnxruntime-gpu"):
        select_providers("cuda", ["CPUExecutionProvider"])
    with pytest.raises(ModelError, match="unknown device"):
        select_providers("tpu", ["CPUExecutionProvider"])


def test_run_and_threads(tmp_path):
    model = OnnxModel(_scale_graph(tmp_path / "s.onnx"), device="cpu", threads=1)
    assert model.device == "cpu"
    x = np.arange(5, dtype=np.float64)[None]  # cast to the graph's float32
    assert np.array_equal(model(x=x)["y"], 2 * x.astype(np.float32))
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda k: model(x=np.full((1, 1000), k, np.float32))["y"], range(32)))
    assert all(np.all(o == 2 * k) for k, o in enumerate(outs))


def test_bad_files_and_inputs(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        OnnxModel(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x00garbage")
    with pytest.raises(ModelError, match="cannot load"):
        OnnxModel(tmp_path / "junk.onnx")
    model = OnnxModel(_scale_graph(tmp_path / "s.onnx"), device="cpu")
    with pytest.raises(ModelError, match="missing inputs"):
        model()
    with pytest.raises(ModelError, match="unexpected input"):
        model(x=np.zeros((1, 2)), z=np.zeros(1))


def test_every_manifest_kind_has_a_loader():
    from imloc.runtime.manifest import KINDS
    from imloc.runtime.models import LOADERS, loader_key

    assert set(KINDS) <= set(LOADERS)
    assert loader_key({"kind": "matcher", "config": {}}) == "matcher"
    assert loader_key({"kind": "matcher", "config": {"parts": ["a.layer0"]}}) == "matcher/parts"
    assert set(LOADERS) - set(KINDS) == {"matcher/parts"}


def test_load_model_dispatches_from_the_table(tmp_path, monkeypatch):
    """A one-graph entry opens as an OnnxModel; a parent entry (config.parts) goes to the table's multi-graph loader,
    also when it carries the dead `runner` field that manifests written before issue 24 hold."""
    from imloc.runtime import models
    from imloc.runtime.manifest import update_manifest

    graph = _scale_graph(tmp_path / "scale.onnx")
    from imloc.core.digest import sha256_file

    io = {"inputs": [{"name": "x", "shape": [1, "N"], "dtype": "float32"}],
          "outputs": [{"name": "y", "shape": [1, "N"], "dtype": "float32"}], "opset": 17}
    old_parent = {"parts": ["scale"], "runner": "imloc.runtime.lightglue_adaptive:AdaptiveLightGlue"}
    update_manifest(tmp_path, {
        "scale": {"kind": "matcher", "file": graph.name, "config": {}, "sha256": sha256_file(graph), **io},
        "parent": {"kind": "matcher", "file": graph.name, "config": old_parent, "sha256": sha256_file(graph), **io},
    })
    assert isinstance(models.load_model(tmp_path, "scale", device="cpu", threads=1), OnnxModel)
    calls = []
    monkeypatch.setitem(models.LOADERS, "matcher/parts", lambda *a: calls.append(a[1]) or "adaptive")
    assert models.load_model(tmp_path, "parent", device="cpu") == "adaptive" and calls == ["parent"]


FOOTPRINT_OPTIONS = {"session.use_env_allocators": "1", "session.intra_op.allow_spinning": "0",
                     "session.set_denormal_as_zero": "1"}


@pytest.mark.parametrize("name", ["lighterglue", "lightglue"])
def test_matcher_graphs_get_the_footprint_session_options(models_dir, name, tmp_path, monkeypatch):
    """RESULTS "Matcher speed regression (issue 21)": matcher graphs open with the options every session has, the
    shared arena and no memory patterns, both when optimised and when loaded from the optimised-graph cache.
    A matcher-only exception (own arena, memory patterns on, no cache) was measured no faster (within 1-3 %,
    paired) and it costs one LightGlue process 715 instead of 433 MiB peak RSS."""
    from imloc.runtime.models import load_model

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    levels = []
    for _ in range(2):  # first open: optimised and cached; second: the cached graph, optimisations off
        options = load_model(models_dir, name, device="cpu", threads=2).session.get_session_options()
        assert {k: options.get_session_config_entry(k) for k in FOOTPRINT_OPTIONS} == FOOTPRINT_OPTIONS
        assert options.enable_mem_pattern is False
        assert options.intra_op_num_threads == 2
        assert options.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
        levels.append(options.graph_optimization_level)
    assert levels == [ort.GraphOptimizationLevel.ORT_ENABLE_ALL, ort.GraphOptimizationLevel.ORT_DISABLE_ALL]
