"""DINOv2 ViT (official key layout): loading, configurations, export with a constant position embedding."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from imloc.core.errors import ModelError  # noqa: E402
from imloc.export.models.dinov2 import DinoVisionTransformer, build_dinov2, load_dinov2  # noqa: E402
from roma_helpers import random_state  # noqa: E402


@pytest.mark.parametrize(
    "arch, dim, depth, params_m", [("vitl14", 1024, 24, 304.4), ("vitb14", 768, 12, 86.6), ("vits14", 384, 12, 22.1)]
)
def test_official_configurations(arch, dim, depth, params_m):
    with torch.device("meta"):
        model = DinoVisionTransformer({"arch": arch})
    state = model.state_dict()
    assert tuple(state["pos_embed"].shape) == (1, 1370, dim)  # 37 x 37 patches + cls, as released
    assert tuple(state["patch_embed.proj.weight"].shape) == (dim, 3, 14, 14)
    assert f"blocks.{depth - 1}.ls2.gamma" in state and f"blocks.{depth}.norm1.weight" not in state
    assert "mask_token" in state and "register_tokens" not in state
    assert abs(sum(p.numel() for p in model.parameters()) / 1e6 - params_m) < 0.5
    with torch.device("meta"):
        reg = DinoVisionTransformer({"arch": arch, "num_register_tokens": 4})
    assert tuple(reg.state_dict()["register_tokens"].shape) == (1, 4, dim)


def test_load_from_file_and_errors(tmp_path):
    model = build_dinov2("vits14")
    state = random_state(model, seed=4)
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(state, path)
    loaded = load_dinov2(path, "vits14")
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in state.items())
    with pytest.raises(ModelError, match=r"missing keys: blocks\.0\.norm1\.weight|shape mismatches"):
        load_dinov2(path, "vitb14")  # wrong architecture for the file
    del state["norm.bias"]
    torch.save(state, tmp_path / "broken.pth")
    with pytest.raises(ModelError, match=r"1 missing keys: norm\.bias"):
        load_dinov2(tmp_path / "broken.pth", "vits14")
    with pytest.raises(ModelError, match="unknown DINOv2 architecture"):
        build_dinov2("vitx14")


def test_position_embedding_is_a_constant_in_the_graph(tmp_path):
    """Non-square input (16 x 22 patches): the official bicubic interpolation happens at export time, the graph
    has no Resize, and ORT matches torch."""
    model = DinoVisionTransformer({"arch": "vits14", "depth": 2}).eval()
    model.load_state_dict(random_state(model, seed=6))
    native = model.interpolated_pos_embed(37, 37)
    assert torch.equal(native, model.pos_embed.detach())
    assert model.interpolated_pos_embed(16, 22).shape == (1, 1 + 16 * 22, 384)

    class Tokens(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.vit = model

        def forward(self, image):
            return self.vit({"image": image})["x_norm_patchtokens"]

    x = torch.randn(1, 3, 224, 308)
    path = tmp_path / "dino.onnx"
    with torch.no_grad():
        torch.onnx.export(Tokens().eval(), (x,), str(path), opset_version=17, dynamo=False,
                          input_names=["image"], output_names=["tokens"])
        want = model({"image": x})["x_norm_patchtokens"].numpy()
    graph = onnx.load(str(path))
    assert not [n for n in graph.graph.node if n.op_type == "Resize"]
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"image": x.numpy()})[0]
    assert np.abs(got - want).max() <= 1e-4
