"""Models of a models folder by name: `load_model` picks the loader of a manifest entry from one table keyed by the
entry's kind (`imloc.runtime.manifest.KINDS`), so a new kind of model is one line in `LOADERS`.

A multi-graph entry (its `config.parts` names the graphs it runs, as the adaptive LightGlue's parent does) is keyed
`KIND/parts`: `loader_key`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from imloc.runtime.lightglue_adaptive import AdaptiveLightGlue
from imloc.runtime.manifest import model_entry, read_manifest
from imloc.runtime.sessions import OnnxModel

Loader = Callable[..., object]  # (models_dir, name, entry, manifest, device, threads) -> a callable model


def _one_graph(models_dir: Path, name: str, entry: dict, manifest: dict, device: str, threads: int) -> OnnxModel:
    return OnnxModel(models_dir / entry["file"], name=name, spec=entry, device=device, threads=threads)


def _adaptive_matcher(models_dir: Path, name: str, entry: dict, manifest: dict, device: str,
                      threads: int) -> AdaptiveLightGlue:
    return AdaptiveLightGlue(models_dir, name, device=device, threads=threads, manifest=manifest)


LOADERS: dict[str, Loader] = {
    "extractor": _one_graph,
    "matcher": _one_graph,
    "dense_matcher": _one_graph,
    "retrieval": _one_graph,
    "matcher/parts": _adaptive_matcher,  # LightGlue's early exit and pruning, driven over its part graphs
}


def is_multi_graph(entry: dict) -> bool:
    """True for a manifest entry made of part graphs (its file is a plan, not a graph: no session opens it)."""
    return "parts" in entry.get("config", {})


def loader_key(entry: dict) -> str:
    """The `LOADERS` key of a manifest entry: its kind, `KIND/parts` for an entry made of part graphs."""
    return f"{entry['kind']}/parts" if is_multi_graph(entry) else entry["kind"]


def load_model(models_dir: str | os.PathLike, name: str, device: str = "auto", threads: int = 0,
               manifest: dict | None = None):
    """Model `name` of a models folder, by its entry's loader (`LOADERS`): an `OnnxModel` for a one-graph entry, an
    `AdaptiveLightGlue` for the multi-graph matcher, which takes the same call. `manifest`: the folder's manifest
    if the caller has read it already (else it is read and verified, once per file version)."""
    manifest = manifest or read_manifest(models_dir)
    entry = model_entry(manifest, name)
    return LOADERS[loader_key(entry)](Path(models_dir), name, entry, manifest, device, threads)
