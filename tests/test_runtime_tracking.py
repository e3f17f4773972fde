"""Streams: pose refinement from a prediction (pose API), `Localizer.track` on the synthetic room's queries in time
order (frames served without retrieval, a forced loss by a wrong motion and by a gap, recovery), `--sequence`."""

import json

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import pose_errors
from imloc.runtime.pose import estimate_absolute_pose, refine_absolute_pose
from imloc.tools.bench_runtime import noisy_motion
from imloc.tools.cli import main
from imloc.tools.pose_problems import CAMERA, make_scene
from imloc.tools.synthetic import look_rotation


def _perturb(R, t, metres: float, degrees: float, seed: int = 0):
    import cv2

    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    dR = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))[0]
    d = rng.normal(size=3)
    return dR @ R, t + metres * d / np.linalg.norm(d)


def test_refine_from_a_close_prediction_matches_ransac():
    scene = make_scene(2000, 0.5, seed=3, noise_px=1.0)
    ransac = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA)
    near = _perturb(scene.R, scene.t, 0.02, 1.0)
    lo = refine_absolute_pose(scene.points2d, scene.points3d, CAMERA, near)
    assert lo.ok and lo.num_iterations == 0  # no minimal sample drawn
    dt_lo, dr_lo = pose_errors(lo.R, lo.t, scene.R, scene.t)
    dt_r, dr_r = pose_errors(ransac.R, ransac.t, scene.R, scene.t)
    assert dt_lo < dt_r + 1e-4 and dr_lo < dr_r + 0.01
    assert abs(lo.num_inliers - ransac.num_inliers) <= 3
    seeded = estimate_absolute_pose(scene.points2d, scene.points3d, CAMERA, initial_pose=near)
    assert seeded.ok and pose_errors(seeded.R, seeded.t, scene.R, scene.t)[0] < dt_r + 1e-4


def test_refine_from_a_wrong_prediction_has_no_support():
    scene = make_scene(2000, 0.5, seed=4, noise_px=1.0)
    # the shrinking threshold (4x, 2x, 1x) still pulls a prediction 0.5 m / 45 deg off into the true pose here
    res = refine_absolute_pose(scene.points2d, scene.points3d, CAMERA, _perturb(scene.R, scene.t, 0.5, 45.0))
    assert res.ok and pose_errors(res.R, res.t, scene.R, scene.t)[0] < 1e-3
    for metres, degrees in ((1.0, 60.0), (2.0, 90.0)):  # beyond it: no pose, or one with almost no inliers
        res = refine_absolute_pose(scene.points2d, scene.points3d, CAMERA, _perturb(scene.R, scene.t, metres, degrees))
        assert not res.ok or res.num_inliers < 0.01 * len(scene.points2d)
    with pytest.raises(InputError, match="initial pose: R is not a rotation matrix"):
        refine_absolute_pose(scene.points2d, scene.points3d, CAMERA, (2 * np.eye(3), np.zeros(3)))


def _motion(prev, q, rng, wrong: bool = False):
    return noisy_motion(prev.R, prev.t, q.R, q.t, 0.003, 0.2, rng, (0.5, 20.0) if wrong else (0.0, 0.0))


def test_track_serves_frames_without_retrieval_and_recovers_from_a_wrong_motion(room_loc, room_dataset):
    queries = room_dataset.queries[:6]  # frame-0002 ... frame-0022, 45 deg of the room's loop apart
    rng = np.random.default_rng(0)
    room_loc.start_tracking()
    results, prev = [], None
    for k, q in enumerate(queries):
        motion = None if prev is None else _motion(prev, q, rng, wrong=k == 4)  # frame-0018 gets a wrong motion
        res = room_loc.track(q.load_image(), q.camera, motion)
        results.append(res)
        prev = q
        assert res.success, (q.name, res.mode, res.lost_reason, res.status, res.message)
        dt, dr = pose_errors(res.R, res.t, q.R, q.t)
        assert dt < 0.06 and dr < 1.0, (q.name, dt, dr)
    assert [r.mode for r in results] == ["global", "track", "track", "track", "global", "track"]
    assert results[0].lost_reason == "no_previous_pose"
    lost = results[4].lost_reason.split(":")[0]
    assert lost in ("motion_disagreement", "low_support", "no_overlap", "too_few_matches")
    for r in (results[1], results[2], results[3], results[5]):
        assert r.served_without_retrieval and r.retrieved == [] and r.times["retrieval"] == 0.0
        assert 1 <= len(r.selected) <= room_loc.tracker.conf["num_images"]
    # frames 10 and 14 are ones global localization does not localize in this map: tracking does
    assert not room_loc.localize(queries[2].load_image(), queries[2].camera).success
    json.dumps(results[1].to_dict())


def test_track_after_a_gap_without_motion_falls_back_and_resumes(room_loc, room_dataset):
    q = room_dataset.queries
    room_loc.start_tracking()
    assert room_loc.track(q[0].load_image(), q[0].camera).mode == "global"
    rng = np.random.default_rng(1)
    assert room_loc.track(q[1].load_image(), q[1].camera, _motion(q[0], q[1], rng)).mode == "track"
    # frames 10 and 14 are skipped and the motion across the gap is unknown: the prediction is frame 6's pose
    res = room_loc.track(q[4].load_image(), q[4].camera)
    assert res.mode == "global" and res.lost_reason and res.success
    assert pose_errors(res.R, res.t, q[4].R, q[4].t)[0] < 0.05
    res = room_loc.track(q[5].load_image(), q[5].camera, _motion(q[4], q[5], rng))
    assert res.mode == "track" and res.success


def test_bad_motion_and_tracking_options_are_one_line_errors(room_loc, room_dataset):
    q = room_dataset.queries[0]
    room_loc.start_tracking()
    with pytest.raises(InputError, match="motion is not a rigid transform"):
        room_loc.track(q.load_image(), q.camera, np.diag([1.0, 1.0, 3.0, 1.0]))
    with pytest.raises(InputError, match="tracking.pose must be"):
        room_loc.start_tracking({"pose": "fast"})
    with pytest.raises(Exception, match="num_image"):
        room_loc.start_tracking({"num_image": 2})  # strict merge: a typo is an error


def test_overlap_prefers_map_images_seen_from_the_predicted_view(room_loc, room_dataset):
    room_loc.start_tracking()
    tracker = room_loc.tracker
    q = room_dataset.queries[1]  # frame-0006, between map frames 4 and 8
    selected, boxes = tracker.select(q.R, q.t, q.camera)
    assert {n for n, _ in [(room_loc.names[i], s) for i, s in selected]} == {"frame-0004", "frame-0008"}
    assert np.all(boxes[:, 2] > boxes[:, 0])
    away = look_rotation(-q.R[2])  # the opposite direction from the same place
    ov, _ = tracker.overlaps(away, -away @ (-q.R.T @ q.t), q.camera)
    assert ov[room_loc.names.index("frame-0004")] < 0.05


def test_cli_sequence(room, room_dataset, tmp_path):
    from imloc.core.geometry import rotmat_to_qvec

    q = room_dataset.queries[:3]
    motion = tmp_path / "motion.txt"  # ground-truth relative motion, as a device's VIO would give it
    lines = ["# NAME QW QX QY QZ TX TY TZ (current_from_previous)"]
    for prev, cur in zip(q, q[1:]):
        Rm = cur.R @ prev.R.T
        lines.append(f"{cur.name} " + " ".join(f"{v:.12g}" for v in [*rotmat_to_qvec(Rm), *(cur.t - Rm @ prev.t)]))
    motion.write_text("\n".join(lines) + "\n")
    out = tmp_path / "seq.txt"
    common = ["--format", "list", "--sequence", "--map", str(room[1]), "--models", str(room[2]), "--quiet"]
    rc = main(["localize", str(room[0]), *common, "--motion", str(motion), "--out", str(out), "--limit", "3"])
    assert rc == 0
    report = json.loads((tmp_path / "seq.txt.json").read_text())
    modes = [r["mode"] for r in report["queries"].values()]
    assert modes == ["global", "track", "track"]
    assert report["summary"]["served_without_retrieval"] == 2
    assert len(out.read_text().splitlines()) == 3
    assert main(["localize", str(room[0]), *common, "--workers", "2"]) == 2
    motion.write_text(lines[1].rsplit(" ", 7)[0] + " 2 0 0 0 0 0 0\n")  # not a unit quaternion
    assert main(["localize", str(room[0]), *common, "--motion", str(motion)]) == 2
