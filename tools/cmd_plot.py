"""`imloc plot WHAT`: figures as PNG (matplotlib, Agg backend).

`imloc plot cdf RESULTS... --dataset PATH [--format F] [--split S] --out cdf.png`: cumulative
translation and rotation error curves of one or several results files against a dataset's
queries. Missing queries never count as localized, so a curve tops out at the localized fraction.
Further plot kinds live in `imloc.tools.plot_<what>` modules with `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_path
from imloc.core.errors import InputError
from imloc.maps.readers import read_dataset
from imloc.tools.cmd_eval import add_dataset_arguments, evaluate_file
from imloc.tools.outputs import add_force_argument, claim, dataset_paths

PLOT_MODULES: list[str] = ["imloc.tools.plot_sweep"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="figures (PNG)", description=__doc__)
    plot_sub = p.add_subparsers(dest="plot", metavar="WHAT")
    plot_sub.required = True
    c = plot_sub.add_parser("cdf", help="cumulative pose-error curves of results files", description=__doc__)
    c.add_argument("results", nargs="+", type=Path, help="hloc-style results files")
    c.add_argument("--dataset", type=Path, required=True, help="dataset folder (or list file)")
    add_dataset_arguments(c)
    c.add_argument("--labels", nargs="+", default=None, help="one legend label per results file (default: file stem)")
    c.add_argument("--max-trans", type=float, default=None, help="x range of the translation plot, metres")
    c.add_argument("--max-rot", type=float, default=None, help="x range of the rotation plot, degrees")
    c.add_argument("--out", type=Path, required=True, help="output PNG")
    add_force_argument(c)
    c.set_defaults(func=run_cdf)
    for name in PLOT_MODULES:
        importlib.import_module(name).register(plot_sub)


def _cdf(values: np.ndarray, total: int) -> tuple[np.ndarray, np.ndarray]:
    """Step curve of the fraction of `total` queries with error <= x (infinite errors never count)."""
    finite = np.sort(values[np.isfinite(values)])
    x = np.r_[0.0, np.repeat(finite, 2)]
    y = np.r_[0.0, 0.0, np.repeat(np.arange(1, len(finite) + 1) / total, 2)[:-1]] if len(finite) else np.zeros(1)
    return x, y


def error_axes(ax_t, ax_r, max_t: float, max_r: float, thresholds: list[tuple[float, float]]) -> None:
    """The two error-CDF axes (translation, rotation): limits, a dashed line at each recall threshold, labels."""
    for ax, limit, index, unit in ((ax_t, max_t, 0, "translation error (m)"), (ax_r, max_r, 1, "rotation error (deg)")):
        for th in sorted({t[index] for t in thresholds}):
            if th <= limit:
                ax.axvline(th, color="0.6", linestyle="--", linewidth=0.8)
        ax.set_xlim(0, limit)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of queries")
        ax.grid(alpha=0.3)


def _x_limit(curves: list[np.ndarray], given: float | None, threshold: float) -> float:
    if given is not None:
        if not given > 0:
            raise InputError(f"plot range must be positive, got {given}")
        return given
    finite = np.concatenate([c[np.isfinite(c)] for c in curves]) if curves else np.zeros(0)
    # show most queries but not the far outliers; never less than the protocol's threshold
    high = float(np.percentile(finite, 90)) * 1.2 if len(finite) else threshold
    return max(high, threshold * 1.5)


def run_cdf(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = args.labels or [p.stem for p in args.results]
    if len(labels) != len(args.results):
        raise InputError(f"--labels gives {len(labels)} labels for {len(args.results)} results files")
    dataset = read_dataset(args.dataset, args.format, args.split)
    inputs, folders = dataset_paths(dataset, args.dataset)
    with claim([(args.out, "png", "--out")], [*(("results file", p) for p in args.results), *inputs], folders,
               args.force):
        return plot_cdf(args, dataset, labels, plt)


def plot_cdf(args: argparse.Namespace, dataset, labels: list[str], plt) -> int:
    errors = [evaluate_file(path, dataset) for path in args.results]
    thresholds = dataset.recall_thresholds or [(0.05, 5.0)]
    max_t = _x_limit([e.trans_m for e in errors], args.max_trans, max(t for t, _ in thresholds[:1]))
    max_r = _x_limit([e.rot_deg for e in errors], args.max_rot, max(r for _, r in thresholds[:1]))

    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for err, label in zip(errors, labels):
        n = len(err.names)
        median_t, median_r = np.median(err.trans_m), np.median(err.rot_deg)
        text = f"{label} (median {100 * median_t:.1f} cm, {median_r:.2f}°" if np.isfinite(median_t) else f"{label} ("
        text += f", {int(err.missing.sum())}/{n} missing)" if err.missing.any() else ")"
        ax_t.plot(*_cdf(err.trans_m, n), label=text)
        ax_r.plot(*_cdf(err.rot_deg, n), label=label)
    error_axes(ax_t, ax_r, max_t, max_r, thresholds)
    ax_t.legend(loc="upper left", fontsize=8)
    split = f" {args.split}" if args.split else ""
    fig.suptitle(f"{dataset.name}{split}: {len(dataset.queries)} queries")
    with atomic_path(args.out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0
