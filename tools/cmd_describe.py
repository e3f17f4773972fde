"""`imloc describe MAP --models DIR [--retrieval NAME]`: compute the map images' global descriptors with a
retrieval model and store them as a named set in the map, in place and atomically, without repacking
(so a retrieval model can be added to or swapped in an existing map)."""

from __future__ import annotations

import argparse
from pathlib import Path

from imloc.core.errors import InputError
from imloc.tools.outputs import claim


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("describe", help="add global descriptors to an existing map", description=__doc__)
    p.add_argument("map", help="map file (*.imloc), edited in place")
    p.add_argument("--models", required=True, help="models folder with models/manifest.json")
    p.add_argument("--retrieval", default=None, help="retrieval model name (default: the manifest's default)")
    p.add_argument("--device", default="auto", help="execution provider: auto, cpu, cuda, ...")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from imloc.maps.describe import describe_map
    from imloc.runtime.sessions import select_providers

    if not Path(args.map).is_file():
        raise InputError(f"map file {args.map} not found")
    # in place: one editor at a time; a file that is not a map fails to open (and is left alone)
    with claim([(args.map, "map", "map")], folders=[("models folder", args.models)], force=True):
        name = describe_map(args.map, args.models, name=args.retrieval, progress=not args.quiet,
                            providers=select_providers(args.device))
    print(f"stored descriptor set {name!r} in {args.map}")
    return 0
