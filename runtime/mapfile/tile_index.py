"""The index of a tile set (`tiles.json`, written by `imloc tile`: imloc.maps.tiles), as a device reads it.

UTF-8 JSON: {"format": "imloc-tiles", "version", "size", "axes", "axes_rule", "meta" (the source map's
preset/settings/created), "descriptor_sets": {name: dim}, "num_images", "tiles": [{"file", "cell": [i, j],
"bounds": {"min": [2], "max": [2]} (the cell on the ground plane), "centers_min": [3], "centers_max": [3] (box of
its camera centres, world), "camera_sizes": distinct original [w, h], "images", "bytes", "sha256"}]}.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from imloc.core.errors import MapFormatError

INDEX_FORMAT = "imloc-tiles"
INDEX_VERSION = 1
INDEX_NAME = "tiles.json"


def read_index(path: str | os.PathLike) -> dict:
    """The validated index of a tile set (MapFormatError naming the problem otherwise)."""
    path = Path(path)
    try:
        index = json.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        raise MapFormatError(f"{path}: no such tile index") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MapFormatError(f"{path}: tile index is not valid UTF-8 JSON: {e}") from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        raise MapFormatError(f"{path}: not an imloc tile index (format must be {INDEX_FORMAT!r})")
    if index.get("version") != INDEX_VERSION:
        raise MapFormatError(f"{path}: unsupported tile index version {index.get('version')!r}")
    tiles, sets, meta = index.get("tiles"), index.get("descriptor_sets"), index.get("meta")
    if not isinstance(tiles, list) or not isinstance(sets, dict) or not isinstance(meta, dict):
        raise MapFormatError(f"{path}: tile index lacks its tiles, descriptor sets or meta")
    for k, t in enumerate(tiles):
        try:
            ok = (Path(t["file"]).name == t["file"] and type(t["images"]) is int and t["images"] >= 0
                  and type(t["bytes"]) is int and np.isfinite(np.asarray(t["centers_min"], float)).all()
                  and np.asarray(t["centers_min"], float).shape == (3,)
                  and np.asarray(t["centers_max"], float).shape == (3,))
        except (TypeError, KeyError, ValueError):
            ok = False
        if not ok:
            raise MapFormatError(f"{path}: tile {k} of the index is malformed (file, images, bytes, centres)")
    if sum(t["images"] for t in tiles) != index.get("num_images"):
        raise MapFormatError(f"{path}: tile image counts do not add up to num_images")
    return index
