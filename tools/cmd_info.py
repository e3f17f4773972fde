"""`imloc info MAP`: what a map holds: image count, bytes by kind, resolutions, preset."""

from __future__ import annotations

import argparse

import numpy as np
from imloc.core.jsonio import emit_json
from imloc.maps.presets import format_size
from imloc.runtime.mapfile.format import FORMAT_VERSION
from imloc.runtime.mapfile.reader import open_map


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise a map file", description=__doc__)
    p.add_argument("map", help="a .imloc map file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--verify", action="store_true", help="also check every blob's checksum and decode it")
    p.set_defaults(func=run)


def map_info(path: str, verify: bool = False) -> dict:
    """The summary `imloc info --json` prints; bytes' parts add up to `total` (the file size)."""
    with open_map(path) as reader:
        if verify:
            reader.verify(decode=True)
        r = reader.records
        counts = reader.byte_counts()
        n = reader.num_images
        depth = r[r["has_depth"] == 1]
        return {
            "path": str(path),
            "format_version": FORMAT_VERSION,
            "num_images": n,
            "bytes": counts,
            "bytes_per_image": {k: (v / n if n else 0.0) for k, v in counts.items()},
            "preset": reader.preset,
            "settings": reader.settings,
            "created": reader.meta["created"],
            "resolutions": {
                "rgb": _size_counts(r["rgb_width"], r["rgb_height"]),
                "depth": _size_counts(depth["depth_width"], depth["depth_height"]),
            },
            "images_with_depth": int(len(depth)),
            "depth_bits": sorted({int(b) for b in depth["depth_bits"]}),
            "descriptor_sets": {
                name: {"dim": reader.meta["descriptor_sets"][name]["dim"], "info": reader.descriptor_info(name)}
                for name in reader.descriptor_sets
            },
            "verified": bool(verify),
        }


def _size_counts(w: np.ndarray, h: np.ndarray) -> list[dict]:
    if len(w) == 0:
        return []
    sizes, counts = np.unique(np.stack([w, h], 1), axis=0, return_counts=True)
    return [{"size": [int(a), int(b)], "count": int(c)} for (a, b), c in zip(sizes, counts)]


def run(args: argparse.Namespace) -> int:
    info = map_info(args.map, verify=args.verify)
    if args.json:
        emit_json(info)
        return 0
    b, n = info["bytes"], info["num_images"]
    print(f"{info['path']}: {n} images, {format_size(b['total'])}, preset {info['preset']}")
    for kind in ("rgb", "depth", "descriptors", "metadata"):
        per = f" ({format_size(int(b[kind] / n))} per image)" if n else ""
        print(f"  {kind:12s}{format_size(b[kind]):>12s}{per}")
    for kind, sizes in info["resolutions"].items():
        text = ", ".join(f"{s['size'][0]}x{s['size'][1]} ({s['count']})" for s in sizes) or "none"
        print(f"  {kind} sizes: {text}")
    if info["descriptor_sets"]:
        print("  descriptor sets: " + ", ".join(f"{k} ({v['dim']}-D)" for k, v in info["descriptor_sets"].items()))
    if info["verified"]:
        print("  all checksums verified, all blobs decode")
    return 0
