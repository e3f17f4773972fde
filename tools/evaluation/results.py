"""hloc-style text files.

Results: one line per query, `name qw qx qy qz tx ty tz`, world-to-camera, COLMAP quaternion
order (w first). Query lists: `name MODEL width height params...` (a COLMAP camera per query, in
COLMAP's pixel convention: the centre of the top-left pixel is (0.5, 0.5); `read_query_list` shifts
the principal point by -0.5 into imloc's convention, `write_query_list` back).
`#` comments and blank lines are skipped. Malformed lines raise `InputError` naming file and line.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_open
from imloc.core.errors import InputError
from imloc.core.geometry import CAMERA_MODELS, Camera, qvec_to_rotmat, rotmat_to_qvec
from imloc.maps.readers.base import camera_from_fields, numbered_fields, shift_principal_point

QUATERNION_TOLERANCE = 1e-3  # |norm - 1| allowed; hloc writes 15+ digits, so anything worse is a bug upstream


def _lines(path: Path, what: str) -> Iterable[tuple[int, list[str]]]:
    path = Path(path)
    if not path.is_file() and not path.is_dir():
        raise InputError(f"{path} not found")
    yield from numbered_fields(path, what, InputError)


class Results(dict):
    """{name: (R 3x3, t (3,))} in file order; `line_of[name]` is the line it came from (for messages)."""

    def __init__(self, path: Path):
        super().__init__()
        self.path = path
        self.line_of: dict[str, int] = {}


def read_results(path: str | os.PathLike) -> Results:
    """Results file -> {name: (R 3x3, t (3,))}, in file order. Duplicate names are an error."""
    path = Path(path)
    poses = Results(path)
    for number, fields in _lines(path, "results file"):
        where = f"{path.name} line {number}"
        if len(fields) != 8:
            raise InputError(f"{where}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(fields)}")
        name = fields[0]
        try:
            v = np.array([float(x) for x in fields[1:]])
        except ValueError:
            raise InputError(f"{where}: pose values of {name} are not numbers") from None
        if not np.all(np.isfinite(v)):
            raise InputError(f"{where}: pose of {name} is not finite")
        norm = float(np.linalg.norm(v[:4]))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise InputError(f"{where}: quaternion of {name} is not unit (norm {norm:.6f})")
        if name in poses:
            raise InputError(f"{where}: {name} appears twice")
        poses[name] = (qvec_to_rotmat(v[:4]), v[4:].copy())
        poses.line_of[name] = number
    return poses


def write_results(path: str | os.PathLike, poses: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """{name: (R, t)} -> results file (names in the mapping's order)."""
    _write_text(Path(path), [format_result_line(name, R, t) for name, (R, t) in poses.items()])


def format_result_line(name: str, R: np.ndarray, t: np.ndarray) -> str:
    """One results line `name qw qx qy qz tx ty tz` (world-to-camera)."""
    if any(c.isspace() for c in name):
        raise InputError(f"query name {name!r} contains whitespace; results files are space-separated")
    q = rotmat_to_qvec(R)
    return " ".join([name, *(repr(float(x)) for x in (*q, *np.asarray(t, dtype=np.float64)))])


def read_query_list(path: str | os.PathLike) -> list[tuple[str, Camera]]:
    """Query list -> [(name, Camera)] in file order."""
    path = Path(path)
    out = []
    seen = set()
    for number, fields in _lines(path, "query list"):
        where = f"{path.name} line {number}"
        if len(fields) < 4:
            raise InputError(f"{where}: expected 'name MODEL width height params...'")
        name, model = fields[0], fields[1]
        if model not in CAMERA_MODELS:
            raise InputError(f"{where}: unknown camera model {model!r}; known: {', '.join(CAMERA_MODELS)}")
        expected = 4 + len(CAMERA_MODELS[model])
        if len(fields) != expected:
            raise InputError(f"{where}: {model} needs {expected - 4} parameters, got {len(fields) - 4}")
        camera = camera_from_fields(model, fields[2], fields[3], fields[4:], where, InputError)
        if name in seen:
            raise InputError(f"{where}: {name} appears twice")
        seen.add(name)
        out.append((name, camera))
    return out


def write_query_list(path: str | os.PathLike, queries: Iterable[tuple[str, Camera]]) -> None:
    lines = [
        " ".join(
            [
                name,
                cam.model,
                str(cam.width),
                str(cam.height),
                *(repr(float(p)) for p in shift_principal_point(cam.model, cam.params, 0.5)),
            ]
        )
        for name, cam in queries
    ]
    _write_text(Path(path), lines)


def _write_text(path: Path, lines: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as f:
        f.write("".join(line + "\n" for line in lines))
