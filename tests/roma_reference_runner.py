"""Runs romatch's reference RoMa / tiny RoMa on given weights and inputs. Executed by the slow parity
tests with the interpreter named by IMLOC_ROMA_REF_PYTHON (a separate venv with romatch==0.1.2 and
torchvision); it must not import imloc.

usage: python roma_reference_runner.py JOB.json
JOB: {"model": "roma" | "tiny", "conf": {...}, "weights": path, "dinov2_weights": path, "xfeat_model_py": path,
      "inputs": path of a torch file with "coarse" [N,3,h,w] / "fine" [N,3,H,W] (RoMa, normalised) or
      "images" [N,3,H,W] (tiny, [0,1]); image 0 is the query}, "output": path}
Output: torch file with "warp", "certainty", "warp_rev", "certainty_rev" stacked over the N-1 pairs
(the reference runs each pair with batch 1: romatch's tiny RoMa mis-broadcasts for batch 2).
"""

import importlib.util
import json
import sys
from functools import partial

import torch


def build_roma(conf, weights, dinov2_weights):
    import romatch.models.transformer as transformer
    from romatch.models.encoders import CNNandDinov2
    from romatch.models.matcher import GP, ConvRefiner, CosKernel, Decoder, RegressionMatcher
    from romatch.models.transformer import Block, MemEffAttention, TransformerDecoder
    from romatch.models.transformer.dinov2 import DinoVisionTransformer
    from romatch.models.transformer.layers import NestedTensorBlock

    dino = conf["dinov2"]
    size = {"vits14": (384, 12, 6), "vitb14": (768, 12, 12), "vitl14": (1024, 24, 16)}[dino["arch"]]
    dim, depth, heads = dino.get("embed_dim") or size[0], dino.get("depth") or size[1], dino.get("num_heads") or size[2]

    def vit(patch_size=16, **kwargs):
        return DinoVisionTransformer(patch_size=patch_size, embed_dim=dim, depth=depth, num_heads=heads, mlp_ratio=4,
                                     block_fn=partial(NestedTensorBlock, attn_class=MemEffAttention), **kwargs)

    transformer.vit_large = vit  # CNNandDinov2 looks it up at construction
    if dim != 1024:  # reduced test configs only: romatch's encoder hard-codes ViT-L's width in one reshape
        def forward(self, x, upsample=False):
            b, _, h, w = x.shape
            feats = self.cnn(x)
            if not upsample:
                tokens = self.dinov2_vitl14[0].forward_features(x)["x_norm_patchtokens"]
                feats[16] = tokens.permute(0, 2, 1).reshape(b, dim, h // 14, w // 14)
            return feats

        CNNandDinov2.forward = forward
    feat, disp, radius = conf["feat_dims"], conf["disp_dims"], conf["corr_radius"]
    gp_dim = feat["16"]
    dec = conf["decoder"]
    coordinate_decoder = TransformerDecoder(
        torch.nn.Sequential(*[Block(gp_dim + feat["16"], dec["heads"], attn_class=MemEffAttention)
                              for _ in range(dec["blocks"])]),
        gp_dim + feat["16"], dec["cls_res"] ** 2 + 1, is_classifier=True, amp=True, pos_enc=False)
    refiners = {}
    for s in ["16", "8", "4", "2", "1"]:
        r = radius[s]
        d = 2 * feat[s] + disp[s] + ((2 * r + 1) ** 2 if r else 0)
        refiners[s] = ConvRefiner(d, d, 3, kernel_size=conf["refiner_kernel"], dw=True,
                                  hidden_blocks=conf["refiner_hidden_blocks"], displacement_emb="linear",
                                  displacement_emb_dim=disp[s], local_corr_radius=r or None, corr_in_other=True,
                                  amp=True, disable_local_corr_grad=True, bn_momentum=0.01, use_custom_corr=False)
    gp = GP(CosKernel, T=conf["gp"]["temperature"], learn_temperature=False, only_attention=False, gp_dim=gp_dim,
            basis="fourier", no_cov=True)
    in_dims = {"16": dim, "8": 512, "4": 256, "2": 128, "1": 64}
    proj = torch.nn.ModuleDict({s: torch.nn.Sequential(torch.nn.Conv2d(in_dims[s], feat[s], 1, 1),
                                                       torch.nn.BatchNorm2d(feat[s])) for s in in_dims})
    decoder = Decoder(coordinate_decoder, torch.nn.ModuleDict({"16": gp}), proj, torch.nn.ModuleDict(refiners),
                      detach=True, scales=["16", "8", "4", "2", "1"], displacement_dropout_p=0.0,
                      gm_warp_dropout_p=0.0)
    encoder = CNNandDinov2(cnn_kwargs=dict(pretrained=False, amp=True), amp=True,
                           dinov2_weights=torch.load(dinov2_weights, weights_only=True), amp_dtype=torch.float32)
    h, w = conf["coarse_res"]
    up = conf["upsample_res"]
    matcher = RegressionMatcher(encoder, decoder, h=h, w=w, upsample_preds=up is not None,
                                upsample_res=tuple(up) if up else None, symmetric=True,
                                attenuate_cert=conf["attenuate_cert"], sample_mode="threshold_balanced")
    matcher.load_state_dict(torch.load(weights, weights_only=True))  # strict: proves the key layout
    return matcher.eval()


def run_roma(job):
    conf = job["conf"]
    model = build_roma(conf, job["weights"], job["dinov2_weights"])
    data = torch.load(job["inputs"])
    coarse, fine = data["coarse"], data.get("fine")
    outs = {k: [] for k in ("warp", "certainty", "warp_rev", "certainty_rev")}
    for i in range(1, coarse.shape[0]):
        kwargs = {}
        if fine is not None:
            kwargs = {"im_A_high_res": fine[:1], "im_B_high_res": fine[i : i + 1]}
        warp, cert = model.match(coarse[:1], coarse[i : i + 1], **kwargs)
        w = warp.shape[2] // 2
        outs["warp"].append(warp[0, :, :w])
        outs["warp_rev"].append(warp[0, :, w:])
        outs["certainty"].append(cert[0, :, :w])
        outs["certainty_rev"].append(cert[0, :, w:])
    return {k: torch.stack(v) for k, v in outs.items()}


def run_tiny(job):
    from romatch.models.model_zoo.roma_models import tiny_roma_v1_model

    spec = importlib.util.spec_from_file_location("xfeat_model", job["xfeat_model_py"])
    xfeat_model = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(xfeat_model)
    model = tiny_roma_v1_model(weights=torch.load(job["weights"], weights_only=True), xfeat=xfeat_model.XFeatModel())
    model = model.eval()
    images = torch.load(job["inputs"])["images"]
    outs = {k: [] for k in ("warp", "certainty", "warp_rev", "certainty_rev")}
    for i in range(1, images.shape[0]):
        warp, cert = model.match(images[:1], images[i : i + 1])
        rev, cert_rev = model.match(images[i : i + 1], images[:1])
        outs["warp"].append(warp[0])
        outs["certainty"].append(cert[0])
        outs["warp_rev"].append(torch.cat((rev[0, ..., 2:], rev[0, ..., :2]), dim=-1))  # (query xy, ref xy)
        outs["certainty_rev"].append(cert_rev[0])
    return {k: torch.stack(v) for k, v in outs.items()}


if __name__ == "__main__":
    job = json.load(open(sys.argv[1]))
    torch.set_grad_enabled(False)
    result = run_roma(job) if job["model"] == "roma" else run_tiny(job)
    torch.save(result, job["output"])
    print(json.dumps({k: list(v.shape) for k, v in result.items()}))
