"""Covisible-view selection through the spatial index gives the lists of the original quadratic scan.

The oracle is the quadratic scan (`method="exact"`): every scene here, the real ones included, must select exactly
the same views, best first, with and without descriptors.
"""


import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, camera_center
from imloc.maps.depth.covisibility import ViewIndex, covisible_images
from imloc.maps.readers import read_dataset
from imloc.tools.synthetic import look_rotation

CAM = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))


def _reference(cameras, poses, conf=None, descriptors=None):
    """The quadratic scan (`method="exact"`, the selection before the index; the reference maps packed before the
    index was added come out byte-identical with it, docs/RESULTS.md "One house")."""
    return covisible_images(cameras, poses, {**(conf or {}), "method": "exact"}, descriptors)


def _pose(center, forward):
    R = look_rotation(np.asarray(forward, float))
    return R, -R @ np.asarray(center, float)


def _street(n=120, step=1.0, seed=0):
    """A long street: cameras every `step` m along x facing the facades (+y, every 5th -y), yaw within ~10 deg:
    no view looks down the street, which the occlusion-free overlap would count as covisible."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        yaw = rng.normal(0, 0.15) + (np.pi if k % 5 == 0 else 0.0)
        out.append(_pose([k * step, 0, 1.5], [np.sin(yaw), np.cos(yaw), rng.normal(0, 0.05)]))
    return out


def _descriptors(n, seed=1):
    d = np.random.default_rng(seed).normal(size=(n, 16)) + 2.0  # mostly positive cosines
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("conf", [{}, {"max_covisible": 50}, {"min_overlap": 0.3, "max_view_angle_deg": 40.0}])
def test_index_equals_the_quadratic_scan_on_a_street(conf):
    """A street 120 m long against a 20 m radius (depth 1.25-5 m): the index prunes, the lists stay the same."""
    poses = _street()
    conf = {"depth_range": (1.25, 5.0), **conf}
    ref = _reference([CAM] * len(poses), poses, conf)
    assert covisible_images([CAM] * len(poses), poses, conf) == ref
    assert sum(map(len, ref.values())) > len(poses)  # the scene has covisible views to find
    desc = _descriptors(len(poses))
    assert covisible_images([CAM] * len(poses), poses, conf, desc) == _reference([CAM] * len(poses), poses, conf, desc)
    # the index really prunes: far fewer candidates than the angle test alone lets through
    centers = np.array([camera_center(R, t) for R, t in poses])
    axes = np.array([R[2] for R, _ in poses])
    index = ViewIndex(centers, axes, 20.0, np.cos(np.radians(70)))
    assert max(len(index(i)) for i in range(len(poses))) <= 41


def test_view_index_finds_exactly_the_views_within_radius_and_angle():
    rng = np.random.default_rng(3)
    centers = rng.uniform(-50, 50, size=(2000, 3)) * [1, 1, 0.05]
    axes = rng.normal(size=(2000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    index = ViewIndex(centers, axes, 7.5, np.cos(np.radians(60)))
    for i in range(0, 2000, 97):
        brute = np.nonzero((np.linalg.norm(centers - centers[i], axis=1) <= 7.5) & (axes @ axes[i] >= 0.5)
                           & (np.arange(2000) != i))[0]
        np.testing.assert_array_equal(index(i), brute)


def test_method_and_radius_validated():
    with pytest.raises(InputError, match="method"):
        covisible_images([CAM] * 3, _street(3), {"method": "kdtree"})
    with pytest.raises(InputError, match="max_distance"):
        covisible_images([CAM] * 3, _street(3), {"max_distance": -1.0})


def _frames(path, fmt, split=None):
    ds = read_dataset(path, fmt, split)
    return [f.camera for f in ds.mapping], [(f.R, f.t) for f in ds.mapping]


def _check_real(cams, poses):
    for conf in ({}, {"max_covisible": 50}, {"depth_range": (0.5, 8.0)}):
        ref = _reference(cams, poses, conf)
        assert covisible_images(cams, poses, conf) == ref, conf
    desc = _descriptors(len(cams))
    assert covisible_images(cams, poses, {}, desc) == _reference(cams, poses, {}, desc)


def test_index_equals_the_quadratic_scan_on_7scenes(seven_scenes):
    _check_real(*_frames(seven_scenes, "7scenes", "s25"))


def test_index_equals_the_quadratic_scan_on_the_exact_pose_sets(exact_pose_set):
    _check_real(*_frames(exact_pose_set, "list"))


def test_covisible_views_in_blocks_on_an_engine_equal_one_call(monkeypatch):
    """The Ray path selects covisible views in blocks on the workers: the lists equal the local engine's."""
    from types import SimpleNamespace

    from imloc.maps.depth import pipeline

    poses = _street()
    frames = [SimpleNamespace(camera=CAM, R=R, t=t) for R, t in poses]

    class InProcess:  # an engine that runs each task here, in reverse order (results arrive unordered)
        name = "cluster"

        def run(self, task, indices, ordered=True):
            for i in reversed(list(indices)):
                yield i, task(i, {})

    monkeypatch.setattr(pipeline, "COVISIBLE_BLOCK", 7)
    conf = {"depth_range": (1.25, 5.0)}
    targets = list(range(0, len(poses), 3))
    local = pipeline.covisible_views(frames, conf, None, targets, SimpleNamespace(name="local"))
    assert pipeline.covisible_views(frames, conf, None, targets, InProcess()) == local
    assert list(local) == targets and sum(map(len, local.values())) > 0
