"""`imloc bench retrieval`: recall@1/5/10 of the exported retrieval models on 7-Scenes splits, and time per image.

Ground truth: the "distance" between two views is the camera-centre distance in metres plus
`ROTATION_WEIGHT` metres per degree of relative rotation (0.025 m/deg: at the ~1.5 m viewing distance of
a room scene, 1 degree of rotation moves the view about as much as 2.5 cm of translation). A retrieved map
image is correct when it is one of the `CORRECT_NEAREST` (2) nearest map images by that distance; recall@k is
the fraction of queries with a correct image among the top k. Also reported: strict recall (only the
single nearest counts) and the overlap of the top-5 with the oracle's top-5 (the 5 nearest by pose, what
the reference pipeline matches against).

Map images are described as a map stores them when `--map-rgb-size N` is given (resized to N x N, then
described at their original aspect, exactly as `imloc.maps.describe.describe_map` does); otherwise from the originals.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from imloc.core.errors import DatasetError, ModelError
from imloc.core.geometry import camera_center
from imloc.core.jsonio import emit_json
from imloc.tools.common import DEFAULT_DATA
from tqdm import tqdm

ROTATION_WEIGHT = 0.025  # metres per degree
CORRECT_NEAREST = 2
KS = (1, 5, 10)


def pose_distances(query_poses: list, map_poses: list, rotation_weight: float = ROTATION_WEIGHT) -> np.ndarray:
    """[Q, M] view distances: centre distance (m) + rotation_weight * relative rotation angle (deg)."""
    cq = np.stack([camera_center(R, t) for R, t in query_poses])
    cm = np.stack([camera_center(R, t) for R, t in map_poses])
    Rq = np.stack([R for R, _ in query_poses])
    Rm = np.stack([R for R, _ in map_poses])
    cos = (np.einsum("qij,mij->qm", Rq, Rm) - 1.0) / 2.0  # trace(Rq Rm^T)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.linalg.norm(cq[:, None] - cm[None], axis=2) + rotation_weight * angle


def recall_at_k(ranking: np.ndarray, distances: np.ndarray, ks=KS, nearest: int = CORRECT_NEAREST) -> dict:
    """ranking [Q, >=max(ks)] map indices best first; correct = among the `nearest` closest by `distances`."""
    good = np.argsort(distances, axis=1, kind="stable")[:, :nearest]
    hits = (ranking[:, :, None] == good[:, None, :]).any(axis=2)  # [Q, R]
    return {f"recall@{k}": float(hits[:, :k].any(axis=1).mean()) for k in ks}


def oracle_overlap(ranking: np.ndarray, distances: np.ndarray, k: int = 5) -> float:
    """Mean fraction of the oracle's top-k (nearest by pose) that the ranking's top-k contains."""
    oracle = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return float(np.mean([len(set(r[:k]) & set(o)) / k for r, o in zip(ranking, oracle)]))


def _read_split(data: Path, split: str):
    from imloc.maps.readers import read_dataset

    return read_dataset(data, "7scenes", split)


def _stored_like_map(image: np.ndarray, size: int | None) -> np.ndarray:
    if not size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


def limit_queries(dataset, limit: int | None):
    """The dataset with only `limit` queries, evenly spread over the sorted list (all map images kept)."""
    if not limit or limit >= len(dataset.queries):
        return dataset
    keep = np.linspace(0, len(dataset.queries) - 1, limit).round().astype(int)
    return replace(dataset, queries=[dataset.queries[i] for i in keep])


def bench_model(retriever, dataset, map_rgb_size: int | None, progress: bool = True) -> dict:
    from imloc.runtime.retrieval import retrieve

    times = []

    def describe(frame, stored_size):
        image = _stored_like_map(frame.load_image(), stored_size)
        t0 = time.perf_counter()
        d = retriever.describe(image, original_size=(frame.camera.width, frame.camera.height))
        times.append(time.perf_counter() - t0)
        return d

    frames = [(f, map_rgb_size) for f in dataset.mapping] + [(f, None) for f in dataset.queries]
    descs = [describe(f, s) for f, s in tqdm(frames, desc=f"{retriever.name} {dataset.name}", disable=not progress)]
    M = np.stack(descs[: len(dataset.mapping)])
    Q = np.stack(descs[len(dataset.mapping) :])
    kmax = min(max(KS), len(M))
    ranking = np.stack([retrieve(q, M, kmax)[0] for q in Q])
    D = pose_distances([(f.R, f.t) for f in dataset.queries], [(f.R, f.t) for f in dataset.mapping])
    t0 = time.perf_counter()
    for q in Q:
        retrieve(q, M, kmax)
    search_ms = 1e3 * (time.perf_counter() - t0) / len(Q)
    result = recall_at_k(ranking, D)
    result.update({f"strict_recall@{k}": v for k, v in
                   ((k, recall_at_k(ranking, D, (k,), nearest=1)[f"recall@{k}"]) for k in KS)})
    result.update({
        "oracle_top5_overlap": oracle_overlap(ranking, D),
        "descriptor_dim": int(M.shape[1]),
        "input_size_640x480": list(retriever.input_size(640, 480)),
        "ms_per_image_median": 1e3 * float(np.median(times[1:] or times)),  # first call includes warm-up
        "ms_per_image_mean": 1e3 * float(np.mean(times[1:] or times)),
        "search_ms_per_query": search_ms,
        "num_map": len(M),
        "num_queries": len(Q),
    })
    return result


def torch_reference_ms(name: str, image: np.ndarray, repeats: int = 5) -> float | None:
    """Median ms of the torch model behind an XFeat-pooling variant at the same input, or None without torch."""
    try:
        import torch
        from imloc.export.models import default_retrieval
    except ImportError:
        return None
    if name not in default_retrieval.VARIANTS:
        return None
    model = default_retrieval.build(name)
    x = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None].float() / 255
    times = []
    with torch.no_grad():
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            model({"image": x})
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times[1:]))


def run(args: argparse.Namespace) -> int:
    from imloc.runtime.images import resize_image
    from imloc.runtime.manifest import read_manifest
    from imloc.runtime.retrieval import Retriever, default_retrieval_name, retrieval_models

    data = Path(args.data)
    if not (data / "frames").is_dir():
        raise DatasetError(f"7-Scenes data not found at {data} (pass --data)")
    manifest = read_manifest(args.models)
    names = args.model or retrieval_models(manifest)
    if not names:
        raise ModelError(f"models folder {args.models} has no retrieval model (run `imloc export` first)")
    out = {"benchmark": "retrieval", "data": str(data), "models_dir": str(args.models),
           "ground_truth": {"rotation_weight_m_per_deg": ROTATION_WEIGHT, "correct_nearest": CORRECT_NEAREST},
           "map_rgb_size": args.map_rgb_size, "threads": args.threads, "limit": args.limit, "results": {}}
    splits = [s.strip() for s in args.split.split(",") if s.strip()]
    datasets = {s: limit_queries(_read_split(data, s), args.limit) for s in splits}
    for name in names:
        retriever = Retriever(args.models, name, providers=args.device, threads=args.threads)
        out["results"][name] = {s: bench_model(retriever, ds, args.map_rgb_size, not args.quiet)
                                for s, ds in datasets.items()}
        if args.torch_reference:
            frame = datasets[splits[0]].queries[0]
            image = resize_image(frame.load_image(), *retriever.input_size(frame.camera.width, frame.camera.height))
            ref = torch_reference_ms(name, image)
            if ref is not None:
                t = []
                for _ in range(6):
                    t0 = time.perf_counter()
                    retriever.describe(image)
                    t.append(time.perf_counter() - t0)
                ort_ms = 1e3 * float(np.median(t[1:]))
                out["results"][name]["speed_vs_torch"] = {"ort_ms": ort_ms, "torch_ms": ref,
                                                          "torch_over_ort": ref / ort_ms}
    try:
        out["default"] = default_retrieval_name(manifest)
    except ModelError:
        out["default"] = None
    emit_json(out, args.json)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("retrieval", help="retrieval recall@1/5/10 on 7-Scenes and time per image",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="models", help="models folder with manifest.json (default: models)")
    p.add_argument("--model", action="append", help="retrieval model name (repeatable; default: all in the manifest)")
    p.add_argument("--data", default=str(DEFAULT_DATA), help="7-Scenes scene folder")
    p.add_argument("--split", default="s25", help="comma-separated splits, e.g. s10,s25,s50 (default: s25)")
    p.add_argument("--map-rgb-size", type=int, default=None, help="describe map images stored at N x N (e.g. 560)")
    p.add_argument("--device", default="cpu", help="ONNX Runtime device (default: cpu)")
    p.add_argument("--threads", type=int, default=0, help="ONNX Runtime intra-op threads (0 = all cores)")
    p.add_argument("--torch-reference", action="store_true", help="also time the torch model (needs torch)")
    p.add_argument("--limit", type=int, default=None, help="only N queries per split, evenly spread")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--json", help="also write the JSON here")
    p.set_defaults(func=run)
