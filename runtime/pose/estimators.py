"""Estimators for the robust loop: they draw minimal samples and turn them into pose hypotheses.
Scoring and refinement are shared (they only need `Correspondences`), so an estimator is just
its data and its minimal solver, as in PoseLib's design."""

from __future__ import annotations

import numpy as np
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.gp3p import gp3p
from imloc.runtime.pose.p3p import p3p

SAMPLE_SIZE = 3


def draw_samples(rng: np.random.Generator, n: int, count: int, p: np.ndarray | None = None) -> np.ndarray:
    """`count` minimal samples of 3 distinct indices in [0, n): [count, 3]; drawn with probabilities p if given."""

    def draw(size):
        return rng.integers(0, n, size=size) if p is None else rng.choice(n, size=size, p=p)

    s = draw((count, SAMPLE_SIZE))
    for _ in range(1000):
        dup = (s[:, 0] == s[:, 1]) | (s[:, 0] == s[:, 2]) | (s[:, 1] == s[:, 2])
        if not dup.any():
            return s
        s[dup] = draw((int(dup.sum()), SAMPLE_SIZE))
    return s[~dup]  # only with (almost) all probability mass on fewer than 3 points


class AbsolutePoseEstimator:
    """One pinhole camera: P3P (Lambda Twist) on focal-normalised points."""

    def __init__(self, data: Correspondences, device_p3p=None):
        self.data = data
        self.bearings = np.concatenate([data.x, np.ones((len(data), 1))], axis=1)
        self.device_p3p = device_p3p  # a backend's P3P on its own copy of the points (same solutions)

    def generate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """samples [B, 3] -> every valid hypothesis R [M, 3, 3], t [M, 3]."""
        if self.device_p3p is not None:
            return self.device_p3p(samples, self.data)
        R, t, valid = p3p(self.bearings[samples], self.data.X[samples])
        return R[valid], t[valid]


class GeneralizedAbsolutePoseEstimator:
    """A calibrated camera rig: gP3P on rays (origin, direction) expressed in the rig frame."""

    def __init__(self, data: Correspondences):
        self.data = data
        cam = data.cam_index
        bearings = np.concatenate([data.x, np.ones((len(data), 1))], axis=1)
        Rc, tc = data.cam_R[cam], data.cam_t[cam]
        self.origins = -np.einsum("nji,nj->ni", Rc, tc)  # camera centres in the rig frame
        self.directions = np.einsum("nji,nj->ni", Rc, bearings)

    def generate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t, valid = gp3p(self.origins[samples], self.directions[samples], self.data.X[samples])
        return R[valid], t[valid]
