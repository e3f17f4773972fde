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
from dataclasses import dataclass, field, replace

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.geometry import Camera, pose_errors
from imloc.runtime import lifting as lifting_mod
from imloc.runtime.matching import SparseMatcher
from imloc.runtime.result import Result, StageTimer
from imloc.runtime.rig import rigid_pair
from imloc.runtime.stages import Lifted, Stages
from imloc.runtime.status import Status

TRACK_STAGES = ("selection", "retrieval", "decode", "matching", "lifting", "ransac")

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

    def __init__(self, localizer: Stages, conf: dict | None = None):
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

    def _guide(self, camera: Camera, indices: list[int], boxes: np.ndarray):
        """`Localizer.match`'s guide: each map image matched only by the query keypoints inside its predicted footprint
        (None: every keypoint, for matchers that do not select query rows by "valid" before matching, LightGlue)."""
        margin = float(self.conf["guide_margin"])
        matcher = self.loc.matcher
        if not margin or type(matcher) is not SparseMatcher or matcher.matcher is not None:
            return None
        grow = margin * max(camera.width, camera.height)
        footprint = {i: box for i, box in zip(indices, boxes)}

        def guide(index: int, query: dict) -> dict:
            x0, y0, x1, y1 = footprint[index]
            xy = query["keypoints"]
            inside = ((xy[:, 0] >= x0 - grow) & (xy[:, 0] <= x1 + grow)
                      & (xy[:, 1] >= y0 - grow) & (xy[:, 1] <= y1 + grow))
            return query | {"valid": query["valid"] & inside}

        return guide

    # -- one frame ------------------------------------------------------------------------------------
    def track(self, image: np.ndarray | str | os.PathLike, camera: Camera, motion=None) -> TrackResult:
        loc = self.loc
        timer = StageTimer(TRACK_STAGES)
        predicted = None
        if self.previous is not None:
            predicted = compose_motion(*self.previous, motion) if motion is not None else self.previous
        elif motion is not None:
            rigid_pair(motion, "motion")  # bad input is an error whatever the state
        if predicted is None:
            return self._global(image, camera, "no_previous_pose")
        prepared, cam = loc.prepare(image, camera)
        with timer.stage("selection"):
            selected, boxes = self.select(*predicted, cam)
        if not selected:
            return self._global(image, camera, "no_overlap", timer)
        indices = [i for i, _ in selected]
        found = loc.match(prepared, indices, timer, self._guide(cam, indices, boxes))
        with timer.stage("lifting"):
            lifted = loc.lift(found)
        if loc.too_few(len(lifted)):
            return self._global(image, camera, f"too_few_matches: {len(lifted)}", timer)
        with timer.stage("ransac"):
            pose = self._estimate(lifted, cam, predicted)
        status, message, inliers = loc.judge(pose, lifted, cam)
        reason = self._lost(status, message, pose, motion, predicted)
        if reason:
            return self._global(image, camera, reason, timer)
        self.previous = (pose.R, pose.t)
        return TrackResult(
            Status.OK, R=pose.R, t=pose.t, num_inliers=int(inliers.sum()), inlier_ratio=float(inliers.mean()),
            num_correspondences=len(lifted), correspondences_per_image=lifted.per_image(loc.names),
            inliers_per_image=lifted.per_image(loc.names, inliers), times=timer.done(),
            ransac_iterations=int(pose.num_iterations), mode="track", skipped=found.skipped,
            selected=[(loc.names[i], s) for i, s in selected])

    def _lost(self, status: Status, message: str, pose, motion, predicted) -> str:
        """Why tracking is lost with this pose ("" when it is not): low support, or a pose far from the motion's."""
        if status != Status.OK:
            return f"low_support: {message or status}"
        if motion is not None:
            dt, dr = pose_errors(pose.R, pose.t, *predicted)
            if dt > self.conf["max_motion_error_m"] or dr > self.conf["max_motion_error_deg"]:
                return f"motion_disagreement: {dt:.3f} m, {dr:.2f} deg from the motion's prediction"
        return ""

    def _estimate(self, lifted: Lifted, camera: Camera, predicted):
        from imloc.runtime.pose import refine_absolute_pose

        loc = self.loc
        if self.conf["pose"] == "lo":
            pose = refine_absolute_pose(lifted.points2d, lifted.points3d, camera, predicted, lifted.weights,
                                        loc.ransac_options, loc.conf["ransac"]["backend"])
            n_in, conf = pose.num_inliers, loc.conf
            if pose.ok and n_in >= conf["min_inliers"] and n_in >= conf["min_inlier_ratio"] * len(lifted):
                return pose
        opt = replace(loc.ransac_options, min_iterations=int(self.conf["ransac_min_iterations"]))
        return loc.estimate(lifted, camera, opt, initial_pose=predicted)

    def _global(self, image, camera: Camera, reason: str, timer: StageTimer | None = None) -> TrackResult:
        """The frame localized globally (`timer`: the tracking attempt's stages, part of this frame's cost)."""
        start = timer or StageTimer(())
        res = self.loc.localize(image, camera)
        self.previous = (res.R, res.t) if res.success else None
        times = dict(res.times)
        for k, v in start.times.items():
            times[k] = times.get(k, 0.0) + v
        times["total"] = start.done()["total"]
        fields = {k: getattr(res, k) for k in Result.__dataclass_fields__ if k != "times"}
        return TrackResult(**fields, times=times, mode="global", lost_reason=reason)
