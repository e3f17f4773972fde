"""COLMAP model (binary or text, read with pycolmap) plus its image folder.

Layout: the model is the first of `sparse/0/`, `sparse/`, `model/`, or the folder itself that holds
`cameras.bin` or `cameras.txt`; images are under `images/` (else the folder itself), at the paths
the model names them by. Frame names are those image names. Only registered images are read.

Cameras keep their COLMAP model: undistorted models (PINHOLE, SIMPLE_PINHOLE) as is, distorted ones
(SIMPLE_RADIAL, RADIAL, OPENCV) with their distortion recorded in `Camera.params`
(`camera.has_distortion`); whoever stores pinhole images undistorts them. Other COLMAP models are an
error naming the camera. COLMAP puts the top-left pixel centre at (0.5, 0.5), imloc at (0, 0): the
principal point is shifted by -0.5 on reading.

Depth: a COLMAP dense workspace (`images/`, `sparse/`, `stereo/depth_maps/`) gives
`stereo/depth_maps/<name>.geometric.bin` (else `.photometric.bin`) per image.

Split: `split` is a text file (absolute, or relative to the folder) listing query image names,
first token per line (so an hloc query list with intrinsics works too); every other registered image
is mapping. Without a split: mapping = all registered images, queries = none.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, ImlocError
from imloc.core.geometry import CAMERA_MODELS, Camera
from imloc.core.signals import restore_exit_handlers
from imloc.maps.readers.base import Dataset, Frame, camera_from_colmap, read_name_list, sort_frames
from imloc.maps.readers.protocols import GENERIC_THRESHOLDS

MODEL_DIRS = ("sparse/0", "sparse", "model", ".")


def find_model_dir(root: Path) -> Path:
    for sub in MODEL_DIRS:
        d = root / sub
        if any((d / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return d
    raise DatasetError(f"no COLMAP model (cameras.bin or cameras.txt) in {root} or {', '.join(MODEL_DIRS[:-1])}")


def load_reconstruction(model_dir: Path):
    import pycolmap

    restore_exit_handlers()  # its import installs glog's SIGTERM handler (a C++ stack dump, no cleanup)

    for ext in ("bin", "txt"):
        missing = [f"{n}.{ext}" for n in ("cameras", "images", "points3D") if not (model_dir / f"{n}.{ext}").is_file()]
        if (model_dir / f"cameras.{ext}").is_file():
            if missing:
                raise DatasetError(f"COLMAP model {model_dir}: {', '.join(missing)} is missing")
            break
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        raise DatasetError(
            f"COLMAP model {model_dir} cannot be read: {str(e).splitlines()[0] if str(e) else e}"
        ) from None


def camera_from_pycolmap(cam, what: str) -> Camera:
    model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
    if model not in CAMERA_MODELS:
        raise DatasetError(f"{what}: camera model {model} is not supported; supported: {', '.join(CAMERA_MODELS)}")
    try:
        return camera_from_colmap(model, int(cam.width), int(cam.height), tuple(float(p) for p in cam.params))
    except ImlocError as e:
        raise DatasetError(f"{what}: {e}") from None


def pose_from_pycolmap(image) -> tuple[np.ndarray, np.ndarray]:
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    return np.array(pose.rotation.matrix(), dtype=np.float64), np.array(pose.translation, dtype=np.float64)


def read_colmap_depth(path: Path) -> np.ndarray:
    """COLMAP dense depth map (`width&height&channels&` text header, then float32 column-major)."""
    data = path.read_bytes()
    try:
        parts = data.split(b"&", 3)
        width, height, channels = (int(x) for x in parts[:3])
        array = np.frombuffer(parts[3], dtype="<f4")
        depth = array.reshape((width, height, channels), order="F").transpose(1, 0, 2)[..., 0]
    except (ValueError, IndexError):
        raise DatasetError(f"depth {path} is not a COLMAP depth map") from None
    depth = np.array(depth, dtype=np.float32, order="C")  # own, writable copy
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_colmap(root: Path, split: str | None = None) -> Dataset:
    root = Path(root)
    model_dir = find_model_dir(root)
    rec = load_reconstruction(model_dir)
    image_dir = root / "images" if (root / "images").is_dir() else root
    depth_dir = root / "stereo" / "depth_maps"

    frames: dict[str, Frame] = {}
    cameras: dict[int, Camera] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        if image.camera_id not in cameras:
            cameras[image.camera_id] = camera_from_pycolmap(rec.cameras[image.camera_id], f"camera {image.camera_id}")
        R, t = pose_from_pycolmap(image)
        loader = None
        for kind in ("geometric", "photometric"):
            depth_path = depth_dir / f"{image.name}.{kind}.bin"
            if depth_path.is_file():
                loader = partial(read_colmap_depth, depth_path)
                break
        frames[image.name] = Frame(image.name, image_dir / image.name, cameras[image.camera_id], R, t, loader)
    if not frames:
        raise DatasetError(f"COLMAP model {model_dir} has no registered images")

    query_names: list[str] = []
    if split is not None:
        split_path = Path(split) if Path(split).is_absolute() else root / split
        query_names = read_name_list(split_path, "query list")
        unknown = [n for n in query_names if n not in frames]
        if unknown:
            raise DatasetError(
                f"query list {split_path.name}: {unknown[0]} is not a registered image of the model"
                + (f" ({len(unknown) - 1} more)" if len(unknown) > 1 else "")
            )
    queries = set(query_names)
    mapping = sort_frames([f for n, f in frames.items() if n not in queries])
    query_frames = sort_frames([frames[n] for n in query_names])
    return Dataset(root.name, "colmap", root, mapping, query_frames, list(GENERIC_THRESHOLDS))
