"""The device install (`pip install .`, pyproject's dependencies) is what `imloc localize` needs: localizing runs
with the workstation's and the exporter's packages made unimportable, and a workstation command stops with one line
naming the extra. Sizes of both installs: docs/RESULTS.md "Device install (issue 24)"."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
BLOCKED = ("pycolmap", "matplotlib", "tqdm", "torch", "kornia", "scipy", "onnx")
# import name -> distribution of the device layer's third-party row in docs/ARCHITECTURE.md
DEVICE_DISTRIBUTIONS = {"numpy": "numpy", "onnxruntime": "onnxruntime", "cv2": "opencv-python-headless",
                        "imagecodecs": "imagecodecs", "PIL": "Pillow"}

BLOCKER = """
import importlib.abc, sys
BLOCKED = set({blocked!r})


class NotInTheDeviceInstall(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)


sys.meta_path.insert(0, NotInTheDeviceInstall())
from imloc.tools.cli import main

rc = main(sys.argv[1:])
print("LOADED", sorted({{m.split(".")[0] for m in sys.modules}} & BLOCKED), file=sys.stderr)
sys.exit(rc)
"""


def run_blocked(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER.format(blocked=BLOCKED), *argv], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def test_localize_runs_without_the_workstation_packages(room, tmp_path):
    """The same results with and without them: the device path never touches them."""
    listing, map_path, models_dir = room
    argv = ["localize", str(listing), "--format", "list", "--map", str(map_path), "--models", str(models_dir),
            "--limit", "3", "--threads", "1"]
    done = run_blocked(*argv, "--out", str(tmp_path / "device.txt"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "LOADED []" in done.stderr  # none of them got imported on the way
    full = subprocess.run([sys.executable, "-m", "imloc.tools.cli", *argv, "--out", str(tmp_path / "full.txt")],
                          capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert full.returncode == 0, full.stderr
    lines = (tmp_path / "device.txt").read_text().splitlines()
    assert len(lines) >= 2 and all(len(line.split()) == 8 for line in lines)
    assert lines == (tmp_path / "full.txt").read_text().splitlines()


def test_a_workstation_command_names_the_extra_in_one_line(room, tmp_path):
    listing, _, models_dir = room
    done = run_blocked("pack", str(listing), "--format", "list", "--preset", "nano", "--models", str(models_dir),
                       "--out", str(tmp_path / "m.imloc"), cwd=tmp_path)
    assert done.returncode == 2
    errors = [line for line in done.stderr.splitlines() if not line.startswith("LOADED")]
    assert len(errors) == 1 and "Traceback" not in done.stderr, done.stderr
    assert re.search(r"imloc pack: error: this needs \w+, which the 'workstation' extra installs", errors[0])
    assert 'pip install "imloc-edge[workstation]"' in errors[0]


def test_the_device_dependencies_are_the_device_layers():
    """pyproject's dependencies are exactly the device layer's third-party packages, and every extra that
    imloc.core.extras names exists in pyproject with the distribution it names."""
    from imloc.core.extras import EXTRAS
    from test_layers import layers

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def dists(requirements: list[str]) -> set[str]:
        return {re.split(r"[<>=!~\[ ;]", r, maxsplit=1)[0] for r in requirements}

    assert layers()["device"].third_party == set(DEVICE_DISTRIBUTIONS)
    assert dists(project["dependencies"]) == set(DEVICE_DISTRIBUTIONS.values())
    extras = project["optional-dependencies"]
    for module, (dist, extra) in EXTRAS.items():
        assert dist in dists(extras[extra]), f"{module}: {dist} is not in the {extra!r} extra"
    assert "imloc-edge[workstation]" in extras["dev"]  # the test install brings the workstation's packages


@pytest.mark.parametrize("module", ["tqdm", "pycolmap.Reconstruction", "matplotlib.pyplot"])
def test_missing_extra_is_one_line(module):
    from imloc.core.extras import missing_extra

    err = missing_extra(ModuleNotFoundError(f"No module named {module!r}", name=module))
    assert err is not None and "\n" not in str(err) and "[workstation]" in str(err)
    assert missing_extra(ModuleNotFoundError("No module named 'numpy_x'", name="numpy_x")) is None
    assert missing_extra(ImportError("cannot import name 'x' from 'tqdm'", name="tqdm")) is None  # a real bug
