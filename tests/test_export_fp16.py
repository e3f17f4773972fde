"""The float16 variant: float32 IO kept, weights halved, same keypoints up to fp16 rounding."""

import numpy as np
import onnx
import onnxruntime as ort
from imloc.export.parity import load_rgb, to_input
from imloc.export.tracing import to_float16
from imloc.runtime.manifest import read_manifest


def test_xfeat_fp16_keeps_io_and_keypoints(models_dir, seven_scenes):
    entry = read_manifest(models_dir)["models"]["xfeat"]
    model = onnx.load(str(models_dir / entry["file"]))
    half = to_float16(model)
    onnx.checker.check_model(half)
    io_types = {v.type.tensor_type.elem_type for v in list(half.graph.input) + list(half.graph.output)}
    assert io_types == {onnx.TensorProto.FLOAT}
    weights = [t for t in half.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16]
    assert weights and len(half.SerializeToString()) < 0.6 * len(model.SerializeToString())

    image = to_input(load_rgb(seven_scenes / "frames" / "frame-000000.color.jpg"))
    cpu = ["CPUExecutionProvider"]
    full = ort.InferenceSession(model.SerializeToString(), providers=cpu).run(None, {"image": image})
    low = ort.InferenceSession(half.SerializeToString(), providers=cpu).run(None, {"image": image})
    a = {tuple(p) for p in full[0][0].tolist()}
    b = {tuple(p) for p in low[0][0].tolist()}
    assert len(a & b) >= 0.9 * len(a)  # measured 0.95 on this frame: changes only near the top-K cut
    common = {p: i for i, p in enumerate(map(tuple, low[0][0].tolist()))}
    rows = [(i, common[p]) for i, p in enumerate(map(tuple, full[0][0].tolist())) if p in common]
    i, j = np.array(rows).T
    assert np.abs(full[2][0][i] - low[2][0][j]).max() < 0.05
