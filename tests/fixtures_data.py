"""Real data from ../shared (never copied into the repo): 7-Scenes redkitchen and the exact-pose `list` sets.

Without the data every test that asks for `seven_scenes` is skipped with one reason (README "Test data"),
so a fresh clone passes; CI sets IMLOC_REQUIRE_DATA=1 (or CI=true), and then missing data is a failure.
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SEVEN_SCENES = Path(os.environ.get("IMLOC_7SCENES", REPO.parent / "shared" / "data" / "7scenes-redkitchen"))
SHARED_DATA = Path(os.environ.get("IMLOC_DATA", REPO.parent / "shared" / "data"))
# Exact-pose development sets (calibrated gantry, Blender renders, laser-scan aligned), each an `imloc.list`
EXACT_POSE_SETS = ("middlebury-templering", "nerf-synthetic-mic", "strecha-castle-p30")


def data_required() -> bool:
    """True where skipping real-data tests would hide them (CI): missing data then fails the test."""
    return os.environ.get("IMLOC_REQUIRE_DATA") == "1" or os.environ.get("CI", "").lower() == "true"


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """Path of the real 7-Scenes redkitchen folder (frames/, splits/, intrinsics)."""
    if not (SEVEN_SCENES / "frames").is_dir():
        _missing(f"7-Scenes data not found at {SEVEN_SCENES}: set IMLOC_7SCENES to the redkitchen folder "
                 "(README 'Test data')")
    return SEVEN_SCENES


@pytest.fixture(scope="session", params=EXACT_POSE_SETS)
def exact_pose_set(request) -> Path:
    """The `imloc.list` file of one exact-pose development set (the test runs once per set)."""
    path = SHARED_DATA / request.param / "imloc.list"
    if not path.is_file():
        _missing(f"exact-pose set not found at {path}: set IMLOC_DATA to the folder holding {request.param}/ "
                 "(README 'Test data')")
    return path


def _missing(reason: str) -> None:
    if data_required():
        pytest.fail(reason + " [IMLOC_REQUIRE_DATA/CI set: real-data tests must run]")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def mini_scene(seven_scenes, tmp_path_factory):
    """A 7-Scenes folder (links to the real frames) with split `mini`: the first 6 mapping frames and 5 queries of
    s25, for tests that need real data but not a whole split."""
    root = tmp_path_factory.mktemp("mini7scenes")
    (root / "frames").symlink_to(seven_scenes / "frames")
    for name in ("color-intrinsics.txt", "depth-intrinsics.txt", "depth-to-color.txt"):
        (root / name).symlink_to(seven_scenes / name)
    split = root / "splits" / "mini"
    split.mkdir(parents=True)
    mapping = (seven_scenes / "splits" / "s25" / "mapping.txt").read_text().split()[:6]
    queries = (seven_scenes / "splits" / "s25" / "queries.txt").read_text().split()[:5]
    (split / "mapping.txt").write_text("\n".join(mapping) + "\n")
    (split / "queries.txt").write_text("\n".join(queries) + "\n")
    return root
