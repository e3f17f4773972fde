"""Estimators for the robust loop (PoseLib's shape): each carries its data, its minimal sample size and its
minimal solver, and turns minimal samples into pose hypotheses. Scoring and refinement are the backend's
(`kernels.Kernels`, on `Correspondences`), so the loop never knows which estimator or backend it runs."""

from __future__ import annotations

import numpy as np
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.gp3p import gp3p
from imloc.runtime.pose.kernels import Kernels


def draw_samples(rng: np.random.Generator, n: int, count: int, sample_size: int,
                 p: np.ndarray | None = None) -> np.ndarray:
    """`count` minimal samples of `sample_size` distinct indices in [0, n): [count, sample_size]; drawn with
    probabilities p if given."""

    def draw(size):
        return rng.integers(0, n, size=size) if p is None else rng.choice(n, size=size, p=p)

    s = draw((count, sample_size))
    for _ in range(1000):
        ordered = np.sort(s, axis=1)
        dup = (ordered[:, 1:] == ordered[:, :-1]).any(axis=1)
        if not dup.any():
            return s
        s[dup] = draw((int(dup.sum()), sample_size))
    return s[~dup]  # only with (almost) all probability mass on fewer than sample_size points


class AbsolutePoseEstimator:
    """One pinhole camera: P3P (Lambda Twist) on focal-normalised points, solved by the backend's kernel."""

    sample_size = 3

    def __init__(self, data: Correspondences, kernels: Kernels):
        self.data = data
        self.solve = kernels.p3p

    def generate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """samples [B, 3] -> every valid hypothesis R [M, 3, 3], t [M, 3]."""
        return self.solve(samples, self.data)


class GeneralizedAbsolutePoseEstimator:
    """A calibrated camera rig: gP3P on rays (origin, direction) expressed in the rig frame."""

    sample_size = 3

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
