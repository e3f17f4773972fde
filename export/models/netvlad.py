"""NetVLAD (Arandjelovic et al., CVPR 2016): VGG16 up to conv5_3, NetVLAD with 64 clusters, PCA whitening.

Loads the official MATLAB release as hloc does (`Pitts30K_struct.mat` / `TokyoTM_struct.mat`, converted with
netvlad_tf_open's `net_class2struct.m`): `net.layers{1..29}` are the VGG16 layers up to conv5_3 (conv weights
S x S x IN x OUT, bias OUT), `net.layers{31}` the NetVLAD layer (weights: assignment D x K, centres stored
negated D x K), `net.layers{34}` the whitening (1 x 1 x D*K x OUT, bias OUT), `net.meta.normalization.averageImage`
the RGB mean in 0-255 (0-based indices 30 and 33 below). Read with scipy.io.loadmat (no pickle).

A converted `.pth` state dict uses this module's keys: `backbone.N.weight|bias` (torchvision VGG16 indices),
`netvlad.score_proj.weight` [K, D, 1], `netvlad.centers` [D, K], `whiten.weight` [OUT, D*K], `whiten.bias`,
`mean` [3] (0-255). `convert_mat(mat, pth)` writes one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from imloc.core.errors import ModelError
from imloc.export.models.dinov2 import load_checked, read_checkpoint
from imloc.export.models.retrieval_common import resize_policy, retrieval_spec
from imloc.export.models.vgg import build_vgg
from torch import nn

default_conf = {
    "num_clusters": 64,
    "feature_dim": 512,
    "whiten_dim": 4096,  # None: no whitening (descriptor D*K)
    "resize": resize_policy("longest_side", 640),
}
# 0-based positions in `net.layers` of the official struct files.
MAT_TRUNK_LAYERS = 29  # conv1_1 ... conv5_3 (the last ReLU and pool are not used)
MAT_NETVLAD_LAYER = 30
MAT_WHITEN_LAYER = 33


class NetVLADLayer(nn.Module):
    def __init__(self, dim: int = 512, num_clusters: int = 64):
        super().__init__()
        self.score_proj = nn.Conv1d(dim, num_clusters, kernel_size=1, bias=False)
        self.centers = nn.Parameter(torch.empty(dim, num_clusters))
        nn.init.xavier_uniform_(self.centers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, D, N] (L2-normalised per location) -> [B, D*K], intra- and globally normalised."""
        soft = F.softmax(self.score_proj(x), dim=1)  # [B, K, N]
        # sum_n a_kn (x_n - c_k) = x @ a^T - c * sum_n a_kn, without the [B, D, K, N] residual tensor.
        desc = torch.einsum("bdn,bkn->bdk", x, soft) - self.centers.unsqueeze(0) * soft.sum(dim=2).unsqueeze(1)
        desc = F.normalize(desc, dim=1)  # intra-normalisation, as the official MATLAB code
        return F.normalize(desc.flatten(1), dim=1)


class NetVLAD(nn.Module):
    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        self.backbone = build_vgg("vgg16", batch_norm=False, num_layers=MAT_TRUNK_LAYERS)
        self.netvlad = NetVLADLayer(conf["feature_dim"], conf["num_clusters"])
        vlad_dim = conf["feature_dim"] * conf["num_clusters"]
        self.whiten = nn.Linear(vlad_dim, conf["whiten_dim"]) if conf["whiten_dim"] else None
        self.register_buffer("mean", torch.zeros(3))  # RGB mean of the checkpoint, 0-255
        self.descriptor_dim = conf["whiten_dim"] or vlad_dim

    def forward(self, data: dict) -> dict:
        """data: {"image": [B, 3, H, W] RGB in [0, 1]} -> {"descriptor": [B, D] L2-normalised}"""
        x = data["image"].clamp(0.0, 1.0) * 255.0 - self.mean.view(1, 3, 1, 1)
        f = self.backbone(x).flatten(2)
        desc = self.netvlad(F.normalize(f, dim=1))
        if self.whiten is not None:
            desc = F.normalize(self.whiten(desc), dim=1)
        return {"descriptor": desc}


def _mat_weights(layers, i: int, what: str) -> list[np.ndarray]:
    try:
        weights = layers[i].weights
    except (IndexError, AttributeError):
        raise ModelError(f"NetVLAD .mat: net.layers[{i}] ({what}) is missing or has no weights") from None
    weights = [np.asarray(w, dtype=np.float32) for w in np.atleast_1d(np.asarray(weights, dtype=object))]
    if len(weights) < 1:
        raise ModelError(f"NetVLAD .mat: net.layers[{i}] ({what}) holds no weights")
    return weights


def state_from_mat(path: str | Path) -> dict[str, torch.Tensor]:
    """The `.pth` key layout from an official struct `.mat` file (as hloc parses it)."""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"NetVLAD checkpoint not found: {path}")
    try:
        mat = loadmat(str(path), struct_as_record=False, squeeze_me=True)
        net = mat["net"]
        layers = np.atleast_1d(net.layers)
    except Exception as e:  # scipy raises several types for foreign or truncated files
        raise ModelError(f"{path} is not a NetVLAD struct .mat (net.layers): {e}") from None
    if len(layers) <= MAT_NETVLAD_LAYER:
        raise ModelError(f"NetVLAD .mat {path} has {len(layers)} layers; the official layout has at least "
                         f"{MAT_NETVLAD_LAYER + 1} (VGG16 to conv5_3, normalisation, NetVLAD, ...)")
    state: dict[str, torch.Tensor] = {}
    trunk = build_vgg("vgg16", num_layers=MAT_TRUNK_LAYERS)
    for i, module in enumerate(trunk):
        if isinstance(module, nn.Conv2d):
            w, b = _mat_weights(layers, i, f"conv of VGG16 index {i}")[:2]
            if w.ndim != 4:
                raise ModelError(f"NetVLAD .mat: net.layers[{i}] weights are {w.shape}, expected S x S x IN x OUT")
            state[f"backbone.{i}.weight"] = torch.from_numpy(w).permute(3, 2, 0, 1).contiguous()
            state[f"backbone.{i}.bias"] = torch.from_numpy(b.reshape(-1))
    score, centers = _mat_weights(layers, MAT_NETVLAD_LAYER, "NetVLAD")[:2]
    score, centers = score.reshape(score.shape[-2:]), centers.reshape(centers.shape[-2:])  # D x K each
    state["netvlad.score_proj.weight"] = torch.from_numpy(score).t().unsqueeze(-1).contiguous()
    state["netvlad.centers"] = torch.from_numpy(-centers)  # stored negated by the MATLAB code
    if len(layers) > MAT_WHITEN_LAYER and getattr(layers[MAT_WHITEN_LAYER], "weights", None) is not None:
        w, b = _mat_weights(layers, MAT_WHITEN_LAYER, "whitening")[:2]
        state["whiten.weight"] = torch.from_numpy(w.reshape(w.shape[-2:])).t().contiguous()
        state["whiten.bias"] = torch.from_numpy(b.reshape(-1))
    try:
        mean = np.asarray(net.meta.normalization.averageImage, dtype=np.float32).reshape(-1, 3)[0]
    except (AttributeError, ValueError):
        raise ModelError(f"NetVLAD .mat {path} lacks net.meta.normalization.averageImage (RGB mean)") from None
    state["mean"] = torch.from_numpy(mean.copy())
    return state


def load_netvlad(checkpoint: str | Path | dict[str, torch.Tensor]) -> NetVLAD:
    """NetVLAD from an official `.mat`, a converted `.pth`, or a state dict; sizes are read from the weights."""
    if isinstance(checkpoint, dict):
        state = checkpoint
    elif Path(checkpoint).suffix.lower() == ".mat":
        state = state_from_mat(checkpoint)
    else:
        state = read_checkpoint(checkpoint, "NetVLAD")
    centers = state.get("netvlad.centers")
    if centers is None or centers.ndim != 2:
        first = ", ".join(list(state)[:5])
        raise ModelError(f"NetVLAD checkpoint lacks netvlad.centers [D, K]; its first keys: {first}")
    whiten = state.get("whiten.weight")
    conf = {"feature_dim": int(centers.shape[0]), "num_clusters": int(centers.shape[1]),
            "whiten_dim": int(whiten.shape[0]) if whiten is not None else None}
    return load_checked(NetVLAD(conf), state, "NetVLAD").eval()


def convert_mat(mat_path: str | Path, pth_path: str | Path) -> None:
    """Write the `.pth` layout of an official `.mat` (so later loads need no scipy)."""
    torch.save(state_from_mat(mat_path), str(pth_path))


SPEC = retrieval_spec(
    "netvlad",
    lambda conf, weights: load_netvlad(weights),
    default_conf,
    "NetVLAD VGG16 + 64 clusters + PCA whitening (official Pitts30K_struct.mat, or its converted .pth)",
)
