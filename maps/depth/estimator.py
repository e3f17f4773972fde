"""One map image's depth from its matches to covisible map images (known poses), on the stored depth grid.

The image is the "query" of the runtime matcher (sparse: extractor + matcher or mutual nearest neighbours;
dense: warp + certainty), matched to each covisible image; matches with confidence >= `min_confidence`
become observations of the image's keypoints (a keypoint's matches to several views are linked by its exact
position, which is the same array entry for every pair); `triangulation` gives each keypoint's depth,
`densify` writes them into the depth grid. Dense matchers run forward-only and unsampled, so their query
pixels are the same warp grid for every pair and link the same way.

Fallback (`mapping.fallback`): an image whose matches triangulate fewer than `below` keypoints (`below_few_views`
where it has at most `few_views` covisible views; wide baselines: a fast matcher's matches across 30-65 deg are
mostly wrong, and its depth stays almost empty) is matched again with a stronger matcher (e.g. DISK + LightGlue), and
both matchers' keypoints are triangulated and filled together.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from imloc.core.geometry import Camera, mean_focal
from imloc.maps import codecs
from imloc.maps.depth import densify as densify_mod
from imloc.maps.depth import triangulation as tri_mod
from imloc.maps.depth.cache import save_npz
from imloc.maps.depth.config import DENSE_DEFAULTS, SPARSE_DEFAULTS, fallback_threshold, upsample_rule


def depth_grid_size(camera: Camera, depth_size: int, file_size: tuple[int, int] | None = None) -> tuple[int, int]:
    """(w, h) of the stored depth for a camera at a preset's depth size (the builder's rule); `file_size`: the size
    of the file a reduced frame (`Frame.at_size`) stands for, which the stored grid follows."""
    return codecs.stored_size(*(file_size or (camera.width, camera.height)), depth_size)


def _bearings(xy: np.ndarray, camera: Camera) -> np.ndarray:
    v = camera.unproject(xy)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


class DepthEstimator:
    """Estimates one map image's depth from its matches to covisible images (frames with known poses)."""

    def __init__(self, frames, models_dir, conf: dict, depth_size: int):
        from imloc.runtime.matching import FrameImageSource, build_matcher, matcher_class
        from imloc.runtime.models import load_model

        self.frames, self.conf, self.depth_size = frames, conf, int(depth_size)

        def load(model):
            return load_model(models_dir, model, device=conf["device"], threads=conf["threads"])

        def build(name: str, user: dict, where: str):
            defaults = DENSE_DEFAULTS if matcher_class(name).dense else SPARSE_DEFAULTS
            # options are checked (strictly, as mapping.matching.*) before any model is loaded
            return build_matcher(name, load, FrameImageSource(frames), {**defaults, **user}, where)

        self._build = build
        self.matcher = build(conf["matcher"], dict(conf["matching"]), "mapping.matching")
        self._fallback_matcher = None
        self._upsampled_matcher = None

    def observe(self, index: int, covisible: list[int], matcher=None, query: dict | None = None) -> dict:
        """Matches of frame `index` to its covisible frames (by `matcher`, default the first; `query`: the frame's
        features by that matcher, if already extracted) as keypoint observations: {"keypoints" [P, 2] (pixels of
        the frame), "pixel" [M], "view" [M] (index into covisible), "bearing" [M, 3] (unit, in that view's camera),
        "confidence" [M], "times": {...}}."""
        matcher = matcher or self.matcher
        times = {"extract": 0.0, "match": 0.0}
        t0 = time.perf_counter()
        if query is None:
            query = matcher.extract_query(self.frames[index].load_image())
        times["extract"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        matches = matcher.match_many(query, list(covisible))
        times["match"] = time.perf_counter() - t0
        ref_xy, view, bearing, weight = [np.zeros((0, 2), np.float32)], [np.zeros(0, np.int64)], [np.zeros((0, 3))], \
            [np.zeros(0, np.float32)]
        for v, (j, m) in enumerate(zip(covisible, matches)):
            keep = m.confidence >= self.conf["min_confidence"]
            ref_xy.append(m.query_xy[keep].astype(np.float32))
            view.append(np.full(int(keep.sum()), v, np.int64))
            bearing.append(_bearings(m.map_xy[keep].astype(np.float64), self.frames[j].camera))
            weight.append(m.confidence[keep].astype(np.float32))
        keypoints, pixel = np.unique(np.concatenate(ref_xy), axis=0, return_inverse=True)  # same keypoint, same xy
        return {"keypoints": keypoints, "pixel": pixel.ravel().astype(np.int64), "view": np.concatenate(view),
                "bearing": np.concatenate(bearing), "confidence": np.concatenate(weight), "times": times}

    def _observations(self, matcher, index: int, covisible: list[int], matches_file: Path | None,
                      stats: dict, upsample: dict | None = None) -> dict:
        """`observe` by `matcher`, read from / written to `matches_file` (matching is most of the cost); `upsample`
        (`mapping.upsample` where it applies; `matcher` is then the first): by its upsampled copy where the keypoints
        cover little of the frame (the choice is stored with the matches and set in `stats["upsampled"]`)."""
        if matches_file is not None and matches_file.is_file():
            with np.load(matches_file) as z:
                obs = {k: z[k] for k in z.files}
            stats["matches_cached"] = True
            stats["upsampled"] = stats["upsampled"] or bool(obs.pop("upsampled", False))
            return obs
        query = None
        if upsample:
            t0 = time.perf_counter()
            query = matcher.extract_query(self.frames[index].load_image())
            stats["keypoint_coverage"] = keypoint_coverage(query, upsample["grid"])
            if stats["keypoint_coverage"] < upsample["below_coverage"]:
                matcher, query, stats["upsampled"] = self._upsampled(upsample["factor"]), None, True
            stats["times"]["extract"] += time.perf_counter() - t0
        obs = self.observe(index, covisible, matcher, query)
        for k, v in obs.pop("times").items():
            stats["times"][k] += v
        if matches_file is not None:  # the choice travels with the matches, so a rerun from them makes it again
            save_npz(matches_file, {**obs, "upsampled": np.array(stats["upsampled"])} if upsample else obs)
        return obs

    def _upsampled(self, factor: float):
        """The first matcher at `factor` x its working side (opened at its first use)."""
        if self._upsampled_matcher is None:
            side = int(round(factor * self.matcher.working_side / 32)) * 32
            self._upsampled_matcher = self._build(self.conf["matcher"],
                                                  {**self.conf["matching"], "max_size": side}, "mapping.matching")
        return self._upsampled_matcher

    def _fallback(self):
        """The fallback matcher (mapping.fallback), opened at its first use; None when off."""
        fb = self.conf["fallback"]
        if fb["matcher"] is None:
            return None
        if self._fallback_matcher is None:
            self._fallback_matcher = self._build(fb["matcher"], fb["matching"], "mapping.fallback.matching")
        return self._fallback_matcher

    def estimate(self, index: int, covisible: list[int], matches_file: Path | None = None,
                 fallback_file: Path | None = None) -> dict:
        """{"depth" [h, w] float32 (0 = invalid), "stats": {...}, ...} for frame `index`; the observations are
        read from / written to `matches_file` (`fallback_file`: the fallback matcher's, where it runs)."""
        frame = self.frames[index]
        cam = frame.camera
        gw, gh = depth_grid_size(cam, self.depth_size, frame.file_size)
        stats = {"covisible": len(covisible), "matches": 0, "keypoints": 0, "triangulated": 0, "matches_cached": False,
                 "fallback": False, "wide_fill": False, "upsampled": False,
                 "times": dict.fromkeys(("extract", "match", "triangulate", "densify"), 0.0), "warning": ""}
        empty = {"depth": np.zeros((gh, gw), np.float32), "stats": stats}
        if not covisible:
            stats["warning"] = f"{frame.name}: no covisible map image; its depth is all invalid"
            return empty
        obs = self._observations(self.matcher, index, covisible, matches_file, stats,
                                 upsample=upsample_rule(self.conf, self.depth_size))
        tri = self._triangulate(index, covisible, obs, stats)
        fallback = self._fallback()
        if fallback is not None and stats["triangulated"] < fallback_threshold(self.conf["fallback"], len(covisible)):
            more = self._observations(fallback, index, covisible, fallback_file, stats)
            stats["fallback"], stats["triangulated_first"] = True, stats["triangulated"]
            obs = merge_observations(obs, more)
            tri = self._triangulate(index, covisible, obs, stats)
        if tri is None:
            stats["warning"] = (f"{frame.name}: no match with confidence >= {self.conf['min_confidence']}; "
                                "its depth is all invalid")
            return empty

        t0 = time.perf_counter()
        keypoints = obs["keypoints"].astype(np.float64)
        grid_xy = (keypoints + 0.5) * np.array([gw / cam.width, gh / cam.height]) - 0.5
        dconf = densify_mod.merge(self.conf["densify"])
        edge = densify_mod.max_edge_for(dconf, len(covisible), stats["triangulated"])
        stats["wide_fill"] = edge > dconf["max_edge"]
        depth = densify_mod.keypoints_to_grid(grid_xy, tri["depth"], gw, gh, {**dconf, "max_edge": edge},
                                              scale=cam.width / gw)
        stats["times"]["densify"] = time.perf_counter() - t0
        if frame.file_size is not None:  # results speak of the file's pixels, whatever size it was matched at
            from imloc.runtime.matching import rescale_xy

            keypoints = rescale_xy(keypoints, (cam.width, cam.height), frame.file_size)
        return {"depth": depth, "stats": stats, "keypoints": keypoints.astype(np.float32),
                "keypoint_depth": tri["depth"].astype(np.float32), "num_inliers": tri["num_inliers"]}

    def _triangulate(self, index: int, covisible: list[int], obs: dict, stats: dict) -> dict | None:
        """`triangulation.triangulate_pixels` of the observations of frame `index` (None: there are none); sets the
        match, keypoint and triangulated counts in `stats`."""
        stats["matches"] = len(obs["pixel"])
        if stats["matches"] == 0:
            return None
        frame = self.frames[index]
        t0 = time.perf_counter()
        keypoints = obs["keypoints"].astype(np.float64)
        Rs = np.array([self.frames[j].R for j in covisible], np.float64)
        ts = np.array([self.frames[j].t for j in covisible], np.float64)
        R_rel, t_rel = tri_mod.relative_poses(np.asarray(frame.R, np.float64), np.asarray(frame.t, np.float64), Rs, ts)
        tri = tri_mod.triangulate_pixels({"rays": frame.camera.unproject(keypoints), "pixel": obs["pixel"],
                                          "view": obs["view"], "R_rel": R_rel, "t_rel": t_rel,
                                          "bearing": obs["bearing"], "confidence": obs["confidence"],
                                          "focal": mean_focal(frame.camera.K)},
                                         self.conf["triangulation"])
        stats["times"]["triangulate"] += time.perf_counter() - t0
        stats["keypoints"] = len(keypoints)
        stats["triangulated"] = int((tri["depth"] > 0).sum())
        return tri


def keypoint_coverage(features: dict, grid: int = 16) -> float:
    """Fraction of a grid x grid partition of the image holding at least one keypoint of `features` (an extractor's
    `_extract` output); 1.0 where the matcher reports no keypoints of its own (dense and semi-dense matchers)."""
    valid, xy, size = features.get("valid"), features.get("keypoints_work"), features.get("size")
    if valid is None or xy is None or size is None:
        return 1.0
    wh = np.asarray(size, np.float64).reshape(-1)[:2]
    cells = np.clip((np.asarray(xy, np.float64)[np.asarray(valid, bool)] / wh * grid).astype(np.int64), 0, grid - 1)
    return float(len(np.unique(cells[:, 0] * grid + cells[:, 1])) / grid**2)


def merge_observations(a: dict, b: dict) -> dict:
    """Two matchers' observations of one frame as one set: keypoints [Pa + Pb, 2] (one entry per position, so a
    keypoint both found is linked across both), the rest concatenated."""
    kp = np.concatenate([a["keypoints"], b["keypoints"]]).astype(np.float32)
    keypoints, inverse = np.unique(kp, axis=0, return_inverse=True)
    pixel = inverse.ravel()[np.concatenate([a["pixel"], b["pixel"] + len(a["keypoints"])])]
    return {"keypoints": keypoints, "pixel": pixel.astype(np.int64),
            **{k: np.concatenate([a[k], b[k]]) for k in ("view", "bearing", "confidence")}}
