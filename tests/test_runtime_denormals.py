"""Denormal flushing around ONNX Runtime calls: the calling thread's state is set and restored."""

import numpy as np
import pytest
from imloc.runtime import denormals

CONTROL = ~0x3F  # MXCSR without its sticky exception flags (a denormal product sets two of them)


def tiny_product() -> np.float32:
    return np.float32(1e-30) * np.float32(1e-10)  # 1e-40: a denormal float32


@pytest.mark.skipif(not denormals.supported(), reason="flush_denormals is a no-op on this CPU / C library")
def test_flush_denormals_sets_and_restores_the_calling_thread():
    before = denormals.mxcsr() & CONTROL
    assert tiny_product() > 0  # denormals are kept by default
    with denormals.flush_denormals():
        assert denormals.mxcsr() & 0x8040 == 0x8040
        assert tiny_product() == 0
    assert denormals.mxcsr() & CONTROL == before
    assert tiny_product() > 0


def test_flush_denormals_restores_after_an_exception():
    before = denormals.mxcsr()
    with pytest.raises(RuntimeError), denormals.flush_denormals():
        raise RuntimeError("inside")
    assert denormals.mxcsr() == before  # None == None where unsupported


def test_sessions_flush_on_the_calling_thread(tmp_path):
    """A graph whose output is a denormal product: the runtime's sessions give 0, the raw session does not."""
    import onnx
    import onnxruntime as ort
    from imloc.runtime.denormals import keep_fp_state
    from imloc.runtime.sessions import OnnxModel, Session, session_options
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Mul", ["x", "y"], ["z"])], "mul",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, [4]) for n in "xy"],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [4])])
    path = tmp_path / "mul.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    feeds = {"x": np.full(4, 1e-30, np.float32), "y": np.full(4, 1e-10, np.float32)}
    before = denormals.mxcsr()
    with keep_fp_state():  # ORT may set FTZ/DAZ on the creating thread for good: undone here
        raw = ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])
    assert denormals.mxcsr() == before  # (None where unsupported)
    assert (raw.run(None, feeds)[0] > 0).all()  # the pool-thread option alone leaves the calling thread as it was
    if denormals.supported():
        assert (Session(raw).run(None, feeds)[0] == 0).all()
        model = OnnxModel(path, device="cpu", threads=1)
        assert denormals.mxcsr() & CONTROL == before & CONTROL  # creating a model left the caller's state alone
        assert (model(**feeds)["z"] == 0).all()
