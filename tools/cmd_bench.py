"""`imloc bench WHAT`: speed, memory and accuracy measurements as JSON. Each benchmark lives in
`imloc.tools.bench_<what>` with `register(subparsers)`, like the top-level commands."""

from __future__ import annotations

import argparse
from pathlib import Path

from imloc.tools import (
    bench_ablation,
    bench_accuracy,
    bench_build,
    bench_depth,
    bench_export,
    bench_footprint,
    bench_map,
    bench_ransac,
    bench_retrieval,
    bench_runtime,
    bench_scale,
)
from imloc.tools.common import check_limit
from imloc.tools.outputs import add_force_argument, claim

# In the order `imloc bench --help` lists them.
BENCHMARKS = [bench_ransac, bench_export, bench_map, bench_runtime, bench_depth, bench_accuracy, bench_ablation,
              bench_retrieval, bench_scale, bench_footprint, bench_build]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON output)", description=__doc__)
    bench_sub = p.add_subparsers(dest="bench", metavar="WHAT")
    bench_sub.required = True
    for module in BENCHMARKS:
        module.register(bench_sub)
    for parser in bench_sub.choices.values():
        if any(a.dest == "json" for a in parser._actions):
            add_force_argument(parser)
        parser.set_defaults(func=_checked(parser.get_default("func")))


def _checked(func):
    """A benchmark's `func` that checks --limit and claims its --json FILE before measuring (not after an hour of
    it); the inputs are the files its arguments name."""
    def run(args: argparse.Namespace):
        check_limit(getattr(args, "limit", None))
        if not getattr(args, "json", None):
            return func(args)
        inputs = [(k.replace("_", "-"), v) for k, v in vars(args).items()
                  if k != "json" and isinstance(v, (str, Path)) and Path(v).is_file()]
        folders = [("models folder", args.models)] if getattr(args, "models", None) else []
        with claim([(args.json, "json", "--json")], inputs, folders, args.force):
            return func(args)

    return run
