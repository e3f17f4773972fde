"""Streams: localize the frames of one camera in time order, from the previous pose instead of from scratch.

The previous pose, moved by the relative motion the device reports (VIO; identity without one), predicts this
frame's pose. Map images are chosen by predicted frustum overlap (the share of each map image's stored surface,
sampled once from its depth, that falls inside the predicted view, scaled by the cosine between the optical axes),
with no retrieval; the query is matched against those only and the pose comes from a local optimisation started at
the prediction (LO-RANSAC seeded with it when that fails, or always with pose "ransac"). Tracking is lost when
support is low (the Localizer's min_inliers / ratio / spread) or, given a motion, when the pose disagrees with the
prediction by more than max_motion_error_m / max_motion_error_deg: the frame is then localized globally
(`Localizer.localize`), and the stream goes on from that pose.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.geometry import Camera, pose_errors
from imloc.runtime import lifting as lifting_mod
from imloc.runtime.localizer import Result, inlier_spread
from imloc.runtime.matching import SparseMatcher
from imloc.runtime.rig import match_images, rigid_pair
from imloc.runtime.status import Status

if TYPE_CHECKING:
    from imloc.runtime.localizer import Localizer

default_conf = {
    # map images matched per tracked frame (global localization matches retrieval.topk = 5); 7-Scenes s25 micro, every
    # 10th frame: 2 keeps the error and recall of 3 at 0.28 instead of 0.38 CPU-s per frame (RESULTS, rigs and streams)
    "num_images": 2,
    "min_overlap": 0.1,  # below this predicted overlap a map image is not matched; none left: tracking lost
    "grid": [16, 12],  # depth samples per map image (columns, rows) for the overlap test
    # query keypoints matched against a map image: only those inside the predicted footprint of that image (the
    # bounding box of its depth samples projected into the predicted view, grown by guide_margin of the image
    # side); the mutual-NN cost is query x map keypoints. 0: off (every query keypoint)
    "guide_margin": 0.15,
    "pose": "lo",  # lo: local optimisation from the prediction, seeded LO-RANSAC if that fails | ransac: seeded always
    "ransac_min_iterations": 200,  # the seeded LO-RANSAC's (the prediction is a good first model)
    "max_motion_error_m": 0.10,  # pose vs motion-predicted pose beyond either bound: tracking lost (with a motion)
    "max_motion_error_deg": 5.0,
}
MODES = ("track", "global")  # TrackResult.mode: served from the previous pose, or by global localization


@dataclass
class TrackResult(Result):
    mode: str = "track"
    lost_reason: str = ""  # why this frame went global: no_previous_pose | no_overlap | low_support | motion...
    selected: list[tuple[str, float]] = field(default_factory=list)  # (map image, predicted overlap) when tracked

    @property
    def served_without_retrieval(self) -> bool:
        return self.mode == "track"

    def to_dict(self) -> dict:
        return super().to_dict() | {"mode": self.mode, "lost_reason": self.lost_reason,
                                    "served_without_retrieval": self.served_without_retrieval,
                                    "selected": [[n, float(s)] for n, s in self.selected]}


def compose_motion(R: np.ndarray, t: np.ndarray, motion) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose after `motion` (current_from_previous camera: x_cur = Rm x_prev + tm)."""
    Rm, tm = rigid_pair(motion, "motion")
    return Rm @ R, Rm @ t + tm


class Tracker:
    """The state of one stream: the previous world-to-camera pose (None: localize the next frame globally)."""

    def __init__(self, localizer: Localizer, conf: dict | None = None):
        self.loc = localizer
        self.conf = merge_conf(default_conf, conf, "tracking", name="tracking")
        if self.conf["pose"] not in ("lo", "ransac"):
            from imloc.core.errors import InputError

            raise InputError(f"tracking.pose must be 'lo' or 'ransac', got {self.conf['pose']!r}")
        self.previous: tuple[np.ndarray, np.ndarray] | None = None
        self._samples: list[np.ndarray] | None = None  # world points per map image (overlap test)
        self._axes: np.ndarray | None = None

    def reset(self) -> None:
        self.previous = None

    # -- map image selection --------------------------------------------------------------------------
    def _map_samples(self) -> list[np.ndarray]:
        """A grid of each map image's pixels lifted through its stored depth, once per map: [M_i, 3] world."""
        if self._samples is None:
            loc, (gw, gh) = self.loc, self.conf["grid"]
            samples, axes = [], []
            for i, im in enumerate(loc.reader.images):
                rgb_cam, depth_cam, depth = loc.reader.rgb_camera(i), loc.reader.depth_camera(i), loc.maps.depth(i)
                axes.append(im.R[2])
                if depth is None:
                    samples.append(np.zeros((0, 3)))
                    continue
                xs = (np.arange(gw) + 0.5) * rgb_cam.width / gw - 0.5
                ys = (np.arange(gh) + 0.5) * rgb_cam.height / gh - 0.5
                xy = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
                pts, valid = lifting_mod.lift(xy, depth, rgb_cam, depth_cam, im.R, im.t,
                                              {**loc.conf["lifting"], "interpolation": "nearest"})
                samples.append(pts[valid])
            self._samples, self._axes = samples, np.array(axes)
        return self._samples

    def overlaps(self, R: np.ndarray, t: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Predicted overlap [N map images] in [0, 1] of a view (R, t, camera) with each map image, and the
        footprints [N, 4] (x0, y0, x1, y1: bounding box of each map image's samples inside the view)."""
        samples = self._map_samples()
        out = np.zeros(len(samples))
        boxes = np.zeros((len(samples), 4))
        for i, X in enumerate(samples):
            if len(X) == 0:
                continue
            Xc = X @ R.T + t
            front = Xc[:, 2] > 1e-3
            u, v = camera.project(np.where(front[:, None], Xc, (0.0, 0.0, 1.0))).T  # points behind: not inside
            inside = front & (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5)
            out[i] = inside.mean()
            if inside.any():
                boxes[i] = u[inside].min(), v[inside].min(), u[inside].max(), v[inside].max()
        # a surface seen from another side or at a grazing angle hardly matches: weigh by the axes' cosine
        return out * np.clip(self._axes @ R[2], 0.0, 1.0), boxes

    def select(self, R: np.ndarray, t: np.ndarray, camera: Camera) -> tuple[list[tuple[int, float]], np.ndarray]:
        """[(map image, overlap)] best first, at most num_images, and their footprints [len, 4]."""
        ov, boxes = self.overlaps(R, t, camera)
        order = [int(i) for i in np.argsort(-ov, kind="stable")[: int(self.conf["num_images"])]
                 if ov[i] >= self.conf["min_overlap"]]
        return [(i, float(ov[i])) for i in order], boxes[order]

    def _match(self, image: np.ndarray, camera: Camera, indices: list[int], boxes: np.ndarray):
        """`rig.match_images`, each map image matched only by the query keypoints in its footprint."""
        margin = float(self.conf["guide_margin"])
        matcher = self.loc.matcher
        # only the mutual-NN matcher selects query rows by "valid" before matching (LightGlue filters after it)
        if not margin or type(matcher) is not SparseMatcher or matcher.matcher is not None:
            return match_images(self.loc, image, indices)
        t0 = time.perf_counter()
        depths = {i: self.loc.maps.depth(i) for i in indices}
        images = matcher.prefetch(indices)
        t1 = time.perf_counter()
        query = matcher.extract_query(image)
        xy = query["keypoints"]
        grow = margin * max(camera.width, camera.height)
        matches = []
        for i, (x0, y0, x1, y1) in zip(indices, boxes):
            inside = ((xy[:, 0] >= x0 - grow) & (xy[:, 0] <= x1 + grow)
                      & (xy[:, 1] >= y0 - grow) & (xy[:, 1] <= y1 + grow))
            matches.append(matcher.match(query | {"valid": query["valid"] & inside}, i, images.get(i)))
        return matches, depths, {"decode": t1 - t0, "matching": time.perf_counter() - t1}

    # -- one frame ------------------------------------------------------------------------------------
    def track(self, image: np.ndarray | str | os.PathLike, camera: Camera, motion=None) -> TrackResult:
        loc = self.loc
        t_start = time.perf_counter()
        predicted = None
        if self.previous is not None:
            predicted = compose_motion(*self.previous, motion) if motion is not None else self.previous
        elif motion is not None:
            rigid_pair(motion, "motion")  # bad input is an error whatever the state
        if predicted is None:
            return self._global(image, camera, "no_previous_pose", t_start, {})
        prepared, cam = loc.prepare(image, camera)
        times = {"selection": 0.0, "retrieval": 0.0, "decode": 0.0, "matching": 0.0, "lifting": 0.0, "ransac": 0.0}
        t0 = time.perf_counter()
        selected, boxes = self.select(*predicted, cam)
        times["selection"] = time.perf_counter() - t0
        if not selected:
            return self._global(image, camera, "no_overlap", t_start, times)
        indices = [i for i, _ in selected]
        matches, depths, stage = self._match(prepared, cam, indices, boxes)
        times.update(stage)
        t0 = time.perf_counter()
        p2d, p3d, w, owner = loc._lift(indices, matches, depths)
        times["lifting"] = time.perf_counter() - t0
        if len(p2d) < max(4, loc.conf["min_correspondences"]):
            return self._global(image, camera, f"too_few_matches: {len(p2d)}", t_start, times)
        t0 = time.perf_counter()
        pose = self._estimate(p2d, p3d, w, cam, predicted)
        times["ransac"] = time.perf_counter() - t0
        inliers = np.asarray(pose.inliers, dtype=bool)
        n_in, ratio = int(inliers.sum()), float(inliers.mean())
        status, message = loc.verdict(pose.status, n_in, len(p2d),
                                      lambda: (inlier_spread(p2d[inliers], cam.width, cam.height), "the image"))
        reason = ""
        if status != Status.OK:
            reason = f"low_support: {message or status}"
        elif motion is not None:
            dt, dr = pose_errors(pose.R, pose.t, *predicted)
            if dt > self.conf["max_motion_error_m"] or dr > self.conf["max_motion_error_deg"]:
                reason = f"motion_disagreement: {dt:.3f} m, {dr:.2f} deg from the motion's prediction"
        if reason:
            return self._global(image, camera, reason, t_start, times)
        self.previous = (pose.R, pose.t)
        times["total"] = time.perf_counter() - t_start
        names = loc.names
        return TrackResult(
            Status.OK, R=pose.R, t=pose.t, num_inliers=n_in, inlier_ratio=ratio, num_correspondences=len(p2d),
            correspondences_per_image={names[i]: int((owner == k).sum()) for k, i in enumerate(indices)},
            inliers_per_image={names[i]: int(inliers[owner == k].sum()) for k, i in enumerate(indices)},
            times=times, ransac_iterations=int(pose.num_iterations), mode="track",
            selected=[(names[i], s) for i, s in selected])

    def _estimate(self, p2d, p3d, w, camera: Camera, predicted):
        from dataclasses import replace

        from imloc.runtime.pose import estimate_absolute_pose, refine_absolute_pose

        if camera.has_distortion:  # the solvers are pinhole
            p2d, camera = camera.undistort_points(p2d), camera.without_distortion()
        backend = self.loc.conf["ransac"]["backend"]
        if self.conf["pose"] == "lo":
            pose = refine_absolute_pose(p2d, p3d, camera, predicted, w, self.loc.ransac_options, backend)
            n_in, conf = pose.num_inliers, self.loc.conf
            if pose.ok and n_in >= conf["min_inliers"] and n_in >= conf["min_inlier_ratio"] * len(p2d):
                return pose
        opt = replace(self.loc.ransac_options, min_iterations=int(self.conf["ransac_min_iterations"]))
        return estimate_absolute_pose(p2d, p3d, camera, w, opt, backend, initial_pose=predicted)

    def _global(self, image, camera: Camera, reason: str, t_start: float, spent: dict) -> TrackResult:
        res = self.loc.localize(image, camera)
        self.previous = (res.R, res.t) if res.success else None
        times = dict(res.times)
        for k, v in spent.items():  # the failed tracking attempt is part of this frame's cost
            times[k] = times.get(k, 0.0) + v
        times["total"] = time.perf_counter() - t_start
        fields = {k: getattr(res, k) for k in Result.__dataclass_fields__ if k != "times"}
        return TrackResult(**fields, times=times, mode="global", lost_reason=reason)
