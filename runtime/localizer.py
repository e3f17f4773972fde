"""`Localizer`: one query image + camera -> pose against an `.imloc` map.

retrieval (top-K map images, optionally restricted by a position prior) -> decode (map RGB when its
features are not cached, depth) -> matching (query to each map image) -> lifting (map pixels to world
points through stored depth) -> ONE LO-RANSAC over all images' correspondences, confidences as weights.

A pose with too little support is NOT reported as localized: `Result.status` says why and `R`, `t`
hold the best estimate (or None when there is none); only `status == "ok"` is a localization.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError, MapFormatError, ModelError
from imloc.core.geometry import Camera, camera_center, view_angle_deg
from imloc.runtime import images as images_mod
from imloc.runtime import lifting as lifting_mod
from imloc.runtime import search as search_mod
from imloc.runtime import tiles as tiles_mod
from imloc.runtime.manifest import read_manifest
from imloc.runtime.matching import MapImageSource, build_matcher
from imloc.runtime.models import load_model
from imloc.runtime.result import Prior, Result, StageTimer, inlier_spread, judge
from imloc.runtime.rig import RigResult, localize_rig
from imloc.runtime.sessions import OnnxModel
from imloc.runtime.stages import Lifted, MapMatches
from imloc.runtime.status import Status
from imloc.runtime.tracking import Tracker, TrackResult

if TYPE_CHECKING:
    from imloc.runtime.lightglue_adaptive import AdaptiveLightGlue

default_conf = {
    "device": "auto",  # auto | cpu | cuda | tensorrt | openvino | coreml | directml
    "threads": 0,  # ONNX Runtime intra-op threads per session; 0 = its default
    # graph variant of the extractor and retrieval models, picked by the manifest's `precision` record: fp32 | int8
    # (`imloc export --int8`) | fp16 (`imloc export --fp16`). fp32 stays the default: int8 needs calibration images
    # a plain `imloc export` lacks; measured (2-core AVX2 EPYC) int8 1.2-1.3x faster per model, s25 micro median
    # 1.17 vs 1.19 cm at the same recall; fp16 is no faster on CPU (docs/RESULTS.md "Footprint and int8 models")
    "precision": "fp32",
    "image": dict(images_mod.default_conf),
    "retrieval": {
        "model": None,  # descriptor set / model name; None = the only (or first) one map and models share
        # 10 loses to 5 on 7-Scenes s25 (full +0.10 cm, micro +0.15 cm paired) and templeRing, ties castle and mic
        # (docs/RESULTS.md, "What closed the gap"): past 5 the extra images add more wrong matches than support
        "topk": 5,
    },
    "search": dict(search_mod.default_conf),  # retrieval's top-K: exact below search.min_images, an index above
    "tiles": dict(tiles_mod.default_conf),  # a tile set (imloc tile): tiles kept open
    "matcher": "xfeat+mnn",  # most accurate and fastest on 7-Scenes s25 micro (docs/ARCHITECTURE.md, Runtime)
    "matching": {},  # options of the matcher's class (imloc.runtime.matching, its default_conf), checked strictly
    "lifting": dict(lifting_mod.default_conf),
    "ransac": {
        "backend": "numpy",  # numpy | opencl | poselib
        "max_reproj_error": None,  # px, in the query image as given; None: by the map's depth (REPROJ_ERROR_BY_DEPTH)
        "options": {},  # passed to imloc.runtime.pose.estimate_absolute_pose
    },
    "min_correspondences": 12,  # fewer lifted matches: too_few_matches
    "min_inliers": 30,  # fewer: low_inlier_support
    # 0.12, not 0.05: wrong poses on sparse maps (a symmetric object seen from the other side) keep 5-11 % inliers;
    # paired over 3 seeds it ties on every dense set and 7-Scenes (sensor and triangulated) and removes all false
    # accepts on templeRing-sparse3 (docs/RESULTS.md, "Sparse captures"); no accepted stream or rig pose of issue 15
    # had under 0.19
    "min_inlier_ratio": 0.12,
    # inliers huddled in one spot "support" a degenerate pose (measured: a random-weight dense matcher whose warps
    # collapse gave 10 000 inliers for a camera 3 km away); the 10-90 % range of inlier pixels must cover this
    # fraction of the image width and height
    "min_inlier_spread": 0.05,
    # a pose whose optical axis is further than this from the best-retrieved map image's is rejected
    # (retrieval_disagreement) unless one map image alone holds `retrieval_override_inliers` of its inliers. The
    # false accepts of every development set are a symmetric object seen from the other side (mic-sparse8) or the
    # ring's far side (templeRing): 80-117 deg from the top-1 image, their 54-177 inliers gathered from 3-5 images
    # (at most 74 from one), while no right pose of those sets is more than 35 deg from it; where retrieval's best is
    # wrong and the pose right (the 8-image test room: 93 and 146 deg) one image holds 416-421 inliers
    # (docs/RESULTS.md, "Sparse captures"). None: off
    "max_retrieval_angle_deg": 60.0,
    "retrieval_override_inliers": 150,
    "seed": 0,
    "keep_correspondences": False,  # Result.correspondences = the 2D-3D set given to RANSAC (benchmarks)
}

# Inlier threshold by the map's depth source (meta created.depth): triangulated depth agrees with the map poses
# by construction, so a tight 4 px wins on every exact-pose set (templeRing 0.23 -> 0.15 cm, castle 3.0 -> 1.9 cm,
# mic 2.3 -> 1.5 cm) and ties on 7-Scenes; registered sensor depth disagrees with the colour poses by 3-5 % and
# keeps the 8 px it was tuned at (4 px: s25 full 1.32 -> 1.58 cm). docs/RESULTS.md, "What closed the gap".
REPROJ_ERROR_BY_DEPTH = {"triangulate": 4.0, "sensor": 8.0, "fused": 8.0}
DEFAULT_REPROJ_ERROR = 8.0  # a map that does not say where its depth came from
# Cauchy scale of the final refinement (fraction of the threshold; RansacOptions' 0.5 is PoseLib's) by depth source
# and by whether the depth is stored at the RGB's size (then a matched keypoint lifts its own triangulated depth;
# downsized depth, as in micro, blends it with its neighbours' and is noisier). Triangulated, full size: 0.18 beats
# 0.25 paired on mic, templeRing and the synthetic room and ties on castle and 7-Scenes; downsized: 0.25, which
# beats 0.5 on the full preset everywhere and ties on micro, where 0.18 loses (docs/RESULTS.md, "Two-view keypoints").
FINAL_LOSS_SCALE_BY_DEPTH = {("triangulate", True): 0.18, ("triangulate", False): 0.25}


def final_loss_scale(source: str | None, settings: dict | None) -> float | None:
    """The default Cauchy scale for a map's depth source and storage settings; None: RansacOptions' own."""
    settings = settings or {}
    full_size = settings.get("depth_size") is not None and settings.get("depth_size") == settings.get("rgb_size")
    return FINAL_LOSS_SCALE_BY_DEPTH.get((source, full_size))

class Localizer:
    """Localize query images against one map with one models folder. Safe to share between threads.

    `map_path`: a `.imloc` map, or a tile set's index (`imloc tile`, tiles.json): its tiles open lazily, only
    those a prior's radius touches when a prior is given (`self.tiles`, runtime/tiles.py)."""

    def __init__(self, map_path: str | os.PathLike, models_dir: str | os.PathLike, config: dict | None = None):
        self.conf = merge_conf(default_conf, config, open_keys=("matching",))
        from imloc.runtime.mapfile.format import depth_source
        from imloc.runtime.mapfile.reader import open_map

        self.map_path, self.models_dir = Path(map_path), Path(models_dir)
        is_tiles = tiles_mod.is_tile_index(self.map_path)
        self.tiles = tiles_mod.TileSet(self.map_path, self.conf["tiles"]) if is_tiles else None
        self.reader = self.tiles if is_tiles else open_map(self.map_path)
        self.maps = tiles_mod.TileImageSource(self.reader) if is_tiles else MapImageSource(self.reader)
        self.names = self.reader.names if is_tiles else [im.name for im in self.reader.images]  # tiles: lazy
        if not self.names:
            raise MapFormatError(f"map {self.map_path} holds no images")
        # a tile set computes the centres per tile, for the tiles a prior touches
        self.centers = None if is_tiles else np.array([camera_center(im.R, im.t) for im in self.reader.images],
                                                      dtype=np.float64)
        self._manifest = read_manifest(self.models_dir)
        from imloc.runtime.pose import RansacOptions

        limit = self.conf["max_retrieval_angle_deg"]
        number = isinstance(limit, (int, float)) and not isinstance(limit, bool)
        if limit is not None and not (number and 0 < limit <= 180):
            raise InputError(f"max_retrieval_angle_deg must be in (0, 180] degrees or None, got {limit!r}")
        override = self.conf["retrieval_override_inliers"]
        if isinstance(override, bool) or not isinstance(override, int) or override < 0:
            raise InputError(f"retrieval_override_inliers must be a non-negative integer, got {override!r}")
        rconf = self.conf["ransac"]  # validated now: a typo must fail at start-up, not on every query
        source = depth_source(self.reader.meta)
        if rconf["max_reproj_error"] is None:  # the effective value is kept in the conf (benchmarks report it)
            rconf["max_reproj_error"] = REPROJ_ERROR_BY_DEPTH.get(source, DEFAULT_REPROJ_ERROR)
        scale = final_loss_scale(source, self.reader.meta.get("settings"))
        if "final_loss_scale" not in rconf["options"] and scale is not None:
            rconf["options"] = {**rconf["options"], "final_loss_scale": scale}
        self.ransac_options = RansacOptions.from_dict(
            {"max_reproj_error": rconf["max_reproj_error"], "seed": self.conf["seed"], **rconf["options"]})
        self._init_retrieval()
        self._init_matcher()
        self.tracker: Tracker | None = None  # the stream `track` continues (start_tracking)

    # -- set-up ----------------------------------------------------------------------------------------
    def _load(self, name: str) -> OnnxModel | AdaptiveLightGlue:
        """Model `name` (its `precision` variant) from the manifest read (and sha256-verified) once at start-up."""
        name = precision_variant(self._manifest, name, self.conf["precision"], self.models_dir)
        if name not in self._manifest["models"]:
            raise ModelError(f"models folder {self.models_dir} has no model {name!r} (needed by matcher "
                             f"{self.conf['matcher']}); it has: {', '.join(sorted(self._manifest['models']))}")
        return load_model(self.models_dir, name, device=self.conf["device"], threads=self.conf["threads"],
                          manifest=self._manifest)

    def _init_retrieval(self) -> None:
        from imloc.runtime.retrieval import Retriever, default_retrieval_name, retrieval_models

        sets = list(self.reader.descriptor_sets)
        models = retrieval_models(self._manifest)
        name = self.conf["retrieval"]["model"]
        if name is None:
            try:
                name = default_retrieval_name(self._manifest)
            except ModelError:
                name = None
            if not sets:  # packed without --models
                raise MapFormatError(f"map {self.map_path} has no retrieval descriptors; add them with "
                                     f"`imloc describe {self.map_path} --models {self.models_dir}`")
            if name not in sets:  # the models' default is not in this map: take one they share
                shared = [n for n in sets if n in models]
                if not shared:
                    raise MapFormatError(
                        f"map {self.map_path} has descriptors for {sets or 'no retrieval model'} and the models "
                        f"folder has retrieval models {models or 'none'}: none in common (re-pack the map or "
                        "export the model)")
                name = shared[0]
        if name not in sets:
            raise MapFormatError(f"map {self.map_path} has no descriptors for retrieval model {name!r}; "
                                 f"it has: {', '.join(sets) or 'none'} (`imloc describe {self.map_path} --models "
                                 f"{self.models_dir} --retrieval {name}` adds them)")
        variant = precision_variant(self._manifest, name, self.conf["precision"], self.models_dir)
        self.retriever = Retriever(self.models_dir, variant, providers=self.conf["device"],
                                   threads=self.conf["threads"])
        self.retrieval_model = name
        if self.tiles is not None:  # read from every tile at the first query without a prior (_search)
            self.map_descriptors = None
            shape = (len(self.names), self.tiles.index["descriptor_sets"][name])
        else:
            self.map_descriptors = self._read_descriptors()
            shape = self.map_descriptors.shape
        if shape != (len(self.names), self.retriever.dim):
            raise MapFormatError(f"map {self.map_path}: {name} descriptors have shape {shape}, "
                                 f"expected ({len(self.names)}, {self.retriever.dim})")
        self._searcher = None
        self._search_lock = threading.Lock()  # one search (and index build) however many threads query

    def _read_descriptors(self) -> np.ndarray:
        """[N, D]: float32 below search.min_images images, else the float16 set as stored (memory-mapped)."""
        if len(self.names) >= self.conf["search"]["min_images"]:
            return self.reader.descriptor_view(self.retrieval_model)
        return np.asarray(self.reader.descriptors(self.retrieval_model), dtype=np.float32)

    def _search(self) -> search_mod.DescriptorSearch:
        with self._search_lock:
            if self._searcher is None:
                if self.map_descriptors is None:
                    self.map_descriptors = self._read_descriptors()
                self._searcher = search_mod.DescriptorSearch(self.map_descriptors, self.conf["search"])
            return self._searcher

    def _init_matcher(self) -> None:
        # the options are checked against the matcher's class before any model is loaded
        self.matcher = build_matcher(self.conf["matcher"], self._load, self.maps, self.conf["matching"],
                                     "config.matching")

    def warm_up(self, indices: list[int] | None = None) -> None:
        """Decode depth and compute map-side features now (all images by default) instead of at first use."""
        indices = list(range(len(self.names))) if indices is None else list(indices)
        indices, _ = self._readable(indices)  # a corrupt image is skipped by the queries that retrieve it
        self.matcher.warm_up(indices)

    def cache_bytes(self) -> dict[str, int]:
        return {"map_features": self.matcher.cache_bytes(), "depth": self.maps.depth_cache_bytes()}

    # -- one query: a driver over the stages ----------------------------------------------------------
    def localize(self, image: np.ndarray | str | os.PathLike, camera: Camera, prior: Prior | None = None) -> Result:
        """World-to-camera pose of one query image (a uint8 RGB array, or a file) seen by `camera` (the image's
        intrinsics, at its size as given); `prior` restricts retrieval to the map images it reaches."""
        timer = StageTimer()
        image, camera = self.prepare(image, camera)
        with timer.stage("retrieval"):
            retrieved = self.retrieve(image, prior)
        if not retrieved:
            return Result(Status.NO_RETRIEVAL_MATCH, times=timer.done(),
                          message="no map image within the prior" if prior else "no map image retrieved")
        found = self.match(image, [i for i, _ in retrieved], timer)
        with timer.stage("lifting"):
            lifted = self.lift(found)
        base = {"retrieved": [(self.names[i], s) for i, s in retrieved], "skipped": found.skipped,
                "correspondences_per_image": lifted.per_image(self.names), "num_correspondences": len(lifted)}
        if self.too_few(len(lifted)):
            return Result(Status.TOO_FEW_MATCHES, times=timer.done(), message=f"{len(lifted)} lifted correspondences",
                          **base)
        if self.conf["keep_correspondences"]:
            base["correspondences"] = {"points2d": lifted.points2d, "points3d": lifted.points3d,
                                       "weights": lifted.weights, "camera": camera}
        with timer.stage("ransac"):
            pose = self.estimate(lifted, camera)
        times = timer.done()
        status, message, inliers = self.judge(pose, lifted, camera)
        return Result(status, R=pose.R, t=pose.t, num_inliers=int(inliers.sum()),
                      inlier_ratio=int(inliers.sum()) / len(lifted), times=times, message=message,
                      inliers_per_image=lifted.per_image(self.names, inliers),
                      ransac_iterations=int(getattr(pose, "num_iterations", 0) or 0), **base)

    # -- the stages ----------------------------------------------------------------------------------
    @property
    def query_side(self) -> int:
        """Longest side queries are brought to: the matcher's working size (where its pixel thresholds hold). Readers
        of query files decode at least this large (`images.read_query(..., min_side=)`) and no larger than needed."""
        return self.matcher.working_side

    def prepare(self, image: np.ndarray | str | os.PathLike, camera: Camera) -> tuple[np.ndarray, Camera]:
        """(image, camera) of a query at the matcher's working size: a file is decoded (reduced where the codec can),
        the image checked against its camera, then resized once with the camera scaled to match, so every pixel
        threshold downstream (RANSAC, refinement, spread) is in pixels of the image the features come from."""
        iconf = self.conf["image"]
        if isinstance(image, (str, os.PathLike)):
            image, camera = images_mod.read_query(image, camera, iconf["max_pixels"], self.query_side)
        image = images_mod.check_image(image, iconf)
        images_mod.check_camera(camera, image)
        return images_mod.resize_with_camera(image, camera, *self.matcher.query_size(image.shape[1], image.shape[0]))

    def retrieve(self, image: np.ndarray, prior: Prior | None = None) -> list[tuple[int, float]]:
        """[(map image index, score)] of the top-K map images for a prepared query, best first; with `prior`, only
        among those whose camera centre it reaches (a tile set opens only the tiles it touches)."""
        from imloc.runtime.retrieval import pose_prior_mask, retrieve

        candidates = None
        if prior is not None:
            if not isinstance(prior, Prior):
                raise InputError(f"prior must be an imloc.runtime.result.Prior, got {type(prior).__name__}")
            if self.tiles is not None:  # only the tiles the radius touches are opened
                rows, descs = self.tiles.prior_candidates(self.retrieval_model, prior.position, prior.radius)
                if not len(rows):
                    return []
                idx, scores = retrieve(self.retriever.describe(image), descs, int(self.conf["retrieval"]["topk"]))
                return [(int(rows[i]), float(s)) for i, s in zip(idx, scores)]
            candidates = pose_prior_mask(self.centers, np.asarray(prior.position), prior.radius)
            if not candidates.any():
                return []
        q = self.retriever.describe(image)
        idx, scores = self._search().search(q, int(self.conf["retrieval"]["topk"]), candidates)
        return [(int(i), float(s)) for i, s in zip(idx, scores)]

    def match(self, image: np.ndarray, indices: list[int], timer: StageTimer | None = None,
              guide: Callable[[int, dict], dict] | None = None) -> MapMatches:
        """Matches of a prepared query image against map images `indices`, in order. A map image whose blobs fail
        their checksum is left out (`skipped`): it costs only the queries that retrieve it. `timer` gets the decode
        (depth, and the RGB of images whose features are not cached) and matching seconds. `guide(index, query)`:
        the query's features to match against that map image (a tracker keeps the keypoints of its footprint)."""
        timer = timer or StageTimer()
        with timer.stage("decode"):
            indices, skipped = self._readable(indices)
            rgbs = self.matcher.prefetch(indices)
        with timer.stage("matching"):
            query = self.matcher.extract_query(image)
            if guide is None:
                matches = self.matcher.match_many(query, indices, rgbs)
            else:
                matches = [self.matcher.match(guide(i, query), i, rgbs.get(i)) for i in indices]
        return MapMatches(indices, matches, skipped)

    def lift(self, found: MapMatches) -> Lifted:
        """The 2D-3D correspondences of `found`: each match's map pixel through that image's stored depth to a world
        point (bilinear; on the depth grid, nearest), matches without valid depth dropped."""
        p2d, p3d, w, owner = [], [], [], []
        nearest = {**self.conf["lifting"], "interpolation": "nearest"}
        for k, (i, m) in enumerate(zip(found.indices, found.matches)):
            depth = self.maps.depth(i)
            if len(m) == 0 or depth is None:
                continue
            im = self.reader.images[i]
            rgb_cam, depth_cam = self.reader.rgb_camera(i), self.reader.depth_camera(i)
            pts = np.full((len(m), 3), np.nan)
            valid = np.zeros(len(m), bool)
            for grid, conf in ((~m.on_map_grid, self.conf["lifting"]), (m.on_map_grid, nearest)):
                if grid.any():
                    pts[grid], valid[grid] = lifting_mod.lift(m.map_xy[grid], depth, rgb_cam, depth_cam, im.R, im.t,
                                                              conf)
            p2d.append(m.query_xy[valid])
            p3d.append(pts[valid])
            w.append(m.confidence[valid])
            owner.append(np.full(int(valid.sum()), k))
        if not p2d:
            return Lifted.empty(found.indices)
        return Lifted(np.concatenate(p2d).astype(np.float64), np.concatenate(p3d),
                      np.concatenate(w).astype(np.float64), np.concatenate(owner), found.indices)

    def too_few(self, num_correspondences: int) -> bool:
        """Whether a query has too few lifted correspondences to estimate a pose from (`too_few_matches`)."""
        return num_correspondences < max(4, self.conf["min_correspondences"])

    def estimate(self, lifted: Lifted, camera: Camera, options=None, initial_pose=None):
        """The LO-RANSAC pose of `lifted` seen by the prepared `camera` (`runtime.pose.estimate_absolute_pose`, the
        Localizer's options unless `options`; `initial_pose` seeds the loop)."""
        from imloc.runtime.pose import estimate_absolute_pose

        return estimate_absolute_pose(lifted.points2d, lifted.points3d, camera, lifted.weights,
                                      options or self.ransac_options, backend=self.conf["ransac"]["backend"],
                                      initial_pose=initial_pose)

    def judge(self, pose, lifted: Lifted, camera: Camera) -> tuple[Status, str, np.ndarray]:
        """(status, message, inlier mask [N]) of a pose estimated from `lifted` in the prepared `camera`'s image:
        `result.judge` with this Localizer's thresholds and the inliers' spread over the image, then
        `agrees_with_retrieval` with the first map image of `lifted` (retrieval's best; a tracker's first)."""
        inliers = np.asarray(pose.inliers, dtype=bool) if pose.inliers is not None else np.zeros(len(lifted), bool)
        status, message = self.verdict(pose.status, int(inliers.sum()), len(lifted), lambda: (
            inlier_spread(lifted.points2d[inliers], camera.width, camera.height), "the image"))
        if status == Status.OK and lifted.indices:
            per_image = np.bincount(lifted.owner[inliers], minlength=len(lifted.indices))
            status, message = self.agrees_with_retrieval(pose.R, lifted.indices[0], int(per_image.max()))
        return status, message, inliers

    def agrees_with_retrieval(self, R: np.ndarray, top: int, most_inliers: int) -> tuple[Status, str]:
        """(ok, "") for a pose (world-to-camera R) looking within max_retrieval_angle_deg of map image `top` (the
        best retrieved) or with `most_inliers` (the most any one map image holds) at least retrieval_override_inliers;
        else (retrieval_disagreement, why)."""
        limit = self.conf["max_retrieval_angle_deg"]
        if limit is None or most_inliers >= self.conf["retrieval_override_inliers"]:
            return Status.OK, ""
        angle = view_angle_deg(R, self.reader.images[top].R)
        if angle <= limit:
            return Status.OK, ""
        return Status.RETRIEVAL_DISAGREEMENT, (
            f"the pose looks {angle:.0f} deg away from the best-retrieved map image {self.names[top]} (> "
            f"max_retrieval_angle_deg {limit:g}) and no map image holds {self.conf['retrieval_override_inliers']} of "
            f"its inliers ({most_inliers} at most)")

    def verdict(self, pose_status: str, num_inliers: int, num_correspondences: int, spread) -> tuple[Status, str]:
        """`result.judge` with this Localizer's thresholds (drivers whose spread is not one image's: rigs)."""
        return judge(self.conf, pose_status, num_inliers, num_correspondences, spread)

    def _readable(self, indices: list[int]) -> tuple[list[int], dict[str, str]]:
        """The map images of `indices` whose depth decodes and whose RGB passes its checksum (unless its features
        are cached), and {name: why} of the others: a corrupt blob costs only the queries that retrieve it."""
        ok, skipped = [], {}
        for i in indices:
            try:
                self.maps.depth(i)
                if not self.matcher.is_cached(i):
                    self.maps.check_rgb(i)
                ok.append(i)
            except MapFormatError as e:
                skipped[self.names[i]] = str(e)
        return ok, skipped

    # -- camera rigs and streams: drivers over the same stages (imloc.runtime.rig, imloc.runtime.tracking) ---
    def localize_rig(self, images: list, cameras: list[Camera], rig_from_cameras: list,
                     prior: Prior | None = None) -> RigResult:
        """World-to-rig pose of one rig exposure: images [C], cameras [C], rig_from_cameras [C] (4x4 or (R, t),
        camera -> rig); one generalized LO-RANSAC over every camera's correspondences (`imloc.runtime.rig`)."""
        return localize_rig(self, images, cameras, rig_from_cameras, prior)

    def track(self, image: np.ndarray | str | os.PathLike, camera: Camera, motion=None) -> TrackResult:
        """Pose of the next frame of a stream: map images chosen by frustum overlap with the pose predicted from
        the previous one (and `motion`, this camera from the previous one: 4x4 or (R, t), e.g. from VIO), no
        retrieval; global localization when there is no previous pose or tracking is lost (`imloc.runtime.tracking`).
        One stream per Localizer (not thread-safe across streams); `start_tracking()` starts a new one."""
        if self.tracker is None:
            self.start_tracking()
        return self.tracker.track(image, camera, motion)

    def start_tracking(self, conf: dict | None = None) -> None:
        """Start a new stream (the next `track` localizes globally), with tracking options `conf`
        (`imloc.runtime.tracking.default_conf`, merged strictly)."""
        self.tracker = Tracker(self, conf)


PRECISIONS = ("fp32", "int8", "fp16")
PRECISION_FLAGS = {"int8": "--int8 --calibration MAP", "fp16": "--fp16"}


def precision_variant(manifest: dict, name: str, precision: str, models_dir: str | os.PathLike = "models") -> str:
    """Manifest entry name of model `name` at `precision`. fp32, and models that are neither extractors nor
    retrieval models (matchers have one graph): `name` itself. Otherwise the entry whose record says `precision`
    and `base: name` (or is named `name_<precision>`); ModelError naming the export command when there is none."""
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    models = manifest["models"]
    if precision == "fp32" or name not in models or models[name].get("kind") not in ("extractor", "retrieval"):
        return name  # matchers have one graph: the variants cover extractors and retrieval models
    for other, entry in models.items():
        if entry.get("precision") == precision and (entry.get("base") == name or other == f"{name}_{precision}"):
            return other
    raise ModelError(f"models folder {models_dir} has no {precision} graph of {name!r}; make one with "
                     f"`imloc export {name} {PRECISION_FLAGS[precision]} --out {models_dir}` (or set precision fp32)")
