"""`imloc bench map`: map container costs. Opening (time and Python peak memory) for maps of
growing image counts, which should stay flat because only the TOC is read; per-image encode and
decode times and bytes at the full and micro presets, against OpenCV JPEG / PNG in the same run."""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from functools import partial
from pathlib import Path

import numpy as np
from imloc.core.geometry import Camera
from imloc.core.jsonio import emit_json
from imloc.maps import codecs
from imloc.maps.presets import preset
from imloc.maps.writer import EncodedImage, MapWriter
from imloc.runtime.mapfile.codecs import decode_depth, decode_rgb
from imloc.runtime.mapfile.reader import open_map


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="map container: open memory vs image count, codec times", description=__doc__)
    p.add_argument("--sizes", default="100,1000,10000", help="image counts of the synthetic maps to open")
    p.add_argument("--dataset", default=None, help="7-Scenes folder: time the codecs on its frames instead")
    p.add_argument("--frames", type=int, default=5, help="frames to time the codecs on")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON here")
    p.set_defaults(func=run)


def synthetic_frame(seed: int, width: int = 640, height: int = 480) -> tuple[np.ndarray, np.ndarray]:
    """A photo-like image (blurred multi-scale noise) and a smooth depth map with holes."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for sigma in (1, 4, 16):
        img += cv2.GaussianBlur(rng.random((height, width, 3)).astype(np.float32), (0, 0), sigma) * sigma
    img = ((img - img.min()) / np.ptp(img) * 255).astype(np.uint8)
    yy, xx = np.mgrid[0:height, 0:width]
    depth = (1.5 + 0.002 * xx + 0.001 * yy).astype(np.float32)
    depth[:, : width // 3] += 1.0
    depth[rng.random((height, width)) < 0.05] = 0
    return img, depth


def _frames(args) -> list[tuple[np.ndarray, np.ndarray]]:
    if not args.dataset:
        return [synthetic_frame(i) for i in range(args.frames)]
    from imloc.maps.readers import read_dataset

    ds = read_dataset(args.dataset, "7scenes", "s25")
    return [(f.load_image(), f.load_depth()) for f in ds.mapping[: args.frames]]


def _ms(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best * 1e3, out


def codec_costs(frames: list) -> dict:
    import cv2

    out = {}
    for name in ("full", "micro"):
        s = preset(name)
        rows = []
        for img, depth in frames:
            rgb = codecs.resize_rgb(img, s.rgb_size)
            h, w = rgb.shape[:2]
            t_resize, _ = _ms(partial(codecs.resize_rgb, img, s.rgb_size))
            t_enc, blob = _ms(partial(codecs.encode_rgb, rgb, s.quality))
            t_dec, _ = _ms(partial(decode_rgb, blob, w, h))
            bgr = rgb[..., ::-1].copy()
            t_jenc, (_, jpg) = _ms(partial(cv2.imencode, ".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, s.quality]))
            t_jdec, _ = _ms(partial(cv2.imdecode, jpg, cv2.IMREAD_COLOR))
            dw, dh = codecs.stored_size(depth.shape[1], depth.shape[0], s.depth_size)
            t_dres, small = _ms(partial(codecs.resize_depth, depth, dw, dh))
            t_denc, dblob = _ms(partial(codecs.encode_depth, small))
            t_ddec, _ = _ms(partial(decode_depth, dblob, dw, dh))
            codes = codecs.quantize_depth(small)
            png = cv2.imencode(".png", codes, [cv2.IMWRITE_PNG_COMPRESSION, 9])[1]
            rows.append([t_resize, t_enc, t_dec, len(blob), t_jenc, t_jdec, len(jpg),
                         t_dres, t_denc, t_ddec, len(dblob), len(png)])  # fmt: skip
        m = np.mean(rows, axis=0)
        out[name] = {
            "rgb": {"size": [w, h], "quality": s.quality, "resize_ms": m[0], "encode_ms": m[1], "decode_ms": m[2],
                    "bytes": m[3], "opencv_jpeg": {"encode_ms": m[4], "decode_ms": m[5], "bytes": m[6]},
                    "jxl_over_jpeg_bytes": m[3] / m[6], "jxl_over_jpeg_decode_time": m[2] / m[5]},
            "depth": {"size": [dw, dh], "resize_ms": m[7], "encode_ms": m[8], "decode_ms": m[9], "bytes": m[10],
                      "opencv_png_bytes": m[11], "jxl_over_png_bytes": m[10] / m[11]},
        }  # fmt: skip
    return out


def open_costs(sizes: list[int], folder: Path) -> list[dict]:
    """Maps of N tiny images (one shared blob pattern, unique names and poses); open + first access."""
    cam = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))
    rgb = codecs.encode_rgb(np.full((6, 8, 3), 128, np.uint8), 30)
    depth = codecs.encode_depth(np.full((3, 4), 2.0, np.float32))
    rows = []
    for n in sizes:
        path = folder / f"open_{n}.imloc"
        w = MapWriter(path)
        for i in range(n):
            w.add_image(EncodedImage(f"seq/frame-{i:06d}.color.jpg", cam, np.eye(3), np.array([i, 0.0, 0.0]),
                                     rgb, (8, 6), depth, (4, 3)))  # fmt: skip
        w.commit()
        tracemalloc.start()
        t = time.perf_counter()
        m = open_map(path)
        t_open = time.perf_counter() - t
        peak_open = tracemalloc.get_traced_memory()[1]
        t = time.perf_counter()
        m.rgb(n // 2)
        m.depth(n // 2)
        t_first = time.perf_counter() - t
        tracemalloc.stop()
        m.close()
        rows.append({"num_images": n, "file_bytes": path.stat().st_size, "open_ms": t_open * 1e3,
                     "open_peak_python_bytes": peak_open, "first_decode_ms": t_first * 1e3})  # fmt: skip
        path.unlink()
    return rows


def run(args: argparse.Namespace) -> int:
    sizes = [int(s) for s in args.sizes.split(",") if s]
    with tempfile.TemporaryDirectory() as tmp:
        opens = open_costs(sizes, Path(tmp))
    result = {
        "benchmark": "map",
        "open": opens,
        "open_peak_growth": opens[-1]["open_peak_python_bytes"] / max(opens[0]["open_peak_python_bytes"], 1),
        "codecs": codec_costs(_frames(args)),
        "frames": "7scenes s25" if args.dataset else "synthetic 640x480",
    }
    emit_json(result, args.json)
    return 0
