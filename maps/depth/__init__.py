"""Map depth from RGB alone (no depth sensor): matching to covisible map images + 1-DoF triangulation.

`covisibility` (which images to match), `estimator` (one image: matching, `triangulation` along known rays,
`densify` to the depth grid), `cache` (per-image result files), `engines` (local fork pool or Ray actors),
`pipeline` (a whole map, and the `imloc pack` hook), `config` (options), `fusion` (with sensor depth).
"""

from imloc.maps.depth.cache import load_result
from imloc.maps.depth.config import default_conf, merge
from imloc.maps.depth.pipeline import estimate_depths, triangulated_frames

__all__ = ["default_conf", "estimate_depths", "load_result", "merge", "triangulated_frames"]
