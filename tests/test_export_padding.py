"""The channel-padding pass: same outputs, no unaligned Conv left, loud failure on what it cannot pad."""

import warnings

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from imloc.core.errors import ModelError
from imloc.export.padding import misaligned_convs, pad_conv_channels
from imloc.runtime.manifest import read_manifest
from torch import nn


class Mixed(nn.Module):
    """Odd channel counts through every rule: image-input conv, conv->relu->BN->conv, depthwise, a
    residual add of two padded tensors, a Resize and a Concat (must be sliced back), a graph output."""

    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(3, 5, 3, padding=1)
        self.body = nn.Sequential(nn.ReLU(), nn.BatchNorm2d(5), nn.Conv2d(5, 13, 3, padding=1), nn.Sigmoid())
        self.depthwise = nn.Conv2d(13, 13, 5, padding=2, groups=13)
        self.skip = nn.Conv2d(5, 13, 1)
        self.head = nn.Conv2d(13, 3, 1)

    def forward(self, x):
        a = self.stem(x)
        b = self.depthwise(self.body(a)) + self.skip(a)
        up = nn.functional.interpolate(b, scale_factor=2.0, mode="bilinear")
        return self.head(b), torch.cat([up, up], 1).mean((2, 3))


def export(module, x, path):
    module.eval()
    with torch.no_grad():
        for m in module.modules():  # non-trivial BN statistics
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(module, (x,), str(path), input_names=["x"], opset_version=17, dynamo=False)
    return onnx.load(str(path))


def run(model, x):
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {"x": x})


def test_padding_keeps_outputs_and_aligns_every_conv(tmp_path):
    torch.manual_seed(0)
    x = torch.rand(1, 3, 24, 32)
    model = export(Mixed(), x, tmp_path / "m.onnx")
    assert len(misaligned_convs(model)) == 5
    padded, changed = pad_conv_channels(model)
    onnx.checker.check_model(padded)
    assert changed == 5
    assert misaligned_convs(padded) == []
    assert any(n.op_type == "BatchNormalization" for n in padded.graph.node)  # the BN rule was exercised
    for a, b in zip(run(model, x.numpy()), run(padded, x.numpy())):
        assert a.shape == b.shape
        assert np.abs(a - b).max() <= 1e-5


def test_grouped_conv_fails_loudly(tmp_path):
    model = export(nn.Sequential(nn.Conv2d(4, 6, 3, groups=2)), torch.rand(1, 4, 8, 8), tmp_path / "g.onnx")
    with pytest.raises(ModelError, match="grouped conv"):
        pad_conv_channels(model)


def test_exported_xfeat_has_only_aligned_convs_and_same_outputs(models_dir, seven_scenes, tmp_path):
    from imloc.export.onnx_export import export_model
    from imloc.export.parity import load_rgb, to_input

    entry = read_manifest(models_dir)["models"]["xfeat"]
    padded = onnx.load(str(models_dir / entry["file"]))
    assert entry["padded_convs"] > 0
    assert misaligned_convs(padded) == []
    plain_entry = export_model("xfeat", tmp_path, pad=False, log=lambda m: None)
    plain = onnx.load(str(tmp_path / plain_entry["file"]))
    assert len(misaligned_convs(plain)) == entry["padded_convs"]
    image = to_input(load_rgb(seven_scenes / "frames" / "frame-000000.color.jpg"))
    cpu = ["CPUExecutionProvider"]
    sessions = [ort.InferenceSession(m.SerializeToString(), providers=cpu) for m in (plain, padded)]
    a, b = (s.run(None, {"image": image}) for s in sessions)
    # top-K order among near-equal scores is not defined: padding changes the summation order, and on ORT 1.32
    # two keypoints whose scores differ by 1e-8 swap slots. Compare keypoint by keypoint, in position order.
    a, b = _by_position(a), _by_position(b)
    for u, v in zip(a, b):
        assert np.abs(u - v).max() <= 1e-5


def _by_position(outputs: list[np.ndarray]) -> list[np.ndarray]:
    """XFeat's (keypoints [1,K,2], scores [1,K], descriptors [1,K,D]) with keypoints sorted by (x, y)."""
    order = np.lexsort(outputs[0][0].T[::-1])
    return [out[:, order] for out in outputs]
