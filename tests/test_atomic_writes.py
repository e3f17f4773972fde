"""Atomic writes keep the umask-derived mode (as open() would), leave no temporary or lock files behind."""

import json
import os
import stat

import numpy as np
import pytest
from imloc.core.atomic import atomic_open, atomic_path
from imloc.core.jsonio import emit_json
from imloc.maps import builder
from imloc.maps.presets import MapSettings
from imloc.runtime.manifest import update_manifest
from imloc.tools.evaluation.results import write_results
from maps_testdata import make_frames


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield 0o644
    os.umask(old)


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_atomic_helpers_keep_umask_mode_and_clean_up(tmp_path, umask_022):
    with atomic_open(tmp_path / "a.txt") as f:
        f.write("x")
    with atomic_path(tmp_path / "b.bin", suffix=".bin") as tmp:
        tmp.write_bytes(b"y")
    assert mode(tmp_path / "a.txt") == mode(tmp_path / "b.bin") == umask_022
    with pytest.raises(RuntimeError), atomic_open(tmp_path / "a.txt") as f:
        f.write("half")
        raise RuntimeError("interrupted")
    assert (tmp_path / "a.txt").read_text() == "x"  # the old file stays whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.bin"]


def test_outputs_are_0644_under_umask_022(tmp_path, umask_022, capsys):
    out = builder.pack(make_frames(3), tmp_path / "scene.imloc", MapSettings(rgb_size=32, quality=80, depth_size=16),
                       {"preset": "test"}, workers=1, progress=False).path
    entry = {"kind": "retrieval", "file": "r.onnx", "opset": 17, "inputs": [], "outputs": [], "config": {},
             "sha256": "0" * 64}
    models = tmp_path / "models"
    update_manifest(models, {"r": entry})
    write_results(tmp_path / "results.txt", {"q": (np.eye(3), np.zeros(3))})
    emit_json({"a": 1}, tmp_path / "report.json")
    for path in (out, models / "manifest.json", tmp_path / "results.txt", tmp_path / "report.json"):
        assert mode(path) == umask_022, path
    assert sorted(p.name for p in models.iterdir()) == ["manifest.json"]  # no .manifest.lock, no temp file
    assert json.loads((tmp_path / "report.json").read_text()) == {"a": 1}


def test_exported_models_and_localize_sidecar_modes(models_dir, tmp_path):
    from imloc.core.jsonio import emit_json

    expected = 0o666 & ~_umask()
    # (a folder reused through IMLOC_TEST_MODELS keeps the modes of whichever run exported into it)
    assert all(mode(p) == expected for p in models_dir.glob("*.onnx"))
    assert mode(models_dir / "manifest.json") == expected
    assert not (models_dir / ".manifest.lock").exists()
    emit_json({"a": 1}, tmp_path / "r.txt.json", echo=False)
    assert mode(tmp_path / "r.txt.json") == expected


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old
