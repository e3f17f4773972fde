"""Covisible map images by pose: overlap, viewing angle, minimum parallax, count, retrieval weighting."""

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.maps.depth.covisibility import covisible_images
from imloc.tools.synthetic import look_rotation

CAM = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))


def _pose(center, forward):
    R = look_rotation(np.asarray(forward, float))
    return R, -R @ np.asarray(center, float)


def _line(n=8, step=0.2):
    """Cameras side by side along x, all looking along +y at a wall ~3 m away."""
    return [_pose([k * step, 0, 1.5], [0, 1, 0]) for k in range(n)]


def test_neighbours_rank_by_overlap():
    poses = _line()
    cov = covisible_images([CAM] * len(poses), poses, {"depth_range": (2.0, 4.0), "good_parallax_deg": 1e-3})
    assert cov[0][:3] == [1, 2, 3]
    assert set(cov[3][:2]) == {2, 4}
    assert all(i not in c for i, c in cov.items())


def test_parallax_outranks_a_little_more_overlap():
    poses = _line()  # 0.2 m steps at 2-4 m: ~4 deg parallax per step
    cov = covisible_images([CAM] * len(poses), poses, {"depth_range": (2.0, 4.0), "good_parallax_deg": 8.0,
                                                       "max_covisible": 7})
    assert cov[0].index(2) < cov[0].index(1)


def test_limits_angle_parallax_and_count():
    poses = _line(4) + [_pose([0.3, 0, 1.5], [0, -1, 0]),  # looking the other way
                        _pose([0.0, 0.001, 1.5], [0, 1, 0])]  # 1 mm from camera 0: no baseline
    cov = covisible_images([CAM] * len(poses), poses, {"depth_range": (2.0, 4.0), "max_covisible": 2})
    assert 4 not in cov[0] and 5 not in cov[0]
    assert len(cov[0]) == 2
    assert cov[4] == []  # nothing looks its way


def test_descriptors_reweight_and_targets():
    poses = _line(4)
    desc = np.eye(4, 3)[[0, 0, 1, 0]].astype(np.float32)  # image 2 looks unlike the others
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    cov = covisible_images([CAM] * 4, poses, {"depth_range": (2.0, 4.0), "good_parallax_deg": 1e-3},
                           descriptors=desc, targets=[1])
    assert list(cov) == [1] and 2 not in cov[1] and cov[1][:1] == [0]


def test_bad_options_and_sizes():
    with pytest.raises(InputError, match="unknown covisibility"):
        covisible_images([CAM], _line(1), {"nope": 1})
    with pytest.raises(InputError, match="2 poses"):
        covisible_images([CAM], _line(2))


def _orbit(n=12, radius=0.5, height=0.2):
    """Cameras on a ring around the origin, all looking at it (an object capture)."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        out.append(_pose(c, -c))
    return out


def test_scene_depth_from_poses():
    from imloc.core.geometry import scene_depth_from_poses

    poses = _orbit()
    Rs, ts = np.array([R for R, _ in poses]), np.array([t for _, t in poses])
    assert scene_depth_from_poses(Rs, ts) == pytest.approx(np.hypot(0.5, 0.2), rel=1e-6)
    assert scene_depth_from_poses(Rs, 100 * ts) == pytest.approx(100 * np.hypot(0.5, 0.2), rel=1e-6)
    parallel = _line()  # all axes parallel: nothing converges
    assert scene_depth_from_poses(np.array([R for R, _ in parallel]), np.array([t for _, t in parallel])) is None


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_default_depth_range_follows_the_scene_scale(scale):
    """The same capture in millimetres, metres or kilometres selects the same covisible views; the fixed indoor
    range it replaced (0.5-8 m) finds nothing at arm's length x 1e-3."""
    poses = [(R, t * scale) for R, t in _orbit()]
    ref = covisible_images([CAM] * len(poses), _orbit(), {"min_overlap": 0.3})
    assert covisible_images([CAM] * len(poses), poses, {"min_overlap": 0.3}) == ref
    assert all(len(v) >= 2 for v in ref.values())
    if scale == 1e-3:
        fixed = covisible_images([CAM] * len(poses), poses, {"min_overlap": 0.3, "depth_range": (0.5, 8.0)})
        assert sum(map(len, fixed.values())) < sum(map(len, ref.values()))


def test_depth_range_validated():
    with pytest.raises(InputError, match="depth_range"):
        covisible_images([CAM] * 3, _line(3), {"depth_range": (4.0, 2.0)})


NARROW = Camera("PINHOLE", 640, 480, (1520.0, 1520.0, 319.5, 239.5))  # templeRing's 24 deg field of view


def _object_ring(step_deg: float, n: int, radius: float = 0.55):
    """n cameras on an arc around an object at the origin, `step_deg` apart, all looking at it."""
    out = []
    for a in np.radians(step_deg * np.arange(n)):
        c = radius * np.array([np.cos(a), np.sin(a), 0.0])
        out.append(_pose(c, -c))
    return out


def test_wide_baselines_fill_up_to_min_covisible():
    # 65 deg steps with a narrow lens: the coarse samples of one view fall outside the next view's image, so
    # without the fallback most views have no covisible view (and would get no depth)
    poses = _object_ring(65.0, 5)
    cams = [NARROW] * len(poses)
    plain = covisible_images(cams, poses, {"min_covisible": 0})
    assert sum(v == [] for v in plain.values()) >= 3
    filled = covisible_images(cams, poses)  # default min_covisible 2
    for i, views in filled.items():
        # its arc neighbours, first any it had; 130 deg is past max_view_angle_deg, so the ends get one
        assert views[:len(plain[i])] == plain[i]
        assert sorted(views) == [j for j in (i - 1, i + 1) if 0 <= j < 5]


def test_dense_views_are_untouched_by_the_fallback():
    poses = _object_ring(10.0, 36)
    cams = [NARROW] * len(poses)
    assert covisible_images(cams, poses) == covisible_images(cams, poses, {"min_covisible": 0})
    assert all(len(v) >= 2 for v in covisible_images(cams, poses).values())
