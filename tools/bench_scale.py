"""`imloc bench scale`: a map at city scale, synthetic. Packs N images (default 100 000) with the real record
layout and small real JPEG XL blobs (a few tiny RGB + depth images, encoded once and reused), spread on a ground
plane at one image per `--spacing`^2 square metres with spatially correlated 640-D descriptors (queries near a map
place score high against it, as a retrieval model's would). Reports:

- pack: seconds, images/s, file size;
- open: time and resident memory of `open_map` in a fresh subprocess, at `--open-sizes` image counts (flat?);
- retrieval: top-10 latency, exact (chunked float16 -> float32 over the memory-mapped set) and through each
  installed index (USearch, FAISS HNSW), its build time and recall@10 against exact;
- covisible-view selection on synthetic poses (`--covis-sizes`): the grid index against the quadratic scan (the
  scan at large N on `--covis-sample` targets only, then projected, flagged "projected");
- tiles: `imloc tile` time, tile count, and the lookup with a position prior (tiles opened, bytes, seconds).

Speed depends on the machine and its load: the JSON holds the load average and the CPU count.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from imloc.core.geometry import Camera
from imloc.core.jsonio import emit_json
from imloc.maps import codecs
from imloc.maps.writer import EncodedImage, MapWriter

DIM = 640  # the shipped retrieval model's descriptor size (xfeat_gem_pyr)
SET = "synthetic"
CAMERA = Camera("PINHOLE", 640, 480, (525.0, 525.0, 320.0, 240.0))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scale", help="city-scale map: pack, open, retrieval, covisibility, tiles", description=__doc__)
    p.add_argument("--images", type=int, default=100_000, help="images of the synthetic map")
    p.add_argument("--open-sizes", default="10000,100000", help="image counts to time opening at")
    p.add_argument("--spacing", type=float, default=10.0, help="metres between neighbouring cameras")
    p.add_argument("--queries", type=int, default=100, help="retrieval queries")
    p.add_argument("--covis-sizes", default="1000,10000,100000", help="pose counts for covisible selection")
    p.add_argument("--covis-sample", type=int, default=200, help="targets timed where the full run is too long")
    p.add_argument("--backends", default="faiss,usearch", help="index libraries to measure (installed ones)")
    p.add_argument("--skip", default="", help="parts to skip, comma-separated: pack (and so open, retrieval, "
                   "tiles), retrieval, tiles, covisibility")
    p.add_argument("--tile-size", type=float, default=200.0, help="tile side in metres")
    p.add_argument("--workdir", default=None, help="folder for the synthetic maps (default: a temporary one)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON here")
    p.set_defaults(func=run)


# ------------------------------------------------------------------------------------------- synthetic data


def _blobs(count: int = 4) -> list[tuple[bytes, bytes, tuple[int, int], tuple[int, int], tuple[float, float]]]:
    """`count` tiny real-codec images: JPEG XL RGB 64x48 and 8-bit log depth 16x12."""
    import cv2

    out = []
    for seed in range(count):
        rng = np.random.default_rng(seed)
        rgb = cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), (5, 5), 1.5)
        depth = (2.0 + rng.random((12, 16)) * 20).astype(np.float32)
        drange = codecs.stored_depth_range(depth, "image")
        out.append((codecs.encode_rgb(rgb, 30), codecs.encode_depth(depth, 8, drange), (64, 48), (16, 12), drange))
    return out


def layout(n: int, spacing: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres [n, 3] uniform over a square of n x spacing^2 (z = 1.5 m up) and yaws [n]."""
    rng = np.random.default_rng(seed)
    side = np.sqrt(n) * spacing
    centers = np.column_stack([rng.uniform(0, side, (n, 2)), np.full(n, 1.5)])
    return centers, rng.uniform(-np.pi, np.pi, n)


def poses_of(centers: np.ndarray, yaws: np.ndarray, seed: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-to-camera (R, t): looking horizontally along `yaw` (x right, y down = -z world, z forward)."""
    pitch = np.random.default_rng(seed).normal(0, 0.05, len(yaws))
    out = []
    for c, yaw, p in zip(centers, yaws, pitch):
        fwd = np.array([np.cos(yaw) * np.cos(p), np.sin(yaw) * np.cos(p), np.sin(p)])
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        out.append((R, -R @ c))
    return out


def descriptors_at(xy: np.ndarray, seed: int, noise: float = 0.5) -> np.ndarray:
    """Unit descriptors [n, DIM] varying smoothly with position (random Fourier features, ~50 m scale) + noise."""
    w = np.random.default_rng(42).normal(size=(2, 64)) / 50.0
    basis = np.random.default_rng(43).normal(size=(128, DIM)).astype(np.float32)
    rng = np.random.default_rng(seed)
    out = np.empty((len(xy), DIM), np.float32)
    for s in range(0, len(xy), 8192):
        f = np.concatenate([np.sin(xy[s : s + 8192] @ w), np.cos(xy[s : s + 8192] @ w)], 1).astype(np.float32)
        d = f @ basis
        d += noise * np.linalg.norm(d, axis=1, keepdims=True) / np.sqrt(DIM) * rng.standard_normal(d.shape,
                                                                                                     np.float32)
        out[s : s + 8192] = d / np.linalg.norm(d, axis=1, keepdims=True)
    return out


def pack_synthetic(path: Path, n: int, spacing: float) -> dict:
    """Write the synthetic map; returns its pack figures."""
    blobs = _blobs()
    centers, yaws = layout(n, spacing)
    poses = poses_of(centers, yaws)
    desc = descriptors_at(centers[:, :2], seed=7)
    t0 = time.perf_counter()
    writer = MapWriter(path, meta={"preset": "micro", "created": {"by": "imloc bench scale", "depth": "sensor"}})
    for i, (R, t) in enumerate(poses):
        rgb, depth, rgb_size, depth_size, drange = blobs[i % len(blobs)]
        writer.add_image(EncodedImage(f"img-{i:07d}", CAMERA, R, t, rgb, rgb_size, depth, depth_size, 8, drange))
    writer.add_descriptor_set(SET, desc, info={"model": "synthetic"})
    writer.commit()
    seconds = time.perf_counter() - t0
    return {"images": n, "seconds": seconds, "images_per_s": n / seconds, "file_bytes": path.stat().st_size,
            "bytes_per_image": path.stat().st_size / n}


# ------------------------------------------------------------------------------------------- measurements

OPEN_PROBE = """
import json, resource, sys, time
def rss(key="VmRSS:"):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
from imloc.runtime.mapfile.reader import open_map
before, anon = rss(), rss("RssAnon:")
t = time.perf_counter()
m = open_map(sys.argv[1])
s = time.perf_counter() - t
after, anon_after = rss(), rss("RssAnon:")
m.image(len(m) - 1); m.rgb(len(m) // 2)
# RSS counts the TOC pages of the memory map the checksum read (page cache, reclaimable); RssAnon is the heap
print(json.dumps({"open_s": s, "open_rss_bytes": after - before, "open_rss_anon_bytes": anon_after - anon,
                  "rss_after_open_bytes": after}))
"""


def measure_open(path: Path, repeat: int = 3) -> dict:
    """Best of `repeat` fresh interpreters: open time and the resident memory opening added."""
    runs = []
    for _ in range(repeat):
        out = subprocess.run([sys.executable, "-c", OPEN_PROBE, str(path)], capture_output=True, text=True,
                             check=True)
        runs.append(json.loads(out.stdout))
    best = min(runs, key=lambda r: r["open_s"])
    return {**best, "open_s_runs": [r["open_s"] for r in runs]}


def _median_s(fn, queries) -> float:
    fn(queries[0])
    times = []
    for q in queries:
        t = time.perf_counter()
        fn(q)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def measure_retrieval(path: Path, n: int, spacing: float, num_queries: int, backends: list[str]) -> dict:
    from imloc.runtime import search
    from imloc.runtime.mapfile.reader import open_map

    side = np.sqrt(n) * spacing
    qxy = np.random.default_rng(11).uniform(0, side, (num_queries, 2))
    queries = descriptors_at(qxy, seed=12)
    out = {}
    with open_map(path) as reader:
        view = reader.descriptor_view(SET)  # float16 on the memory map
        exact = search.DescriptorSearch(view, {"backend": "exact"})
        truth = [exact.search(q, 10)[0] for q in queries]
        out["exact"] = {"top10_s": _median_s(lambda q: exact.search(q, 10), queries),
                        "how": "chunked float16 -> float32 over the memory-mapped set"}
        m32 = np.asarray(view, np.float32)  # the small-map path: retrieve() over a float32 copy
        from imloc.runtime.retrieval import retrieve

        out["exact_float32"] = {"top10_s": _median_s(lambda q: retrieve(q, m32, 10), queries),
                                "how": "retrieve() over a float32 copy (the path below search.min_images)",
                                "extra_bytes": int(m32.nbytes)}
        for backend in backends:
            if search.available_backend(backend) != backend:
                out[backend] = {"skipped": "not installed (pip install -e '.[scale]')"}
                continue
            s = search.DescriptorSearch(view, {"backend": backend, "min_images": 1})
            s.index()
            hits = [s.search(q, 10)[0] for q in queries]
            recall = float(np.mean([len(set(h) & set(t)) / 10 for h, t in zip(hits, truth)]))
            out[backend] = {"build_s": s.build_s, "top10_s": _median_s(lambda q, s=s: s.search(q, 10), queries),
                            "recall_at_10": recall, "conf": {k: s.conf[k] for k in
                                                            ("connectivity", "expansion_add", "expansion_search")}}
        exact = view = None  # release the memory map before the reader closes
    return out


def measure_covisibility(sizes: list[int], spacing: float, sample: int) -> list[dict]:
    from imloc.maps.depth.covisibility import covisible_images

    rows = []
    for n in sizes:
        centers, yaws = layout(n, spacing, seed=5)
        poses = poses_of(centers, yaws)
        cams = [CAMERA] * n
        conf = {"depth_range": (1.0, 12.0)}  # street-side depths: index radius 4 x 12 = 48 m
        row = {"poses": n, "depth_range": conf["depth_range"]}
        from imloc.maps.depth.covisibility import DISTANCE_FACTOR, ViewIndex

        t = time.perf_counter()
        ViewIndex(centers, np.array([R[2] for R, _ in poses]), DISTANCE_FACTOR * conf["depth_range"][1],
                  np.cos(np.radians(70.0)))
        row["index_build_s"] = time.perf_counter() - t  # part of every index run below
        for method in ("index", "exact") if n <= 10_000 else ("index",):  # the scan at 100K: hours
            full = n <= 1000 or (method == "index" and n <= 10_000)
            targets = None if full else list(np.linspace(0, n - 1, sample).round().astype(int))
            t = time.perf_counter()
            sel = covisible_images(cams, poses, {**conf, "method": method}, targets=targets)
            s = time.perf_counter() - t
            projected = s
            if not full:  # setup (arrays, grid: once) + per target x n; per target from a second, doubled sample
                more = list(np.linspace(0, n - 1, 2 * sample).round().astype(int))
                t = time.perf_counter()
                covisible_images(cams, poses, {**conf, "method": method}, targets=more)
                per_target = max(0.0, (time.perf_counter() - t - s) / (len(more) - len(targets)))
                projected = max(0.0, s - per_target * len(targets)) + per_target * n
            row[method] = {"seconds": projected, "projected": not full,
                           "targets_timed": n if full else sample,
                           "mean_selected": float(np.mean([len(v) for v in sel.values()]))}
            if not full:
                row[method]["seconds_timed"] = s
                row[method]["per_target_s"] = per_target
            row[method]["lists"] = sel
        if "exact" not in row:
            row["index"].pop("lists")
            rows.append(row)
            continue
        a, b = row["index"].pop("lists"), row["exact"].pop("lists")
        shared = [i for i in b if i in a]  # the exact scan's targets (a sample at large N)
        row["identical_lists_fraction"] = float(np.mean([a[i] == b[i] for i in shared]))
        row["selected_overlap"] = float(sum(len(set(a[i]) & set(b[i])) for i in shared)
                                        / max(1, sum(len(b[i]) for i in shared)))
        rows.append(row)
    return rows


def measure_tiles(path: Path, out: Path, size: float, n: int, spacing: float) -> dict:
    from imloc.maps.tiles import tile_map
    from imloc.runtime.tiles import TileSet

    t = time.perf_counter()
    index = tile_map(path, out, size, "xy")
    tile_s = time.perf_counter() - t
    side = np.sqrt(n) * spacing
    prior = (side / 2 + 3.0, side / 2 - 7.0, 1.5)
    t = time.perf_counter()
    tiles = TileSet(index, {"max_open": 8})
    open_s = time.perf_counter() - t
    res = {"tile_size_m": size, "tiles": len(tiles.tiles), "tile_s": tile_s, "index_open_s": open_s}
    for radius in (50.0, 150.0):
        t = time.perf_counter()
        rows, desc = tiles.prior_candidates(SET, prior, radius)
        cold = time.perf_counter() - t
        t = time.perf_counter()
        tiles.prior_candidates(SET, prior, radius)
        warm = time.perf_counter() - t
        res[f"prior_{radius:g}m"] = {"candidates": int(len(rows)), "tiles_opened": len(tiles.opened_tiles),
                                     "bytes_opened": tiles.opened_bytes, "cold_s": cold, "warm_s": warm}
    res["total_bytes"] = sum(t["bytes"] for t in tiles.tiles)
    tiles.close()
    return res


def run(args: argparse.Namespace) -> int:
    from imloc.runtime import search

    work_ctx = tempfile.TemporaryDirectory(prefix="imloc-scale-") if args.workdir is None else None
    work = Path(args.workdir or work_ctx.name)
    work.mkdir(parents=True, exist_ok=True)
    try:
        result = {"num_images": args.images, "cpus": os.cpu_count(), "load_average": list(os.getloadavg()),
                  "descriptor_dim": DIM, "spacing_m": args.spacing}
        skip = set(args.skip.split(","))
        sizes = sorted({int(s) for s in args.open_sizes.split(",") if s} | {args.images})
        opens = {}
        for n in sizes if "pack" not in skip else []:
            path = work / f"synthetic-{n}.imloc"
            packed = pack_synthetic(path, n, args.spacing)
            opens[str(n)] = {**measure_open(path), "file_bytes": packed["file_bytes"]}
            if n == args.images:
                result["pack"] = packed
            print(f"bench scale: {n} images packed in {packed['seconds']:.1f} s, opened in "
                  f"{opens[str(n)]['open_s'] * 1e3:.1f} ms", file=sys.stderr)
        main = work / f"synthetic-{args.images}.imloc"
        if "pack" not in skip:
            result["open"] = opens
            result["open_s"] = opens[str(args.images)]["open_s"]
            result["open_rss_bytes"] = opens[str(args.images)]["open_rss_bytes"]
            result["file_bytes"] = result["pack"]["file_bytes"]
        else:  # retrieval and tiles need the map
            skip |= {"retrieval", "tiles"}
        if "retrieval" not in skip:
            backends = [b for b in args.backends.split(",") if b]
            retrieval = measure_retrieval(main, args.images, args.spacing, args.queries, backends)
            result["retrieval"] = retrieval
            chosen = next((b for b in backends if "top10_s" in retrieval.get(b, {})),
                          search.available_backend("auto"))
            result["retrieval_top10_s"] = {"exact": retrieval["exact"]["top10_s"],
                                           "index": retrieval.get(chosen, {}).get("top10_s")}
            result["index_backend"] = chosen
            result["index_recall_at_10"] = retrieval.get(chosen, {}).get("recall_at_10")
            print("bench scale: retrieval done", file=sys.stderr)
        if "tiles" not in skip:
            result["tiles"] = measure_tiles(main, work / "tiles", args.tile_size, args.images, args.spacing)
            print("bench scale: tiles done", file=sys.stderr)
        if "covisibility" not in skip:
            covis = [int(s) for s in args.covis_sizes.split(",") if s]
            result["covisibility"] = measure_covisibility(covis, args.spacing, args.covis_sample)
        result["load_average_end"] = list(os.getloadavg())
    finally:
        if work_ctx is not None:
            work_ctx.cleanup()
    emit_json(result, args.json)
    return 0
