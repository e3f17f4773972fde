"""RoMa (outdoor / indoor), the whole matcher: VGG19-BN + DINOv2 ViT-L/14 encoder, GP coarse matching,
transformer coordinate decoder, five conv refiners with local correlation, optional upsampling pass.

Checkpoints: `roma_outdoor.pth` / `roma_indoor.pth` (the matcher without DINOv2, key layout
`encoder.cnn.layers.*`, `decoder.*`) plus `dinov2_vitl14_pretrain.pth`. Numbers follow romatch's
`RegressionMatcher.match` in symmetric mode; the forward is rewritten for a query against B map images
(query features and GP solve once, both directions in one batch). See docs/COMPONENTS.md "RoMa export".
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from imloc.core.errors import ModelError
from imloc.export.models.dinov2 import DinoVisionTransformer, read_checkpoint, state_problems
from imloc.export.models.roma_common import assemble_warps, imagenet_normalize, resize_bicubic
from imloc.export.models.roma_decoder import TransformerDecoder, cls_to_flow_refine
from imloc.export.models.roma_gp import GP
from imloc.export.models.roma_refiner import ConvRefiner
from imloc.export.models.vgg import build_vgg
from torch import nn

SCALES = ["16", "8", "4", "2", "1"]
VGG_DIMS = {"1": 64, "2": 128, "4": 256, "8": 512}  # VGG19-BN activations before each max pooling
TRAIN_RES = 560  # romatch scales displacement embeddings by sqrt(h * w) / 560


class VGG19(nn.Module):
    """romatch's VGG19 wrapper: `layers` = torchvision vgg19_bn().features[:40]."""

    def __init__(self):
        super().__init__()
        self.layers = nn.ModuleList(list(build_vgg("vgg19", batch_norm=True, num_layers=40)))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        feats, scale = {}, 1
        for layer in self.layers:
            if isinstance(layer, nn.MaxPool2d):
                feats[str(scale)] = x
                scale *= 2
                if scale > 8:  # the last pooling's output is unused
                    break
            x = layer(x)
        return feats


class Encoder(nn.Module):
    def __init__(self, dinov2_conf: dict):
        super().__init__()
        self.cnn = VGG19()
        self.dinov2 = DinoVisionTransformer(dinov2_conf)  # not part of RoMa's checkpoint

    def forward(self, x: torch.Tensor, with_coarse: bool) -> dict[str, torch.Tensor]:
        """x [N, 3, H, W] ImageNet-normalised
        -> {"1": [N, 64, H, W], "2", "4", "8": [N, 512, H/8, W/8], "16": [N, D, H/14, W/14] (with_coarse)}"""
        feats = self.cnn(x)
        if with_coarse:
            n, _, h, w = x.shape
            tokens = self.dinov2({"image": x})["x_norm_patchtokens"]
            feats["16"] = tokens.permute(0, 2, 1).reshape(n, -1, h // 14, w // 14)
        return feats


class Decoder(nn.Module):
    """Container with romatch's key names: embedding_decoder, gps, proj, conv_refiner."""

    def __init__(self, conf: dict, dino_dim: int):
        super().__init__()
        dims, disp, radius = conf["feat_dims"], conf["disp_dims"], conf["corr_radius"]
        dec = conf["decoder"]
        gp_conf = {**conf["gp"], "gp_dim": dims["16"]}
        self.embedding_decoder = TransformerDecoder(gp_conf["gp_dim"] + dims["16"], dec["blocks"], dec["heads"],
                                                    dec["cls_res"])
        self.gps = nn.ModuleDict({"16": GP(gp_conf)})
        in_dims = {"16": dino_dim, **VGG_DIMS}
        self.proj = nn.ModuleDict(
            {s: nn.Sequential(nn.Conv2d(in_dims[s], dims[s], 1, 1), nn.BatchNorm2d(dims[s])) for s in SCALES}
        )
        refiners = {}
        for s in SCALES:
            r = radius[s]
            d = 2 * dims[s] + disp[s] + ((2 * r + 1) ** 2 if r else 0)
            refiners[s] = ConvRefiner(d, d, disp[s], r or None, conf["refiner_hidden_blocks"], conf["refiner_kernel"])
        self.conv_refiner = nn.ModuleDict(refiners)


def _pairs(per_image: torch.Tensor, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[1+B, ...] (query first) -> A side, B side of the 2B pairs (query, ref_i) then (ref_i, query)."""
    q = per_image[:1].expand(b, *per_image.shape[1:])
    r = per_image[1:]
    return torch.cat((q, r), dim=0), torch.cat((r, q), dim=0)


class RoMa(nn.Module):
    default_conf = {
        "coarse_res": [560, 560],  # (h, w), multiples of 14
        "upsample_res": [864, 864],  # None: no upsampling pass; the graph input is this size when set
        "attenuate_cert": True,
        "dinov2": {"arch": "vitl14"},
        "feat_dims": {"16": 512, "8": 512, "4": 256, "2": 64, "1": 9},
        "disp_dims": {"16": 128, "8": 64, "4": 32, "2": 16, "1": 6},
        "corr_radius": {"16": 7, "8": 3, "4": 2, "2": 0, "1": 0},
        "refiner_hidden_blocks": 8,
        "refiner_kernel": 5,
        "decoder": {"blocks": 5, "heads": 8, "cls_res": 64},
        "gp": {"temperature": 0.2, "sigma_noise": 0.1, "solver": "cg", "cg_iterations": 128},
    }

    def __init__(self, conf: dict | None = None):
        super().__init__()
        conf = {**self.default_conf, **(conf or {})}
        conf["gp"] = {**self.default_conf["gp"], **conf["gp"]}
        self.conf = conf
        h, w = conf["coarse_res"]
        if h % 14 or w % 14:
            raise ModelError(f"RoMa coarse_res must be multiples of 14, got {h} x {w}")
        self.encoder = Encoder(conf["dinov2"])
        self.decoder = Decoder(conf, self.encoder.dinov2.embed_dim)

    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.conf["upsample_res"] or self.conf["coarse_res"])

    def _refine(self, a: dict, bside: dict, scales: list[str], flow, certainty, scale_factor: float) -> dict:
        """Refiners over `scales` (romatch's Decoder loop after the coarse step) -> {scale: {flow, certainty}}."""
        h, w = a["1"].shape[-2:]
        out = {}
        for i, s in enumerate(scales):
            if i:  # carry the previous scale's estimate over
                flow = F.interpolate(flow, size=a[s].shape[-2:], mode="bilinear", align_corners=False)
                certainty = F.interpolate(certainty, size=a[s].shape[-2:], mode="bilinear", align_corners=False)
            delta, delta_cert = self.decoder.conv_refiner[s](a[s], bside[s], flow, scale_factor)
            k = int(s)
            flow = flow + k * torch.stack((delta[:, 0] / (4 * w), delta[:, 1] / (4 * h)), dim=1)
            certainty = certainty + delta_cert
            out[s] = {"flow": flow, "certainty": certainty}
        return out

    def _project(self, feats: dict, b: int) -> tuple[dict, dict, dict]:
        """Per-image projections, then the A and B sides of the 2B pairs."""
        proj = {s: self.decoder.proj[s](f) for s, f in feats.items()}
        pairs = {s: _pairs(p, b) for s, p in proj.items()}
        return proj, {s: p[0] for s, p in pairs.items()}, {s: p[1] for s, p in pairs.items()}

    def coarse_pass(self, x: torch.Tensor, b: int) -> dict:
        """x [1+B, 3, h, w] normalised at coarse_res -> {scale: {flow, certainty logits}} for the 2B pairs."""
        proj, a, bside = self._project(self.encoder(x, with_coarse=True), b)
        gp = self.decoder.gps["16"]
        _, solved_b = _pairs(gp.solve(proj["16"]), b)  # one solve per image, shared by all its pairs
        mu = gp.posterior_mean(a["16"], bside["16"], solved_b)
        cls, certainty = self.decoder.embedding_decoder(mu, a["16"])
        flow = cls_to_flow_refine(cls)
        h, w = x.shape[-2:]
        return self._refine(a, bside, SCALES, flow, certainty, math.sqrt(h * w) / TRAIN_RES)

    def upsample_pass(self, x: torch.Tensor, b: int, coarse: dict) -> dict:
        _, a, bside = self._project(self.encoder(x, with_coarse=False), b)
        size8 = a["8"].shape[-2:]
        flow = F.interpolate(coarse["1"]["flow"], size=size8, mode="bilinear", align_corners=False)
        cert = F.interpolate(coarse["1"]["certainty"], size=size8, mode="bilinear", align_corners=False)
        h, w = x.shape[-2:]
        return self._refine(a, bside, SCALES[1:], flow, cert, math.sqrt(h * w) / TRAIN_RES)

    def forward(self, data: dict) -> dict:
        """data: {"query": [1, 3, H, W], "refs": [B, 3, H, W]} RGB in [0, 1], (H, W) = `input_size`
        -> {"warp": [B, H, W, 4] (query xy, ref xy on the query grid), "certainty": [B, H, W] (sigmoid),
            "warp_rev": [B, H, W, 4] (query xy, ref xy on the ref grid), "certainty_rev": [B, H, W]}"""
        images = torch.cat((data["query"], data["refs"]), dim=0)
        b = images.shape[0] - 1
        if tuple(images.shape[-2:]) != self.input_size:
            raise ModelError(f"RoMa expects {self.input_size} inputs, got {tuple(images.shape[-2:])}")
        coarse_in = resize_bicubic(images, tuple(self.conf["coarse_res"])) if self.conf["upsample_res"] else images
        coarse = self.coarse_pass(imagenet_normalize(coarse_in), b)
        fine = self.upsample_pass(imagenet_normalize(images), b, coarse) if self.conf["upsample_res"] else coarse
        return self.finalize(coarse, fine["1"], b)

    def finalize(self, coarse: dict, finest: dict, b: int) -> dict:
        """romatch's match() tail: attenuation by the coarse certainty, sigmoid, out-of-image -> 0, clamp."""
        flow, certainty = finest["flow"], finest["certainty"]
        if self.conf["attenuate_cert"]:
            low = F.interpolate(coarse["16"]["certainty"], size=flow.shape[-2:], mode="bilinear", align_corners=False)
            certainty = certainty - 0.5 * low.clamp(max=0)
        certainty = certainty.sigmoid()
        outside = (flow.abs() > 1).any(dim=1, keepdim=True)
        certainty = torch.where(outside, torch.zeros_like(certainty), certainty)[:, 0]
        flow = flow.clamp(-1, 1)
        warp, warp_rev = assemble_warps(flow[:b], flow[b:])
        return {"warp": warp, "certainty": certainty[:b], "warp_rev": warp_rev, "certainty_rev": certainty[b:]}


def roma_state_dict(model: RoMa) -> dict[str, torch.Tensor]:
    """The model's weights in the layout of roma_outdoor.pth (everything but DINOv2)."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith("encoder.dinov2.")}


def build_roma(conf: dict | None = None) -> RoMa:
    return RoMa(conf).eval()


def load_roma(
    checkpoint: str | Path | dict[str, torch.Tensor],
    dinov2_checkpoint: str | Path | dict[str, torch.Tensor],
    conf: dict | None = None,
) -> RoMa:
    """RoMa from roma_outdoor.pth / roma_indoor.pth plus dinov2_vitl14_pretrain.pth (files or state dicts)."""
    model = build_roma(conf)
    state = checkpoint if isinstance(checkpoint, dict) else read_checkpoint(checkpoint, "RoMa")
    dino = dinov2_checkpoint if isinstance(dinov2_checkpoint, dict) else read_checkpoint(dinov2_checkpoint, "DINOv2")
    if any(k.startswith("encoder.dinov2") for k in state):
        raise ModelError("RoMa checkpoint holds DINOv2 weights; expected the matcher only (roma_outdoor.pth layout)")
    problems = state_problems(roma_state_dict(model), state)
    if problems:
        raise ModelError("RoMa checkpoint does not match the architecture: " + problems)
    problems = state_problems(model.encoder.dinov2.state_dict(), dino)
    if problems:
        raise ModelError("DINOv2 checkpoint does not match RoMa's ViT: " + problems)
    merged = {**{k: v.float() if v.is_floating_point() else v for k, v in state.items()},
              **{f"encoder.dinov2.{k}": v.float() for k, v in dino.items()}}
    model.load_state_dict(merged)
    return model.eval()
