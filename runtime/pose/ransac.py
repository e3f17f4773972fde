"""The one LO-RANSAC loop (PoseLib's structure, in batches): sample minimal sets, solve, score on a
subsample with confidence-weighted MSAC, locally optimise every new best model, stop adaptively, then
refine on all inliers with a Cauchy loss."""

from __future__ import annotations

import math
import time

import numpy as np
from imloc.runtime.pose.backends import Kernels
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.estimators import SAMPLE_SIZE, draw_samples
from imloc.runtime.pose.options import PoseResult, RansacOptions
from imloc.runtime.pose.refine import refine_pose
from imloc.runtime.status import Status


def required_iterations(inlier_ratio: float, opt: RansacOptions) -> float:
    """Samples needed so that an all-inlier sample was drawn with probability success_prob (PoseLib rule)."""
    p_good = inlier_ratio**SAMPLE_SIZE
    if p_good >= 1.0:
        return 0.0
    if p_good <= 0.0:
        return math.inf
    return opt.dyn_num_trials_mult * math.log(1.0 - opt.success_prob) / math.log1p(-p_good)


def run_ransac(estimator, opt: RansacOptions, kernels: Kernels) -> PoseResult:
    """Robust pose of `estimator.data` (a `Correspondences`). The estimator provides `generate(samples)`."""
    t_start = time.perf_counter()
    timings = {"solve": 0.0, "score": 0.0, "lo": 0.0, "final": 0.0}
    data: Correspondences = estimator.data
    n = len(data)
    rng = np.random.default_rng(opt.seed)
    sub = data.subset(rng.choice(n, opt.max_score_points, replace=False)) if n > opt.max_score_points else data
    n_sub = len(sub)
    prefilter_order = rng.permutation(n_sub)
    use_prefilter = 0 < opt.prefilter_points < n_sub
    # Confidence-proportional sampling: the stopping rule then uses the confidence mass of the inliers.
    sample_p = data.w / data.w.sum() if opt.weighted_sampling else None

    best_R, best_t, best_score, best_count = None, None, math.inf, 0
    iterations, needed, batch_index = 0, math.inf, 0
    while iterations < opt.max_iterations:
        count = min(opt.batch_size, opt.max_iterations - iterations)
        if iterations >= opt.min_iterations:
            count = min(count, max(1, math.ceil(needed - iterations)))
        samples = draw_samples(rng, n, count, sample_p)
        iterations += count
        t0 = time.perf_counter()
        R, t = estimator.generate(samples)
        timings["solve"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        keep = max(opt.prefilter_min_keep, math.ceil(opt.prefilter_keep * len(R)))
        if use_prefilter and len(R) > keep:
            start = (batch_index * opt.prefilter_points) % n_sub
            window = np.take(prefilter_order, np.arange(start, start + opt.prefilter_points), mode="wrap")
            pre_score, _ = kernels.score_hypotheses(R, t, sub, np.sort(window))
            chosen = np.sort(np.argpartition(pre_score, keep - 1)[:keep])
            R, t = R[chosen], t[chosen]
        batch_index += 1
        if len(R):
            scores, counts = kernels.score_hypotheses(R, t, sub)
            j = int(np.argmin(scores))
        timings["score"] += time.perf_counter() - t0

        if len(R) and scores[j] < best_score:
            best_R, best_t, best_score, best_count = R[j], t[j], float(scores[j]), int(counts[j])
            if opt.lo_iterations > 0:
                t0 = time.perf_counter()
                R_lo, t_lo, _ = refine_pose(
                    best_R, best_t, sub, kernels.normal_equations, "truncated", sub.thr2, opt.lo_iterations
                )
                s_lo, c_lo = kernels.score_hypotheses(R_lo[None], t_lo[None], sub)
                if s_lo[0] < best_score:
                    best_R, best_t, best_score, best_count = R_lo, t_lo, float(s_lo[0]), int(c_lo[0])
                timings["lo"] += time.perf_counter() - t0
            if opt.weighted_sampling:
                inl = kernels.squared_residuals(best_R, best_t, sub) < sub.thr2
                needed = required_iterations(float(sub.w[inl].sum() / sub.w.sum()), opt)
            else:
                needed = required_iterations(best_count / n_sub, opt)
        if iterations >= max(opt.min_iterations, needed):
            break

    def result(status: Status, R=None, t=None, inliers=None, score=math.inf) -> PoseResult:
        timings["total"] = time.perf_counter() - t_start
        return PoseResult(
            R, t, np.zeros(n, dtype=bool) if inliers is None else inliers, score, iterations, status,
            backend=kernels.name, time_s=timings["total"], timings=timings,
        )

    if best_R is None:
        return result(Status.NO_CONSENSUS)
    t0 = time.perf_counter()
    inliers = kernels.squared_residuals(best_R, best_t, data) < data.thr2
    if opt.final_refinement and inliers.sum() >= opt.min_inliers:
        inl = data.subset(np.flatnonzero(inliers))
        best_R, best_t, _ = refine_pose(
            best_R, best_t, inl, kernels.normal_equations, "cauchy", inl.thr2 * opt.final_loss_scale**2,
            opt.final_iterations,
        )
        inliers = kernels.squared_residuals(best_R, best_t, data) < data.thr2
        best_score = float(kernels.score_hypotheses(best_R[None], best_t[None], sub)[0][0])
    timings["final"] = time.perf_counter() - t0
    if inliers.sum() < max(opt.min_inliers, SAMPLE_SIZE + 1):
        return result(Status.NO_CONSENSUS, inliers=inliers, score=best_score)
    return result(Status.OK, best_R, best_t, inliers, best_score)
