"""Exact pose outputs pinned: refactors of the robust loop (estimators, kernels, backends) must give the same
numbers. The pins were recorded before issue 24's loop refactor; numpy must reproduce them to 1e-12 and OpenCL
(where a device exists) too, as it equals numpy elsewhere.

Regenerate (only for a change that is meant to move the numbers): `python tests/test_pose_pinned.py`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from imloc.runtime.pose import (
    RansacOptions,
    estimate_absolute_pose,
    estimate_generalized_absolute_pose,
    refine_absolute_pose,
)
from imloc.tools.pose_problems import make_scene
from pose_testdata import rig_problem

PINS = Path(__file__).with_name("pose_pins.json")


def _rotation(axis_angle) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis_angle, dtype=np.float64))[0]


def run_case(name: str, backend: str):
    if name == "absolute":
        s = make_scene(2000, 0.5, seed=3)
        return estimate_absolute_pose(s.points2d, s.points3d, s.camera, backend=backend)
    if name == "weighted_sampling":
        s = make_scene(1500, 0.6, seed=5, weighted=True)
        return estimate_absolute_pose(s.points2d, s.points3d, s.camera, s.weights,
                                      RansacOptions(weighted_sampling=True), backend=backend)
    if name == "seeded":
        s = make_scene(800, 0.3, seed=7)
        initial = (_rotation([0.01, -0.02, 0.01]) @ s.R, s.t + [0.02, 0.0, -0.01])
        return estimate_absolute_pose(s.points2d, s.points3d, s.camera, backend=backend, initial_pose=initial)
    if name == "refine":
        s = make_scene(600, 0.2, seed=9)
        initial = (_rotation([0.005, 0.01, -0.01]) @ s.R, s.t + [0.03, -0.02, 0.01])
        return refine_absolute_pose(s.points2d, s.points3d, s.camera, initial, backend=backend)
    if name == "rig":
        p2, p3, cams, rig, *_ = rig_problem(1, n_per_cam=400)
        return estimate_generalized_absolute_pose(p2, p3, cams, rig, backend=backend)
    raise KeyError(name)


CASES = ("absolute", "weighted_sampling", "seeded", "refine", "rig")


def summary(res) -> dict:
    return {"status": str(res.status), "R": res.R.tolist(), "t": res.t.tolist(), "score": res.score,
            "iterations": int(res.num_iterations), "inlier_count": int(res.inliers.sum()),
            "inliers_sha256": hashlib.sha256(np.packbits(res.inliers).tobytes()).hexdigest()}


@pytest.fixture(scope="module")
def pins() -> dict:
    return json.loads(PINS.read_text())


def _check(res, pin: dict) -> None:
    got = summary(res)
    assert got["status"] == pin["status"] == "ok"
    assert got["iterations"] == pin["iterations"]
    assert (got["inlier_count"], got["inliers_sha256"]) == (pin["inlier_count"], pin["inliers_sha256"])
    np.testing.assert_allclose(got["R"], pin["R"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got["t"], pin["t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got["score"], pin["score"], rtol=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_numpy_outputs_are_pinned(case, pins):
    _check(run_case(case, "numpy"), pins[case])


@pytest.mark.opencl
@pytest.mark.parametrize("case", ["absolute", "weighted_sampling", "rig"])
def test_opencl_outputs_are_pinned(case, pins):
    pytest.importorskip("pyopencl")
    from imloc.runtime.pose.opencl import OpenCLUnavailable, make_opencl_kernels

    try:
        make_opencl_kernels()
    except OpenCLUnavailable as e:
        pytest.skip(f"no OpenCL device: {e}")
    _check(run_case(case, "opencl"), pins[case])


def test_a_moved_pin_fails(pins):
    """The check can fail: a pose 1e-9 off is caught."""
    pin = json.loads(json.dumps(pins["absolute"]))
    pin["t"][0] += 1e-9
    with pytest.raises(AssertionError):
        _check(run_case("absolute", "numpy"), pin)


if __name__ == "__main__":
    PINS.write_text(json.dumps({c: summary(run_case(c, "numpy")) for c in CASES}, indent=1) + "\n")
    print(f"wrote {PINS}")
