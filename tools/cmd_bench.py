"""`imloc bench WHAT`: speed, memory and accuracy measurements as JSON. Each benchmark lives in
`imloc.tools.bench_<what>` with `register(subparsers)`, like the top-level commands."""

from __future__ import annotations

import argparse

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

# In the order `imloc bench --help` lists them.
BENCHMARKS = [bench_ransac, bench_export, bench_map, bench_runtime, bench_depth, bench_accuracy, bench_ablation,
              bench_retrieval, bench_scale, bench_footprint, bench_build]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON output)", description=__doc__)
    bench_sub = p.add_subparsers(dest="bench", metavar="WHAT")
    bench_sub.required = True
    for module in BENCHMARKS:
        module.register(bench_sub)
