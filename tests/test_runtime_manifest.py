"""The one manifest reader: a folder's manifest is parsed once per file version and each graph hashed once per
file version, however many Localizers, retrievers and workers read it."""

import os
import shutil
import time
from pathlib import Path

import pytest
from imloc.core.errors import ModelError
from imloc.runtime import manifest as manifest_mod
from imloc.runtime.localizer import Localizer


def copy_folder(models: Path, dest: Path, age_s: float = 3600.0) -> list[str]:
    """Copy a models folder with its files dated `age_s` ago (outside the window where a rewrite in the same
    timestamp tick could go unnoticed, so their digests are cached). Returns the graphs' file names."""
    files = sorted({e["file"] for e in manifest_mod.read_manifest(models, verify=False)["models"].values()})
    dest.mkdir()
    old = time.time_ns() - int(age_s * 1e9)
    for name in [*files, manifest_mod.MANIFEST_NAME]:
        shutil.copy(models / name, dest / name)
        os.utime(dest / name, ns=(old, old))
    return files


@pytest.fixture
def hashed(monkeypatch):
    """Names of the files `sha256_file` reads, in order (caches cleared first)."""
    manifest_mod.clear_caches()
    names, real = [], manifest_mod.sha256_file
    monkeypatch.setattr(manifest_mod, "sha256_file", lambda path, *a: names.append(Path(path).name) or real(path, *a))
    yield names
    manifest_mod.clear_caches()


def test_two_localizer_starts_hash_each_graph_once(room, tmp_path, hashed):
    _, map_path, models = room
    files = copy_folder(models, tmp_path / "models")
    first = Localizer(map_path, tmp_path / "models")
    assert sorted(hashed) == files  # the Localizer's read and its retriever's: one hash per graph
    Localizer(map_path, tmp_path / "models")
    assert sorted(hashed) == files  # a second start: none
    assert first.matcher is not None


def test_a_changed_graph_is_hashed_again_and_rejected(models_dir, tmp_path, hashed):
    files = copy_folder(models_dir, tmp_path / "m")
    manifest = manifest_mod.read_manifest(tmp_path / "m")
    manifest["models"].clear()  # the caller's copy: the cached manifest stays whole
    assert manifest_mod.read_manifest(tmp_path / "m")["models"] and len(hashed) == len(files)
    graph = tmp_path / "m" / files[0]
    data = bytearray(graph.read_bytes())
    data[len(data) // 2] ^= 0xFF
    graph.write_bytes(bytes(data))  # same size, new mtime
    with pytest.raises(ModelError, match="does not match its sha256"):
        manifest_mod.read_manifest(tmp_path / "m")
    assert hashed.count(files[0]) == 2


def test_a_just_written_graph_is_not_trusted_by_its_timestamp(models_dir, tmp_path, hashed):
    """Rewritten within the same timestamp tick, a graph keeps its size and mtime: recent files are re-hashed."""
    files = copy_folder(models_dir, tmp_path / "m", age_s=0.0)
    manifest_mod.read_manifest(tmp_path / "m")
    manifest_mod.read_manifest(tmp_path / "m")
    assert sorted(hashed) == sorted(files * 2)
