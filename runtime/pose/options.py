"""`RansacOptions` (strict dataclass) and `PoseResult`, the public types of `imloc.runtime.pose`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from imloc.core.errors import InputError
from imloc.runtime.status import Status


@dataclass(frozen=True)
class RansacOptions:
    """LO-RANSAC settings. Defaults follow PoseLib's `RansacOptions` where it has one."""

    max_reproj_error: float = 12.0  # inlier threshold, pixels
    max_iterations: int = 100_000  # minimal samples drawn at most
    min_iterations: int = 1000
    success_prob: float = 0.9999
    dyn_num_trials_mult: float = 3.0
    batch_size: int = 1000  # minimal samples solved and scored together
    max_score_points: int = 10_000  # hypotheses are scored on a uniform subsample of this size
    # Pre-filter: every hypothesis of a batch is scored on `prefilter_points` of the subsample and only the
    # best `prefilter_keep` fraction (at least `prefilter_min_keep`) is scored on the whole subsample.
    # 0 scores every hypothesis on the whole subsample (slow in numpy: 2000 x 10 000 residuals per batch).
    prefilter_points: int = 128
    prefilter_keep: float = 0.02
    prefilter_min_keep: int = 16
    # Draw minimal samples with probability proportional to the match confidence (not in PoseLib): far fewer
    # samples when confident matches are mostly right; the stopping rule uses the inliers' confidence mass.
    weighted_sampling: bool = False
    lo_iterations: int = 25  # LM iterations of the local optimisation (truncated loss, subsample)
    # Local optimisation of runner-ups (not in PoseLib): the best `lo_runner_ups` hypotheses by raw score that were
    # not a new best are locally optimised at the end, where the best model's inlier ratio is below
    # `runner_ups_below`, and one that then scores better replaces it. With few, noisy inliers a sample from the right
    # basin scores worse raw than an optimised wrong pose and is never optimised itself (nerf-synthetic-mic-sparse8:
    # poses 22-163 cm off at a worse MSAC score than the one found with more samples). Paired over 3 seeds:
    # mic-sparse8 9.14 -> 8.43 cm full, 10.89 -> 8.81 cm micro, mic micro 1.66 -> 1.59 cm, the other sets tied; 0.35
    # leaves queries with many inliers (7-Scenes: 0.5) as they were, at no cost (docs/RESULTS.md, "Sparse captures")
    lo_runner_ups: int = 4
    runner_ups_below: float = 0.35
    final_refinement: bool = True
    final_iterations: int = 100  # LM iterations of the final Cauchy refinement on all inliers
    final_loss_scale: float = 0.5  # Cauchy scale as a fraction of max_reproj_error (PoseLib: 0.5)
    min_inliers: int = 6  # fewer inliers than this -> status no_consensus
    seed: int = 0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            wanted = bool if f.type == "bool" else (int, np.integer) if f.type == "int" else (int, float, np.number)
            if isinstance(v, bool) != (f.type == "bool") or not isinstance(v, wanted):
                raise InputError(f"RansacOptions.{f.name} must be of type {f.type}, got {v!r}")
        positive = ("max_reproj_error", "max_iterations", "batch_size", "max_score_points", "dyn_num_trials_mult")
        for name in positive:
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise InputError(f"RansacOptions.{name} must be positive, got {getattr(self, name)!r}")
        non_negative = ("min_iterations", "prefilter_points", "prefilter_min_keep", "lo_iterations", "lo_runner_ups",
                        "final_iterations", "min_inliers", "final_loss_scale")
        for name in non_negative:
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise InputError(f"RansacOptions.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 < self.success_prob < 1.0:
            raise InputError(f"RansacOptions.success_prob must be in (0, 1), got {self.success_prob!r}")
        if not 0.0 <= self.runner_ups_below <= 1.0:
            raise InputError(f"RansacOptions.runner_ups_below must be in [0, 1], got {self.runner_ups_below!r}")
        if not 0.0 < self.prefilter_keep <= 1.0:
            raise InputError(f"RansacOptions.prefilter_keep must be in (0, 1], got {self.prefilter_keep!r}")

    @classmethod
    def from_dict(cls, d: dict) -> RansacOptions:
        """Build from a config dict; unknown keys are an error (a typo must not silently use a default)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown RansacOptions key(s) {unknown}; known: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class PoseResult:
    """Outcome of one robust pose estimation. `R`, `t` (world-to-camera, or world-to-rig) are None unless ok.

    score: confidence-weighted MSAC score of the returned pose on the scoring subsample, in focal-normalised
    squared units (lower is better). timings: seconds per stage (solve, score, lo, final, total).
    """

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray
    score: float
    num_iterations: int
    status: Status  # one of status.POSE_STATUSES
    backend: str = "numpy"
    time_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == Status.OK

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))
