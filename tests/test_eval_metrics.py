"""Results / query-list files, pose-error metrics and `imloc eval` (including the 7-Scenes nearest-frame check)."""

import json

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, camera_center, qvec_to_rotmat, rotmat_to_qvec
from imloc.tools.cli import main
from imloc.tools.evaluation.metrics import (
    compute_errors,
    false_accepts,
    parse_thresholds,
    recall,
    summarize,
    threshold_key,
)
from imloc.tools.evaluation.results import read_query_list, read_results, write_query_list, write_results


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    half = np.radians(deg) / 2
    return qvec_to_rotmat(np.r_[np.cos(half), np.sin(half) * axis])


def test_results_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    poses = {f"q{i}": (_rot(rng.normal(size=3), rng.uniform(0, 179)), rng.normal(size=3)) for i in range(5)}
    write_results(tmp_path / "r.txt", poses)
    back = read_results(tmp_path / "r.txt")
    assert list(back) == list(poses)
    for name, (R, t) in poses.items():
        np.testing.assert_allclose(back[name][0], R, atol=1e-12)
        np.testing.assert_allclose(back[name][1], t, atol=1e-12)
    first = (tmp_path / "r.txt").read_text().splitlines()[0].split()
    assert len(first) == 8 and float(first[1]) >= 0  # qw first, non-negative


@pytest.mark.parametrize(
    "line,message",
    [
        ("q1 1 0 0 0 0 0", r"r.txt line 2: expected 'name qw qx qy qz tx ty tz' \(8 fields\), got 7"),
        ("q1 0.9 0 0 0 0 0 0", r"r.txt line 2: quaternion of q1 is not unit \(norm 0.900000\)"),
        ("q1 1 0 0 0 a 0 0", r"r.txt line 2: pose values of q1 are not numbers"),
        ("q1 1 0 0 0 nan 0 0", r"r.txt line 2: pose of q1 is not finite"),
        ("q0 1 0 0 0 0 0 0", r"r.txt line 2: q0 appears twice"),
    ],
)
def test_malformed_results_name_the_line(tmp_path, line, message):
    (tmp_path / "r.txt").write_text("q0 1 0 0 0 0 0 0\n" + line + "\n")
    with pytest.raises(InputError, match=message):
        read_results(tmp_path / "r.txt")


def test_query_list_roundtrip_and_pixel_convention(tmp_path):
    (tmp_path / "q.txt").write_text(
        "# comment\nimg/a.jpg SIMPLE_RADIAL 1920 1080 1670.0 960 540 0.01\nb.png PINHOLE 640 480 525 525 320 240\n"
    )
    queries = read_query_list(tmp_path / "q.txt")
    assert [n for n, _ in queries] == ["img/a.jpg", "b.png"]
    # COLMAP's (0.5, 0.5) top-left pixel centre becomes imloc's (0, 0)
    assert queries[0][1] == Camera("SIMPLE_RADIAL", 1920, 1080, (1670.0, 959.5, 539.5, 0.01))
    write_query_list(tmp_path / "q2.txt", queries)
    assert read_query_list(tmp_path / "q2.txt") == queries
    assert (tmp_path / "q2.txt").read_text().split()[5:7] == ["960.0", "540.0"]
    (tmp_path / "bad.txt").write_text("a PINHOLE 640 480 525 525 320\n")
    with pytest.raises(InputError, match=r"bad.txt line 1: PINHOLE needs 4 parameters, got 3"):
        read_query_list(tmp_path / "bad.txt")
    (tmp_path / "bad.txt").write_text("a FISHEYE 640 480 525\n")
    with pytest.raises(InputError, match=r"bad.txt line 1: unknown camera model 'FISHEYE'"):
        read_query_list(tmp_path / "bad.txt")


def test_errors_medians_and_recall():
    R0, t0 = _rot([0, 0, 1], 30), np.array([1.0, 2.0, 3.0])
    gt = [(f"q{i}", R0, t0) for i in range(4)]
    # q0: 3 deg about x, centre moved by 4 cm; q1: exact; q2: 10 deg; q3 missing
    R_err = _rot([1, 0, 0], 3) @ R0
    c0 = camera_center(R0, t0)
    est = {
        "q0": (R_err, -R_err @ (c0 + [0.04, 0, 0])),
        "q1": (R0, t0),
        "q2": (_rot([0, 1, 0], 10) @ R0, t0),
    }
    errors = compute_errors(est, gt)
    np.testing.assert_allclose(errors.trans_m[:2], [0.04, 0.0], atol=1e-9)
    np.testing.assert_allclose(errors.rot_deg[:3], [3.0, 0.0, 10.0], atol=1e-6)
    assert errors.trans_m[2] > 0  # rotating about another centre moves the camera centre
    assert np.isinf(errors.trans_m[3]) and np.isinf(errors.rot_deg[3])
    assert recall(errors, 0.05, 5) == 0.5
    s = summarize(errors, [(0.05, 5.0), (0.01, 1.0)])
    assert s["num_queries"] == 4 and s["num_missing"] == 1
    assert s["recall"] == {"5cm_5deg": 0.5, "1cm_1deg": 0.25}
    assert s["median_rot_deg"] == pytest.approx(6.5)  # (3 + 10) / 2: the missing query sorts last
    # more than half missing: the median is infinite, reported as None
    assert summarize(compute_errors({}, gt), [(0.05, 5.0)])["median_trans_m"] is None
    assert s["false_accepts"] == int(errors.trans_m[2] > 0.25)  # q0, q1 within 5 x (5 cm, 5 deg); q3 has no pose


def test_false_accepts_count_reported_poses_beyond_5x_the_loosest_threshold():
    gt = [(f"q{i}", np.eye(3), np.zeros(3)) for i in range(4)]
    est = {f"q{i}": (np.eye(3), -np.array([d, 0.0, 0.0])) for i, d in enumerate([0.2, 0.26, 3.0])}
    errors = compute_errors(est, gt)  # 0.2, 0.26, 3 m; q3 missing
    assert false_accepts(errors, [(0.05, 2.0), (0.01, 1.0)]) == 2  # 5 x 5 cm: 0.26 m and 3 m
    assert false_accepts(errors, [(1.0, 5.0)]) == 0
    assert false_accepts(errors, []) == 0


def test_threshold_names_and_parsing():
    assert threshold_key(0.05, 5) == "5cm_5deg"
    assert threshold_key(0.25, 2) == "25cm_2deg"
    assert threshold_key(5, 10) == "5m_10deg"
    assert threshold_key(1, 5) == "1m_5deg"
    assert parse_thresholds("0.1,1") == (0.1, 1.0)
    for bad in ("0.1", "a,b", "-1,5"):
        with pytest.raises(InputError):
            parse_thresholds(bad)


def _nearest_frame_results(seven_scenes, split, path):
    """The pose of the nearest map frame (by true camera centre), computed from pose.txt directly.

    Returns median (translation, rotation on SO(3)-projected matrices, rotation on the raw matrices)."""
    names = {k: (seven_scenes / "splits" / split / f"{k}.txt").read_text().split() for k in ("mapping", "queries")}

    def load(name):
        M = np.loadtxt(seven_scenes / "frames" / f"{name}.pose.txt")
        U, _, Vt = np.linalg.svd(M[:3, :3])
        return M[:3, 3], M[:3, :3], U @ Vt

    def angle(A, B):
        return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))

    maps = {n: load(n) for n in names["mapping"]}
    lines, dts, drs, drs_raw = [], [], [], []
    for q in names["queries"]:
        cq, Rq_raw, Rq = load(q)
        best = min(maps, key=lambda n: np.linalg.norm(maps[n][0] - cq))
        cm, Rm_raw, Rm = maps[best]
        R = Rm.T  # world-to-camera
        lines.append(" ".join([q, *(f"{v:.17g}" for v in (*rotmat_to_qvec(R), *(-R @ cm)))]))
        dts.append(np.linalg.norm(cm - cq))
        drs.append(angle(Rm, Rq))
        drs_raw.append(angle(Rm_raw, Rq_raw))
    path.write_text("\n".join(lines) + "\n")
    return float(np.median(dts)), float(np.median(drs)), float(np.median(drs_raw))


def test_eval_7scenes_nearest_map_frame(seven_scenes, tmp_path, capsys):
    """Reader + eval against an independent computation, and the README's s25 figures (7.7 cm / 4.7 deg)."""
    results = tmp_path / "nearest.txt"
    dt, dr, dr_raw = _nearest_frame_results(seven_scenes, "s25", results)
    out_json = tmp_path / "eval.json"
    argv = ["eval", str(results), str(seven_scenes), "--format", "7scenes", "--split", "s25", "--json", str(out_json)]
    assert main(argv) == 0
    report = json.loads(out_json.read_text())
    assert report["num_queries"] == 40 and report["num_missing"] == 0
    assert report["median_trans_m"] == pytest.approx(dt, abs=1e-6)
    assert report["median_rot_deg"] == pytest.approx(dr, abs=1e-3)
    assert report["median_trans_m"] == pytest.approx(0.077, abs=0.001)  # README: 7.7 cm
    # README: 4.7 deg. pose.txt rotations are ~2e-4 off orthonormal (singular values < 1), which inflates
    # trace-based angles; the reader snaps them onto SO(3), which gives 4.43 deg for the same frames.
    assert dr_raw == pytest.approx(4.7, abs=0.05)
    assert report["median_rot_deg"] == pytest.approx(4.43, abs=0.02)
    assert set(report["recall"]) == {"5cm_5deg"}
    assert 0 < report["recall"]["5cm_5deg"] < 0.5


def test_eval_missing_and_unknown_queries(seven_scenes, tmp_path, capsys):
    results = tmp_path / "nearest.txt"
    _nearest_frame_results(seven_scenes, "s25", results)
    lines = results.read_text().splitlines()
    (tmp_path / "half.txt").write_text("\n".join(lines[:10]) + "\n")
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "half.txt"), str(seven_scenes), "--split", "s25", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["num_missing"] == 30 and report["median_trans_m"] is None

    (tmp_path / "unknown.txt").write_text(lines[0] + "\nframe-000000 1 0 0 0 0 0 0\n")
    assert main(["eval", str(tmp_path / "unknown.txt"), str(seven_scenes), "--split", "s25"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "imloc eval: error: unknown.txt line 2: frame-000000 is not a query of 7scenes-redkitchen"

    # image paths relative to the dataset work as names too; explicit thresholds replace the defaults
    alias = lines[0].replace("frame-000012", "frames/frame-000012.color.jpg", 1)
    (tmp_path / "alias.txt").write_text(alias + "\n")
    assert (
        main(
            [
                "eval",
                str(tmp_path / "alias.txt"),
                str(seven_scenes),
                "--split",
                "s25",
                "--json",
                "--thresholds",
                "0.5,10",
                "1,20",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["num_missing"] == 39 and set(report["recall"]) == {"50cm_10deg", "1m_20deg"}
    assert report["recall"]["1m_20deg"] == pytest.approx(1 / 40)
