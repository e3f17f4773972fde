"""Cambridge Landmarks (one scene folder as downloaded from the PoseNet project page).

    dataset_train.txt, dataset_test.txt   3 header lines, then `name X Y Z W P Q R`
    reconstruction.nvm                    VisualSfM model: per-image focal length
    seqN/frameNNNNN.png                   images (1920x1080)

`X Y Z` is the camera centre in world coordinates and `W P Q R` the world-to-camera rotation as a
quaternion (w first), so t = -R @ C. Train images are mapping, test images are queries; `split` must
be None. Names are the paths from the dataset files ("seq1/frame00001.png").

Intrinsics follow the dataset's reconstruction, as hloc and DSAC* do: with `reconstruction.nvm`,
each image gets a PINHOLE camera with the NVM focal length (it refers to the images' full
resolution; the NVM lists the images as .jpg) and the principal point at the image centre; the
NVM's single radial term is small and ignored. Without an NVM, a COLMAP model in `sparse/`,
`model/` or `empty_all/` (hloc's Cambridge models, 1024 px) gives the cameras, rescaled to each
image file's size the way hloc does. Images that the reconstruction does not contain, and poses with
a translation above 1e4 (failed reconstructions), are skipped as DSAC* does, with a warning counting
them.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError
from imloc.core.geometry import Camera, qvec_to_rotmat
from imloc.core.textio import read_text
from imloc.maps.readers.base import Dataset, Frame, camera_from_colmap, image_size, sort_frames
from imloc.maps.readers.protocols import PROTOCOLS

HEADER_LINES = 3
COLMAP_DIRS = ("sparse", "model", "empty_all")
OUTLIER_TRANSLATION = 1e4  # a few poses in the files are reconstruction failures (DSAC* drops them too)


def _read_pose_list(path: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    if not path.is_file():
        raise DatasetError(f"{path.name} is missing")
    out = []
    for number, line in enumerate(read_text(path, path.name, DatasetError).splitlines(), start=1):
        if number <= HEADER_LINES or not line.strip():
            continue
        fields = line.split()
        where = f"{path.name} line {number}"
        if len(fields) != 8:
            raise DatasetError(f"{where}: expected 'name X Y Z W P Q R' (8 fields), got {len(fields)}")
        try:
            v = np.array([float(x) for x in fields[1:]])
        except ValueError:
            raise DatasetError(f"{where}: pose of {fields[0]} is not numbers") from None
        norm = np.linalg.norm(v[3:])
        if not np.all(np.isfinite(v)) or abs(norm - 1) > 1e-2:
            raise DatasetError(f"{where}: pose of {fields[0]} is not a rigid transform (quaternion norm {norm:.4f})")
        R = qvec_to_rotmat(v[3:] / norm)
        out.append((fields[0], R, -R @ v[:3]))
    return out


def _stem(name: str) -> str:
    return str(Path(name).with_suffix(""))


def _read_nvm_focals(path: Path) -> dict[str, float]:
    """{image path without extension: focal length} from an NVM_V3 file's camera block."""
    tokens_lines = [line.split() for line in read_text(path, path.name, DatasetError).splitlines()]
    if not tokens_lines or not tokens_lines[0] or not tokens_lines[0][0].startswith("NVM_V3"):
        raise DatasetError(f"{path.name} is not an NVM_V3 file")
    i = 1
    while i < len(tokens_lines) and not tokens_lines[i]:
        i += 1
    try:
        count = int(tokens_lines[i][0])
        focals = {}
        for fields in tokens_lines[i + 1 : i + 1 + count]:
            focals[_stem(fields[0])] = float(fields[1])
    except (IndexError, ValueError):
        raise DatasetError(f"{path.name}: malformed camera list") from None
    if len(focals) != count:
        raise DatasetError(f"{path.name}: camera list is truncated ({len(focals)} of {count})")
    return focals


def _colmap_cameras(root: Path) -> dict[str, tuple[str, int, int, tuple[float, ...]]] | None:
    from imloc.maps.readers.colmap import load_reconstruction

    for sub in COLMAP_DIRS:
        d = root / sub
        if any((d / f"cameras.{e}").is_file() for e in ("bin", "txt")):
            rec = load_reconstruction(d)
            out = {}
            for image in rec.images.values():
                cam = rec.cameras[image.camera_id]
                model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
                out[_stem(image.name)] = (model, int(cam.width), int(cam.height), tuple(float(p) for p in cam.params))
            return out
    return None


def _scaled_colmap(model: str, w0: int, h0: int, params: tuple[float, ...], w: int, h: int, name: str) -> Camera:
    """Rescale COLMAP-convention intrinsics to the file size (hloc's scale_sfm_images), then convert."""
    s = w / w0
    if abs(h / h0 - s) > 1e-3:
        raise DatasetError(f"{name}: image is {w}x{h} but its COLMAP camera is {w0}x{h0} (aspect differs)")
    focal_pp = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 3, "RADIAL": 3, "OPENCV": 4}.get(model)
    if focal_pp is None:
        raise DatasetError(f"{name}: camera model {model} is not supported")
    p = [v * s if i < focal_pp else v for i, v in enumerate(params)]
    return camera_from_colmap(model, w, h, tuple(p))


def read_cambridge(root: Path, split: str | None = None) -> Dataset:
    root = Path(root)
    if split is not None:
        raise DatasetError("Cambridge Landmarks has one split (dataset_train.txt / dataset_test.txt); pass no split")
    train = _read_pose_list(root / "dataset_train.txt")
    test = _read_pose_list(root / "dataset_test.txt")

    nvm = root / "reconstruction.nvm"
    focals = _read_nvm_focals(nvm) if nvm.is_file() else None
    colmap = None if focals is not None else _colmap_cameras(root)
    if focals is None and colmap is None:
        raise DatasetError(
            f"{root}: no intrinsics: reconstruction.nvm is missing and there is no COLMAP model in "
            + ", ".join(COLMAP_DIRS)
        )
    sizes: dict[Path, tuple[int, int]] = {}  # one size per sequence folder, load_image() checks each file
    skipped = 0

    def make(entries) -> list[Frame]:
        nonlocal skipped
        frames = []
        for name, R, t in entries:
            path = root / name
            key = _stem(name)
            outlier = np.abs(t).max() > OUTLIER_TRANSLATION
            if outlier or (focals is not None and key not in focals) or (colmap is not None and key not in colmap):
                skipped += 1
                continue
            if path.parent not in sizes:
                sizes[path.parent] = image_size(path)
            w, h = sizes[path.parent]
            if focals is not None:
                f = focals[key]
                camera = Camera("PINHOLE", w, h, (f, f, (w - 1) / 2, (h - 1) / 2))
            else:
                camera = _scaled_colmap(*colmap[key], w, h, name)
            frames.append(Frame(name, path, camera, R, t, None))
        return frames

    mapping, queries = make(train), make(test)
    if skipped:
        warnings.warn(
            f"{root.name}: skipped {skipped} images outside the reconstruction or with outlier poses", stacklevel=2
        )
    names = [f.name for f in mapping + queries]
    if len(set(names)) != len(names):
        raise DatasetError(f"{root.name}: an image is listed twice in dataset_train.txt / dataset_test.txt")
    return Dataset(
        root.name, "cambridge", root, sort_frames(mapping), sort_frames(queries), list(PROTOCOLS["cambridge"])
    )
