"""A small map of the synthetic room (owner: the runtime stage), for tests that localize without real data.

`room`: (list dataset file, packed micro map with descriptors, models folder). 32 trajectory frames at
320x240 (8 mapping images, 8 queries), packed once per test session with the `models_dir` models.
"""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def room(tmp_path_factory, models_dir) -> tuple[Path, Path, Path]:
    from imloc.tools.cli import main
    from imloc.tools.synthetic import make_synthetic_scene

    work = tmp_path_factory.mktemp("room")
    listing = make_synthetic_scene(work / "scene", seed=0, num_frames=32, size=(320, 240), progress=False)
    out = work / "room-micro.imloc"
    rc = main(["pack", str(listing), "--format", "list", "--preset", "micro", "--models", str(models_dir),
               "--out", str(out), "--quiet"])
    assert rc == 0
    return listing, out, models_dir


@pytest.fixture(scope="module")
def room_dataset(room):
    """The room's `list` dataset (mapping frames and queries with exact poses)."""
    from imloc.maps.readers import read_dataset

    return read_dataset(room[0], "list")


@pytest.fixture(scope="module")
def room_loc(room):
    """A warmed-up Localizer on the room's micro map, one per test module (tracking keeps state in it)."""
    from imloc.runtime.localizer import Localizer

    loc = Localizer(room[1], room[2])
    loc.warm_up()
    return loc
