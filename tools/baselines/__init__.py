"""Baselines localizing against the same data with the same retrieval and matcher as the product (torch-free).

- `features`: map-side features of posed dataset frames through the runtime's `SparseMatcher`, and
  matches as keypoint-index pairs.
- `structure`: hloc-style structure-based map (pycolmap triangulation of map-image matches with the known
  poses) and localization from 2D-3D matches with `pycolmap.estimate_and_refine_absolute_pose`.
- `structureless`: the top retrieved image's pose, and relative-pose interpolation (essential matrix per
  retrieved image, rotations averaged, camera centre triangulated from the retrieved images' rays).
"""
