"""The one LO-RANSAC loop (PoseLib's structure, in batches): sample minimal sets, solve, score on a
subsample with confidence-weighted MSAC, locally optimise every new best model (and, at the end, the best
runner-ups: `lo_runner_ups`), stop adaptively, then
refine on all inliers with a Cauchy loss. An initial pose (a tracker's prediction) can seed the loop as its
first model, or replace sampling altogether (`refine_from_pose`: local optimisation and the final stage only)."""

from __future__ import annotations

import math
import time

import numpy as np
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.estimators import draw_samples
from imloc.runtime.pose.kernels import Kernels
from imloc.runtime.pose.options import PoseResult, RansacOptions
from imloc.runtime.pose.refine import refine_pose
from imloc.runtime.status import Status


def required_iterations(inlier_ratio: float, opt: RansacOptions, sample_size: int) -> float:
    """Samples of `sample_size` points needed so that an all-inlier one was drawn with probability success_prob
    (PoseLib rule)."""
    p_good = inlier_ratio**sample_size
    if p_good >= 1.0:
        return 0.0
    if p_good <= 0.0:
        return math.inf
    return opt.dyn_num_trials_mult * math.log(1.0 - opt.success_prob) / math.log1p(-p_good)


def _scoring_subset(data: Correspondences, opt: RansacOptions, rng: np.random.Generator) -> Correspondences:
    n = len(data)
    return data.subset(rng.choice(n, opt.max_score_points, replace=False)) if n > opt.max_score_points else data


def _local_optimisation(R, t, score, count, sub: Correspondences, opt: RansacOptions, kernels: Kernels,
                        scales: tuple[float, ...] = (1.0,)):
    """Truncated-loss LM of (R, t) on the scoring subsample, at each threshold scale in turn (coarse to fine);
    kept only where it lowers the MSAC score. Returns (R, t, score, count)."""
    R_lo, t_lo = R, t
    for s in scales:
        R_lo, t_lo, _ = refine_pose(R_lo, t_lo, sub, kernels.normal_equations, "truncated", sub.thr2 * s * s,
                                    opt.lo_iterations)
    s_lo, c_lo = kernels.score_hypotheses(R_lo[None], t_lo[None], sub)
    if s_lo[0] < score:
        return R_lo, t_lo, float(s_lo[0]), int(c_lo[0])
    return R, t, score, count


def _keep_best(pool, R, t, scores, counts, k: int):
    """The `k` lowest-score hypotheses of `pool` and the new ones."""
    if pool is not None:
        R, t, scores, counts = (np.concatenate([a, b]) for a, b in zip(pool, (R, t, scores, counts)))
    order = np.argsort(scores, kind="stable")[:k]
    return R[order], t[order], scores[order], counts[order]


def run_ransac(estimator, opt: RansacOptions, kernels: Kernels, initial: tuple | None = None) -> PoseResult:
    """Robust pose of `estimator.data` (a `Correspondences`). The estimator provides `sample_size` and
    `generate(samples)`; scoring and refinement are the kernels'.
    `initial` (R [3, 3], t [3]), in the data's frame: scored (and locally optimised) before any sample."""
    t_start = time.perf_counter()
    timings = {"solve": 0.0, "score": 0.0, "lo": 0.0, "final": 0.0}
    data: Correspondences = estimator.data
    sample_size = estimator.sample_size
    n = len(data)
    rng = np.random.default_rng(opt.seed)
    sub = _scoring_subset(data, opt, rng)
    n_sub = len(sub)
    prefilter_order = rng.permutation(n_sub)
    use_prefilter = 0 < opt.prefilter_points < n_sub
    # Confidence-proportional sampling: the stopping rule then uses the confidence mass of the inliers.
    sample_p = data.w / data.w.sum() if opt.weighted_sampling else None

    best_R, best_t, best_score, best_count = None, None, math.inf, 0
    pool = None  # runner-ups (R [K, 3, 3], t [K, 3], score [K], count [K]), opt.lo_runner_ups
    iterations, needed, batch_index = 0, math.inf, 0
    if initial is not None:
        t0 = time.perf_counter()
        R0, t0_ = (np.asarray(v, dtype=np.float64) for v in initial)
        s0, c0 = kernels.score_hypotheses(R0[None], t0_[None], sub)
        best_R, best_t, best_score, best_count = R0, t0_, float(s0[0]), int(c0[0])
        if opt.lo_iterations > 0:
            best_R, best_t, best_score, best_count = _local_optimisation(best_R, best_t, best_score, best_count,
                                                                         sub, opt, kernels)
        needed = _needed(best_R, best_t, best_count, sub, opt, kernels, sample_size)
        timings["lo"] += time.perf_counter() - t0
    while iterations < opt.max_iterations:
        count = min(opt.batch_size, opt.max_iterations - iterations)
        if iterations >= opt.min_iterations:
            count = min(count, max(1, math.ceil(needed - iterations)))
        samples = draw_samples(rng, n, count, sample_size, sample_p)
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

        new_best = bool(len(R)) and scores[j] < best_score
        if opt.lo_runner_ups and len(R):
            others = np.ones(len(R), bool)
            others[j] = not new_best
            pool = _keep_best(pool, R[others], t[others], scores[others], counts[others], opt.lo_runner_ups)
        if new_best:
            best_R, best_t, best_score, best_count = R[j], t[j], float(scores[j]), int(counts[j])
            if opt.lo_iterations > 0:
                t0 = time.perf_counter()
                best_R, best_t, best_score, best_count = _local_optimisation(best_R, best_t, best_score,
                                                                             best_count, sub, opt, kernels)
                timings["lo"] += time.perf_counter() - t0
            needed = _needed(best_R, best_t, best_count, sub, opt, kernels, sample_size)
        if iterations >= max(opt.min_iterations, needed):
            break
    if pool is not None and opt.lo_iterations > 0 and best_count < opt.runner_ups_below * n_sub:
        t0 = time.perf_counter()
        for R_, t_, s_, c_ in zip(*pool):
            R_lo, t_lo, s_lo, c_lo = _local_optimisation(R_, t_, float(s_), int(c_), sub, opt, kernels)
            if s_lo < best_score:
                best_R, best_t, best_score, best_count = R_lo, t_lo, s_lo, c_lo
        timings["lo"] += time.perf_counter() - t0
    return _finish(best_R, best_t, best_score, estimator, sub, opt, kernels, timings, iterations, t_start)


def refine_from_pose(estimator, initial: tuple, opt: RansacOptions, kernels: Kernels,
                     scales: tuple[float, ...] = (4.0, 2.0, 1.0)) -> PoseResult:
    """No sampling: the truncated-loss local optimisation from `initial` (R, t), with the inlier threshold
    shrinking through `scales` (a prediction a few thresholds off still pulls in), then the final stage.
    A wrong prediction ends in too few inliers (status no_consensus), for the caller to fall back."""
    t_start = time.perf_counter()
    timings = {"solve": 0.0, "score": 0.0, "lo": 0.0, "final": 0.0}
    sub = _scoring_subset(estimator.data, opt, np.random.default_rng(opt.seed))
    R0, t0_ = (np.asarray(v, dtype=np.float64) for v in initial)
    t0 = time.perf_counter()
    s0, c0 = kernels.score_hypotheses(R0[None], t0_[None], sub)
    R, t, score, _ = _local_optimisation(R0, t0_, float(s0[0]), int(c0[0]), sub, opt, kernels, scales)
    timings["lo"] = time.perf_counter() - t0
    return _finish(R, t, score, estimator, sub, opt, kernels, timings, 0, t_start)


def _needed(R, t, count: int, sub: Correspondences, opt: RansacOptions, kernels: Kernels, sample_size: int) -> float:
    if opt.weighted_sampling:
        inl = kernels.squared_residuals(R, t, sub) < sub.thr2
        return required_iterations(float(sub.w[inl].sum() / sub.w.sum()), opt, sample_size)
    return required_iterations(count / len(sub), opt, sample_size)


def _finish(best_R, best_t, best_score: float, estimator, sub: Correspondences, opt: RansacOptions,
            kernels: Kernels, timings: dict, iterations: int, t_start: float) -> PoseResult:
    """Final Cauchy refinement on all inliers of the best model and the verdict."""
    data: Correspondences = estimator.data
    n = len(data)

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
    if inliers.sum() < max(opt.min_inliers, estimator.sample_size + 1):
        return result(Status.NO_CONSENSUS, inliers=inliers, score=best_score)
    return result(Status.OK, best_R, best_t, inliers, best_score)
