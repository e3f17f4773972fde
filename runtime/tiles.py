"""A tile set (`imloc tile`, imloc.maps.tiles) seen as one map: what `Localizer` needs of a `MapReader`.

Images are numbered tile by tile in index order, each tile's in its own order. Nothing is opened up front: a
tile opens on first use (its size checked against the index, then the container's own header/TOC checks) and
at most `max_open` stay open, least recently used closed first. With a position prior only the tiles whose
box of camera centres lies within the prior's radius are opened (`prior_candidates`); without one, retrieval
reads every tile's descriptors (one tile open at a time beyond the bound).
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError, MapFormatError
from imloc.core.geometry import Camera, camera_center
from imloc.runtime.mapfile.format import MapImage
from imloc.runtime.mapfile.reader import MapReader, open_map
from imloc.runtime.mapfile.tile_index import INDEX_FORMAT, read_index
from imloc.runtime.matching import MapImageSource

default_conf = {
    "max_open": 8,  # tiles kept open at once (memory maps + parsed TOCs); least recently used closed first
}


def is_tile_index(path: str | os.PathLike) -> bool:
    """True for a tile index file (JSON of format imloc-tiles), False for anything else (e.g. a .imloc map)."""
    path = Path(path)
    if path.suffix != ".json" or not path.is_file():
        return False
    try:
        with open(path, "rb") as f:
            return b'"format"' in f.read(1 << 16) and json.loads(path.read_text("utf-8")).get("format") == INDEX_FORMAT
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return False


class TileSet:
    """Tiles of one map behind the `MapReader` surface the localizer uses, with global image indices."""

    def __init__(self, index_path: str | os.PathLike, conf: dict | None = None):
        self.conf = merge_conf(default_conf, conf, "tiles", name="tiles")
        if int(self.conf["max_open"]) < 1:
            raise InputError(f"tiles.max_open must be at least 1, got {self.conf['max_open']}")
        self.path = Path(index_path)
        self.index = read_index(self.path)
        self.tiles = self.index["tiles"]
        counts = np.array([t["images"] for t in self.tiles], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        self.num_images = int(self._starts[-1])
        self.meta = dict(self.index["meta"], descriptor_sets={n: {"dim": d} for n, d in
                                                              self.index["descriptor_sets"].items()})
        self._open: OrderedDict[int, MapReader] = OrderedDict()
        self._lock = threading.RLock()
        self.opened_tiles: set[int] = set()  # every tile opened so far
        self.opened_bytes = 0  # sum of the sizes of the tiles opened (each counted once)
        self._centers: dict[int, np.ndarray] = {}  # per tile opened: [n_k, 3], kept (24 bytes an image)
        self._lo = np.array([t["centers_min"] for t in self.tiles], np.float64).reshape(-1, 3)
        self._hi = np.array([t["centers_max"] for t in self.tiles], np.float64).reshape(-1, 3)

    # -- tiles ---------------------------------------------------------------------------------------
    def tile(self, k: int) -> MapReader:
        """The reader of tile `k`, opened (and checked against the index) on first use."""
        with self._lock:
            if k in self._open:
                self._open.move_to_end(k)
                return self._open[k]
            entry = self.tiles[k]
            path = self.path.parent / entry["file"]
            try:
                size = path.stat().st_size
            except FileNotFoundError:
                raise MapFormatError(f"{self.path}: tile {entry['file']} is missing") from None
            if size != entry["bytes"]:
                raise MapFormatError(f"{path}: {size} bytes, the tile index says {entry['bytes']} (stale index?)")
            reader = open_map(path)
            if reader.num_images != entry["images"]:
                reader.close()
                raise MapFormatError(f"{path}: {reader.num_images} images, the tile index says {entry['images']}")
            self._open[k] = reader
            if k not in self.opened_tiles:
                self.opened_tiles.add(k)
                self.opened_bytes += size
            while len(self._open) > int(self.conf["max_open"]):
                _, old = self._open.popitem(last=False)
                old.close()
            return reader

    def locate(self, i: int) -> tuple[int, int]:
        """(tile, index in the tile) of global image `i`."""
        if not -self.num_images <= int(i) < self.num_images:
            raise InputError(f"image index {i} out of range for a tile set of {self.num_images} images")
        i = int(i) % self.num_images
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        return k, i - int(self._starts[k])

    def tiles_near(self, position: Sequence[float], radius: float) -> list[int]:
        """Tiles whose box of camera centres lies within `radius` of `position` (world): exactly those that can
        hold an image whose centre is within the radius."""
        p = np.asarray(position, np.float64).reshape(3)
        gap = np.maximum(np.maximum(self._lo - p, p - self._hi), 0.0)
        return [int(k) for k in np.nonzero(np.linalg.norm(gap, axis=1) <= radius)[0]]

    def centers(self, k: int) -> np.ndarray:
        """Camera centres [n_k, 3] of tile `k`'s images (computed as the single-map localizer does)."""
        if k not in self._centers:
            reader = self.tile(k)
            self._centers[k] = np.array([camera_center(im.R, im.t) for im in reader.images],
                                        np.float64).reshape(-1, 3)
        return self._centers[k]

    def prior_candidates(self, name: str, position: Sequence[float], radius: float
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(global indices int64 [C] ascending, descriptors float32 [C, D] of set `name`) of the images whose
        centre lies within `radius` of `position`, opening only the tiles that radius touches."""
        from imloc.runtime.retrieval import pose_prior_mask

        idx, desc = [], []
        for k in self.tiles_near(position, radius):
            mask = pose_prior_mask(self.centers(k), np.asarray(position), radius)
            if mask.any():
                local = np.nonzero(mask)[0]
                idx.append(local + self._starts[k])
                with self._lock:  # the view lives on the tile's memory map: copy the rows while it is open
                    desc.append(np.asarray(self.tile(k).descriptor_view(name)[local], np.float32))
        dim = self.index["descriptor_sets"].get(name, 0)
        if not idx:
            return np.zeros(0, np.int64), np.zeros((0, dim), np.float32)
        return np.concatenate(idx).astype(np.int64), np.concatenate(desc)

    # -- the MapReader surface the localizer and MapImageSource use -----------------------------------
    def __len__(self) -> int:
        return self.num_images

    @property
    def descriptor_sets(self) -> list[str]:
        return sorted(self.index["descriptor_sets"])

    def descriptors(self, name: str) -> np.ndarray:
        """float32 [num_images, D] of set `name` over every tile (opens each tile in turn)."""
        if name not in self.index["descriptor_sets"]:
            raise InputError(f"no descriptor set {name!r} in {self.path} (has: {', '.join(self.descriptor_sets)})")
        parts = [np.asarray(self.tile(k).descriptors(name), np.float32) for k in range(len(self.tiles))]
        return np.concatenate(parts) if parts else np.zeros((0, self.index["descriptor_sets"][name]), np.float32)

    def descriptor_view(self, name: str) -> np.ndarray:
        """float16 [num_images, D] of set `name` over every tile, as stored (half the memory of `descriptors`)."""
        if name not in self.index["descriptor_sets"]:
            raise InputError(f"no descriptor set {name!r} in {self.path} (has: {', '.join(self.descriptor_sets)})")
        out = np.empty((self.num_images, self.index["descriptor_sets"][name]), "<f2")
        for k in range(len(self.tiles)):
            with self._lock:
                out[self._starts[k] : self._starts[k + 1]] = self.tile(k).descriptor_view(name)
        return out

    @property
    def images(self) -> Sequence[MapImage]:
        return _Lazy(self, self.image)

    @property
    def names(self) -> Sequence[str]:
        return _Lazy(self, self.name)

    def _at(self, i: int) -> tuple[MapReader, int]:
        k, j = self.locate(i)
        return self.tile(k), j

    def image(self, i: int) -> MapImage:
        reader, j = self._at(i)
        return reader.image(j)

    def name(self, i: int) -> str:
        reader, j = self._at(i)
        return reader.name(j)

    def rgb(self, i: int) -> np.ndarray:
        with self._lock:  # the tile must stay open while it decodes
            reader, j = self._at(i)
            return reader.rgb(j)

    def depth(self, i: int) -> np.ndarray | None:
        with self._lock:
            reader, j = self._at(i)
            return reader.depth(j)

    def rgb_bytes(self, i: int) -> bytes:
        with self._lock:
            reader, j = self._at(i)
            return reader.rgb_bytes(j)

    def rgb_digest(self, i: int) -> bytes:
        with self._lock:
            reader, j = self._at(i)
            return reader.rgb_digest(j)

    def original_size(self, i: int) -> tuple[int, int]:
        """(w, h) image `i` was taken at; from the index when its tile has one size (the tile stays closed)."""
        k, j = self.locate(i)
        sizes = self.tiles[k].get("camera_sizes")
        if isinstance(sizes, list) and len(sizes) == 1:
            return int(sizes[0][0]), int(sizes[0][1])
        cam = self.tile(k).image(j).camera
        return cam.width, cam.height

    def rgb_camera(self, i: int) -> Camera:
        reader, j = self._at(i)
        return reader.rgb_camera(j)

    def depth_camera(self, i: int) -> Camera | None:
        reader, j = self._at(i)
        return reader.depth_camera(j)

    def close(self) -> None:
        with self._lock:
            while self._open:
                self._open.popitem()[1].close()

    def __enter__(self) -> TileSet:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TileImageSource(MapImageSource):
    """`MapImageSource` over a tile set: original and stored sizes from the index (the stored one by the builder's
    rule from the source map's `settings.rgb_size`), so the matcher's working size opens no tile."""

    def original_size(self, index: int) -> tuple[int, int]:
        return self.reader.original_size(index)

    def size(self, index: int) -> tuple[int, int]:
        from imloc.runtime.mapfile.codecs import stored_size

        rgb_size = (self.reader.index["meta"].get("settings") or {}).get("rgb_size")
        if not isinstance(rgb_size, int):  # an index without the source map's settings: read the tile's record
            return super().size(index)
        return stored_size(*self.original_size(index), rgb_size)


class _Lazy(Sequence):
    """A read-only sequence over the tile set's global indices (`images`, `names`)."""

    def __init__(self, tiles: TileSet, get):
        self._tiles, self._get = tiles, get

    def __len__(self) -> int:
        return self._tiles.num_images

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._get(j) for j in range(*i.indices(len(self)))]
        return self._get(i)

    def __iter__(self):
        return (self._get(j) for j in range(len(self)))
