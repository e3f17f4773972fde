"""Baselines on synthetic geometry (no models): pycolmap triangulation + 2D-3D pose, essential-matrix
relative poses and their interpolation, epipolar verification, size accounting."""

from pathlib import Path

import numpy as np
import pytest
from imloc.core.geometry import Camera, camera_center, pose_errors
from imloc.maps.readers.base import Frame
from imloc.runtime.matching import Matches
from imloc.tools.baselines import structure, structureless
from imloc.tools.baselines.features import KeypointIndex

CAMERA = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))


def look_pose(center, yaw_deg, pitch_deg=0.0):
    """World-to-camera pose of a camera at `center` looking along +z turned by yaw / pitch."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    yaw = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    pitch = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    R = (yaw @ pitch).T
    return R, -R @ np.asarray(center, float)


def project(R, t, X, camera=CAMERA):
    x = (X @ R.T + t) @ camera.K.T
    return x[:, :2] / x[:, 2:3], x[:, 2]


def make_frames(n, rng):
    frames = []
    for k in range(n):
        R, t = look_pose([0.25 * k, 0.05 * rng.standard_normal(), 0.0], yaw_deg=-4 + 2 * k + rng.normal(0, 1))
        frames.append(Frame(f"map-{k:02d}", Path("unused.png"), CAMERA, R, t))
    return frames


class FakeMatcher:
    """Keypoints = projections of known 3D points (+ noise); matches = shared point ids (+ a few wrong ones)."""

    def __init__(self, frames, points, rng, noise_px=0.3, outliers=0.05):
        self.frames, self.points, self.rng = frames, points, rng
        self.noise_px, self.outliers = noise_px, outliers
        self.feats = [self.features(f.R, f.t) for f in frames]

    def features(self, R, t):
        xy, z = project(R, t, self.points)
        ok = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < 640) & (xy[:, 1] >= 0) & (xy[:, 1] < 480)
        ids = np.nonzero(ok)[0]
        kp = (xy[ids] + self.rng.normal(0, self.noise_px, (len(ids), 2))).astype(np.float32)
        return {"keypoints": kp, "descriptors": np.zeros((len(ids), 8), np.float32), "ids": ids}

    def map_features(self, index, max_size):
        return self.feats[index]

    def extract_query(self, image):
        raise NotImplementedError

    def match(self, q, index):
        ref = self.feats[index]
        _, a, b = np.intersect1d(q["ids"], ref["ids"], return_indices=True)
        n_bad = int(self.outliers * len(a))
        b = b.copy()
        b[:n_bad] = self.rng.permutation(b[:n_bad])  # wrong matches that epipolar checks must drop
        return Matches(q["keypoints"][a], ref["keypoints"][b], np.ones(len(a), np.float32))


@pytest.fixture
def scene():
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-2, 3, 600), rng.uniform(-1.5, 1.5, 600), rng.uniform(3, 7, 600)]
    frames = make_frames(6, rng)
    return frames, points, FakeMatcher(frames, points, rng)


def test_triangulated_points_match_the_truth_and_localize_a_query(scene):
    frames, points, matcher = scene
    cloud = structure.triangulate_map(frames, matcher, 640)
    assert cloud.num_points > 300
    assert cloud.mean_reproj_px < 1.0
    # every kept point is the true point of its keypoints' id
    errs = []
    for k, f in enumerate(matcher.feats):
        has = cloud.point_of_keypoint[k] >= 0
        errs.append(np.linalg.norm(cloud.xyz[cloud.point_of_keypoint[k][has]] - points[f["ids"][has]], axis=1))
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.03 and np.percentile(errs, 99) < 0.2  # 0.3 px noise at 3-7 m depth

    R_q, t_q = look_pose([0.6, 0.1, 0.05], yaw_deg=1.0, pitch_deg=2.0)
    query = matcher.features(R_q, t_q)
    per_image = []
    for j in range(len(frames)):
        m = matcher.match(query, j)
        per_image.append((j, KeypointIndex(matcher.feats[j]["keypoints"])(m.map_xy), m.query_xy))
    xy, xyz = structure.lift_to_points(per_image, cloud)
    assert len(xy) > 100
    res = structure.localize_2d3d(xy, xyz, CAMERA, 12.0)
    assert res["status"] == "ok"
    dt, dr = pose_errors(res["R"], res["t"], R_q, t_q)
    assert dt < 0.01 and dr < 0.1


def test_too_few_2d3d_matches_is_a_status_not_a_crash():
    res = structure.localize_2d3d(np.zeros((3, 2)), np.zeros((3, 3)), CAMERA, 12.0)
    assert res["status"] == "too_few_matches" and res["R"] is None


def test_epipolar_distance_is_zero_for_true_matches_and_large_for_wrong_ones(scene):
    frames, points, _ = scene
    x0, _ = project(frames[0].R, frames[0].t, points[:50])
    x1, _ = project(frames[2].R, frames[2].t, points[:50])
    assert structure.epipolar_distance(x0, x1, frames[0], frames[2]).max() < 1e-6
    assert np.median(structure.epipolar_distance(x0, x1[::-1], frames[0], frames[2])) > 5


def test_view_neighbors_pairs_nearest_frames(scene):
    frames = scene[0]
    pairs = structure.view_neighbors(frames, 1, 0.025)
    assert all(j == i + 1 for i, j in pairs)  # a line of cameras: the nearest is the next one


def test_relative_pose_interpolation_recovers_the_query(scene):
    frames, points, matcher = scene
    R_q, t_q = look_pose([0.55, 0.3, 0.2], yaw_deg=3.0, pitch_deg=-2.0)
    query = matcher.features(R_q, t_q)
    relative = []
    for j in (0, 2, 4):
        m = matcher.match(query, j)
        rel = structureless.relative_pose(m.query_xy, m.map_xy, CAMERA, CAMERA, structureless.default_conf)
        assert rel is not None
        relative.append((frames[j], *rel))
        R_true = R_q @ frames[j].R.T
        assert pose_errors(rel[0], np.zeros(3), R_true, np.zeros(3))[1] < 0.5  # 0.3 px noise, 0.6 m baseline
    res = structureless.interpolate_relative_poses(relative)
    assert res["status"] == "ok" and res["num_rays"] == 3
    dt, dr = pose_errors(res["R"], res["t"], R_q, t_q)
    assert dt < 0.03 and dr < 0.2
    # one map image fixes the rotation but not the position: reported as such
    one = structureless.interpolate_relative_poses(relative[:1])
    assert one["status"] == "one_ray"
    assert np.allclose(camera_center(one["R"], one["t"]), camera_center(frames[0].R, frames[0].t))
    assert structureless.interpolate_relative_poses([])["status"] == "no_relative_pose"


def test_map_bytes_accounting(scene):
    frames, _, matcher = scene
    cloud = structure.triangulate_map(frames, matcher, 640)
    sizes = structure.map_bytes(cloud, matcher.feats, len(frames), retrieval_dim=640)
    kpts = sum(len(f["keypoints"]) for f in matcher.feats)
    assert sizes["points"] == 12 * cloud.num_points and sizes["tracks"] == 8 * cloud.num_observations
    assert sizes["descriptors"] == kpts * 8 * 2 and sizes["keypoints"] == kpts * 8
    assert sizes["total"] == sum(v for k, v in sizes.items() if k not in ("total", "pruned_total"))
    assert sizes["pruned_total"] < sizes["total"]
