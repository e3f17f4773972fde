"""Retrieval descriptors of a packed map's images on a build engine: `imloc pack --engine ray` describes the map on
the cluster like it estimates depth there. The local engine keeps `imloc.runtime.retrieval.compute_map_descriptors`
(one process, the same graph); either way the set is stored with `MapWriter.edit`, atomically.

Workers read the map being built from its staging path, so on a cluster it must sit on a file system every node
sees (as the depth cache does).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class DescribeTask:
    """One map image -> its global descriptor [D] float32 (`maps.depth.engines.Task`). A worker opens the map and the
    retrieval session at its first image and keeps them for the rest."""

    def __init__(self, map_path: str | os.PathLike, models_dir: str | os.PathLike, name: str | None, names: list[str]):
        self.map_path, self.models_dir, self.model, self.names = str(map_path), str(models_dir), name, names

    def name_of(self, index: int) -> str:
        return self.names[index]

    def worker_init(self) -> None:
        pass

    def __call__(self, index: int, state: dict) -> np.ndarray:
        from imloc.maps.container import open_map
        from imloc.runtime.retrieval import Retriever

        key = ("describe", self.map_path, self.models_dir, self.model)
        if state.get("describe_key") != key:  # a worker may serve several maps or models in its life
            if state.get("describe_reader") is not None:
                state["describe_reader"].close()
            state["describe_key"] = key
            state["describe_reader"] = open_map(self.map_path)
            state["describe_retriever"] = Retriever(self.models_dir, self.model)
        reader, retriever = state["describe_reader"], state["describe_retriever"]
        cam = reader.images[index].camera
        return retriever.describe(reader.rgb(index), original_size=(cam.width, cam.height))


def describe_map(map_path: str | os.PathLike, models_dir: str | os.PathLike, name: str | None = None,
                 engine=None, progress: bool = True) -> str:
    """Describe every image of the map at `map_path` on `engine` (None or local: in this process) and store the set
    under the model's name. Returns the set's name."""
    from imloc.maps.container import open_map
    from imloc.runtime.retrieval import Retriever, compute_map_descriptors, store_map_descriptors
    from tqdm import tqdm

    if engine is None or engine.name == "local":
        return compute_map_descriptors(map_path, models_dir, name=name, progress=progress)
    retriever = Retriever(models_dir, name)  # the driver's copy: name, dim and the info record only
    with open_map(map_path) as reader:
        names = [im.name for im in reader.images]
    descs = np.zeros((len(names), retriever.dim), dtype=np.float32)
    task = DescribeTask(Path(map_path).resolve(), Path(models_dir).resolve(), retriever.name, names)
    with tqdm(total=len(names), desc=f"retrieval {retriever.name} ({engine.name})", unit="image",
              disable=not progress) as bar:
        for i, desc in engine.run(task, range(len(names)), ordered=False):
            descs[i] = desc
            bar.update(1)
    return store_map_descriptors(map_path, retriever, descs)
