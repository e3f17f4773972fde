"""Exported ONNX models for runtime tests (owner: the export stage).

`models_dir`: one folder per test session holding the small shipped models exported with the real
`imloc.export.onnx_export.export_model` (fp32, padded convs, default resolution 480x640) and their
manifest. Exported once, shared by every test that asks for it; do not write into it.
Set IMLOC_TEST_MODELS=/path to reuse a folder across sessions (exported there if its manifest lacks a model).
"""

import os
from pathlib import Path

import pytest

# Models the fixture exports: the sparse matchers (always), plus whatever other helpers register here.
FIXTURE_MODELS = ["xfeat", "lighterglue", "disk", "lightglue", "xfeat_gem_pyr"]  # + the default retrieval model


def _export_missing(folder: Path, names: list[str]) -> Path:
    from imloc.export.onnx_export import export_model
    from imloc.runtime.manifest import read_manifest

    have = set()
    if (folder / "manifest.json").is_file():
        have = set(read_manifest(folder)["models"])
    for name in names:
        if name not in have:
            export_model(name, folder, log=lambda m: None)
    return folder


def _folder(tmp_path_factory) -> Path:
    reuse = os.environ.get("IMLOC_TEST_MODELS")
    folder = Path(reuse) if reuse else tmp_path_factory.mktemp("models")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory) -> Path:
    """Folder with manifest.json + xfeat, lighterglue, disk, lightglue .onnx (fp32, 480x640 defaults)."""
    return _export_missing(_folder(tmp_path_factory), FIXTURE_MODELS)


@pytest.fixture(scope="session")
def default_models(tmp_path_factory) -> Path:
    """The folder of `models_dir` holding at least what the Localizer's defaults use (xfeat, xfeat_gem_pyr): on a
    machine with only those (a GPU machine that cannot export), tests that need no more run."""
    return _export_missing(_folder(tmp_path_factory), ["xfeat", "xfeat_gem_pyr"])
