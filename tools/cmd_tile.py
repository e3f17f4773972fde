"""`imloc tile MAP --size 100m --out DIR`: split a map into spatial tiles (ordinary .imloc maps) plus an index
(DIR/tiles.json) that `imloc localize` / `Localizer` accept in place of the map; with a position prior only the
tiles its radius touches are opened. Tiles lie on the two world axes along which the cameras spread most
(`--axes auto`, recorded in the index) or the ones given (`--axes xy`)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from imloc.core.errors import InputError
from imloc.core.jsonio import emit_json
from imloc.maps.presets import format_size
from imloc.tools.outputs import add_force_argument, claim


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tile", help="split a map into spatial tiles with an index", description=__doc__)
    p.add_argument("map", help="a .imloc map file")
    p.add_argument("--size", required=True, help="tile side in the map's unit: 100, 100m, 0.5km")
    p.add_argument("--out", required=True, help="folder for the tiles and tiles.json")
    add_force_argument(p)
    p.add_argument("--axes", default="auto", choices=["auto", "xy", "xz", "yz"],
                   help="ground plane: auto = the two axes of largest camera spread (default)")
    p.add_argument("--json", action="store_true", help="print the index as JSON")
    p.set_defaults(func=run)


def parse_length(text: str) -> float:
    """'100', '100m', '0.5km', '250cm' -> metres (the map's unit)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*(km|cm|mm|m)?\s*", str(text), re.IGNORECASE)
    if not m or float(m.group(1)) <= 0:
        raise InputError(f"tile size must be a positive length like 100m or 0.5km, got {text!r}")
    return float(m.group(1)) * {"km": 1000.0, "m": 1.0, "cm": 0.01, "mm": 0.001, None: 1.0}[
        m.group(2).lower() if m.group(2) else None]


def run(args: argparse.Namespace) -> int:
    from imloc.maps.tiles import read_index, tile_map

    size = parse_length(args.size)
    if Path(args.map).resolve().parent.is_relative_to(Path(args.out).resolve()):  # a tile could take its name
        raise InputError(f"--out {args.out} holds the map {args.map}: write the tiles to another folder")
    with claim([(args.out, "tiles", "--out")], [("map", args.map)], force=args.force):
        path = tile_map(args.map, args.out, size, args.axes)
    index = read_index(path)
    if args.json:
        emit_json(index)
        return 0
    total = sum(t["bytes"] for t in index["tiles"])
    print(f"wrote {path}: {len(index['tiles'])} tiles of {index['size']:g} on axes {index['axes']} "
          f"({index['axes_rule']}), {index['num_images']} images, {format_size(total)}")
    return 0
