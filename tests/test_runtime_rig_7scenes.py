"""Rigs and streams on real 7-Scenes frames (skipped without the data): a mini micro map of the first 6 s25 map
frames (0-125), a virtual rig of frames 12 and 22, frames 3-43 tracked in time order, and `imloc bench runtime`'s
track and rig modes on the same map."""

import json

import numpy as np
import pytest
from imloc.core.geometry import pose_errors
from imloc.maps.readers import read_dataset
from imloc.runtime.localizer import Localizer
from imloc.tools.bench_runtime import noisy_motion
from imloc.tools.cli import main


@pytest.fixture(scope="module")
def mini(mini_scene, models_dir, tmp_path_factory):
    """(7-Scenes folder with split `mini`, its packed micro map)."""
    root = mini_scene
    out = tmp_path_factory.mktemp("mini7scenes-rig") / "mini-micro.imloc"
    assert main(["pack", str(root), "--format", "7scenes", "--split", "mini", "--preset", "micro", "--models",
                 str(models_dir), "--out", str(out), "--quiet"]) == 0
    return root, out


@pytest.fixture(scope="module")
def frames(seven_scenes):
    return {f.name: f for f in read_dataset(seven_scenes, "7scenes", None).mapping}


@pytest.fixture(scope="module")
def loc(mini, models_dir):
    return Localizer(mini[1], models_dir)


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_virtual_rig_of_two_frames(loc, frames):
    f0, f1 = frames["frame-000012"], frames["frame-000022"]
    rig_from_cam1 = _T(f0.R, f0.t) @ np.linalg.inv(_T(f1.R, f1.t))
    res = loc.localize_rig([f0.load_image(), f1.load_image()], [f0.camera, f1.camera], [np.eye(4), rig_from_cam1])
    assert res.success and res.solver == "gp3p", (res.status, res.message)
    dt, dr = pose_errors(res.R, res.t, f0.R, f0.t)
    assert dt < 0.03 and dr < 1.0
    assert all(c.num_inliers > 100 for c in res.cameras)


def test_track_real_frames_in_time_order(loc, frames):
    names = [f"frame-{k:06d}" for k in range(3, 53, 10)]
    rng = np.random.default_rng(0)
    loc.start_tracking()
    prev, modes = None, []
    for name in names:
        f = frames[name]
        motion = None if prev is None else noisy_motion(prev.R, prev.t, f.R, f.t, 0.01, 0.5, rng)
        res = loc.track(f.load_image(), f.camera, motion)
        assert res.success, (name, res.mode, res.lost_reason)
        assert pose_errors(res.R, res.t, f.R, f.t)[0] < 0.03
        modes.append(res.mode)
        prev = f
    assert modes == ["global"] + ["track"] * (len(names) - 1)


@pytest.mark.parametrize("mode, extra", [("track", ["--every", "10", "--offset", "3", "--limit", "4",
                                                    "--wrong-motion-every", "3"]),
                                         ("rig", ["--limit", "2"])])
def test_bench_runtime_modes(mini, models_dir, tmp_path, mode, extra):
    root, map_path = mini
    out = tmp_path / f"{mode}.json"
    argv = ["bench", "runtime", "--data", str(root), "--split", "mini", "--map", str(map_path), "--models",
            str(models_dir), "--mode", mode, "--no-cold-start", "--no-poselib", "--json", str(out), "--quiet", *extra]
    assert main(argv) == 0
    d = json.loads(out.read_text())
    assert d["mode"] == mode and "total" in d["stages_s"] and "5cm_5deg" in d["recall"]
    assert d["median_trans_m"] < 0.05 and d["median_rot_deg"] < 2.0
    if mode == "track":
        assert d["num_queries"] == 4 and d["served_without_retrieval"] >= 0.5
        assert d["losses"]["forced"] == 1  # frame 4 of the stream (n = 3) got the wrong motion
    else:
        assert d["num_queries"] == 2 and d["single_camera"]["num_localized"] == 2
