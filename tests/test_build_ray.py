"""Map building on Ray (`imloc pack --engine ray`) on a local Ray instance (`ray.init(num_cpus=2)`): the map is
byte-identical to the local engine's, also when a worker dies mid-build (its tasks are retried) and when the
driver is killed mid-build (the rerun resumes from the cached per-image results, redoing none of them).

Scene: the synthetic room, 8 mapping images at 256x192, depth by triangulation (XFeat, models_dir)."""

import hashlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from imloc.maps import engines
from imloc.tools.cli import main

NUM_MAP = 8
PACK = ["pack"]
# a given covisibility range: no probe triangulation before the map's own (the tests are about the engine)
OPTIONS = ["--format", "list", "--preset", "micro", "--depth", "triangulate", "--covisible-depths", "0.5", "8",
           "--retrieval", "none", "--quiet"]


@pytest.fixture(scope="module")
def ray_address():
    try:
        import ray
    except ImportError:
        if os.environ.get("CI") == "true":
            raise
        pytest.skip('ray is not installed (pip install -e ".[cluster]"); the Ray build tests need it')
    ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield ctx.address_info["gcs_address"]
    ray.shutdown()


@pytest.fixture(scope="module")
def scene(tmp_path_factory, models_dir):
    """(list file, models, digest of the local engine's map)."""
    from imloc.tools.synthetic import make_synthetic_scene

    work = tmp_path_factory.mktemp("ray-scene")
    # 64 frames a loop: the 8 mapping images are 22 deg apart, so each has covisible views to match
    listing = make_synthetic_scene(work / "scene", seed=0, num_frames=32, size=(256, 192),
                                   conf={"frames_per_loop": 64}, progress=False)
    local = work / "local.imloc"
    assert _pack(listing, models_dir, local, "--workers", "1") == 0
    return listing, models_dir, _digest(local)


def _pack(listing, models_dir, out, *extra) -> int:
    return main([*PACK, str(listing), *OPTIONS, "--models", str(models_dir), "--out", str(out), *extra])


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _results(cache: Path) -> dict[Path, int]:
    """The map's per-image depth results (not the probe's, not the matches, not the temporaries a killed writer
    leaves: `.NAME.npz.<hex>.npz`) and their mtimes."""
    return {p: p.stat().st_mtime_ns for p in cache.glob("*/[!.]*.npz") if not p.parent.name.startswith("matches-")}


def test_ray_build_is_byte_identical(scene, ray_address, tmp_path, capsys):
    listing, models_dir, local = scene
    out = tmp_path / "ray.imloc"
    assert _pack(listing, models_dir, out, "--engine", "ray", "--workers", "2", "--keep-cache") == 0
    assert _digest(out) == local
    assert "ray: 2 actors" in capsys.readouterr().err
    assert len(_results(tmp_path / "ray.imloc.depth-work")) == NUM_MAP  # the cache beside the map


def exit_once(task, target: str, marker: Path):
    """`task` whose worker process dies (os._exit) the first time it is given image `target`, across all workers
    (the marker file is created exactly once). The crash is the test's: the engine ships this wrapper to its actors
    like any task (a class local to a function is pickled by value)."""

    class ExitOnce:
        def __init__(self, inner):
            self.inner = inner

        def name_of(self, index):
            return self.inner.name_of(index)

        def worker_init(self):
            self.inner.worker_init()

        def __call__(self, index, state):
            if self.inner.name_of(index) == target:
                try:
                    os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                    os._exit(1)
                except FileExistsError:
                    pass
            return self.inner(index, state)

    return ExitOnce(task)


def test_a_worker_killed_mid_build_is_retried(scene, ray_address, tmp_path, monkeypatch, capsys):
    listing, models_dir, local = scene
    marker = tmp_path / "exited"
    run = engines.RayEngine.run
    # that image's worker exits once, mid-matching (the depth tasks name their images; so do the encoding ones)
    monkeypatch.setattr(engines.RayEngine, "run",
                        lambda self, task, *a, **k: run(self, exit_once(task, "frame-0012", marker), *a, **k))
    out = tmp_path / "ray.imloc"
    assert _pack(listing, models_dir, out, "--engine", "ray", "--workers", "2", "--cache", str(tmp_path / "c")) == 0
    assert marker.exists()  # the hook fired: a worker died
    err = capsys.readouterr().err
    # the dead actor's tasks in flight (that image's and maybe the one queued behind it) ran again elsewhere
    # 1 covisibility block + 8 depth + 8 encoding tasks
    assert re.search(r"ray: 2 actors, 17 tasks; [12] task\(s\) retried after a worker died: [^\n]*frame-0012", err)
    assert _digest(out) == local


def test_a_killed_driver_resumes_from_the_cache(scene, ray_address, tmp_path, capsys):
    listing, models_dir, local = scene
    cache, out = tmp_path / "cache", tmp_path / "ray.imloc"
    args = [*PACK, str(listing), *OPTIONS, "--models", str(models_dir), "--out", str(out), "--engine", "ray",
            "--ray-address", ray_address, "--cache", str(cache)]
    driver = subprocess.Popen([sys.executable, "-c", f"from imloc.tools.cli import main; main({args!r})"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(_results(cache)) < 2 and driver.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    import ray

    # the dead driver's actors may finish the image they hold: count the results once Ray has ended them
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    done = _results(cache)
    assert 2 <= len(done) < NUM_MAP, "the driver was not killed mid-build"
    assert not out.exists()
    assert main(args) == 0  # in this process, on the same Ray instance
    after = _results(cache)
    assert len(after) == NUM_MAP
    assert all(after[p] == t for p, t in done.items())  # finished images were not recomputed
    # tasks this run: the covisibility block, the images without a result, then encoding every image
    assert f"ray: 2 actors, {1 + NUM_MAP - len(done) + NUM_MAP} tasks" in capsys.readouterr().err
    assert _digest(out) == local


def test_engine_choice_errors(monkeypatch):
    """One-line errors: Ray missing (the optional extra), Ray options without the Ray engine, bad workers."""
    from imloc.core.errors import InputError
    from imloc.maps.engines import make_engine

    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(InputError, match=r'needs Ray: pip install -e "\.\[cluster\]"'):
        make_engine("ray")
    with pytest.raises(InputError, match="--ray-address needs --engine ray"):
        make_engine("local", address="auto")
    with pytest.raises(InputError, match="unknown build engine 'spark'"):
        make_engine("spark")
    with pytest.raises(InputError, match="--workers must be >= 1"):
        make_engine("local", workers=0)


def test_ray_describes_the_map_like_the_local_engine(scene, ray_address, tmp_path, capsys):
    """Retrieval descriptors computed on the Ray actors (`maps.describe`) give the local engine's map, bit for bit."""
    from imloc.runtime.mapfile.reader import open_map

    listing, models_dir, _ = scene
    opts = [*PACK, str(listing), "--format", "list", "--preset", "micro", "--depth", "sensor", "--models",
            str(models_dir), "--quiet"]
    assert main([*opts, "--out", str(tmp_path / "local.imloc"), "--workers", "1"]) == 0
    assert main([*opts, "--out", str(tmp_path / "ray.imloc"), "--engine", "ray", "--workers", "2"]) == 0
    assert "ray: 2 actors" in capsys.readouterr().err
    with open_map(tmp_path / "ray.imloc") as reader:
        assert reader.descriptor_sets and reader.descriptors(reader.descriptor_sets[0]).shape[0] == NUM_MAP
    assert _digest(tmp_path / "ray.imloc") == _digest(tmp_path / "local.imloc")
