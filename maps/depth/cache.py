"""Per-image results of map depth estimation on disk, so that an interrupted build resumes.

Layout: `ROOT/<settings key>/<image>.<hash>.npz` holds one image's depth result, `ROOT/matches-<key>/...` its
matches (matching is most of the cost and depends on fewer options), and those of the fallback matcher where it ran
in their own `matches-<key>` folder. ROOT is a folder every worker can reach:
beside the output map (`imloc pack` uses OUT.depth-work) or the one `--cache DIR` names. Files are written
atomically, so a file that exists is finished: whatever killed the build (a worker, the driver), rerunning it
redoes only the images without a file.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_path
from imloc.maps.depth.config import MATCH_KEYS, fallback_match_conf, upsample_rule

CACHE_VERSION = 1
STALE_TEMP_S = 3600  # a result file is written in well under a second: an older temporary lost its writer


def settings_key(conf: dict, depth_size: int, models_dir) -> str:
    """Short hash of everything that changes a result: options, depth size, the models' manifest."""
    manifest = Path(models_dir) / "manifest.json"
    models = hashlib.sha1(manifest.read_bytes()).hexdigest() if manifest.is_file() else "none"
    blob = json.dumps({"v": CACHE_VERSION, "conf": conf, "depth_size": depth_size, "models": models},
                      sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def cache_file(folder: Path, name: str, covisible_names: list[str], pose) -> Path:
    """Per image: its name (made file-safe) plus a hash of its covisible set and pose."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[-80:]
    h = hashlib.sha1(json.dumps([name, covisible_names, np.asarray(pose[0]).round(9).tolist(),
                                 np.asarray(pose[1]).round(9).tolist()]).encode()).hexdigest()[:12]
    return folder / f"{safe}.{h}.npz"


class ResultCache:
    """The result and matches files of the images `targets` of `frames` for one set of options."""

    def __init__(self, root, frames, covisible: dict[int, list[int]], conf: dict, depth_size: int, models_dir,
                 targets: list[int]):
        root = Path(root)
        self.folder = root / settings_key(conf, depth_size, models_dir)
        # the first matcher's matches also depend on whether mapping.upsample applies at this depth size
        first = {**{k: conf[k] for k in MATCH_KEYS}, "upsample": upsample_rule(conf, depth_size)}
        self.match_folder = root / f"matches-{settings_key(first, 0, models_dir)}"

        def file_of(base: Path, i: int) -> Path:
            return cache_file(base, frames[i].name, [frames[j].name for j in covisible[i]], (frames[i].R, frames[i].t))

        self.files = {i: file_of(self.folder, i) for i in targets}
        self.match_files = {i: file_of(self.match_folder, i) for i in targets}
        fallback = fallback_match_conf(conf)  # the fallback matcher's matches, apart: turning it on re-uses the rest
        fallback_folder = None if fallback is None else root / f"matches-{settings_key(fallback, 0, models_dir)}"
        self.fallback_match_files = {i: None if fallback_folder is None else file_of(fallback_folder, i)
                                     for i in targets}
        for folder in {self.folder, self.match_folder, fallback_folder} - {None}:
            remove_stale_temporaries(folder)


    def todo(self) -> list[int]:
        """Targets without a finished result file, in target order."""
        return [i for i, f in self.files.items() if not f.is_file()]


def remove_stale_temporaries(folder: Path, max_age_s: float = STALE_TEMP_S) -> int:
    """Delete the temporaries of writers killed mid-write (SIGKILL skips their cleanup): never results, they would
    only pile up in a kept cache. Young ones may be another worker's write in flight, so they stay."""
    removed, now = 0, time.time()
    for tmp in folder.glob(".*.npz") if folder.is_dir() else ():
        try:
            if now - tmp.stat().st_mtime > max_age_s:
                tmp.unlink()
                removed += 1
        except FileNotFoundError:  # its writer finished (renamed it) or another cleaner was first
            pass
    return removed


def save_npz(path: Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:  # an interrupted write never looks finished
        np.savez_compressed(tmp, **arrays)


def save_result(path: Path, result: dict) -> None:
    """One image's `DepthEstimator.estimate` result (arrays + JSON stats)."""
    save_npz(path, {"depth": result["depth"], "stats": json.dumps(result["stats"]),
                    "keypoints": result.get("keypoints", np.zeros((0, 2), np.float32)),
                    "keypoint_depth": result.get("keypoint_depth", np.zeros(0, np.float32)),
                    "num_inliers": result.get("num_inliers", np.zeros(0, np.int64))})


def load_stats(path: Path) -> dict:
    """A cached per-image result's stats alone (its arrays stay unread)."""
    with np.load(path) as z:
        return json.loads(str(z["stats"]))


def load_result(path: Path) -> dict:
    """A cached per-image result: depth grid [h, w], keypoints [P, 2], keypoint_depth [P], num_inliers [P], stats."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["stats"] = json.loads(str(out["stats"]))
    return out
