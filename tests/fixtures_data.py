"""Real data: 7-Scenes redkitchen from ../shared (never copied into the repo).

Without the data every test that asks for `seven_scenes` is skipped with one reason (README "Test data"),
so a fresh clone passes; CI sets IMLOC_REQUIRE_DATA=1 (or CI=true), and then missing data is a failure.
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SEVEN_SCENES = Path(os.environ.get("IMLOC_7SCENES", REPO.parent / "shared" / "data" / "7scenes-redkitchen"))


def data_required() -> bool:
    """True where skipping real-data tests would hide them (CI): missing data then fails the test."""
    return os.environ.get("IMLOC_REQUIRE_DATA") == "1" or os.environ.get("CI", "").lower() == "true"


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """Path of the real 7-Scenes redkitchen folder (frames/, splits/, intrinsics)."""
    if not (SEVEN_SCENES / "frames").is_dir():
        reason = (f"7-Scenes data not found at {SEVEN_SCENES}: set IMLOC_7SCENES to the redkitchen folder "
                  "(README 'Test data')")
        if data_required():
            pytest.fail(reason + " [IMLOC_REQUIRE_DATA/CI set: real-data tests must run]")
        pytest.skip(reason)
    return SEVEN_SCENES
