"""Real-data tests on a clone without data: skipped with one reason; under IMLOC_REQUIRE_DATA=1 / CI=true (and in
.ci/run) missing data is a failure instead."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


@pytest.fixture
def probe(tmp_path):
    (tmp_path / "conftest.py").write_text(f"import sys\nsys.path.insert(0, {str(TESTS)!r})\n"
                                          "pytest_plugins = ['fixtures_data']\n")
    (tmp_path / "test_probe.py").write_text("def test_needs_data(seven_scenes):\n    assert seven_scenes.is_dir()\n")
    return tmp_path


def run_probe(folder: Path, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in ("CI", "IMLOC_REQUIRE_DATA", "IMLOC_7SCENES")}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(folder)],
                          cwd=folder, env=base | env, capture_output=True, text=True)


def test_missing_data_skips_with_where_to_put_it(probe, tmp_path):
    out = run_probe(probe, IMLOC_7SCENES=str(tmp_path / "nowhere")).stdout
    assert "1 skipped" in out and "7-Scenes data not found" in out and "set IMLOC_7SCENES" in out


@pytest.mark.parametrize("env", [{"IMLOC_REQUIRE_DATA": "1"}, {"CI": "true"}])
def test_missing_data_fails_where_required(probe, tmp_path, env):
    proc = run_probe(probe, IMLOC_7SCENES=str(tmp_path / "nowhere"), **env)
    assert proc.returncode != 0 and "real-data tests must run" in proc.stdout


def test_ci_script_refuses_to_run_without_data(tmp_path):
    proc = subprocess.run(["bash", str(REPO / ".ci" / "run")], env={**os.environ, "IMLOC_7SCENES": str(tmp_path)},
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "7-Scenes data not found" in proc.stderr
    assert proc.stdout == ""  # refused before creating the venv or installing anything
