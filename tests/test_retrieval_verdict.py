"""The retrieval verdict: a supported pose that looks far from the best-retrieved map image is not `ok` (a symmetric
object seen from the other side), unless one map image alone backs it strongly (retrieval's best was wrong)."""

from types import SimpleNamespace

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import view_angle_deg
from imloc.runtime.localizer import Localizer
from imloc.runtime.stages import Lifted


def _turned(R: np.ndarray, deg: float) -> np.ndarray:
    """R (world-to-camera) turned by `deg` about the camera's own x axis: its optical axis moves by `deg`."""
    a = np.radians(deg)
    turn = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return turn @ R


def test_view_angle_is_the_angle_between_optical_axes():
    R = np.eye(3)
    assert view_angle_deg(R, _turned(R, 30.0)) == pytest.approx(30.0)
    roll = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 deg about the axis itself: same viewing direction
    assert view_angle_deg(R, roll @ R) == pytest.approx(0.0)


def test_a_pose_turned_away_from_the_best_retrieved_image_is_rejected(room_loc):
    R_top = np.asarray(room_loc.reader.images[0].R)
    assert room_loc.agrees_with_retrieval(_turned(R_top, 40.0), 0, 30)[0] == "ok"
    status, message = room_loc.agrees_with_retrieval(_turned(R_top, 90.0), 0, 30)
    assert status == "retrieval_disagreement"
    assert "90 deg" in message and room_loc.names[0] in message and "30 at most" in message
    # one map image holding many inliers keeps the pose (retrieval's best was the wrong image)
    assert room_loc.agrees_with_retrieval(_turned(R_top, 90.0), 0, 150)[0] == "ok"


def test_judge_checks_the_first_lifted_image(room_loc):
    """`judge` gives retrieval_disagreement for a well-supported pose turned 90 deg from the first map image of the
    lifted set, and ok for the same support facing it."""
    rng = np.random.default_rng(0)
    n = 200
    lifted = Lifted(points2d=rng.uniform([20, 20], [300, 220], (n, 2)), points3d=rng.normal(size=(n, 3)),
                    weights=np.ones(n), owner=np.repeat(np.arange(4), n // 4), indices=[0, 1, 2, 3])
    camera = room_loc.reader.rgb_camera(0)
    R_top = np.asarray(room_loc.reader.images[0].R)
    for deg, expected in ((0.0, "ok"), (90.0, "retrieval_disagreement")):
        pose = SimpleNamespace(status="ok", R=_turned(R_top, deg), t=np.zeros(3), inliers=np.ones(n, bool))
        assert room_loc.judge(pose, lifted, camera)[0] == expected


@pytest.mark.parametrize("value", [0, -5.0, 200.0, "60", True])
def test_bad_angle_limits_are_refused(room, value):
    listing, map_path, models = room
    with pytest.raises(InputError, match="max_retrieval_angle_deg"):
        Localizer(map_path, models, {"max_retrieval_angle_deg": value})


@pytest.mark.parametrize("value", [-1, 1.5, "many"])
def test_bad_override_counts_are_refused(room, value):
    listing, map_path, models = room
    with pytest.raises(InputError, match="retrieval_override_inliers"):
        Localizer(map_path, models, {"retrieval_override_inliers": value})


def test_the_check_can_be_turned_off(room):
    listing, map_path, models = room
    loc = Localizer(map_path, models, {"max_retrieval_angle_deg": None})
    R_top = np.asarray(loc.reader.images[0].R)
    assert loc.agrees_with_retrieval(_turned(R_top, 170.0), 0, 0)[0] == "ok"
