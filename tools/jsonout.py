"""Writing benchmark and report JSON: to a file when asked, always to stdout."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def emit_json(obj: dict, path: str | os.PathLike | None = None) -> None:
    text = json.dumps(obj, indent=2, sort_keys=False, default=_default)
    if path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, path)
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
