"""Real data: 7-Scenes redkitchen from ../shared (never copied into the repo)."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SEVEN_SCENES = Path(os.environ.get("IMLOC_7SCENES", REPO.parent / "shared" / "data" / "7scenes-redkitchen"))


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """Path of the real 7-Scenes redkitchen folder (frames/, splits/, intrinsics)."""
    if not (SEVEN_SCENES / "frames").is_dir():
        pytest.fail(f"7-Scenes data not found at {SEVEN_SCENES} (set IMLOC_7SCENES)")
    return SEVEN_SCENES
