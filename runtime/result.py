"""What a localization gives back and the verdict that decides it: `Prior`, `Outcome` / `Result`, `judge`, timing.

Every input shape (one image: `Localizer.localize`; a rig: `runtime.rig`; a stream: `runtime.tracking`) is a short
driver over the Localizer's public stages (prepare, retrieve, match, lift, estimate) and ends here: `judge` turns a
pose and its support into a status, the only one that counts being `ok`, and `Outcome` carries it with the pose and
the stage times (`StageTimer`, one timer for every driver).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import camera_center
from imloc.runtime.status import Status

STAGES = ("retrieval", "decode", "matching", "lifting", "ransac", "total")


class StageTimer:
    """Seconds per stage of one query: `with timer.stage("matching"): ...` adds to that stage; `total` runs from
    the timer's creation to `done()`. A stage may be timed in several pieces (a rig's cameras, decode inside match)."""

    def __init__(self, stages: tuple[str, ...] = STAGES):
        self.times = dict.fromkeys(stages, 0.0)
        self._start = time.perf_counter()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + seconds

    def done(self) -> dict[str, float]:
        """The stage times, `total` set to the time since the timer started."""
        self.times["total"] = time.perf_counter() - self._start
        return self.times


@dataclass(frozen=True)
class Prior:
    """A position prior: only map images whose camera centre lies within `radius` metres are candidates."""

    position: tuple[float, float, float]
    radius: float

    def __post_init__(self):
        p = np.asarray(self.position, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(f"prior position must be 3 finite numbers, got {self.position!r}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise InputError(f"prior radius must be positive, got {self.radius!r}")


@dataclass
class Outcome:
    """A localization's answer: `status` (`ok` is the only localization; otherwise why not), the pose (`R`, `t`:
    world-to-camera, or world-to-rig; the rejected estimate when support was too low, None when there is none), its
    support and the seconds per stage. The base of `Result`, `runtime.rig.RigResult` and `runtime.tracking
    .TrackResult`."""

    status: Status  # one of status.LOCALIZER_STATUSES (a str Enum: compare with the bare strings)
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    num_correspondences: int = 0
    retrieved: list[tuple[str, float]] = field(default_factory=list)  # (map image name, score), best first
    times: dict[str, float] = field(default_factory=dict)  # seconds per stage, keys STAGES
    message: str = ""
    ransac_iterations: int = 0

    @property
    def success(self) -> bool:
        return self.status == Status.OK

    @property
    def center(self) -> np.ndarray | None:
        """Camera (or rig) centre in world coordinates, [3]; None without a pose."""
        return None if self.R is None else camera_center(self.R, self.t)

    def to_dict(self) -> dict:
        return {
            "status": str(self.status),
            "message": self.message,
            "R": None if self.R is None else np.asarray(self.R).tolist(),
            "t": None if self.t is None else np.asarray(self.t).tolist(),
            "center": None if self.R is None else self.center.tolist(),
            "num_inliers": int(self.num_inliers),
            "inlier_ratio": float(self.inlier_ratio),
            "num_correspondences": int(self.num_correspondences),
            "ransac_iterations": int(self.ransac_iterations),
            "retrieved": [[n, float(s)] for n, s in self.retrieved],
            "times": {k: float(v) for k, v in self.times.items()},
        }


@dataclass
class Result(Outcome):
    """One query image's `Outcome`, with its support per map image."""

    correspondences_per_image: dict[str, int] = field(default_factory=dict)
    inliers_per_image: dict[str, int] = field(default_factory=dict)
    correspondences: dict | None = field(default=None, repr=False)  # points2d, points3d, weights, camera
    skipped: dict[str, str] = field(default_factory=dict)  # retrieved map images left out: name -> why (corrupt)

    def to_dict(self) -> dict:
        return super().to_dict() | {"correspondences_per_image": self.correspondences_per_image,
                                    "inliers_per_image": self.inliers_per_image,
                                    "skipped_map_images": dict(self.skipped)}


def judge(conf: dict, pose_status: str, num_inliers: int, num_correspondences: int,
          spread: Callable[[], tuple[float, str]]) -> tuple[Status, str]:
    """(status, message) of a pose with this support under the Localizer config `conf`: the pose's own status
    (too_few_correspondences reads too_few_matches), else low_inlier_support below min_inliers / min_inlier_ratio, or
    when `spread()` -> (fraction, what) is below min_inlier_spread. `spread` is called only for a pose that passed."""
    status = Status(pose_status) if pose_status != Status.TOO_FEW_CORRESPONDENCES else Status.TOO_FEW_MATCHES
    ratio = num_inliers / max(num_correspondences, 1)
    if status != Status.OK:
        return status, ""
    if num_inliers < conf["min_inliers"] or ratio < conf["min_inlier_ratio"]:
        return Status.LOW_INLIER_SUPPORT, (f"{num_inliers} inliers ({ratio:.1%}) < min_inliers {conf['min_inliers']} "
                                           f"or min_inlier_ratio {conf['min_inlier_ratio']:.1%}")
    fraction, what = spread()
    if fraction < conf["min_inlier_spread"]:
        return Status.LOW_INLIER_SUPPORT, f"inliers cover {fraction:.1%} of {what} (< min_inlier_spread)"
    return status, ""


def inlier_spread(xy: np.ndarray, width: int, height: int) -> float:
    """min over x and y of the 10-90 % percentile range of `xy [N, 2]`, as a fraction of the image side."""
    if len(xy) < 2:
        return 0.0
    lo, hi = np.percentile(xy, [10, 90], axis=0)
    return float(min((hi[0] - lo[0]) / width, (hi[1] - lo[1]) / height))
