"""`imloc plot sweep ABLATION.json... --key matching.max_size --out sweep.png`: one setting swept over several sets.

Each input is an `imloc bench ablation` JSON whose variants set the swept option (a dotted key of the Localizer
config) to different values. One line per input (its dataset and preset): the seed-averaged median translation
error relative to the line's smallest (so sets of any scale share one axis and each line's best value sits at 1),
and the median seconds of query extraction + matching per query. Variants without the key are left out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from imloc.core.atomic import atomic_path
from imloc.core.errors import InputError
from imloc.core.textio import read_text
from imloc.tools.outputs import add_force_argument, claim


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="one option swept on several sets (imloc bench ablation JSONs)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ablations", nargs="+", type=Path, help="imloc bench ablation --json files")
    p.add_argument("--key", required=True, help="dotted config key the variants sweep, e.g. matching.max_size")
    p.add_argument("--xlabel", default=None, help="x axis label (default: the key)")
    p.add_argument("--labels", nargs="+", default=None, help="one legend label per input (default: dataset preset)")
    p.add_argument("--out", type=Path, required=True, help="output PNG")
    add_force_argument(p)
    p.set_defaults(func=run)


def config_value(conf: dict, key: str):
    """The value at dotted `key` in a nested dict, None when absent."""
    for part in key.split("."):
        if not isinstance(conf, dict) or part not in conf:
            return None
        conf = conf[part]
    return conf


def sweep_lines(report: dict, key: str) -> tuple[list[float], list[float | None], list[float]]:
    """(x values, error relative to the line's smallest (None without a median), matching seconds), by x."""
    rows = report.get("variants") or []
    points = sorted(((float(v), r) for r in rows if isinstance(v := config_value(r.get("config", {}), key),
                                                               (int, float))), key=lambda p: p[0])
    medians = [r["median_trans_m"] for _, r in points if r["median_trans_m"] is not None]
    if not medians:
        raise InputError(f"ablation of {report.get('dataset')}: no variant that sets {key} has a median")
    best = min(medians)
    rel = [None if r["median_trans_m"] is None else r["median_trans_m"] / best for _, r in points]
    return [x for x, _ in points], rel, [r.get("match_s") for _, r in points]


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if args.out.suffix.lower() != ".png":
        raise InputError(f"--out must name a .png file, got {args.out}")
    if args.labels is not None and len(args.labels) != len(args.ablations):
        raise InputError(f"--labels gives {len(args.labels)} labels for {len(args.ablations)} inputs")
    with claim([(args.out, "png", "--out")], [("ablation JSON", p) for p in args.ablations], force=args.force):
        return plot_sweep(args, plt)


def plot_sweep(args: argparse.Namespace, plt) -> int:
    fig, (ax_e, ax_t) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, path in enumerate(args.ablations):
        try:
            report = json.loads(read_text(path, "ablation JSON"))
        except ValueError as e:
            raise InputError(f"cannot read ablation JSON {path}: {e}") from None
        xs, rel, secs = sweep_lines(report, args.key)
        if not xs:
            raise InputError(f"{path}: no variant sets {args.key}")
        label = args.labels[k] if args.labels else f"{report.get('dataset')} {report.get('preset', '')}"
        # past the colour cycle (10 colours) the line style changes, so no two lines look alike
        style = {"color": colors[k % len(colors)], "linestyle": ("-", "--", ":")[(k // len(colors)) % 3],
                 "marker": "o"}
        ax_e.plot(xs, [float("nan") if v is None else v for v in rel], label=label, **style)
        ax_t.plot(xs, [float("nan") if v is None else v for v in secs], label=label, **style)
    ax_e.axhline(1.0, color="0.6", linestyle="--", linewidth=0.8)
    ax_e.set_ylabel("median translation error / the line's best")
    ax_t.set_ylabel("query extraction + matching (s, median)")
    for ax in (ax_e, ax_t):
        ax.set_xlabel(args.xlabel or args.key)
        ax.grid(alpha=0.3)
    ax_e.legend(fontsize=7)
    with atomic_path(args.out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0
