"""Spatial tiles of a large map: a grid over the camera centres, one ordinary `.imloc` map per non-empty cell,
and an index file (`tiles.json`) that lets a device open only the tiles a position prior touches
(`imloc.runtime.tiles.TileSet`).

The ground plane is the two world axes along which the camera centres spread most (`axes="auto"`, recorded in
the index), or the ones given (`axes=(0, 1)` for x/y). Cells are aligned to the world origin
(cell = floor(centre / size)), so images added later fall in the cell they would have had from the start. A tile
holds its images in the source map's order; records and blobs are copied byte for byte (never re-encoded), so a
tile's image localizes exactly as in the source map.

The index (`tiles.json`, format in `imloc.runtime.mapfile.tile_index`) is written atomically after the tiles.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_open, fsync_dir
from imloc.core.digest import sha256_file
from imloc.core.errors import InputError, MapFormatError
from imloc.core.geometry import camera_center
from imloc.maps.writer import EncodedImage, MapWriter
from imloc.runtime.mapfile.reader import MapReader, open_map
from imloc.runtime.mapfile.tile_index import INDEX_FORMAT, INDEX_NAME, INDEX_VERSION, read_index


def reader_centers(reader: MapReader) -> np.ndarray:
    """Camera centres [N, 3] (world) of a map's images, from their stored poses."""
    return np.array([camera_center(im.R, im.t) for im in reader.images], dtype=np.float64).reshape(-1, 3)


def ground_axes(centers: np.ndarray, axes: str | Sequence[int] = "auto") -> tuple[int, int]:
    """The two world axes tiles are laid on: those with the largest extent of `centers` [N, 3], or the ones given."""
    if isinstance(axes, str):
        if axes == "auto":
            extent = np.ptp(centers, axis=0) if len(centers) else np.zeros(3)
            return tuple(sorted(int(a) for a in np.argsort(-extent, kind="stable")[:2]))
        names = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
        if axes not in names:
            raise InputError(f"tile axes must be auto, xy, xz or yz, got {axes!r}")
        return names[axes]
    a = tuple(int(v) for v in axes)
    if len(a) != 2 or a[0] == a[1] or not all(0 <= v <= 2 for v in a):
        raise InputError(f"tile axes must be two different world axes 0..2, got {axes!r}")
    return tuple(sorted(a))


def cells_of(centers: np.ndarray, size: float, axes: tuple[int, int]) -> np.ndarray:
    """int64 [N, 2] grid cell of each camera centre."""
    return np.floor(np.asarray(centers, np.float64)[:, list(axes)] / size).astype(np.int64)


def tile_file_name(cell: Sequence[int]) -> str:
    return f"tile_{int(cell[0])}_{int(cell[1])}.imloc"


def _tile_entry(path: Path, cell, size: float, reader: MapReader) -> dict:
    lo = np.asarray(cell, np.float64) * size
    centers = reader_centers(reader)
    sizes = np.unique(np.stack([reader.records["camera_width"], reader.records["camera_height"]], 1), axis=0)
    return {"file": path.name, "cell": [int(cell[0]), int(cell[1])], "images": reader.num_images,
            "camera_sizes": sizes.tolist(),  # distinct original (w, h): the matcher's working size, unopened
            "bounds": {"min": lo.tolist(), "max": (lo + size).tolist()},
            "centers_min": centers.min(axis=0).tolist(), "centers_max": centers.max(axis=0).tolist(),
            "bytes": path.stat().st_size, "sha256": sha256_file(path)}


def tile_map(map_path: str | os.PathLike, out_dir: str | os.PathLike, size: float,
             axes: str | Sequence[int] = "auto") -> Path:
    """Split the map at `map_path` into `size`-metre square tiles in `out_dir`; returns the index file's path.

    Each tile is written atomically, then the index (so a crash leaves the previous index or none, never one
    naming missing tiles)."""
    if not (np.isfinite(size) and size > 0):
        raise InputError(f"tile size must be a positive number of metres, got {size}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open_map(map_path) as reader:
        if reader.num_images == 0:
            raise InputError(f"{map_path}: the map holds no images to tile")
        centers = reader_centers(reader)
        ground = ground_axes(centers, axes)
        cells = cells_of(centers, size, ground)
        keys, inverse = np.unique(cells, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        views = {n: reader.descriptor_view(n) for n in reader.descriptor_sets}  # checksums verified once
        order = np.argsort(inverse, kind="stable")  # members of each cell, in the source map's order
        bounds = np.searchsorted(inverse[order], np.arange(len(keys) + 1))
        tiles = []
        for c, cell in enumerate(keys):
            members = order[bounds[c] : bounds[c + 1]]
            path = out / tile_file_name(cell)
            meta = {"created": dict(reader.meta.get("created") or {},
                                    tile={"source": Path(map_path).name, "cell": cell.tolist(), "size": size,
                                          "axes": list(ground)})}
            MapWriter.subset(path, reader, members, meta, views).commit()
            with open_map(path) as tile:
                tiles.append(_tile_entry(path, cell, size, tile))
        index = {
            "format": INDEX_FORMAT, "version": INDEX_VERSION, "size": float(size), "axes": list(ground),
            "axes_rule": "largest extent of the camera centres" if axes == "auto" else "given",
            "source": {"file": Path(map_path).name, "num_images": reader.num_images},
            "meta": {k: v for k, v in reader.meta.items() if k != "descriptor_sets"},
            "descriptor_sets": {n: reader.meta["descriptor_sets"][n]["dim"] for n in reader.descriptor_sets},
            "num_images": int(reader.num_images), "tiles": tiles,
        }
        views = None  # release the memory map before the reader closes
    return write_index(out / INDEX_NAME, index)


def write_index(path: str | os.PathLike, index: dict) -> Path:
    path = Path(path)
    with atomic_open(path, "w", fsync=True) as f:
        json.dump(index, f, indent=1, sort_keys=True)
        f.write("\n")
    fsync_dir(path.parent)
    return path


def add_images(index_path: str | os.PathLike, images: Sequence[EncodedImage],
               descriptors: Sequence[dict[str, np.ndarray]] | None = None) -> list[str]:
    """Add encoded images to the tile set: each goes to the tile of its camera centre's cell (a new tile when the
    cell has none). Only those tiles are rewritten (atomically, blobs of the kept images copied), then the index.
    `descriptors[k]`: {set name: [D]} for image k, for every descriptor set of the tile set. Returns the files
    written."""
    index_path = Path(index_path)
    index = read_index(index_path)
    folder = index_path.parent
    size, ground = float(index["size"]), tuple(index["axes"])
    descriptors = list(descriptors) if descriptors is not None else [{} for _ in images]
    if len(descriptors) != len(images):
        raise InputError(f"{len(images)} images but {len(descriptors)} descriptor rows")
    by_cell: dict[tuple[int, int], list[int]] = {}
    for k, im in enumerate(images):
        c = cells_of(camera_center(im.R, im.t)[None], size, ground)[0]
        by_cell.setdefault((int(c[0]), int(c[1])), []).append(k)
    tiles = {tuple(t["cell"]): t for t in index["tiles"]}
    written = []
    for cell, members in sorted(by_cell.items()):
        entry = tiles.get(cell)
        path = folder / (entry["file"] if entry else tile_file_name(cell))
        if entry is not None:
            if path.stat().st_size != entry["bytes"] or sha256_file(path) != entry["sha256"]:
                raise MapFormatError(f"{path}: tile differs from its index entry (bytes or sha256)")
            writer = MapWriter.edit(path)
        else:
            meta = {k: v for k, v in index["meta"].items()}
            meta["created"] = dict(meta.get("created") or {}, tile={"cell": list(cell), "size": size,
                                                                     "axes": list(ground)})
            writer = MapWriter(path, meta=meta)
            for name, dim in sorted(index["descriptor_sets"].items()):
                writer.add_descriptor_set(name, np.zeros((0, dim), np.float32))
        for k in members:
            writer.add_image(images[k], descriptors[k])
        writer.commit()
        with open_map(path) as reader:
            new = _tile_entry(path, cell, size, reader)
        if entry is None:
            index["tiles"].append(new)
        else:
            entry.update(new)
        written.append(path.name)
    index["num_images"] = sum(t["images"] for t in index["tiles"])
    write_index(index_path, index)
    return written
