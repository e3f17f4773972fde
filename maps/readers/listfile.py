"""`list`: one plain text file describing any posed image set.

One line per image, whitespace-separated, `#` starts a comment line:

    ROLE NAME IMAGE_PATH MODEL WIDTH HEIGHT PARAMS... QW QX QY QZ TX TY TZ [DEPTH_PATH]

- ROLE: `mapping` or `query`.
- NAME: unique image name (used in results files).
- IMAGE_PATH, DEPTH_PATH: relative to the list file's folder (or absolute).
- MODEL WIDTH HEIGHT PARAMS: a COLMAP camera (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL,
  OPENCV); the number of PARAMS follows from MODEL.
- QW..TZ: world-to-camera pose, COLMAP quaternion (w first). A query without ground truth writes a
  single `-` instead of the seven numbers.
- DEPTH_PATH (optional): 16-bit PNG in millimetres (0 and 65535 invalid) or float32 `.npy` in
  metres, in this camera's pixel grid (same width and height).

Example:

    mapping frame-000 images/000.jpg PINHOLE 640 480 525 525 319.5 239.5 1 0 0 0 0 0 0 depth/000.png
    query   q-001     images/q1.jpg  SIMPLE_PINHOLE 640 480 525 319.5 239.5 -

`split` must be None (roles live in the file).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

from imloc.core.errors import DatasetError, ImlocError
from imloc.core.geometry import CAMERA_MODELS, Camera
from imloc.maps.readers.base import Dataset, Frame, numbered_fields, read_depth_file, rigid_from_qt, sort_frames
from imloc.maps.readers.protocols import scene_thresholds

ROLES = ("mapping", "query")


def _parse_line(fields: list[str], where: str, base: Path) -> tuple[str, Frame]:
    if len(fields) < 6:
        raise DatasetError(f"{where}: expected 'ROLE NAME IMAGE_PATH MODEL WIDTH HEIGHT PARAMS... POSE [DEPTH]'")
    role, name, image_rel, model = fields[:4]
    if role not in ROLES:
        raise DatasetError(f"{where}: role must be 'mapping' or 'query', got {role!r}")
    if model not in CAMERA_MODELS:
        raise DatasetError(f"{where}: unknown camera model {model!r}; known: {', '.join(CAMERA_MODELS)}")
    n_params = len(CAMERA_MODELS[model])
    if len(fields) < 7 + n_params:
        raise DatasetError(f"{where}: {model} needs {n_params} parameters, then the pose (or '-')")
    rest = fields[6 + n_params :]
    try:
        camera = Camera(model, int(fields[4]), int(fields[5]), tuple(float(x) for x in fields[6 : 6 + n_params]))
    except ValueError:
        raise DatasetError(f"{where}: camera of {name} must be integer width/height and {n_params} numbers") from None
    except ImlocError as e:
        raise DatasetError(f"{where}: camera of {name}: {e}") from None
    if rest[:1] == ["-"]:
        R = t = None
        depth = rest[1:]
        if role == "mapping":
            raise DatasetError(f"{where}: mapping image {name} needs a pose")
    elif len(rest) in (7, 8):
        R, t = rigid_from_qt(rest[:7], f"{where}: pose of {name}")
        depth = rest[7:]
    else:
        raise DatasetError(f"{where}: after the camera expected 7 pose values (or '-') and an optional depth path")
    if len(depth) > 1:
        raise DatasetError(f"{where}: too many fields after the pose")

    def resolve(rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else base / p

    loader = partial(read_depth_file, resolve(depth[0])) if depth else None
    return role, Frame(name, resolve(image_rel), camera, R, t, loader)


LIST_NAME = "imloc.list"  # the conventional file name: a folder holding one is a `list` dataset


def read_list(path: Path, split: str | None = None) -> Dataset:
    path = Path(path)
    if path.is_dir():
        if not (path / LIST_NAME).is_file():
            raise DatasetError(f"list format takes a list file, or a folder holding {LIST_NAME}; {path} has none")
        path = path / LIST_NAME
    if split is not None:
        raise DatasetError("the list format has no named splits: roles (mapping/query) are in the file")
    frames: dict[str, list[Frame]] = {r: [] for r in ROLES}
    seen: set[str] = set()
    for number, fields in numbered_fields(path, "list file"):
        role, frame = _parse_line(fields, f"{path.name} line {number}", path.parent)
        if frame.name in seen:
            raise DatasetError(f"{path.name} line {number}: name {frame.name} appears twice")
        seen.add(frame.name)
        frames[role].append(frame)
    if not seen:
        raise DatasetError(f"{path} lists no images")
    mapping = sort_frames(frames["mapping"])
    # `imloc.list` is the conventional file name: the folder names the dataset (results and caches are keyed by it)
    name = path.parent.name if path.name == LIST_NAME else path.stem
    return Dataset(name, "list", path.parent, mapping, sort_frames(frames["query"]), scene_thresholds(mapping))


def write_list(dataset: Dataset, out_dir: Path, name: str = LIST_NAME) -> Path:
    """Write `dataset`'s frames as a `list` dataset in `out_dir` (images/NAME.png, depth/NAME.npy as loaded, so
    remapping frames such as `undistort.UndistortedFrame` are stored as they load) and return the list file."""
    import cv2
    import numpy as np
    from imloc.core.geometry import rotmat_to_qvec

    out_dir = Path(out_dir)
    for sub in ("images", "depth"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    lines = ["# ROLE NAME IMAGE MODEL W H PARAMS QW QX QY QZ TX TY TZ [DEPTH]"]
    for role, frames in (("mapping", dataset.mapping), ("query", dataset.queries)):
        for f in frames:
            safe = f.name.replace("/", "_")
            image_rel = f"images/{safe}.png"
            cv2.imwrite(str(out_dir / image_rel), cv2.cvtColor(f.load_image(), cv2.COLOR_RGB2BGR))
            cam = f.camera
            line = f"{role} {f.name} {image_rel} {cam.model} {cam.width} {cam.height} " + " ".join(
                f"{v:.12g}" for v in cam.params)  # as the reader takes them: imloc's pixel-centre convention
            line += " " + (" ".join(f"{v:.12g}" for v in [*rotmat_to_qvec(f.R), *f.t]) if f.has_pose else "-")
            depth = f.load_depth()
            if depth is not None:
                np.save(out_dir / f"depth/{safe}.npy", depth.astype(np.float32))
                line += f" depth/{safe}.npy"
            lines.append(line)
    path = out_dir / name
    path.write_text("\n".join(lines) + "\n")
    return path
