"""`imloc eval RESULTS PATH --format F [--split S]`: pose errors of a results file against a dataset's
query ground truth: median translation (m) / rotation (deg) errors and recall at thresholds.

Queries missing from the results count as failures (infinite error). Result names must be query
names of the dataset (or a query's image path relative to the dataset folder)."""

from __future__ import annotations

import argparse
from pathlib import Path

from imloc.core.errors import DatasetError, InputError
from imloc.core.jsonio import emit_json
from imloc.maps.readers import Dataset, read_dataset
from imloc.maps.readers.protocols import PROTOCOLS
from imloc.tools.common import DATASET_FORMATS
from imloc.tools.evaluation.metrics import PoseErrors, compute_errors, parse_thresholds, summarize
from imloc.tools.evaluation.results import read_results
from imloc.tools.outputs import add_force_argument, claim, dataset_paths


def add_dataset_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", default="auto", choices=DATASET_FORMATS, help="dataset format (default: auto)")
    p.add_argument("--split", default=None, help="split name or query-list file, as the format defines")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="pose errors and recall of a results file", description=__doc__)
    p.add_argument("results", type=Path, help="hloc-style results: name qw qx qy qz tx ty tz")
    p.add_argument("dataset", type=Path, help="dataset folder (or list file)")
    add_dataset_arguments(p)
    p.add_argument(
        "--thresholds",
        nargs="+",
        default=None,
        metavar="M,DEG",
        help="recall thresholds 'metres,degrees' (default: the dataset's protocol)",
    )
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default=None, help="use a benchmark's thresholds")
    p.add_argument("--json", nargs="?", const="", default=None, metavar="FILE", help="print JSON (and write FILE)")
    add_force_argument(p)
    p.set_defaults(func=run)


def ground_truth(dataset: Dataset) -> list:
    if not dataset.queries:
        raise DatasetError(f"dataset {dataset.name} has no queries (pass --split?)")
    unposed = [q.name for q in dataset.queries if not q.has_pose]
    if unposed:
        raise DatasetError(f"{len(unposed)} queries have no ground-truth pose (first: {unposed[0]}); cannot evaluate")
    return [(q.name, q.R, q.t) for q in dataset.queries]


def evaluate_file(results_path: Path, dataset: Dataset) -> PoseErrors:
    """Errors of every query of `dataset` for one results file (unknown names are an InputError)."""
    truth = ground_truth(dataset)
    results = read_results(results_path)
    aliases = {}
    for q in dataset.queries:
        aliases[q.name] = q.name
        try:
            aliases.setdefault(str(q.image_path.relative_to(dataset.root)), q.name)
        except ValueError:
            pass
    estimates = {}
    for name, pose in results.items():
        if name not in aliases:
            raise InputError(
                f"{results_path.name} line {results.line_of[name]}: {name} is not a query of {dataset.name}"
            )
        if aliases[name] in estimates:
            raise InputError(f"{results_path.name} line {results.line_of[name]}: query {aliases[name]} given twice")
        estimates[aliases[name]] = pose
    return compute_errors(estimates, truth)


def thresholds_from_args(args: argparse.Namespace, dataset: Dataset) -> list[tuple[float, float]]:
    if args.thresholds:
        return [parse_thresholds(t) for t in args.thresholds]
    if args.protocol:
        return list(PROTOCOLS[args.protocol])
    return list(dataset.recall_thresholds)


def run(args: argparse.Namespace) -> int:
    dataset = read_dataset(args.dataset, args.format, args.split)
    thresholds = thresholds_from_args(args, dataset)
    errors = evaluate_file(args.results, dataset)
    summary = summarize(errors, thresholds)
    report = {
        **summary,
        "results": str(args.results),
        "dataset": str(dataset.root),
        "format": dataset.format,
        "split": args.split,
        "thresholds": [list(t) for t in thresholds],
    }
    if args.json is not None:
        inputs, folders = dataset_paths(dataset, args.dataset)
        with claim([(args.json or None, "json", "--json")], [("results file", args.results), *inputs], folders,
                   args.force):
            emit_json(report, args.json or None)
        return 0

    def fmt(v, unit):
        return "inf (more than half missing)" if v is None else f"{v:.4g} {unit}"

    print(f"{args.results}: {summary['num_queries']} queries, {summary['num_missing']} missing")
    print(f"median error: {fmt(summary['median_trans_m'], 'm')}, {fmt(summary['median_rot_deg'], 'deg')}")
    for key, value in summary["recall"].items():
        print(f"recall {key}: {100 * value:.1f} %")
    return 0
