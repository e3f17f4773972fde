"""Each benchmark's recall thresholds (metres, degrees): a dataset reader attaches them to its queries,
`imloc.tools.evaluation.metrics` reports recall at them."""

from __future__ import annotations

import numpy as np
from imloc.core.geometry import scene_depth_from_poses

# The thresholds each benchmark reports (metres, degrees).
PROTOCOLS: dict[str, list[tuple[float, float]]] = {
    "7scenes": [(0.05, 5.0)],
    # Cambridge papers report median errors; hloc's evaluation also prints these recalls.
    "cambridge": [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)],
    "aachen": [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)],
    "lamar": [(0.1, 1.0), (1.0, 5.0)],
}
GENERIC_THRESHOLDS = [(0.05, 5.0), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0)]
# Datasets of any scale or unit (the list format): translation thresholds as fractions of the scene depth the
# poses imply (pose error grows with distance), paired with degrees: (0.5 %, 0.5 deg), (2 %, 2 deg).
SCENE_RELATIVE_THRESHOLDS = [(0.005, 0.5), (0.02, 2.0)]


def scene_thresholds(frames) -> list[tuple[float, float]]:
    """Recall thresholds for posed `frames` of unknown scale: SCENE_RELATIVE_THRESHOLDS x the scene depth of their
    poses (`geometry.scene_depth_from_poses`), rounded to 3 significant digits; GENERIC_THRESHOLDS without one."""
    posed = [f for f in frames if f.R is not None and f.t is not None]
    depth = scene_depth_from_poses(np.array([f.R for f in posed]), np.array([f.t for f in posed])) if posed else None
    if depth is None:
        return list(GENERIC_THRESHOLDS)
    return [(float(f"{frac * depth:.3g}"), deg) for frac, deg in SCENE_RELATIVE_THRESHOLDS]
