"""Map depth from RGB alone (no depth sensor): matching to covisible map images + 1-DoF triangulation.

`covisibility` (which images to match), `triangulation` (per-pixel depth along known rays), `densify`
(keypoint depths -> the preset's depth grid), `pipeline` (matching, process pool, cache, pack hook).
"""

from imloc.maps.depth.pipeline import default_conf, estimate_depths, load_result, merge, triangulated_frames

__all__ = ["default_conf", "estimate_depths", "load_result", "merge", "triangulated_frames"]
