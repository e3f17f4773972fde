"""JSON for what imloc writes (numpy scalars and arrays, paths): reports to a file and stdout, sidecars to a file."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_open


def json_default(o):
    """`json.dumps(default=...)` for what imloc writes: numpy scalars and arrays, paths; TypeError otherwise."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def emit_json(obj: dict, path: str | os.PathLike | None = None, echo: bool = True, indent: int = 2) -> None:
    """Write `obj` as JSON to `path` (atomically; parent folders made) when given, and to stdout when `echo`."""
    text = json.dumps(obj, indent=indent, sort_keys=False, default=json_default)
    if path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(path) as f:
            f.write(text + "\n")
    if echo:
        print(text)
