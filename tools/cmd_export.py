"""`imloc export [MODEL ...] --out models/`: torch models -> ONNX graphs + models/manifest.json.

Without MODEL: exactly what the defaults use (`imloc pack --models`, `imloc localize` and `--depth triangulate`
at their defaults): the default matcher's graphs (xfeat for xfeat+mnn) and the default retrieval model."""

from __future__ import annotations

import argparse
from pathlib import Path

from imloc.core.errors import InputError


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be HxW, e.g. 480x640, not {text!r}") from None
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"resolution must be positive, not {text!r}")
    return h, w


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export models to ONNX (needs torch)", description=__doc__)
    p.add_argument("models", nargs="*", metavar="MODEL",
                   help="model names (see --list), 'all-shipped', or none: what the defaults use")
    p.add_argument("--list", action="store_true", help="list exportable models and whether weights ship")
    p.add_argument("--out", default="models", help="output folder (manifest.json is updated in place)")
    p.add_argument("--weights", nargs="+", default=None, metavar="PATH",
                   help="checkpoint per model, in MODEL order (default: the shipped weights)")
    p.add_argument("--resolution", type=parse_resolution, default=None, metavar="HxW",
                   help="tracing/parity resolution recorded in the manifest (default per model, 480x640)")
    p.add_argument("--num-keypoints", type=int, default=None, metavar="K",
                   help="extractors: fixed keypoint count K of the graph")
    p.add_argument("--dinov2-weights", default=None, metavar="PATH",
                   help="RoMa: the DINOv2 ViT-L/14 checkpoint (default: dinov2_vitl14_pretrain.pth beside --weights)")
    p.add_argument("--fp16", action="store_true", help="float16 weights and compute, float32 inputs/outputs")
    p.add_argument("--no-pad", action="store_true", help="do not pad convolution channels to multiples of 8")
    p.set_defaults(func=run)


def default_models() -> list[str]:
    """The models the default configuration runs: the localizer's and map building's matcher, the default retrieval."""
    from imloc.export.models.default_retrieval import DEFAULT_NAME
    from imloc.maps.depth.config import default_conf as mapping_conf
    from imloc.runtime.localizer import default_conf as localizer_conf
    from imloc.runtime.matching import PIPELINES

    names = [m for matcher in (localizer_conf["matcher"], mapping_conf["matcher"]) for m in PIPELINES[matcher] if m]
    return list(dict.fromkeys([*names, DEFAULT_NAME]))


def run(args: argparse.Namespace) -> int:
    from imloc.export import registry

    if args.list:
        shipped = set(registry.shipped())
        for name in registry.MODELS:
            spec = registry.get_spec(name)
            weights = "shipped" if name in shipped else "needs --weights"
            print(f"{name:20s} {spec.kind:14s} {weights:16s} {spec.description}")
        return 0
    names = list(args.models)
    if not names:
        names = default_models()
        print(f"exporting the models the defaults use: {', '.join(names)} (see --list for others)")
    if names == ["all-shipped"]:
        names = registry.shipped()
    if args.weights is not None and len(args.weights) != len(names):
        raise InputError(f"--weights gives {len(args.weights)} paths for {len(names)} models")
    if args.num_keypoints is not None and args.num_keypoints <= 0:
        raise InputError("--num-keypoints must be positive")
    for name in names:
        registry.get_spec(name)  # unknown names fail before any export starts

    from imloc.export.onnx_export import export_model

    for i, name in enumerate(names):
        spec = registry.get_spec(name)
        conf = {}
        if args.num_keypoints is not None:
            if "num_keypoints" not in spec.default_conf:
                raise InputError(f"--num-keypoints does not apply to {name} ({spec.kind})")
            conf["num_keypoints"] = args.num_keypoints
        if args.dinov2_weights is not None:
            if "dinov2_weights" not in spec.default_conf:
                raise InputError(f"--dinov2-weights does not apply to {name} (RoMa only)")
            if not Path(args.dinov2_weights).is_file():
                raise InputError(f"--dinov2-weights: file not found: {args.dinov2_weights}")
            conf["dinov2_weights"] = str(args.dinov2_weights)
        weights = args.weights[i] if args.weights else None
        print(f"({i + 1}/{len(names)}) exporting {name}", flush=True)
        export_model(name, args.out, conf=conf, weights=weights, resolution=args.resolution, fp16=args.fp16,
                     pad=not args.no_pad, log=lambda m: print("  " + m, flush=True))
    print(f"manifest: {args.out}/manifest.json")
    return 0
