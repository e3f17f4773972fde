"""MegaLoc: official key layout, SALAD's Sinkhorn as the original writes it, loader errors, ORT parity on a real
frame (random-init weights of the real architecture saved to a file and loaded through the user's path)."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from imloc.core.errors import ModelError  # noqa: E402
from imloc.export.models.megaloc import MegaLoc, load_megaloc, log_optimal_transport  # noqa: E402
from imloc.export.onnx_export import export_model  # noqa: E402

SMALL = {"resize": {"mode": "fixed", "size": [224, 168], "multiple": 14}}  # 16 x 12 patches: a short test

# Keys and shapes of the official megaloc.torch (MegaLocModel: DINOv2 ViT-B/14 + SALAD(768, 64, 256, 256, 512)).
OFFICIAL = {
    "backbone.model.pos_embed": (1, 1370, 768),
    "backbone.model.blocks.11.attn.qkv.weight": (2304, 768),
    "backbone.model.blocks.0.ls1.gamma": (768,),
    "aggregator.agg.dust_bin": (),
    "aggregator.agg.token_features.2.weight": (256, 512),
    "aggregator.agg.cluster_features.3.weight": (256, 512, 1, 1),
    "aggregator.agg.score.3.weight": (64, 512, 1, 1),
    "aggregator.linear.weight": (8448, 16640),
}


def original_matching_probs(S, dustbin_score, num_iters=3, reg=1.0):
    """SALAD/MegaLoc's get_matching_probs + log_otp_solver, transcribed (empty tensor filled in place, squeeze)."""
    batch_size, m, n = S.size()
    S_aug = torch.empty(batch_size, m + 1, n, dtype=S.dtype)
    S_aug[:, :m, :n] = S
    S_aug[:, m, :] = dustbin_score
    norm = -torch.tensor(math.log(n + m))
    log_a, log_b = norm.expand(m + 1).contiguous(), norm.expand(n).contiguous()
    log_a[-1] = log_a[-1] + math.log(n - m)
    log_a, log_b = log_a.expand(batch_size, -1), log_b.expand(batch_size, -1)
    M = S_aug / reg
    u, v = torch.zeros_like(log_a), torch.zeros_like(log_b)
    for _ in range(num_iters):
        u = log_a - torch.logsumexp(M + v.unsqueeze(1), dim=2).squeeze()
        v = log_b - torch.logsumexp(M + u.unsqueeze(2), dim=1).squeeze()
    return M + u.unsqueeze(2) + v.unsqueeze(1) - norm


@pytest.mark.parametrize("batch", [1, 2])
def test_sinkhorn_matches_the_original(batch):
    torch.manual_seed(0)
    scores = torch.randn(batch, 64, 150)
    dust = torch.tensor(0.7)
    assert torch.allclose(log_optimal_transport(scores, dust, 3), original_matching_probs(scores, dust), atol=1e-5)


def test_key_layout_is_official():
    state = MegaLoc().state_dict()
    assert len(state) == 175 + 15  # ViT-B/14: 12 blocks x 14 + 7; SALAD 13 + linear 2
    for key, shape in OFFICIAL.items():
        assert tuple(state[key].shape) == shape, key


def _random_checkpoint(path, descriptor_dim=512, seed=0):
    torch.manual_seed(seed)
    model = MegaLoc({**SMALL, "descriptor_dim": descriptor_dim})
    state = model.state_dict()
    for k, v in state.items():  # ViT parameters start at zero or one: randomise what the forward pass reads
        if k.endswith(("cls_token", "pos_embed", "gamma", "dust_bin")):
            state[k] = 0.1 * torch.randn_like(v) + (1.0 if k.endswith("gamma") else 0.0)
    torch.save(state, path)
    return state


def test_bad_checkpoints_name_the_keys(tmp_path):
    state = MegaLoc({"descriptor_dim": 64}).state_dict()  # the loader reads the size from aggregator.linear
    del state["backbone.model.blocks.3.mlp.fc1.bias"]
    state["aggregator.agg.extra"] = torch.zeros(1)
    with pytest.raises(ModelError, match=r"missing keys: backbone\.model\.blocks\.3\.mlp\.fc1\.bias.*unexpected"):
        load_megaloc(state)
    with pytest.raises(ModelError, match="aggregator.linear.weight"):
        load_megaloc({"backbone.model.cls_token": torch.zeros(1, 1, 768)})


@pytest.mark.slow  # ViT-B/14 export: ~50 s on 2 cores
def test_onnx_parity_on_real_frame(tmp_path, seven_scenes):
    from imloc.maps.readers.base import read_rgb
    from imloc.runtime.images import resize_image, to_tensor
    from imloc.runtime.retrieval import Retriever

    ckpt = tmp_path / "megaloc.torch"
    _random_checkpoint(ckpt)
    model = load_megaloc(ckpt, SMALL)
    assert model.descriptor_dim == 512
    export_model("megaloc", tmp_path, conf=SMALL, weights=ckpt, log=lambda m: None)
    retriever = Retriever(tmp_path, "megaloc")
    assert retriever.input_size(640, 480) == (224, 168)
    image = read_rgb(seven_scenes / "frames" / "frame-000900.color.jpg")
    out = retriever.describe(image)
    with torch.no_grad():
        ref = model({"image": torch.from_numpy(to_tensor(resize_image(image, 224, 168)))})["descriptor"][0].numpy()
    assert out.shape == (512,)
    assert np.abs(out - ref).max() <= 1e-4
