"""PNG of one query's matches to a map image (`imloc demo`); error curves come from `imloc plot cdf`."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def draw_matches(
    query: np.ndarray,
    ref: np.ndarray,
    query_xy: np.ndarray,
    ref_xy: np.ndarray,
    inliers: np.ndarray,
    path: str | Path,
    caption: str = "",
    max_lines: int = 120,
) -> Path:
    """Query (left) and map image (right, scaled to the query's height) side by side; inlier matches as
    green lines, outliers as red dots. Writes an RGB PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h = query.shape[0]
    s = h / ref.shape[0]
    ref_big = cv2.resize(ref, (round(ref.shape[1] * s), h), interpolation=cv2.INTER_LINEAR)
    canvas = np.concatenate([query, ref_big], axis=1).copy()
    offset = np.array([query.shape[1], 0.0])
    r_xy = (np.asarray(ref_xy, np.float64) + 0.5) * s - 0.5 + offset
    q_xy = np.asarray(query_xy, np.float64)
    inliers = np.asarray(inliers, bool)
    for p in np.r_[q_xy[~inliers], r_xy[~inliers]]:
        cv2.circle(canvas, (int(round(p[0])), int(round(p[1]))), 2, (230, 40, 40), -1, cv2.LINE_AA)
    idx = np.nonzero(inliers)[0]
    if len(idx) > max_lines:  # a readable subset, spread over the matches
        idx = idx[np.linspace(0, len(idx) - 1, max_lines).round().astype(int)]
    for i in idx:
        a = (int(round(q_xy[i, 0])), int(round(q_xy[i, 1])))
        b = (int(round(r_xy[i, 0])), int(round(r_xy[i, 1])))
        cv2.line(canvas, a, b, (40, 200, 60), 1, cv2.LINE_AA)
        cv2.circle(canvas, a, 2, (40, 200, 60), -1, cv2.LINE_AA)
        cv2.circle(canvas, b, 2, (40, 200, 60), -1, cv2.LINE_AA)
    if caption:
        band = np.full((28, canvas.shape[1], 3), 255, np.uint8)
        cv2.putText(band, caption, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        canvas = np.concatenate([band, canvas], axis=0)
    cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    return path
