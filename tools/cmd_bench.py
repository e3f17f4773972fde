"""`imloc bench WHAT`: speed, memory and accuracy measurements as JSON. Each benchmark lives in
`imloc.tools.bench_<what>` with `register(subparsers)`, like the top-level commands."""

from __future__ import annotations

import argparse
import importlib

BENCH_MODULES = [
    "imloc.tools.bench_ransac",
    "imloc.tools.bench_export",
    "imloc.tools.bench_map",
    "imloc.tools.bench_runtime",
    "imloc.tools.bench_depth",
    "imloc.tools.bench_accuracy",
    "imloc.tools.bench_ablation",
    "imloc.tools.bench_retrieval",
]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON output)", description=__doc__)
    bench_sub = p.add_subparsers(dest="bench", metavar="WHAT")
    bench_sub.required = True
    for name in BENCH_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(bench_sub)
