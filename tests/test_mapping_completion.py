"""Depth completion across covisible map images: splatting, the agreement rule, the consistent mean, options."""

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.maps.depth import completion
from imloc.maps.depth.pipeline import completes

W, H = 64, 48
CAM = Camera("PINHOLE", W, H, (60.0, 60.0, (W - 1) / 2, (H - 1) / 2))
I3 = np.eye(3)


def _view(x: float, plane: float = 4.0) -> tuple:
    """(depth, camera, R, t) of a camera at (x, 0, 0) looking down +z at the plane z = `plane` (exact depth)."""
    return np.full((H, W), plane, np.float32), CAM, I3, np.array([-x, 0.0, 0.0])


def _holed(depth: np.ndarray) -> np.ndarray:
    out = depth.copy()
    out[16:32, 20:44] = 0
    return out


def test_two_agreeing_views_fill_a_hole_with_their_depth():
    own = _holed(_view(0.0)[0])
    out, filled = completion.complete_depth(own, CAM, I3, np.zeros(3), [_view(0.2), _view(-0.2)])
    assert filled == 16 * 24
    np.testing.assert_allclose(out, 4.0, rtol=1e-6)


def test_one_view_alone_fills_nothing():
    own = _holed(_view(0.0)[0])
    out, filled = completion.complete_depth(own, CAM, I3, np.zeros(3), [_view(0.2)])
    assert filled == 0 and (out == own).all()
    # nor do two views that are asked for three
    _, filled = completion.complete_depth(own, CAM, I3, np.zeros(3), [_view(0.2), _view(-0.2)], {"min_views": 3})
    assert filled == 0


def test_views_that_disagree_fill_nothing():
    own = _holed(_view(0.0)[0])
    near, far = _view(0.2, 4.0), _view(-0.2, 5.0)  # 25 % apart: no two agree within 2 %
    out, filled = completion.complete_depth(own, CAM, I3, np.zeros(3), [near, far])
    assert filled == 0 and (out[16:32, 20:44] == 0).all()


def test_the_splat_keeps_the_nearest_surface():
    cam = Camera("PINHOLE", 65, 49, (60.0, 60.0, 32.0, 24.0))
    # two points on the target's optical axis, at 2 m and 6 m, as seen from a view 0.5 m to the side
    depth = np.zeros((49, 65), np.float32)
    depth[24, 32 - 15], depth[24, 32 - 5] = 2.0, 6.0  # x = cx - f * 0.5 / z
    seen = completion.splat(depth, cam, I3, np.array([-0.5, 0, 0]), cam, I3, np.zeros(3), (49, 65))
    assert seen[24, 32] == pytest.approx(2.0) and np.isfinite(seen).sum() == 1
    # a point behind the target camera lands on no cell
    assert np.isinf(completion.splat(depth, cam, I3, np.array([-0.5, 0, 0]), cam, I3, np.array([0, 0, -7.0]),
                                     (49, 65))).all()


def test_own_cells_move_towards_the_views_that_agree():
    truth = _view(0.0)[0]
    own = truth * np.float32(1.01)  # 1 % off: both views agree within 2 % and pull it to the mean
    out = completion.consistent_mean(own, CAM, I3, np.zeros(3), [_view(0.2), _view(-0.2)], 0.02, 1.0)
    inner = (slice(4, H - 4), slice(8, W - 8))  # cells whose point both views see
    np.testing.assert_allclose(out[inner], (4.04 + 2 * 4.0) / 3, rtol=1e-4)
    # exact depth stays exact, and a view 10 % off is no agreeing view
    np.testing.assert_allclose(completion.consistent_mean(truth, CAM, I3, np.zeros(3), [_view(0.2)], 0.02, 1.0), truth,
                               rtol=1e-6)
    off = completion.consistent_mean(truth, CAM, I3, np.zeros(3), [_view(0.2, 4.4)], 0.02, 1.0)
    np.testing.assert_array_equal(off, truth)


@pytest.mark.parametrize("bad", [{"max_views": -1}, {"min_views": 0}, {"tolerance": 0.0}, {"tolerance": 1.5}])
def test_bad_options_are_one_line_errors(bad):
    with pytest.raises(InputError, match="mapping.completion"):
        completion.complete_depth(_view(0.0)[0], CAM, I3, np.zeros(3), [], bad)
    with pytest.raises(InputError, match="unknown completion option"):
        completion.merge({"max_veiws": 3})


def test_the_rule_completes_images_with_few_keypoints_only():
    conf = completion.merge(None)
    assert completes(conf, {"triangulated": conf["below_keypoints"] - 1})
    assert not completes(conf, {"triangulated": conf["below_keypoints"]})
    assert not completes({**conf, "max_views": 0}, {"triangulated": 0})
