"""The LO-RANSAC loop (numpy backend): accuracy on synthetic scenes, confidences, camera rigs,
determinism, statuses and input validation; PoseLib as a reference behind the same interface."""

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import pose_errors
from imloc.runtime.pose import (
    PoseResult,
    RansacOptions,
    estimate_absolute_pose,
    estimate_generalized_absolute_pose,
)
from imloc.runtime.pose.ransac import required_iterations
from imloc.tools.pose_problems import CAMERA, make_scene, random_rotation
from pose_testdata import rig_problem


def _errors(res: PoseResult, scene):
    assert res.status == "ok", res.status
    dt, dr = pose_errors(res.R, res.t, scene.R, scene.t)
    return dr, dt


@pytest.mark.parametrize("outlier_ratio", [0.2, 0.5, 0.8])
def test_absolute_pose_synthetic(outlier_ratio):
    scene = make_scene(2000, outlier_ratio, seed=3)
    res = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera)
    dr, dt = _errors(res, scene)
    assert dr < 0.1 and dt < 0.01
    # Inliers found are (nearly) the true ones: outliers may fall within 12 px by chance.
    assert np.mean(res.inliers[scene.is_inlier]) > 0.99
    assert np.mean(res.inliers[~scene.is_inlier]) < 0.02
    assert res.num_iterations >= RansacOptions().min_iterations
    assert set(res.timings) >= {"solve", "score", "lo", "final", "total"}
    np.testing.assert_allclose(res.R @ res.R.T, np.eye(3), atol=1e-10)


def test_accepts_K_matrix_and_matches_camera():
    scene = make_scene(1000, 0.5, seed=4)
    a = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera)
    b = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera.K)
    np.testing.assert_array_equal(a.R, b.R)


def test_deterministic_for_a_seed():
    scene = make_scene(3000, 0.6, seed=5)
    runs = [estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, options=RansacOptions(seed=s))
            for s in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0].R, runs[1].R)
    np.testing.assert_array_equal(runs[0].inliers, runs[1].inliers)
    assert runs[0].score == runs[1].score
    assert not np.array_equal(runs[0].t, runs[2].t)  # another seed draws other samples


def test_confidences_help_when_outliers_are_unsure():
    """95 % outliers, but the outliers carry low confidence: weighted MSAC finds the pose in a budget
    where ignoring the weights often does not."""
    scene = make_scene(4000, 0.95, seed=6, weighted=True)
    w = scene.weights.copy()
    w[~scene.is_inlier] *= 0.05
    opt = RansacOptions(max_iterations=3000, min_iterations=3000, seed=1)
    res = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, w, opt)
    dr, dt = _errors(res, scene)
    assert dr < 0.5 and dt < 0.05
    assert res.score < estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, None, opt).score


def test_final_refinement_improves_on_noisy_data():
    scene = make_scene(3000, 0.3, seed=7, noise_px=2.0)
    on = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA)
    off = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA,
                                 options=RansacOptions(final_refinement=False, lo_iterations=0))
    assert _errors(on, scene)[0] <= _errors(off, scene)[0] + 1e-9


def test_runner_ups_find_lower_scores_where_inliers_are_few_and_noisy():
    """25 % inliers at 3 px noise, a 4 px threshold: a sample from the right basin often scores worse raw than the
    optimised best so far and is never optimised. The runner-ups' local optimisation never scores worse (it only
    replaces the best by a lower score) and scores lower for several seeds."""
    scene = make_scene(800, 0.75, seed=11, noise_px=3.0)
    lower = 0
    for seed in range(10):
        kw = {"max_reproj_error": 4.0, "final_refinement": False, "seed": seed}
        off = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA,
                                     options=RansacOptions(**kw, lo_runner_ups=0))
        on = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, options=RansacOptions(**kw))
        assert on.score <= off.score
        lower += on.score < off.score
    assert lower >= 3


def test_runner_ups_leave_searches_with_many_inliers_alone():
    """Above `runner_ups_below` (and with it 0) the loop is the one without runner-ups, to the bit."""
    many = make_scene(1000, 0.3, seed=12, noise_px=3.0)
    few = make_scene(800, 0.75, seed=11, noise_px=3.0)
    for scene, opt in ((many, RansacOptions()), (few, RansacOptions(runner_ups_below=0.0))):
        a = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, options=opt)
        b = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, options=RansacOptions(lo_runner_ups=0))
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)


@pytest.mark.parametrize("backend", ["numpy", "poselib"])
def test_generalized_absolute_pose_rig(backend):
    if backend == "poselib":
        pytest.importorskip("poselib")
    p2, p3, cams, rig, R, t, truth = rig_problem(1)
    res = estimate_generalized_absolute_pose(p2, p3, cams, rig, backend=backend)
    assert res.status == "ok"
    dt, dr = pose_errors(res.R, res.t, R, t)
    assert dr < 0.1 and dt < 0.01
    assert res.inliers.shape == truth.shape and np.mean(res.inliers[truth]) > 0.98


def test_generalized_with_one_camera_equals_absolute_setup():
    scene = make_scene(1500, 0.5, seed=8)
    g = estimate_generalized_absolute_pose([scene.points2d], [scene.points3d], [CAMERA], [(np.eye(3), np.zeros(3))])
    dt, dr = pose_errors(g.R, g.t, scene.R, scene.t)
    assert g.status == "ok" and dr < 0.1 and dt < 0.01


def test_poselib_backend_agrees():
    pytest.importorskip("poselib")
    scene = make_scene(3000, 0.5, seed=9)
    ours = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA)
    ref = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, backend="poselib")
    assert ref.status == "ok" and ref.backend == "poselib"
    dr_o, dt_o = _errors(ours, scene)
    dr_r, dt_r = _errors(ref, scene)
    assert abs(dr_o - dr_r) < 0.02 and abs(dt_o - dt_r) < 1e-3
    assert abs(ours.num_inliers - ref.num_inliers) <= 5


def test_statuses_for_hopeless_inputs():
    scene = make_scene(200, 0.0, seed=10)
    few = estimate_absolute_pose(scene.points2d[:3], scene.points3d[:3], CAMERA)
    assert few.status == "too_few_correspondences" and few.R is None and few.inliers.shape == (3,)
    zero_w = np.zeros(200)
    zero_w[:3] = 1
    assert estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, zero_w).status == "too_few_correspondences"
    same = np.repeat(scene.points3d[:1], 200, axis=0)
    assert estimate_absolute_pose(scene.points2d, same, CAMERA).status == "degenerate"
    line = scene.points3d[:1] + np.linspace(0, 1, 200)[:, None] * np.array([1.0, 2.0, 0.5])
    assert estimate_absolute_pose(scene.points2d, line, CAMERA).status == "degenerate"
    flat2d = np.repeat(scene.points2d[:1], 200, axis=0)
    assert estimate_absolute_pose(flat2d, scene.points3d, CAMERA).status == "degenerate"
    # Pure noise: no pose explains more than a handful of matches.
    rng = np.random.default_rng(0)
    noise2d = rng.uniform(0, 1, (300, 2)) * [640, 480]
    noise3d = rng.uniform(-3, 3, (300, 3)) + [0, 0, 5]
    res = estimate_absolute_pose(noise2d, noise3d, CAMERA, options=RansacOptions(min_inliers=30))
    assert res.status == "no_consensus" and res.R is None and res.t is None


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda a: {**a, "points2d": a["points2d"][:-1]}, "rows"),
        (lambda a: {**a, "points2d": a["points2d"][:, :1]}, "shape"),
        (lambda a: {**a, "points3d": np.where(np.arange(50)[:, None] == 3, np.nan, a["points3d"])}, "NaN"),
        (lambda a: {**a, "points2d": np.where(np.arange(50)[:, None] == 3, np.inf, a["points2d"])}, "inf"),
        (lambda a: {**a, "camera": np.diag([0.0, 525.0, 1.0])}, "focal"),
        (lambda a: {**a, "camera": -np.eye(3)}, "focal"),
        (lambda a: {**a, "camera": np.eye(4)}, "3x3"),
        (lambda a: {**a, "weights": np.full(50, 2.0)}, "confidences"),
        (lambda a: {**a, "weights": np.ones(49)}, "weights"),
        (lambda a: {**a, "options": {"max_reproj_eror": 8}}, "unknown RansacOptions"),
        (lambda a: {**a, "options": {"success_prob": 1.5}}, "success_prob"),
        (lambda a: {**a, "options": {"runner_ups_below": 1.5}}, "runner_ups_below"),
        (lambda a: {**a, "options": {"lo_runner_ups": -1}}, "lo_runner_ups"),
        (lambda a: {**a, "options": {"max_iterations": "many"}}, "type int"),
        (lambda a: {**a, "options": {"final_refinement": 1}}, "type bool"),
        (lambda a: {**a, "options": 12}, "options must be"),
        (lambda a: {**a, "backend": "cuda"}, "backend"),
    ],
)
def test_bad_input_raises_input_error(mutate, message):
    scene = make_scene(50, 0.0, seed=11)
    args = {"points2d": scene.points2d, "points3d": scene.points3d, "camera": CAMERA, "weights": None,
            "options": None, "backend": "numpy"}
    with pytest.raises(InputError, match=message):
        estimate_absolute_pose(**mutate(args))


def test_bad_rig_raises_input_error():
    p2, p3, cams, rig, *_ = rig_problem(2, n_per_cam=20)
    with pytest.raises(InputError, match="one points2d"):
        estimate_generalized_absolute_pose(p2, p3, cams[:2], rig)
    with pytest.raises(InputError, match="rotation"):
        estimate_generalized_absolute_pose(p2, p3, cams, [(2 * np.eye(3), np.zeros(3))] * 3)


def test_options_from_dict_and_required_iterations():
    opt = RansacOptions.from_dict({"max_reproj_error": 8.0, "seed": 3})
    assert opt.max_reproj_error == 8.0 and opt.to_dict()["seed"] == 3
    # PoseLib's rule: mult * log(1 - p) / log(1 - w^3).
    assert required_iterations(0.5, opt, 3) == pytest.approx(3 * np.log(1e-4) / np.log(1 - 0.125))
    assert required_iterations(1.0, opt, 3) == 0
    assert required_iterations(0.0, opt, 3) == float("inf")


def _exact_data(n=400, seed=12):
    from imloc.runtime.pose.data import Correspondences

    rng = np.random.default_rng(seed)
    R, t = random_rotation(rng), rng.normal(0, 0.5, 3)
    Xc = rng.uniform(-1, 1, (n, 3)) * [2, 1.5, 0] + [0, 0, 1] * rng.uniform(1, 6, (n, 1))
    X = (Xc - t) @ R
    x = Xc[:, :2] / Xc[:, 2:]
    data = Correspondences(x, X, rng.uniform(0.2, 1, n), np.full(n, (12 / 525) ** 2), np.eye(3)[None],
                           np.zeros((1, 3)), [slice(0, n)])
    return data, R, t


def test_points_behind_the_camera_are_outliers():
    from imloc.runtime.pose import numpy_kernels

    data, R, t = _exact_data()
    score, count = numpy_kernels.score_hypotheses(R[None], t[None], data)
    assert count[0] == len(data) and score[0] < 1e-20
    # The same rays through the camera centre but behind it: zero image residual, still outliers.
    behind = np.diag([-1.0, -1.0, -1.0]) @ R, -t
    score, count = numpy_kernels.score_hypotheses(behind[0][None], behind[1][None], data)
    np.testing.assert_allclose(numpy_kernels.squared_residuals(*behind, data), np.inf)
    assert count[0] == 0 and score[0] == pytest.approx(np.sum(data.w * data.thr2))


@pytest.mark.parametrize("loss", ["truncated", "cauchy"])
def test_refinement_converges_from_a_perturbed_pose(loss):
    from imloc.runtime.pose import numpy_kernels
    from imloc.runtime.pose.refine import refine_pose, so3_exp

    data, R, t = _exact_data()
    R0, t0 = so3_exp(np.array([0.01, -0.02, 0.015])) @ R, t + [0.02, -0.01, 0.03]
    scale2 = data.thr2 * (100.0 if loss == "truncated" else 1.0)
    R1, t1, cost = refine_pose(R0, t0, data, numpy_kernels.normal_equations, loss, scale2, 50)
    dt, dr = pose_errors(R1, t1, R, t)
    assert dr < 1e-6 and dt < 1e-6 and cost < 1e-12


def test_far_from_origin_world_coordinates():
    """Map coordinates in a projected CRS (a million metres from the origin) lose no accuracy."""
    scene = make_scene(2000, 0.5, seed=13)
    offset = np.array([6.5e5, 5.3e6, 120.0])
    res = estimate_absolute_pose(scene.points2d, scene.points3d + offset, CAMERA)
    assert res.status == "ok"
    dt, dr = pose_errors(res.R, res.t, scene.R, scene.t - scene.R @ offset)
    ref = _errors(estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA), scene)
    assert dr < ref[0] + 1e-3 and dt < ref[1] + 1e-4


def test_weighted_sampling_needs_fewer_samples():
    scene = make_scene(5000, 0.85, seed=14, weighted=True)
    plain = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, scene.weights)
    ws = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, scene.weights,
                                RansacOptions(weighted_sampling=True))
    assert ws.num_iterations < plain.num_iterations / 2
    dr, dt = _errors(ws, scene)
    dr0, dt0 = _errors(plain, scene)
    assert dr < dr0 + 0.01 and dt < dt0 + 1e-3
    again = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, scene.weights,
                                   RansacOptions(weighted_sampling=True))
    np.testing.assert_array_equal(again.R, ws.R)


def test_the_loop_draws_the_estimators_sample_size(monkeypatch):
    """The loop is generic over estimators (PoseLib's shape): it draws `estimator.sample_size` points per sample;
    here a 4-point estimator that solves P3P on the first three finds the pose as well."""
    import imloc.runtime.pose.api as api
    from imloc.runtime.pose import backends
    from imloc.runtime.pose.estimators import AbsolutePoseEstimator
    from imloc.runtime.pose.ransac import run_ransac

    scene = make_scene(600, 0.3, seed=21)
    seen, widths = [], []
    real_run = api.run_ransac
    monkeypatch.setattr(api, "run_ransac", lambda est, *a: seen.append(est.data) or real_run(est, *a))
    three = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera)

    class FourPoint(AbsolutePoseEstimator):
        sample_size = 4

        def generate(self, samples):
            widths.append(samples.shape[1])
            assert all(len(set(s)) == 4 for s in samples.tolist())  # distinct points in every sample
            return super().generate(samples[:, :3])

    four = run_ransac(FourPoint(seen[0], backends.NUMPY), RansacOptions(), backends.NUMPY)
    assert set(widths) == {4} and four.status == three.status == "ok"
    dr = np.degrees(np.arccos(np.clip((np.trace(four.R.T @ scene.R) - 1) / 2, -1, 1)))
    assert dr < 0.1 and abs(int(four.inliers.sum()) - int(three.inliers.sum())) < 10
