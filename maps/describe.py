"""Retrieval descriptors of a packed map's images, stored in the map as a named set (`imloc pack`, `imloc describe`,
the demo and the depth bench all come here). In this process by default; `imloc pack --engine ray` describes the
map on the cluster like it estimates depth there. Either way the set is stored with `MapWriter.edit`, atomically.

Workers read the map being built from its staging path, so on a cluster it must sit on a file system every node
sees (as the depth cache does).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from imloc.maps.writer import MapWriter
from imloc.runtime.mapfile.reader import MapReader, open_map
from imloc.runtime.retrieval import Retriever


def describe_image(reader: MapReader, retriever: Retriever, index: int) -> np.ndarray:
    """Global descriptor [D] float32 of map image `index`, from its stored RGB at its original aspect."""
    cam = reader.images[index].camera
    return retriever.describe(reader.rgb(index), original_size=(cam.width, cam.height))


class DescribeTask:
    """One map image -> its global descriptor [D] float32 (`maps.engines.Task`). A worker opens the map and the
    retrieval session at its first image and keeps them for the rest."""

    def __init__(self, map_path: str | os.PathLike, models_dir: str | os.PathLike, name: str | None, names: list[str]):
        self.map_path, self.models_dir, self.model, self.names = str(map_path), str(models_dir), name, names

    def name_of(self, index: int) -> str:
        return self.names[index]

    def worker_init(self) -> None:
        pass

    def __call__(self, index: int, state: dict) -> np.ndarray:
        key = ("describe", self.map_path, self.models_dir, self.model)
        if state.get("describe_key") != key:  # a worker may serve several maps or models in its life
            if state.get("describe_reader") is not None:
                state["describe_reader"].close()
            state["describe_key"] = key
            state["describe_reader"] = open_map(self.map_path)
            state["describe_retriever"] = Retriever(self.models_dir, self.model)
        return describe_image(state["describe_reader"], state["describe_retriever"], index)


def describe_map(map_path: str | os.PathLike, models_dir: str | os.PathLike, name: str | None = None,
                 engine=None, progress: bool = True, providers=None) -> str:
    """Describe every image of the map at `map_path` with retrieval model `name` (None: the folder's default) on
    `engine` (None or local: in this process, on `providers`) and store the set under the model's name, in place
    (images are not re-encoded). Returns the set's name."""
    from tqdm import tqdm

    local = engine is None or engine.name == "local"
    retriever = Retriever(models_dir, name, providers=providers)  # on an engine: name, dim and the info record
    with open_map(map_path) as reader:
        names = [im.name for im in reader.images]
        descs = np.zeros((len(names), retriever.dim), dtype=np.float32)
        if local:
            for i in tqdm(range(len(names)), desc=f"retrieval {retriever.name}", disable=not progress):
                descs[i] = describe_image(reader, retriever, i)
    if not local:
        task = DescribeTask(Path(map_path).resolve(), Path(models_dir).resolve(), retriever.name, names)
        with tqdm(total=len(names), desc=f"retrieval {retriever.name} ({engine.name})", unit="image",
                  disable=not progress) as bar:
            for i, desc in engine.run(task, range(len(names)), ordered=False):
                descs[i] = desc
                bar.update(1)
    return store_map_descriptors(map_path, retriever, descs)


def store_map_descriptors(map_path: str | os.PathLike, retriever: Retriever, descs: np.ndarray) -> str:
    """Store `descs [N, D]` (map image order) as the map's descriptor set of `retriever`'s model, in place and
    atomically, with the record of what made them. Returns the set's name."""
    writer = MapWriter.edit(map_path)
    info = {"model": retriever.name, "resize": retriever.policy, "onnx_sha256": retriever.spec.get("sha256")}
    writer.add_descriptor_set(retriever.name, descs, info=info)
    writer.commit()
    return retriever.name
