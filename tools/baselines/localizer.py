"""`BaselineLocalizer`: the baselines behind one call per query, sharing the query's retrieval, features and
matches between them (so each baseline's time is what it would cost alone: retrieval, plus extraction
and matching where it matches, plus its own pose step).

Map side (the dataset's posed mapping frames at their own resolution): global descriptors from the
product's retrieval model; for `interp` and `hloc` the matcher's keypoints and descriptors; for `hloc`
the triangulated point cloud (`structure.triangulate_map`).
"""

from __future__ import annotations

import os
import time

import numpy as np
from imloc.core.config import merge_conf
from imloc.runtime.models import load_model
from imloc.tools.baselines import structure, structureless
from imloc.tools.baselines.features import KeypointIndex, build_frame_matcher, match_indices

METHODS = ("top1", "interp", "hloc")
MATCHING_METHODS = ("interp", "hloc")

default_conf = {
    "topk": 5,  # retrieved map images matched per query (the product's default in the benchmarks)
    "matching": {},  # SparseMatcher options (e.g. max_keypoints)
    "structure": dict(structure.default_conf),
    "structureless": dict(structureless.default_conf),
}


class BaselineLocalizer:
    def __init__(self, frames: list, models_dir: str | os.PathLike, matcher: str = "xfeat+mnn",
                 methods: tuple[str, ...] = METHODS, conf: dict | None = None, device: str = "auto",
                 progress: bool = False, retrieval: str | None = None):
        from imloc.core.errors import InputError
        from imloc.runtime.retrieval import Retriever
        from tqdm import tqdm

        self.conf = merge_conf(default_conf, conf, "baseline", name="baseline")
        unknown = set(methods) - set(METHODS)
        if unknown:
            raise InputError(f"unknown baseline(s) {', '.join(sorted(unknown))}; known: {', '.join(METHODS)}")
        if not frames or any(not f.has_pose for f in frames):
            raise InputError("the baselines need posed mapping frames")
        self.frames, self.methods = list(frames), tuple(methods)
        self.retriever = Retriever(models_dir, retrieval, providers=device)
        self.map_descriptors = np.stack([
            self.retriever.describe(f.load_image())
            for f in tqdm(self.frames, desc="baseline map descriptors", unit="image", disable=not progress)])
        self.matcher = self.cloud = None
        self.max_size = max(max(f.camera.width, f.camera.height) for f in self.frames)
        self.mapping_s = 0.0
        if set(self.methods) & set(MATCHING_METHODS):
            t0 = time.perf_counter()
            self.matcher = build_frame_matcher(matcher, lambda n: load_model(models_dir, n, device=device),
                                               self.frames, self.conf["matching"])
            if "hloc" in self.methods:
                self.cloud = structure.triangulate_map(self.frames, self.matcher, self.max_size,
                                                       self.conf["structure"], progress)
            self.features = [self.matcher.map_features(i, self.max_size) for i in
                             tqdm(range(len(self.frames)), desc="baseline map features", unit="image",
                                  disable=not progress)]
            self.lookups = [KeypointIndex(f["keypoints"]) for f in self.features]
            self.mapping_s = time.perf_counter() - t0

    def map_bytes(self, method: str) -> dict:
        """Bytes each baseline's map needs at query time (see `structure.map_bytes` for the layout)."""
        n, dim = len(self.frames), self.map_descriptors.shape[1]
        base = {"poses_intrinsics": n * (7 + 4) * 8, "retrieval": n * dim * 2}
        if method == "top1":
            return base | {"total": sum(base.values())}
        if method == "interp":
            kpts = sum(len(f["keypoints"]) for f in self.features)
            d = self.features[0]["descriptors"].shape[1]
            parts = base | {"keypoints": kpts * 8, "descriptors": kpts * d * 2}
            return parts | {"total": sum(parts.values())}
        return structure.map_bytes(self.cloud, self.features, n, dim)

    def localize(self, image: np.ndarray, camera) -> dict[str, dict]:
        """{method: {"status", "R", "t", "time_s", ...}} for every configured baseline."""
        from imloc.runtime.retrieval import retrieve

        t0 = time.perf_counter()
        idx, _ = retrieve(self.retriever.describe(image), self.map_descriptors, int(self.conf["topk"]))
        t_retrieval = time.perf_counter() - t0
        out = {}
        if "top1" in self.methods:
            out["top1"] = structureless.top_retrieved_pose(self.frames[int(idx[0])]) | {"time_s": t_retrieval}
        if self.matcher is None:
            return out
        t0 = time.perf_counter()
        query = self.matcher.extract_query(image)
        matches = [(int(j), *match_indices(self.matcher, query, int(j), None, self.lookups[int(j)],
                                           query["max_size"])[1:]) for j in idx]
        t_matching = time.perf_counter() - t0
        if "interp" in self.methods:
            t0 = time.perf_counter()
            relative = []
            for j, _, m in matches:
                rel = structureless.relative_pose(m.query_xy, m.map_xy, camera, self.frames[j].camera,
                                                  self.conf["structureless"])
                if rel is not None:
                    relative.append((self.frames[j], *rel))
            res = structureless.interpolate_relative_poses(relative, self.conf["structureless"])
            out["interp"] = res | {"time_s": t_retrieval + t_matching + time.perf_counter() - t0}
        if "hloc" in self.methods:
            t0 = time.perf_counter()
            xy, xyz = structure.lift_to_points([(j, kp, m.query_xy) for j, kp, m in matches], self.cloud)
            res = structure.localize_2d3d(xy, xyz, camera, self.conf["structure"]["max_error_px"])
            out["hloc"] = res | {"time_s": t_retrieval + t_matching + time.perf_counter() - t0}
        return out
