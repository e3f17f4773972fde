"""`imloc localize --map MAP --models DIR PATH... [--out results.txt]`: localize query images against a map.

PATH is one of: image files (one's own photos: .jpg, .png, ...), whose intrinsics come from their EXIF (focal
length with the focal-plane resolution, or the 35 mm equivalent focal length); a dataset (folder, or list file)
and its queries (`--format`, `--split`); or the folder the images of an hloc query list are relative to
(`--queries list.txt`, lines `name MODEL width height params...`, COLMAP convention).

`--rigs`: PATH is a rig list or a kapture with `sensors/rigs.txt`; each rig exposure (the cameras of one rig at one
timestamp) is localized as one query (`Localizer.localize_rig`) and the results are per rig, world-to-rig. A rig list
has one line per camera, the lines sharing a RIG name forming one exposure:
    RIG IMAGE MODEL WIDTH HEIGHT PARAMS... QW QX QY QZ TX TY TZ
IMAGE relative to the list's folder, COLMAP camera model and parameters, (q, t) camera_from_rig (x_cam = R(q) x_rig
+ t, as kapture's rigs.txt). `--sequence`: the queries, in the order given (datasets: by name, i.e. time), are one
stream for `Localizer.track` (map images chosen by overlap with the previous pose; global localization when lost);
`--motion FILE` gives the device's relative motion per frame, lines `NAME QW QX QY QZ TX TY TZ` (this frame's camera
from the previous frame's: x_cur = R(q) x_prev + t; a frame without a line is predicted at the previous pose).

A folder that is no dataset (no format detected) and holds image files is a folder of photos: every image file
in it (not in subfolders), in name order, with EXIF intrinsics.

Writes hloc results (`name qw qx qy qz tx ty tz`, world-to-camera) for the localized queries only, to --out
(default: stdout); per-query status, inliers, retrieved images and stage times go to a JSON sidecar
(`OUT.json` or `--status-json`). An output that is an input (the map, a query image, a list), or lies inside the
models folder or the folder of the query images, is refused; an existing file that is not a results file (a
sidecar: not JSON) needs --force; a second run writing the same --out while one runs stops with one line.
Exit status: 0 when every query image was read, localized or not (the summary line counts them); 1 when some
query image is missing, empty, too large, undecodable or has no intrinsics, or a map image that some query
retrieved fails its checksum (each reported on stderr; that image is skipped for the query, the other queries
and images are still used and written; the sidecar names them); 2 for an error that stops the run (bad map,
models, options).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, ImlocError, InputError, MapFormatError
from imloc.core.textio import read_text
from imloc.tools.common import DATASET_FORMATS, check_limit, progress_bar
from imloc.tools.outputs import add_force_argument, claim, image_folders


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("localize", help="localize query images against a map", description=__doc__)
    p.add_argument("path", type=Path, nargs="+", metavar="PATH",
                   help="image files (EXIF intrinsics), a dataset, or the folder --queries images are relative to")
    p.add_argument("--map", required=True, type=Path, help="map file (.imloc)")
    p.add_argument("--models", required=True, type=Path, help="models folder (manifest.json + ONNX graphs)")
    p.add_argument("--out", type=Path, default=None, help="results file to write (default: print the results)")
    add_force_argument(p)
    p.add_argument("--format", default="auto", metavar="|".join(DATASET_FORMATS), help="dataset format (default auto)")
    p.add_argument("--split", default=None, help="dataset split (e.g. s25 for 7-Scenes)")
    p.add_argument("--queries", type=Path, default=None, help="hloc query list 'name MODEL w h params...'")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | tensorrt | openvino | coreml | directml")
    p.add_argument("--topk", type=int, default=None, help="map images retrieved per query (default 5)")
    p.add_argument("--matcher", default=None, help="matching pipeline (default xfeat+mnn)")
    p.add_argument("--threads", type=int, default=0, help="ONNX Runtime threads per session (0: its default)")
    p.add_argument("--workers", type=int, default=1, help="queries localized concurrently (one shared Localizer)")
    p.add_argument("--config", default=None, help="Localizer config as JSON text or a .json file (merged strictly)")
    p.add_argument("--status-json", type=Path, default=None, help="sidecar JSON (default: OUT.json)")
    p.add_argument("--limit", type=int, default=None, help="localize only the first N queries")
    p.add_argument("--warm-up", action="store_true",
                   help="extract every map image's features before the first query (time reported in the sidecar)")
    p.add_argument("--rigs", action="store_true",
                   help="PATH is a rig list or a kapture with sensors/rigs.txt: one pose per rig exposure")
    p.add_argument("--sequence", action="store_true",
                   help="the queries in order are one stream: track from the previous pose, global when lost")
    p.add_argument("--tracking", default=None, help="with --sequence: tracking options (JSON; imloc.runtime.tracking)")
    p.add_argument("--motion", type=Path, default=None,
                   help="with --sequence: relative motion per frame, lines 'NAME QW QX QY QZ TX TY TZ' (e.g. from VIO)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def load_config(text: str | None) -> dict:
    if not text:
        return {}
    path = Path(text)
    raw = read_text(path, "--config file") if path.suffix == ".json" and path.is_file() else text
    try:
        conf = json.loads(raw)
    except ValueError as e:
        raise InputError(f"--config is neither a JSON object nor a readable .json file: {e}") from None
    if not isinstance(conf, dict):
        raise InputError("--config must be a JSON object")
    return conf


def config_from_args(args: argparse.Namespace) -> dict:
    conf = load_config(args.config)
    conf.setdefault("device", args.device)
    conf.setdefault("threads", args.threads)
    if args.topk is not None:
        if args.topk < 1:
            raise InputError(f"--topk must be at least 1, got {args.topk}")
        conf.setdefault("retrieval", {})["topk"] = args.topk
    if args.matcher:
        conf["matcher"] = args.matcher
    return conf


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".jxl")


def photo_folder(path: Path) -> list[Path] | None:
    """The image files of a folder that is no dataset (no format detected), in name order; None otherwise."""
    from imloc.maps.readers import detect_format

    if not path.is_dir():
        return None
    try:
        detect_format(path)
        return None
    except DatasetError:
        pass
    photos = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                    and not p.name.startswith("."))
    return photos or None


def query_jobs(args: argparse.Namespace) -> list[tuple[str, Path, object]]:
    """[(name, image path, Camera or None for EXIF intrinsics)] from image files, a folder of photos, a query list
    or a dataset."""
    paths = list(args.path)
    dataset_options = args.queries is not None or args.format != "auto" or args.split is not None
    if not dataset_options and all(p.suffix.lower() in IMAGE_SUFFIXES for p in paths):
        # a missing file is a bad query (reported, exit status 1), not an error that stops the others
        return [(str(p), p, None) for p in paths]
    photos = photo_folder(paths[0]) if len(paths) == 1 and not dataset_options else None
    if photos:
        return [(p.name, p, None) for p in photos]
    if len(paths) != 1:
        raise InputError(f"give one dataset (folder or list file) or only image files ({', '.join(IMAGE_SUFFIXES)}); "
                         f"got {len(paths)} paths")
    path = paths[0]
    if args.queries is not None:
        from imloc.tools.evaluation.results import read_query_list

        if not path.is_dir():
            raise DatasetError(f"{path} is not a folder (query list images are relative to it)")
        return [(name, path / name, cam) for name, cam in read_query_list(args.queries)]
    from imloc.maps.readers import read_dataset

    dataset = read_dataset(path, args.format, args.split)
    if not dataset.queries:
        raise DatasetError(f"dataset {path} has no queries" + ("" if args.split else " (pass --split?)"))
    return [(q.name, q.image_path, q.camera) for q in dataset.queries]


def read_rig_list(path: Path) -> list[tuple[str, list[tuple[Path, object]], list[np.ndarray]]]:
    """A rig list -> [(rig name, [(image path, Camera)], [rig_from_camera 4x4])] in first-appearance order."""
    from imloc.core.geometry import CAMERA_MODELS
    from imloc.maps.readers.base import camera_from_fields, numbered_fields, rigid_from_qt

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"rig list {path} not found")
    rigs: dict[str, tuple[list, list]] = {}
    for number, fields in numbered_fields(path, "rig list", DatasetError):
        where = f"{path.name} line {number}"
        if len(fields) < 5 or fields[2] not in CAMERA_MODELS:
            raise InputError(f"{where}: expected 'RIG IMAGE MODEL WIDTH HEIGHT PARAMS... QW QX QY QZ TX TY TZ'"
                             + (f"; unknown camera model {fields[2]!r}" if len(fields) >= 5 else ""))
        expected = 5 + len(CAMERA_MODELS[fields[2]]) + 7
        if len(fields) != expected:
            raise InputError(f"{where}: {fields[2]} needs {expected} fields (parameters then 7 pose values), "
                             f"got {len(fields)}")
        camera = camera_from_fields(fields[2], fields[3], fields[4], fields[5:-7], where, InputError)
        try:
            R, t = rigid_from_qt(fields[-7:], f"{where} (camera_from_rig)")
        except ImlocError as e:
            raise InputError(f"{where}: {e}") from None
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R.T, -R.T @ t  # rig_from_camera
        images, calib = rigs.setdefault(fields[0], ([], []))
        images.append((path.parent / fields[1], camera))
        calib.append(T)
    if not rigs:
        raise InputError(f"rig list {path} holds no cameras")
    return [(name, images, calib) for name, (images, calib) in rigs.items()]


def read_motions(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A motion file -> {frame name: (R, t)} current_from_previous camera."""
    from imloc.maps.readers.base import numbered_fields, rigid_from_qt

    if not path.is_file():
        raise InputError(f"motion file {path} not found")
    out = {}
    for number, fields in numbered_fields(path, "motion file", InputError):
        where = f"{path.name} line {number}"
        if len(fields) != 8:
            raise InputError(f"{where}: expected 'NAME QW QX QY QZ TX TY TZ', got {len(fields)} fields")
        try:
            out[fields[0]] = rigid_from_qt(fields[1:], where)
        except ImlocError as e:
            raise InputError(str(e)) from None
    return out


def rig_jobs(args: argparse.Namespace) -> list[tuple[str, list[tuple[Path, object]], list[np.ndarray]]]:
    if len(args.path) != 1:
        raise InputError(f"--rigs takes one rig list or kapture folder, got {len(args.path)} paths")
    path = args.path[0]
    if path.is_dir():
        if args.format not in ("auto", "kapture"):
            raise InputError(f"--rigs reads kapture folders or rig lists, not --format {args.format}")
        from imloc.maps.readers.kapture import read_kapture_rigs

        rigs = read_kapture_rigs(path, args.split)
        if not rigs:
            raise DatasetError(f"kapture {path} has no query records to group into rigs" +
                               ("" if args.split else " (pass --split?)"))
        return [(r.name, [(f.image_path, f.camera) for f in r.frames], r.rig_from_cameras) for r in rigs]
    return read_rig_list(path)


def run_rigs(args: argparse.Namespace) -> int:
    jobs = rig_jobs(args)[: args.limit]
    sidecar, outputs = claim_outputs(args, [p for _, cams, _ in jobs for p, _ in cams])
    with outputs:
        return localize_rigs(args, jobs, sidecar)


def localize_rigs(args: argparse.Namespace, jobs: list, sidecar: Path | None) -> int:
    from imloc.runtime.images import read_query
    from imloc.runtime.localizer import Localizer

    localizer = Localizer(args.map, args.models, config_from_args(args))
    max_pixels = localizer.conf["image"]["max_pixels"]
    results: dict[str, dict] = {}
    counts: Counter = Counter()
    for name, cams, calib in progress_bar(jobs, desc="localize rigs", unit="rig", disable=args.quiet,
                                          file=sys.stderr):
        try:
            loaded = [read_query(p, c, max_pixels, localizer.query_side) for p, c in cams]
            res = localizer.localize_rig([im for im, _ in loaded], [c for _, c in loaded], calib).to_dict()
        except (InputError, MapFormatError) as e:
            res = failed_query(e)
            print(f"imloc localize: rig {name}: {e}", file=sys.stderr)
        res["images"] = [str(p) for p, _ in cams]
        results[name] = res
        counts[res["status"]] += 1
    poses = write_poses(args, results)
    summary = {"num_rigs": len(jobs), "num_localized": len(poses), "num_invalid_input": counts["invalid_input"],
               "num_map_errors": counts[MAP_ERROR], "statuses": dict(counts)}
    write_sidecar(sidecar, {"map": str(args.map), "models": str(args.models), "results": str(args.out or "-"),
                            "config": localizer.conf, "summary": summary, "rigs": results})
    print(f"localized {len(poses)}/{len(jobs)} rigs ({counts['invalid_input']} invalid input"
          + (f", {counts[MAP_ERROR]} with a corrupt map image" if counts[MAP_ERROR] else "")
          + f") -> {args.out or 'stdout'}", file=sys.stdout if args.out else sys.stderr)
    return 1 if counts["invalid_input"] or counts[MAP_ERROR] else 0


def write_poses(args: argparse.Namespace, results: dict[str, dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The localized results' poses, written to --out as hloc results, or printed alone on stdout (pipeable)."""
    from imloc.tools.evaluation.results import format_result_line, write_results

    poses = {n: (np.array(r["R"]), np.array(r["t"])) for n, r in results.items() if r["status"] == "ok"}
    if args.out is not None:
        write_results(args.out, poses)
    else:
        for name, (R, t) in poses.items():
            print(format_result_line(name, R, t))
    return poses


def write_sidecar(sidecar: Path | None, report: dict) -> None:
    from imloc.core.jsonio import emit_json

    if sidecar is not None:
        try:
            emit_json(report, sidecar, echo=False, indent=1)
        except OSError as e:
            raise ImlocError(f"cannot write {sidecar}: {e}") from None


MAP_ERROR = "map_error"  # a map image this query needed could not be read (rigs and streams: the query is lost)


def failed_query(e: ImlocError) -> dict:
    """The sidecar entry of a query that could not be localized at all: a bad query image, or a map image it
    needed is corrupt (the whole-frame paths, rigs and streams, do not skip images)."""
    return {"status": MAP_ERROR if isinstance(e, MapFormatError) else "invalid_input", "message": str(e),
            "R": None, "t": None}


def claim_outputs(args: argparse.Namespace, images: list[Path]):
    """(sidecar path or None, the `imloc.tools.outputs.claim` of --out and the sidecar for this run's inputs)."""
    sidecar = args.status_json or (args.out.with_name(args.out.name + ".json") if args.out else None)
    given = {str(p) for p in args.path}
    inputs = [("map", args.map), ("query list", args.queries), ("motion file", args.motion),
              *(("query image", p) for p in images),
              *(("dataset or list file", p) for p in args.path if p.is_file() and str(p) not in map(str, images))]
    if args.config and Path(args.config).is_file():
        inputs.append(("config file", Path(args.config)))
    folders = [("models folder", args.models)]
    if not all(str(p) in given for p in images):  # from a dataset or a folder: its image folders stay read-only
        roots = [p.parent for p in (*args.path, args.queries) if p is not None and p.is_file()]
        roots += [p for p in args.path if p.is_dir() and photo_folder(p) is None]  # a dataset's own folder
        folders += image_folders(images, roots, "folder of query images")
    outputs = [(args.out, "results", "--out"),
               (sidecar, "json", "--status-json" if args.status_json else "status sidecar")]
    return sidecar, claim(outputs, inputs, folders, args.force)


def run(args: argparse.Namespace) -> int:
    check_limit(args.limit)
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    if args.sequence and args.workers != 1:
        raise InputError("--sequence localizes one frame after the other: --workers must be 1")
    if (args.tracking or args.motion) and not args.sequence:
        raise InputError("--tracking and --motion apply to --sequence only")
    motions = read_motions(args.motion) if args.motion else {}
    if args.rigs:
        if args.sequence:
            raise InputError("--rigs and --sequence do not combine (rig streams are not supported)")
        return run_rigs(args)
    from imloc.runtime.memory import limit_heap_growth

    limit_heap_growth()  # the device's memory policy, set before any model or map is opened
    jobs = query_jobs(args)[: args.limit]
    sidecar, outputs = claim_outputs(args, [path for _, path, _ in jobs])
    with outputs:
        return localize_queries(args, jobs, motions, sidecar)


def localize_queries(args: argparse.Namespace, jobs: list, motions: dict, sidecar: Path | None) -> int:
    import time

    from imloc.core.jsonio import emit_json
    from imloc.runtime.localizer import Localizer

    localizer = Localizer(args.map, args.models, config_from_args(args))
    if args.sequence:
        localizer.start_tracking(load_config(args.tracking))
    warm_s = None
    if args.warm_up:
        t0 = time.perf_counter()
        localizer.warm_up()
        warm_s = time.perf_counter() - t0
    results, counts = localize_jobs(args, localizer, jobs, motions)
    ordered = {name: results[name] for name, _, _ in jobs}
    corrupt = corrupt_map_images(ordered)
    for image, (message, num) in corrupt.items():  # once per image, not per query
        print(f"imloc localize: map image {image} skipped for {num} quer{'y' if num == 1 else 'ies'}: {message}",
              file=sys.stderr)
    poses = write_poses(args, ordered)
    summary = query_summary(args, jobs, ordered, poses, counts, warm_s, corrupt)
    write_sidecar(sidecar, {"map": str(args.map), "models": str(args.models), "results": str(args.out or "-"),
                            "config": localizer.conf, "retrieval_model": localizer.retrieval_model,
                            "summary": summary, "queries": ordered})
    invalid = counts["invalid_input"] + counts[MAP_ERROR]
    not_localized = len(jobs) - len(poses) - invalid
    skipped = (f", {len(corrupt)} corrupt map image{'s' if len(corrupt) != 1 else ''} skipped" if corrupt else "") + (
        f", {counts[MAP_ERROR]} lost to a corrupt map image" if counts[MAP_ERROR] else "")
    line = (f"localized {len(poses)}/{len(jobs)} queries ({not_localized} read but not localized, "
            f"{counts['invalid_input']} invalid input{skipped}) -> {args.out or 'stdout'}"
            + (f" (status: {sidecar})" if sidecar else ""))
    print(line, file=sys.stdout if args.out else sys.stderr)
    if not args.quiet and args.out is not None:
        emit_json(summary)
    return 1 if invalid or corrupt else 0


def localize_jobs(args: argparse.Namespace, localizer, jobs: list, motions: dict) -> tuple[dict[str, dict], Counter]:
    """Every query job localized (or tracked, with --sequence) on `args.workers` threads sharing `localizer`:
    ({name: result dict}, status counts). A bad image is reported on stderr and counted, not raised."""
    from imloc.runtime.images import read_query

    max_pixels = localizer.conf["image"]["max_pixels"]
    results: dict[str, dict] = {}
    counts: Counter = Counter()
    lock = threading.Lock()
    bar = progress_bar(total=len(jobs), desc="localize", unit="query", disable=args.quiet, file=sys.stderr)

    def one(job):
        name, path, camera = job
        try:
            image, camera = read_query(path, camera, max_pixels, localizer.query_side)  # reduced at decode
            res = (localizer.track(image, camera, motions.get(name)) if args.sequence
                   else localizer.localize(image, camera)).to_dict()
        except (InputError, MapFormatError) as e:  # one bad image must not abort a whole run; said on stderr
            res = failed_query(e)
            with lock:
                bar.write(f"imloc localize: {name}: {e}", file=sys.stderr)
        with lock:
            results[name] = res
            counts[res["status"]] += 1
            bar.set_postfix(ok=counts["ok"], failed=sum(counts.values()) - counts["ok"])
            bar.update(1)

    with ThreadPoolExecutor(args.workers) as pool:
        list(pool.map(one, jobs))
    bar.close()
    return results, counts


def query_summary(args: argparse.Namespace, jobs: list, ordered: dict, poses: dict, counts: Counter,
                  warm_s: float | None, corrupt: dict) -> dict:
    from imloc.runtime.result import STAGES

    timed = [r["times"] for r in ordered.values() if "times" in r]
    summary = {
        "num_queries": len(jobs),
        "num_localized": len(poses),
        "num_invalid_input": counts["invalid_input"],
        "num_map_errors": counts[MAP_ERROR],
        "skipped_map_images": {n: {"message": m, "num_queries": k} for n, (m, k) in corrupt.items()},
        "statuses": dict(counts),
        "warm_up_s": warm_s,
        "stages_median_s": {s: float(np.median([t[s] for t in timed])) if timed else None for s in STAGES},
    }
    if args.sequence:
        summary["served_without_retrieval"] = sum(bool(r.get("served_without_retrieval")) for r in ordered.values())
    return summary


def corrupt_map_images(results: dict[str, dict]) -> dict[str, tuple[str, int]]:
    """{map image: (why, number of queries that skipped it)} over the run's results."""
    out: dict[str, tuple[str, int]] = {}
    for res in results.values():
        for image, message in (res.get("skipped_map_images") or {}).items():
            out[image] = (message, out.get(image, ("", 0))[1] + 1)
    return out


