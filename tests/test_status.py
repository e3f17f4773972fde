"""One enumeration of statuses for the Localizer and the pose estimator; the strings and JSON stay as they were."""

import json

import numpy as np
from imloc.runtime import localizer
from imloc.runtime.pose import estimate_absolute_pose
from imloc.runtime.status import LOCALIZER_STATUSES, POSE_STATUSES, Status
from imloc.tools.pose_problems import make_scene


def test_strings_are_the_documented_ones():
    assert LOCALIZER_STATUSES == ("ok", "no_retrieval_match", "too_few_matches", "degenerate", "no_consensus",
                                 "low_inlier_support", "retrieval_disagreement")
    assert POSE_STATUSES == ("ok", "too_few_correspondences", "degenerate", "no_consensus")
    assert set(LOCALIZER_STATUSES) | set(POSE_STATUSES) == set(Status)


def test_a_status_reads_as_its_string():
    s = Status.NO_CONSENSUS
    assert s == "no_consensus" and str(s) == f"{s}" == f"{s:>0}" == "no_consensus"
    assert {s: 1}["no_consensus"] == 1 and Status("no_consensus") is s
    assert json.dumps({s: [s]}) == '{"no_consensus": ["no_consensus"]}'
    res = localizer.Result(Status.LOW_INLIER_SUPPORT, R=np.eye(3), t=np.zeros(3))
    plain = localizer.Result("low_inlier_support", R=np.eye(3), t=np.zeros(3))
    assert json.dumps(res.to_dict()) == json.dumps(plain.to_dict()) and type(res.to_dict()["status"]) is str
    assert not res.success and localizer.Result(Status.OK).success


def test_pose_results_carry_the_enumeration():
    scene = make_scene(60, 0.2, seed=1)
    ok = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera)
    few = estimate_absolute_pose(scene.points2d[:2], scene.points3d[:2], scene.camera)
    assert ok.status is Status.OK and ok.ok
    assert few.status is Status.TOO_FEW_CORRESPONDENCES and few.status == "too_few_correspondences"
