"""Writing benchmark and report JSON: to a file when asked, always to stdout."""

from __future__ import annotations

import json
import os
from pathlib import Path

from imloc.maps.atomic import atomic_open


def emit_json(obj: dict, path: str | os.PathLike | None = None) -> None:
    text = json.dumps(obj, indent=2, sort_keys=False, default=_default)
    if path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(path) as f:
            f.write(text + "\n")
    print(text)


def _default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
