"""OpenCL backend (PoCL CPU device in CI): kernels equal numpy's, whole estimates equal numpy's for a
seed, and a clear one-time warning plus the numpy path where no device exists."""

import warnings

import numpy as np
import pytest
from imloc.runtime.pose import (
    RansacOptions,
    backends,
    estimate_absolute_pose,
    estimate_generalized_absolute_pose,
    numpy_kernels,
)
from imloc.tools.pose_problems import CAMERA, make_scene
from pose_testdata import rig_problem

pytestmark = pytest.mark.opencl


@pytest.fixture(scope="module")
def cl_kernels():
    pytest.importorskip("pyopencl")
    from imloc.runtime.pose.opencl import make_opencl_kernels

    return make_opencl_kernels()


def _data_and_poses(rig: bool):
    from imloc.runtime.pose.data import Correspondences

    rng = np.random.default_rng(0)
    n = 3000
    cams = 3 if rig else 1
    cam_R = np.stack([np.eye(3)] + [np.linalg.qr(rng.normal(size=(3, 3)))[0] * [1, 1, -1] for _ in range(cams - 1)])
    cam_R = np.stack([r if np.linalg.det(r) > 0 else -r for r in cam_R])
    cam_t = np.zeros((cams, 3)) if not rig else rng.normal(0, 0.2, (cams, 3))
    bounds = np.linspace(0, n, cams + 1).astype(int)
    data = Correspondences(
        rng.normal(0, 0.4, (n, 2)), rng.normal(0, 2, (n, 3)) + [0, 0, 4], rng.uniform(0, 1, n),
        np.full(n, (12 / 525) ** 2), cam_R, cam_t, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])],
    )
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(40)])
    R *= np.sign(np.linalg.det(R))[:, None, None]
    t = rng.normal(0, 0.3, (40, 3))
    return data, R, t


@pytest.mark.parametrize("rig", [False, True])
def test_kernels_match_numpy(cl_kernels, rig):
    data, R, t = _data_and_poses(rig)
    s_np, c_np = numpy_kernels.score_hypotheses(R, t, data)
    s_cl, c_cl = cl_kernels.score_hypotheses(R, t, data)
    np.testing.assert_allclose(s_cl, s_np, rtol=1e-12)
    np.testing.assert_array_equal(c_cl, c_np)
    rows = np.sort(np.random.default_rng(1).choice(len(data), 128, replace=False))
    np.testing.assert_allclose(cl_kernels.score_hypotheses(R, t, data, rows)[0],
                               numpy_kernels.score_hypotheses(R, t, data, rows)[0], rtol=1e-12)
    r_np = numpy_kernels.squared_residuals(R[0], t[0], data)
    r_cl = cl_kernels.squared_residuals(R[0], t[0], data)
    assert np.array_equal(np.isinf(r_np), np.isinf(r_cl)) and np.isinf(r_np).any()
    np.testing.assert_allclose(r_cl[np.isfinite(r_np)], r_np[np.isfinite(r_np)], rtol=1e-10)
    for loss in ("truncated", "cauchy"):
        cost_np, H_np, g_np = numpy_kernels.normal_equations(R[0], t[0], data, loss, data.thr2 * 4)
        cost_cl, H_cl, g_cl = cl_kernels.normal_equations(R[0], t[0], data, loss, data.thr2 * 4)
        assert cost_cl == pytest.approx(cost_np, rel=1e-10)
        np.testing.assert_allclose(H_cl, H_np, rtol=1e-9, atol=1e-9 * np.abs(H_np).max())
        np.testing.assert_allclose(g_cl, g_np, rtol=1e-9, atol=1e-9 * np.abs(g_np).max())


@pytest.mark.parametrize("weighted", [False, True])
def test_estimate_equals_numpy(cl_kernels, weighted):
    scene = make_scene(20_000, 0.7, seed=2, weighted=weighted)
    opt = RansacOptions(seed=4)
    a = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, scene.weights, opt, backend="numpy")
    b = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, scene.weights, opt, backend="opencl")
    assert b.backend.startswith("opencl") and a.status == b.status == "ok"
    assert a.num_iterations == b.num_iterations
    np.testing.assert_allclose(b.R, a.R, atol=1e-9)
    np.testing.assert_allclose(b.t, a.t, atol=1e-9)
    np.testing.assert_array_equal(b.inliers, a.inliers)
    assert b.score == pytest.approx(a.score, rel=1e-9)


def test_generalized_estimate_equals_numpy(cl_kernels):
    p2, p3, cams, rig, *_ = rig_problem(3)
    a = estimate_generalized_absolute_pose(p2, p3, cams, rig, backend="numpy")
    b = estimate_generalized_absolute_pose(p2, p3, cams, rig, backend="opencl")
    np.testing.assert_allclose(b.R, a.R, atol=1e-9)
    np.testing.assert_array_equal(b.inliers, a.inliers)


def test_no_device_warns_once_and_uses_numpy(monkeypatch):
    from imloc.runtime.pose import opencl

    def unavailable():
        raise opencl.OpenCLUnavailable("no OpenCL platform (test)")

    monkeypatch.setattr(opencl, "make_opencl_kernels", unavailable)
    monkeypatch.setattr(backends, "_opencl_kernels", None)
    monkeypatch.setattr(backends, "_opencl_warned", False)
    scene = make_scene(500, 0.3, seed=5)
    with pytest.warns(RuntimeWarning, match="OpenCL backend unavailable"):
        res = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, backend="opencl")
    assert res.status == "ok" and res.backend == "numpy"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, backend="opencl")


def test_p3p_kernel_matches_numpy_solver(cl_kernels):
    from imloc.runtime.pose.data import Correspondences
    from imloc.runtime.pose.estimators import AbsolutePoseEstimator, draw_samples

    scene = make_scene(5000, 0.5, seed=6)
    K = CAMERA.K
    x = (scene.points2d - K[:2, 2]) / K[0, 0]
    n = len(x)
    data = Correspondences(x, scene.points3d, np.ones(n), np.full(n, 5e-4), np.eye(3)[None], np.zeros((1, 3)),
                           [slice(0, n)])
    samples = draw_samples(np.random.default_rng(0), n, 2000, AbsolutePoseEstimator.sample_size)
    samples[:5, 2] = samples[:5, 1]  # a few degenerate samples (a repeated point): no solution either way
    R_np, t_np = AbsolutePoseEstimator(data, backends.NUMPY).generate(samples)
    R_cl, t_cl = AbsolutePoseEstimator(data, cl_kernels).generate(samples)
    assert R_np.shape == R_cl.shape and len(R_np) > 2000
    np.testing.assert_allclose(R_cl, R_np, atol=1e-9)
    np.testing.assert_allclose(t_cl, t_np, atol=1e-9)
