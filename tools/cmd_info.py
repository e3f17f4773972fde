"""`imloc info MAP`: what a map holds: image count, bytes by kind, resolutions, preset, format version.

Every blob is checked against its checksum (the whole file is read; `--quick` reads only the header and table of
contents, `--verify` also decodes every blob). A blob that fails is named on stderr, in one line, and the exit
status is 1: `imloc localize` skips that image for the queries that retrieve it."""

from __future__ import annotations

import argparse
import sys

import numpy as np
from imloc.core.jsonio import emit_json
from imloc.maps.presets import format_size
from imloc.runtime.mapfile.reader import open_map


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise a map file", description=__doc__)
    p.add_argument("map", help="a .imloc map file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    checks = p.add_mutually_exclusive_group()
    checks.add_argument("--verify", action="store_true", help="also decode every blob (and check the cameras)")
    checks.add_argument("--quick", action="store_true",
                        help="read the header and table of contents only: no blob checksums")
    p.set_defaults(func=run)


def map_info(path: str, verify: bool = False, checksums: bool = True) -> dict:
    """The summary `imloc info --json` prints; bytes' parts add up to `total` (the file size). `blobs`: how many
    were checked and those that fail, by name (None with checksums=False)."""
    with open_map(path) as reader:
        if verify:
            for i in range(reader.num_images):
                reader.image(i)  # cameras and poses
        blobs = None
        if checksums or verify:
            checked, failed = reader.check_blobs(decode=verify)
            blobs = {"checked": checked, "failed": [{"blob": what, "message": why} for what, why in failed]}
        r = reader.records
        counts = reader.byte_counts()
        n = reader.num_images
        depth = r[r["has_depth"] == 1]
        return {
            "path": str(path),
            "format_version": reader.version,  # the file's, not the newest this build writes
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
            "blobs": blobs,
            "verified": bool(verify) and not blobs["failed"],
        }


def _size_counts(w: np.ndarray, h: np.ndarray) -> list[dict]:
    if len(w) == 0:
        return []
    sizes, counts = np.unique(np.stack([w, h], 1), axis=0, return_counts=True)
    return [{"size": [int(a), int(b)], "count": int(c)} for (a, b), c in zip(sizes, counts)]


def run(args: argparse.Namespace) -> int:
    info = map_info(args.map, verify=args.verify, checksums=not args.quick)
    failed = info["blobs"]["failed"] if info["blobs"] else []
    if args.json:
        emit_json(info)
    else:
        print_info(info)
    if failed:
        what = ", ".join(f["blob"] for f in failed[:3]) + (f" and {len(failed) - 3} more" if len(failed) > 3 else "")
        print(f"imloc info: error: {args.map}: {len(failed)} of {info['blobs']['checked']} blobs "
              f"{'fails' if len(failed) == 1 else 'fail'} {'to decode or pass' if args.verify else ''} "
              f"{'its' if len(failed) == 1 else 'their'} checksum: {what}; `imloc localize` skips "
              f"{'that image' if len(failed) == 1 else 'those images'}".replace("  ", " "), file=sys.stderr)
        return 1
    return 0


def print_info(info: dict) -> None:
    b, n = info["bytes"], info["num_images"]
    print(f"{info['path']}: {n} images, {format_size(b['total'])}, preset {info['preset']}, "
          f"format version {info['format_version']}")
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
    elif info["blobs"] and not info["blobs"]["failed"]:
        print(f"  all {info['blobs']['checked']} blob checksums verified")
