"""The data between the Localizer's stages, typed: prepare -> retrieve -> match (`MapMatches`) -> lift (`Lifted`)
-> estimate (a `pose.PoseResult`) -> judge (`result.judge`). Drivers (`Localizer.localize`, `rig.localize_rig`,
`tracking.Tracker`, `imloc bench ablation`) pass these along; none reaches into another's internals.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from imloc.core.geometry import Camera
from imloc.runtime.matching import Matches


@dataclass
class MapMatches:
    """Matches of one prepared query image against map images, from `Localizer.match`."""

    indices: list[int]  # the map images matched, in order (retrieved ones whose blobs read)
    matches: list[Matches]  # per map image of `indices`
    skipped: dict[str, str]  # retrieved map images left out: name -> why (a corrupt blob)


@dataclass
class Lifted:
    """2D-3D correspondences of one query image, from `Localizer.lift`: points2d [N, 2] (pixels of the prepared
    image), points3d [N, 3] (world), weights [N] (match confidences), owner [N] (index into `indices`)."""

    points2d: np.ndarray
    points3d: np.ndarray
    weights: np.ndarray
    owner: np.ndarray
    indices: list[int]

    def __len__(self) -> int:
        return len(self.points2d)

    def per_image(self, names: list[str], mask: np.ndarray | None = None) -> dict[str, int]:
        """{map image name: correspondences (those of `mask` [N], e.g. the inliers)} over `indices`."""
        owner = self.owner if mask is None else self.owner[mask]
        return {names[i]: int((owner == k).sum()) for k, i in enumerate(self.indices)}

    @staticmethod
    def empty(indices: list[int]) -> Lifted:
        return Lifted(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), indices)


class Stages(Protocol):
    """What a driver uses of a `Localizer`: its public stages and the state they share (the rig and stream drivers
    take one without importing the Localizer, so the imports run one way)."""

    names: list[str]
    conf: dict
    ransac_options: Any
    reader: Any
    maps: Any
    matcher: Any

    def prepare(self, image: Any, camera: Camera) -> tuple[np.ndarray, Camera]: ...

    def retrieve(self, image: np.ndarray, prior: Any = None) -> list[tuple[int, float]]: ...

    def match(self, image: np.ndarray, indices: list[int], timer: Any = None,
              guide: Callable[[int, dict], dict] | None = None) -> MapMatches: ...

    def lift(self, found: MapMatches) -> Lifted: ...

    def too_few(self, num_correspondences: int) -> bool: ...

    def estimate(self, lifted: Lifted, camera: Camera, options: Any = None, initial_pose: Any = None) -> Any: ...

    def judge(self, pose: Any, lifted: Lifted, camera: Camera) -> tuple[Any, str, np.ndarray]: ...

    def verdict(self, pose_status: str, num_inliers: int, num_correspondences: int, spread: Callable) -> tuple: ...

    def localize(self, image: Any, camera: Camera, prior: Any = None) -> Any: ...
