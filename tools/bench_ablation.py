"""`imloc bench ablation DATASET --format F --split S`: one change at a time to the product's localization, on
cached matches, averaged over RANSAC seeds and compared query by query.

Each query is matched once per matching setting (the Localizer's own retrieval and matcher on the
`--depth-base` map of the preset, from `imloc bench accuracy`'s WORK/maps); every variant then re-runs lifting
and LO-RANSAC with its own depth source and options over `--seeds` seeds. Variants: `NAME=JSON`, where JSON
is a Localizer config (`{"ransac": {"max_reproj_error": 6.0}}`) plus an optional `"depth"`: `sensor`,
`triangulate` or `fused` (the preset's map with that depth, which must exist), or `"map": FILE`, any map packed
from the same frames (e.g. `imloc pack --depth-range fixed` or `--depth-bits 16`). Matches are cached per stored
RGB setting: maps that share their RGB share them; a variant map with other RGB settings is matched anew.
The first variant is the reference: for each other one the paired per-query difference of seed-averaged errors
is reported (median, and how many queries it improves). False accepts: poses the verdict accepts with an error above
5x the set's loosest recall threshold, averaged over seeds. A variant that sets retrieval options is matched with
them (cached per matching, retrieval and RGB setting). Medians of a few dozen queries move with the RANSAC seed
alone (docs/RESULTS.md), hence the seeds and the pairing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from imloc.core.errors import InputError

DEPTHS = ("sensor", "triangulate", "fused")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ablation", help="one change at a time on cached matches, over RANSAC seeds, paired",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("--format", default="auto")
    p.add_argument("--split", default=None)
    p.add_argument("--preset", default="full", help="maps WORK/maps/<dataset>-<split>-<preset>-<depth>.imloc")
    p.add_argument("--depth-base", default="sensor", choices=DEPTHS, help="map the matches are computed on")
    p.add_argument("--variants", nargs="+", required=True, metavar="NAME=JSON",
                   help='e.g. default={} fused=\'{"depth": "fused"}\' 6px=\'{"ransac": {"max_reproj_error": 6.0}}\'')
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--topk", type=int, default=5)
    p.add_argument("--work", type=Path, default=Path("out/bench-accuracy"))
    p.add_argument("--models", type=Path, default=None, help="default WORK/models")
    p.add_argument("--json", default=None, metavar="FILE")
    p.set_defaults(func=run)


def parse_variants(items: list[str]) -> list[tuple[str, dict]]:
    out = []
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise InputError(f"variant {item!r}: write NAME=JSON, e.g. 6px='{{\"ransac\": {{...}}}}'")
        try:
            conf = json.loads(text or "{}")
        except json.JSONDecodeError as e:
            raise InputError(f"variant {name}: not JSON ({e.msg})") from None
        if not isinstance(conf, dict):
            raise InputError(f"variant {name}: JSON must be an object, got {text!r}")
        if not isinstance(conf.get("map", ""), str):
            raise InputError(f"variant {name}: map must be a file path")
        if conf.get("depth", "sensor") not in DEPTHS:
            raise InputError(f"variant {name}: depth must be one of {', '.join(DEPTHS)}, got {conf['depth']!r}")
        out.append((name, conf))
    if len({n for n, _ in out}) != len(out):
        raise InputError("variant names must be unique")
    return out


def rgb_settings(path: Path) -> list:
    """What a map's stored RGB depends on (matches computed on one map hold for another with the same)."""
    from imloc.runtime.mapfile.reader import open_map

    with open_map(path) as m:
        st = m.settings
        return [st.get("rgb_size"), st.get("quality"), st.get("stride"), m.num_images]


def match_queries(loc, queries: list) -> tuple[dict, list[float]]:
    """({query name: (`stages.MapMatches`, prepared query camera)} with the Localizer's retrieval and matcher, and
    the seconds of query extraction + matching per query, map features cached as on a running device)."""
    from imloc.runtime.result import StageTimer

    out, seconds = {}, []
    loc.warm_up()
    for q in queries:
        image, camera = loc.prepare(q.load_image(), q.camera)
        timer = StageTimer()
        out[q.name] = (loc.match(image, [i for i, _ in loc.retrieve(image)], timer), camera)
        seconds.append(timer.times["matching"])
    return out, seconds


def localize_cached(loc, matches: dict, queries: list) -> dict:
    """{query name: (R, t)} for the queries the Localizer's verdict accepts, from cached matches lifted through this
    Localizer's map (the variant's depth)."""
    poses = {}
    for q in queries:
        found, camera = matches[q.name]
        lifted = loc.lift(found)
        if loc.too_few(len(lifted)):
            continue
        pose = loc.estimate(lifted, camera)
        if loc.judge(pose, lifted, camera)[0] == "ok":
            poses[q.name] = (pose.R, pose.t)
    return poses


def run(args: argparse.Namespace) -> int:
    from imloc.core.jsonio import emit_json
    from imloc.maps.readers import read_dataset
    from imloc.runtime.localizer import Localizer
    from imloc.runtime.mapfile.format import depth_source
    from imloc.runtime.mapfile.reader import open_map
    from imloc.tools.evaluation.metrics import compute_errors, summarize
    from tqdm import tqdm

    if args.seeds < 1:
        raise InputError(f"--seeds must be at least 1, got {args.seeds}")
    variants = parse_variants(args.variants)
    dataset = read_dataset(args.dataset, args.format, args.split)
    queries = [q for q in dataset.queries if q.has_pose]
    if not queries:
        raise InputError(f"{args.dataset} split {args.split!r} has no queries with ground-truth poses")
    models = args.models or args.work / "models"
    tag = f"{dataset.name}-{args.split or 'all'}-{args.preset}"

    def map_path(depth: str) -> Path:
        path = args.work / "maps" / f"{tag}-{depth}.imloc"
        if not path.is_file():
            suffix = {"sensor": "", "triangulate": "_tri", "fused": "_fused"}[depth]
            raise InputError(f"{path} is missing: run `imloc bench accuracy ... --methods {args.preset}{suffix}` first")
        return path

    gt = [(q.name, q.R, q.t) for q in queries]
    cached: dict[str, dict] = {}
    match_seconds: dict[str, list[float]] = {}
    rows, reference = [], None
    for name, conf in tqdm(variants, desc="variants", unit="variant"):
        conf = dict(conf)
        depth = conf.pop("depth", "sensor")
        given = conf.pop("map", None)
        variant_map = Path(given) if given else map_path(depth)
        if not variant_map.is_file():
            raise InputError(f"variant {name}: map {variant_map} does not exist")
        if given:  # report the depth the variant map holds, not the unused "depth" key
            with open_map(variant_map) as m:
                depth = depth_source(m.meta)
        base = {"device": "cpu", "retrieval": {"topk": args.topk}}
        # matches hold for every map with the same stored RGB: a variant map with other RGB settings is matched anew
        rgb = rgb_settings(variant_map)
        base_map = map_path(args.depth_base)
        # retrieval options change which map images are matched: a variant that sets them is matched with them
        retrieval = {**base["retrieval"], **conf.get("retrieval", {})}
        key = json.dumps([conf.get("matching", {}), retrieval, rgb], sort_keys=True)
        if key not in cached:
            t0 = time.perf_counter()
            source = base_map if rgb_settings(base_map) == rgb else variant_map
            loc = Localizer(source, models, {**base, "matching": conf.get("matching", {}), "retrieval": retrieval})
            cached[key], match_seconds[key] = match_queries(loc, queries)
            print(f"matched {len(queries)} queries ({key}) in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        per_seed = []
        for seed in range(args.seeds):
            loc = Localizer(variant_map, models, {**base, **conf, "seed": seed})
            errors = compute_errors(localize_cached(loc, cached[key], queries), gt)
            per_seed.append((errors, summarize(errors, dataset.recall_thresholds or [(0.05, 5.0)])))
        row = {"name": name, "depth": depth, "map": str(variant_map), "map_bytes": variant_map.stat().st_size,
               "config": conf, **seed_averages(per_seed),
               "match_s": float(np.median(match_seconds[key]))}  # query extraction + matching, median per query
        trans, rot = np.array(row["per_query_trans_m"]), np.array(row["per_query_rot_deg"])
        if reference is None:
            reference = (trans, rot)
        else:
            row["paired_median_dtrans_m"] = float(np.median(trans - reference[0]))
            row["paired_median_drot_deg"] = float(np.median(rot - reference[1]))
            row["queries_better"] = int(np.sum(trans < reference[0]))
        rows.append(row)
        tqdm.write(format_row(row, len(queries)), file=sys.stderr)
    emit_json({"benchmark": "ablation", "dataset": dataset.name, "split": args.split, "preset": args.preset,
               "depth_base": args.depth_base, "seeds": args.seeds, "topk": args.topk, "num_queries": len(queries),
               "query_names": [q.name for q in queries], "variants": rows}, args.json)
    return 0


def seed_averages(per_seed: list) -> dict:
    """A variant's figures from its seeds' (errors, summary): seed-averaged medians (null when a seed localized fewer
    than half of the queries, so has no median), recall, and per-query errors averaged over seeds (a miss: 1 m,
    180 deg), which the pairing compares."""
    trans = np.mean([np.minimum(e.trans_m, 1.0) for e, _ in per_seed], axis=0)
    rot = np.mean([np.minimum(e.rot_deg, 180.0) for e, _ in per_seed], axis=0)
    medians, rot_medians = [s["median_trans_m"] for _, s in per_seed], [s["median_rot_deg"] for _, s in per_seed]
    has_median = all(m is not None for m in medians + rot_medians)
    return {"median_trans_m": float(np.mean(medians)) if has_median else None,
            "median_trans_m_sd": float(np.std(medians)) if has_median else None,
            "median_rot_deg": float(np.mean(rot_medians)) if has_median else None,
            "recall": float(np.mean([next(iter(s["recall"].values())) for _, s in per_seed])),
            "false_accepts": float(np.mean([s["false_accepts"] for _, s in per_seed])),
            "per_query_trans_m": trans.tolist(), "per_query_rot_deg": rot.tolist()}


def format_row(row: dict, n: int) -> str:
    if row["median_trans_m"] is None:
        s = f"{row['name']:<24} no median (a seed localized fewer than half of the queries) recall {row['recall']:.3f}"
    else:
        s = (f"{row['name']:<24} {100 * row['median_trans_m']:6.2f} +- {100 * row['median_trans_m_sd']:.2f} cm "
             f"{row['median_rot_deg']:5.2f} deg recall {row['recall']:.3f}")
    s += f" false ok {row['false_accepts']:.1f}"
    if "queries_better" in row:
        s += (f" | paired {100 * row['paired_median_dtrans_m']:+.3f} cm {row['paired_median_drot_deg']:+.3f} deg, "
              f"better on {row['queries_better']}/{n}")
    return s
