"""Map bytes against accuracy per development set: the storage variants against the hloc-style baseline
(docs/RESULTS.md "Storage settings against the targets", docs/results/storage_vs_baseline.png).

usage, from the checkout: python lab/storage_plot.py docs/results/storage OUT.png
(reads the abl_*.json reports of `imloc bench ablation` and baseline.json in the given folder)
x: map bytes; y: the variant's seed-averaged median translation error over the baseline's (the better of its 12 px
and 4 px runs). The boxes are issue #11's targets: full at most 1x the error at 5x fewer bytes, micro 1.5x at 50x.
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SETS = {"synroom": "synthetic room", "templering": "templeRing", "castle": "castle-P30", "mic": "NeRF mic",
        "7s": "7-Scenes s25"}


def variants(folder: Path, set_key: str) -> dict[str, list[tuple[str, float, float]]]:
    """{preset: [(name, bytes, median m)]}, each map once (the base row repeats across runs)."""
    out: dict[str, dict] = {}
    for path in sorted(folder.glob(f"abl_{set_key}_*.json")):
        report = json.loads(path.read_text())
        for row in report["variants"]:
            if not row.get("map_bytes") and not Path(row["map"]).is_file():
                sys.exit(f"{path.name}: variant {row['name']} has no map_bytes and its map {row['map']} is not here "
                         "(run from the folder the sweep ran in)")
            size = row.get("map_bytes") or Path(row["map"]).stat().st_size
            out.setdefault(report["preset"], {})[row["map"]] = (row["name"], size, row["median_trans_m"])
    return {preset: list(rows.values()) for preset, rows in out.items()}


def main(folder: Path, out_png: str) -> None:
    baseline = json.loads((folder / "baseline.json").read_text())
    fig, grid = plt.subplots(2, 3, figsize=(14, 8.5))
    axes = grid.ravel()
    for ax, (key, title) in zip(axes, SETS.items()):
        best = min(baseline[key]["runs"], key=lambda r: r["median_trans_m"])
        ref_m, ref_b = best["median_trans_m"], best["map_bytes"]
        ax.add_patch(plt.Rectangle((1e4, 0), ref_b / 5 - 1e4, 1.0, color="tab:blue", alpha=0.08))
        ax.add_patch(plt.Rectangle((1e4, 0), ref_b / 50 - 1e4, 1.5, color="tab:orange", alpha=0.12))
        ax.scatter([ref_b], [1.0], marker="*", s=160, color="k", zorder=3)
        ax.annotate("hloc", (ref_b, 1.0), textcoords="offset points", xytext=(-12, 8), fontsize=8)
        for preset, colour in (("full", "tab:blue"), ("micro", "tab:orange")):
            for name, size, m in variants(folder, key).get(preset, []):
                if m is None:
                    continue
                base = name == "base"
                ax.scatter([size], [m / ref_m], color=colour, s=60 if base else 25, edgecolor="k" if base else None,
                           zorder=4)
                ax.annotate(f"{preset}" if base else name, (size, m / ref_m), textcoords="offset points",
                            xytext=(4, 3), fontsize=7)
        ax.set_xscale("log")
        ax.set_xlim(5e4, 1e8)
        ax.set_ylim(0, 3.0)
        ax.set_title(f"{title} (hloc {100 * ref_m:.3g} cm)", fontsize=10)
        ax.set_xlabel("map bytes")
        ax.grid(alpha=0.3, which="both")
        ax.set_ylabel("median translation error / hloc's")
    axes[-1].axis("off")
    axes[-1].text(0, 0.5, "big dots: the defaults (full_tri, micro_tri)\nsmall: one storage change each\n"
                  "d280/d140: full depth at 280/140 px\nq75/q60: full RGB quality\n"
                  "m280: micro RGB at 280 px\nq20: micro RGB quality\ns2: micro, every second frame\n\n"
                  "blue box: full target (<= 1x, 5x fewer bytes)\norange box: micro target (<= 1.5x, 50x fewer)",
                  fontsize=10, va="center")
    fig.suptitle("Storage variants of the triangulated maps (3 RANSAC seeds) against the hloc-style baseline",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python lab/storage_plot.py JSON_FOLDER OUT.png")
    main(Path(sys.argv[1]), sys.argv[2])
