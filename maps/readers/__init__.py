"""Dataset readers: 7-Scenes, COLMAP, kapture, Cambridge Landmarks, plain list.

`read_dataset(path, format, split=None) -> Dataset` with `.mapping` and `.queries` (lists of
`Frame`, sorted by name) and `.recall_thresholds` (the dataset's usual protocol).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from imloc.core.errors import DatasetError
from imloc.maps.readers.base import Dataset, Frame
from imloc.maps.readers.cambridge import read_cambridge
from imloc.maps.readers.colmap import read_colmap
from imloc.maps.readers.kapture import read_kapture
from imloc.maps.readers.listfile import LIST_NAME, read_list
from imloc.maps.readers.seven_scenes import read_7scenes

FORMATS: dict[str, Callable[..., Dataset]] = {
    "7scenes": read_7scenes,
    "colmap": read_colmap,
    "kapture": read_kapture,
    "cambridge": read_cambridge,
    "list": read_list,
}


def detect_format(path: str | os.PathLike) -> str:
    """Guess the format from the files present; DatasetError when nothing fits."""
    p = Path(path)
    if p.is_file() or (p / LIST_NAME).is_file():
        return "list"
    if (p / "frames").is_dir() and (p / "color-intrinsics.txt").is_file():
        return "7scenes"
    if (p / "sensors" / "sensors.txt").is_file() or (p / "mapping" / "sensors" / "sensors.txt").is_file():
        return "kapture"
    if (p / "dataset_train.txt").is_file():
        return "cambridge"
    for sub in ("sparse/0", "sparse", "model", "."):
        if any((p / sub / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return "colmap"
    raise DatasetError(f"cannot tell the dataset format of {p}; pass one of: {', '.join(FORMATS)}")


def read_dataset(path: str | os.PathLike, format: str, split: str | None = None) -> Dataset:
    """Read a dataset folder (or list file) of `format` (a key of FORMATS, or "auto")."""
    if format == "auto":
        format = detect_format(path)
    if format not in FORMATS:
        raise DatasetError(f"unknown dataset format {format!r}; known: {', '.join(FORMATS)}, auto")
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path} not found")
    return FORMATS[format](path, split)


__all__ = ["FORMATS", "Dataset", "Frame", "detect_format", "read_dataset"]
