"""What every dataset reader returns: `Dataset` of `Frame`s, plus the small checks readers share."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from imloc.core.errors import DatasetError, ImlocError
from imloc.core.geometry import Camera, qvec_to_rotmat
from imloc.core.textio import read_text
from imloc.runtime.exif import displayed_size, exif_orientation
from imloc.runtime.imagefile import read_displayed


@dataclass
class Frame:
    """One posed (or, for some queries, unposed) image of a dataset.

    `camera` is the colour camera at the image file's resolution, or at a smaller size for a frame made by
    `at_size` (then `file_size` is the file's (w, h)); `(R, t)` is world-to-camera (`x_cam = R @ X + t`), or
    `None` for queries without ground truth. `depth_loader` returns float32 metres in the file's pixel grid
    (0 = invalid), or is None when the dataset has no depth.
    """

    name: str
    image_path: Path
    camera: Camera
    R: np.ndarray | None
    t: np.ndarray | None
    depth_loader: Callable[[], np.ndarray] | None = field(default=None, repr=False, compare=False)
    file_size: tuple[int, int] | None = None  # (w, h) of the file when `camera` is of a smaller copy (`at_size`)

    @property
    def has_pose(self) -> bool:
        return self.R is not None and self.t is not None

    def at_size(self, max_side: int | None) -> Frame:
        """This frame with its longest side at most `max_side` (None: as it is): the camera scaled (pixel-centre
        convention), the image decoded reduced where the codec can (`imloc.runtime.imagefile`), then resized."""
        w, h = self.camera.width, self.camera.height
        if not max_side or max(w, h) <= max_side:
            return self
        scale = max_side / max(w, h)
        size = max(1, round(w * scale)), max(1, round(h * scale))
        return replace(self, camera=self.camera.scaled(*size, keep_distortion=True),
                       file_size=self.file_size or (w, h))

    def load_image(self, min_side: int | None = None) -> np.ndarray:
        """uint8 H x W x 3 RGB at the camera's size (the file's, which must match it, or `at_size`'s). With
        `min_side`, the image as decoded reduced (`imloc.runtime.imagefile`) with its longest side at least that:
        the camera's aspect, at any size from `min_side` up to the file's."""
        cam_w, cam_h = self.camera.width, self.camera.height
        file_w, file_h = self.file_size or (cam_w, cam_h)
        need = min_side if min_side is not None else max(cam_w, cam_h)
        image, r = read_rgb_reduced(self.image_path, need if self.file_size or min_side else None)
        h, w = image.shape[:2]
        if (w * r, h * r) != (file_w, file_h):
            raise DatasetError(f"image {self.image_path} is {w * r}x{h * r} but its camera says {file_w}x{file_h}")
        if min_side is None and (w, h) != (cam_w, cam_h):
            image = cv2.resize(image, (cam_w, cam_h), interpolation=cv2.INTER_AREA)
        return image

    def load_depth(self) -> np.ndarray | None:
        """float32 H x W metres registered to this camera's pixels (0 = invalid), or None without depth; a frame
        `at_size` gets the file's depth downsized validity-aware (`codecs.resize_depth`)."""
        if self.depth_loader is None:
            return None
        depth = self.depth_loader()
        want = self.file_size or (self.camera.width, self.camera.height)
        if depth.shape != (want[1], want[0]):
            raise DatasetError(
                f"depth of {self.name} is {depth.shape[1]}x{depth.shape[0]} but its camera is {want[0]}x{want[1]}")
        if self.file_size is not None:
            from imloc.maps.codecs import resize_depth

            depth = resize_depth(depth, self.camera.width, self.camera.height)
        return depth


@dataclass
class Dataset:
    """A dataset split: map (mapping) frames and query frames, both sorted by name."""

    name: str
    format: str
    root: Path
    mapping: list[Frame]
    queries: list[Frame]
    recall_thresholds: list[tuple[float, float]]  # (metres, degrees): the dataset's usual protocol

    def frame(self, name: str) -> Frame:
        for f in self.mapping + self.queries:
            if f.name == name:
                return f
        raise KeyError(name)


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as uint8 RGB; DatasetError naming the file if it is missing or unreadable."""
    return read_rgb_reduced(path)[0]


def read_rgb_reduced(path: Path, min_side: int | None = None) -> tuple[np.ndarray, int]:
    """(uint8 RGB as displayed, reduction r): `read_rgb`, decoded at 1/r where a JPEG allows it with the longest side
    still at least `min_side` (`imloc.runtime.imagefile`, the rule queries follow too)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"image {path} is {'a folder, not an image file' if path.is_dir() else 'missing'}")
    bgr, r = read_displayed(path, min_side)
    if bgr is None:
        raise DatasetError(f"image {path} cannot be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), r


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file as displayed (EXIF orientation applied), from its header only."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"image {path} is {'a folder, not an image file' if path.is_dir() else 'missing'}")
    try:
        with Image.open(path) as im:
            size = im.size
    except (UnidentifiedImageError, OSError) as e:
        raise DatasetError(f"image {path} cannot be decoded: {e}") from None
    return displayed_size(size, exif_orientation(path))


def rigid_from_matrix(M: np.ndarray, what: str, tol: float = 1e-2) -> tuple[np.ndarray, np.ndarray]:
    """Check a 3x4/4x4 pose is a proper rigid transform; return (R snapped onto SO(3), t)."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(M)):
        raise DatasetError(f"{what} is not a finite 3x4 or 4x4 matrix")
    if M.shape == (4, 4) and not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(f"{what} is not a rigid transform (last row {M[3].tolist()})")
    R, t = M[:3, :3], M[:3, 3]
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise DatasetError(f"{what} is not a rigid transform (rotation not orthonormal)")
    U, _, Vt = np.linalg.svd(R)  # pseudo ground truth is often a hair off orthonormal
    return U @ Vt, t.copy()


def rigid_from_qt(values: list[str] | np.ndarray, what: str, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(qw, qx, qy, qz, tx, ty, tz) as text or numbers -> (R, t); the quaternion must be unit within `tol`."""
    try:
        v = np.array([float(x) for x in values], dtype=np.float64)
    except ValueError:
        raise DatasetError(f"{what}: pose values must be numbers, got {' '.join(map(str, values))}") from None
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise DatasetError(f"{what}: expected 7 finite pose values qw qx qy qz tx ty tz")
    norm = np.linalg.norm(v[:4])
    if abs(norm - 1.0) > tol:
        raise DatasetError(f"{what}: quaternion is not unit (norm {norm:.6f})")
    return qvec_to_rotmat(v[:4]), v[4:]


def read_name_list(path: Path, what: str) -> list[str]:
    """Names, one per line (first token; `#` comments and blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} {path} not found")
    names = []
    for line in read_text(path, what, DatasetError).splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            names.append(line.split()[0])
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:3]
        raise DatasetError(f"{what} {path} lists some names twice: {', '.join(dup)}")
    return names


def read_depth_file(path: Path) -> np.ndarray:
    """Depth as float32 metres from a 16-bit PNG in millimetres (0 and 65535 invalid) or a float32 .npy."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"depth {path} is missing")
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DatasetError(f"depth {path} cannot be read: {e}") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise DatasetError(f"depth {path} must be a 2-D float array of metres, got {depth.dtype} {depth.shape}")
        depth = depth.astype(np.float32)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"depth {path} cannot be decoded")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(
            f"depth {path} must be a single-channel 16-bit PNG in millimetres, got {raw.dtype} {raw.shape}"
        )
    depth = raw.astype(np.float32) * 1e-3
    depth[(raw == 0) | (raw == 65535)] = 0.0
    return depth


def sort_frames(frames: list[Frame]) -> list[Frame]:
    return sorted(frames, key=lambda f: f.name)


# COLMAP (and so hloc query lists and kapture) puts the centre of the top-left pixel at (0.5, 0.5);
# imloc puts it at (0, 0). Index of cx in each model's parameters (cy follows it).
_CX_INDEX = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 1, "RADIAL": 1, "OPENCV": 2}


def shift_principal_point(model: str, params: tuple[float, ...], offset: float) -> tuple[float, ...]:
    """Add `offset` to (cx, cy): -0.5 turns COLMAP-convention intrinsics into imloc's, +0.5 back."""
    p = list(params)
    i = _CX_INDEX[model]
    if len(p) > i + 1:  # a wrong parameter count is reported by Camera itself
        p[i] += offset
        p[i + 1] += offset
    return tuple(p)


def camera_from_colmap(model: str, width: int, height: int, params: tuple[float, ...]) -> Camera:
    """A Camera from COLMAP-convention intrinsics (principal point shifted by -0.5)."""
    return Camera(model, width, height, shift_principal_point(model, tuple(float(v) for v in params), -0.5))


def camera_from_fields(model: str, width: str, height: str, params: Sequence[str], where: str,
                       error: type[ImlocError] = DatasetError) -> Camera:
    """`camera_from_colmap` of a text line's fields (width, height integers; params numbers); `error` naming
    `where` when they are not, or the camera is invalid."""
    try:
        return camera_from_colmap(model, int(width), int(height), tuple(float(x) for x in params))
    except ValueError:
        raise error(f"{where}: width/height must be integers and parameters numbers") from None
    except ImlocError as e:
        raise error(f"{where}: {e}") from None


def numbered_fields(path: Path, what: str = "file", error: type[ImlocError] = DatasetError
                    ) -> Iterator[tuple[int, list[str]]]:
    """(line number from 1, whitespace-split fields) of a text file's lines, blank and `#` comment lines skipped;
    read by `core.textio.read_text` (UTF-8, a BOM dropped; `error` naming `what` otherwise)."""
    for number, line in enumerate(read_text(path, what, error).splitlines(), start=1):
        fields = line.split()
        if fields and not fields[0].startswith("#"):
            yield number, fields
