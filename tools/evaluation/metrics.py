"""Localization metrics: per-query pose errors, medians, recall at (metres, degrees) thresholds.

Translation error is the distance between camera centres, rotation error the angle of
R_est R_gt^T (`geometry.pose_errors`). A query without an estimate counts as a failure with
infinite errors, so it lowers recall and raises the median (hloc counts it the same way).
A false accept is a pose the localizer reported (status ok) that is wrong beyond doubt: an error above
FALSE_ACCEPT_FACTOR x the loosest recall threshold. A wrong pose reported is worse than none.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import pose_errors


@dataclass
class PoseErrors:
    """Per-query errors in query order; inf where the query has no estimate."""

    names: list[str]
    trans_m: np.ndarray
    rot_deg: np.ndarray

    @property
    def missing(self) -> np.ndarray:
        return ~np.isfinite(self.trans_m)


def compute_errors(
    estimates: Mapping[str, tuple[np.ndarray, np.ndarray]],
    ground_truth: Sequence[tuple[str, np.ndarray, np.ndarray]],
) -> PoseErrors:
    """Errors of `estimates` ({name: (R, t)}) against `ground_truth` [(name, R, t)]."""
    names, et, er = [], [], []
    for name, R_gt, t_gt in ground_truth:
        names.append(name)
        if name in estimates:
            R, t = estimates[name]
            dt, dr = pose_errors(R, t, R_gt, t_gt)
        else:
            dt, dr = np.inf, np.inf
        et.append(dt)
        er.append(dr)
    return PoseErrors(names, np.array(et, dtype=np.float64), np.array(er, dtype=np.float64))


def recall(errors: PoseErrors, max_trans_m: float, max_rot_deg: float) -> float:
    """Fraction of queries with translation error < max_trans_m and rotation error < max_rot_deg."""
    if len(errors.names) == 0:
        return float("nan")
    return float(np.mean((errors.trans_m < max_trans_m) & (errors.rot_deg < max_rot_deg)))


FALSE_ACCEPT_FACTOR = 5.0  # issue 23: "status ok with an error above 5x the set's loose recall threshold"


def false_accepts(errors: PoseErrors, thresholds: Sequence[tuple[float, float]]) -> int:
    """Queries with an estimate whose translation or rotation error exceeds FALSE_ACCEPT_FACTOR x the loosest of
    `thresholds` [(metres, degrees)] (loosest: the largest translation)."""
    if not thresholds:
        return 0
    max_t, max_r = max(thresholds)
    found = ~errors.missing
    wrong = (errors.trans_m > FALSE_ACCEPT_FACTOR * max_t) | (errors.rot_deg > FALSE_ACCEPT_FACTOR * max_r)
    return int(np.sum(found & wrong))


def threshold_key(max_trans_m: float, max_rot_deg: float) -> str:
    """(0.05, 5) -> '5cm_5deg'; (5, 10) -> '5m_10deg'."""
    trans = f"{max_trans_m * 100:g}cm" if max_trans_m < 1 else f"{max_trans_m:g}m"
    return f"{trans}_{max_rot_deg:g}deg"


def parse_thresholds(text: str) -> tuple[float, float]:
    """'0.05,5' -> (0.05, 5.0): metres, degrees."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        t, r = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(f"threshold {text!r} must be 'metres,degrees', e.g. 0.05,5") from None
    if not (t > 0 and r > 0 and np.isfinite(t) and np.isfinite(r)):
        raise InputError(f"threshold {text!r} must be positive")
    return t, r


def summarize(errors: PoseErrors, thresholds: Sequence[tuple[float, float]]) -> dict:
    """Summary dict: counts, medians (None when infinite: more than half missing), recall per threshold, false
    accepts (`false_accepts`)."""
    n = len(errors.names)

    def median(x: np.ndarray) -> float | None:
        if n == 0:
            return None
        m = float(np.median(x))
        return m if np.isfinite(m) else None

    return {
        "num_queries": n,
        "num_missing": int(errors.missing.sum()),
        "median_trans_m": median(errors.trans_m),
        "median_rot_deg": median(errors.rot_deg),
        "recall": {threshold_key(t, r): recall(errors, t, r) for t, r in thresholds},
        "false_accepts": false_accepts(errors, thresholds),
    }
