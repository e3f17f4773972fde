"""Writing benchmark and report JSON: to a file when asked, always to stdout."""

from __future__ import annotations

import json
import os
from pathlib import Path

from imloc.maps.atomic import atomic_open
from imloc.maps.container import json_default


def emit_json(obj: dict, path: str | os.PathLike | None = None) -> None:
    text = json.dumps(obj, indent=2, sort_keys=False, default=json_default)
    if path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(path) as f:
            f.write(text + "\n")
    print(text)
