"""7-Scenes: one scene folder laid out as

    frames/frame-NNNNNN.color.jpg   colour 640x480 (.color.png, as the official download ships, when no .jpg exists)
    frames/frame-NNNNNN.depth.png   uint16 mm of the depth camera (0 and 65535 invalid)
    frames/frame-NNNNNN.pose.txt    4x4 camera-to-world (inverted here to world-to-camera)
    color-intrinsics.txt, depth-intrinsics.txt   3x3 K (colour 525 px, depth 585 px)
    depth-to-color.txt              4x4 rigid transform depth camera -> colour camera
    splits/<name>/{mapping,queries}.txt          frame stems

Without a split, mapping = every frame and queries = none. Frame names are the stems
("frame-000012"). `load_depth()` registers the Kinect depth to the colour camera
(`registration.register_depth`, nearest pixel with z-buffer).
"""

from __future__ import annotations

import io
from functools import partial
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError
from imloc.core.geometry import Camera
from imloc.core.textio import read_text
from imloc.maps.readers.base import Dataset, Frame, image_size, read_depth_file, read_name_list, rigid_from_matrix
from imloc.maps.readers.registration import register_depth

RECALL_THRESHOLDS = [(0.05, 5.0)]


def _read_matrix(path: Path, shape: tuple[int, int], root: Path) -> np.ndarray:
    rel = path.relative_to(root)
    if not path.is_file():
        raise DatasetError(f"{rel} is missing")
    text = read_text(path, str(rel), DatasetError)
    try:
        M = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    except ValueError:
        raise DatasetError(f"{rel} does not hold a {shape[0]}x{shape[1]} matrix of numbers") from None
    if M.shape != shape:
        raise DatasetError(f"{rel} holds a {M.shape[0]}x{M.shape[1]} matrix, expected {shape[0]}x{shape[1]}")
    return M


def _intrinsics(path: Path, root: Path) -> np.ndarray:
    K = _read_matrix(path, (3, 3), root)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DatasetError(f"{path.relative_to(root)} is not an intrinsic matrix")
    return K


def _split_names(root: Path, split: str) -> tuple[list[str], list[str]]:
    folder = root / "splits" / split
    out = []
    for kind in ("mapping", "queries"):
        path = folder / f"{kind}.txt"
        if not path.is_file():
            available = sorted(p.name for p in (root / "splits").glob("*") if p.is_dir())
            raise DatasetError(
                f"split file splits/{split}/{kind}.txt not found; available: {', '.join(available) or 'none'}"
            )
        out.append(read_name_list(path, f"split file splits/{split}/{kind}.txt"))
    overlap = set(out[0]) & set(out[1])
    if overlap:
        raise DatasetError(f"split {split}: {sorted(overlap)[0]} is both a mapping and a query frame")
    return out[0], out[1]


def _load_registered_depth(
    path: Path, K_depth: np.ndarray, color_from_depth: np.ndarray, K_color: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    return register_depth(read_depth_file(path), K_depth, color_from_depth, K_color, size)


def read_7scenes(root: Path, split: str | None = None) -> Dataset:
    root = Path(root)
    frames_dir = root / "frames"
    if not frames_dir.is_dir():
        raise DatasetError(f"{root} is not a 7-Scenes scene: frames/ is missing")
    K_color = _intrinsics(root / "color-intrinsics.txt", root)
    K_depth = _intrinsics(root / "depth-intrinsics.txt", root)
    color_from_depth_m = _read_matrix(root / "depth-to-color.txt", (4, 4), root)
    R_cd, t_cd = rigid_from_matrix(color_from_depth_m, "depth-to-color.txt")
    color_from_depth = np.eye(4)
    color_from_depth[:3, :3], color_from_depth[:3, 3] = R_cd, t_cd

    # the shared copy is JPEG; the official download (seq-NN folders) is PNG
    png_only = not any(frames_dir.glob("*.color.jpg")) and any(frames_dir.glob("*.color.png"))
    color = ".color.png" if png_only else ".color.jpg"
    if split is None:
        mapping_names = sorted(p.name[: -len(color)] for p in frames_dir.glob(f"*{color}"))
        query_names: list[str] = []
        if not mapping_names:
            raise DatasetError(f"{root}/frames holds no *.color.jpg (or *.color.png) images")
    else:
        mapping_names, query_names = _split_names(root, split)

    # All frames of a scene share one sensor: read the size once, load_image() checks each file.
    first = frames_dir / f"{(mapping_names or query_names)[0]}{color}"
    if not first.is_file():
        raise DatasetError(f"frames/{first.name} is missing")
    width, height = image_size(first)
    camera = Camera("PINHOLE", width, height, tuple(float(v) for v in K_color[[0, 1, 0, 1], [0, 1, 2, 2]]))

    def make(name: str) -> Frame:
        image = frames_dir / f"{name}{color}"
        pose = frames_dir / f"{name}.pose.txt"
        depth = frames_dir / f"{name}.depth.png"
        if not image.is_file():
            raise DatasetError(f"frames/{image.name} is missing")
        cam_to_world = _read_matrix(pose, (4, 4), root)
        R_cw, t_cw = rigid_from_matrix(cam_to_world, f"pose of {name}")
        R = R_cw.T
        loader = None
        if depth.is_file():
            loader = partial(_load_registered_depth, depth, K_depth, color_from_depth, K_color, (width, height))
        return Frame(name, image, camera, R, -R @ t_cw, loader)

    mapping = [make(n) for n in sorted(mapping_names)]
    queries = [make(n) for n in sorted(query_names)]
    return Dataset(root.name, "7scenes", root, mapping, queries, list(RECALL_THRESHOLDS))
