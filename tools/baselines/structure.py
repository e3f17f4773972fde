"""hloc-style structure-based baseline: a global 3D point cloud triangulated with pycolmap from the map
images' matches and their known poses, and queries localized from 2D-3D matches.

Mapping (COLMAP's point triangulator, driven through pycolmap): each map image is matched to its
`num_neighbors` nearest map images by view distance (camera-centre distance + `view_deg_weight` metres per
degree); matches are verified against the known relative pose (symmetric epipolar distance <
`max_epipolar_px`), fed to a `CorrespondenceGraph`, and `IncrementalTriangulator` creates, continues,
completes and merges the tracks. Points are then kept only where every observation reprojects within
`max_reproj_px` and the largest triangulation angle exceeds `min_tri_angle_deg`.

Query: keypoints matched to the retrieved map images' keypoints that carry a 3D point give 2D-3D matches,
posed by `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC, P3P, `max_error_px`).
All pixel coordinates stay in this project's convention (top-left pixel centre at 0, 0) on both sides,
so COLMAP's own convention never enters the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
from imloc.core.config import merge_conf
from imloc.core.geometry import Camera, camera_center
from imloc.core.signals import restore_exit_handlers
from imloc.tools.baselines.features import KeypointIndex, match_indices

restore_exit_handlers()  # pycolmap's import installs glog's SIGTERM handler (a C++ stack dump, no cleanup)

default_conf = {
    "num_neighbors": 5,  # map pairs per map image, nearest by view distance (the known poses)
    "view_deg_weight": 0.025,  # metres per degree of relative rotation in the view distance
    "max_epipolar_px": 4.0,  # matches verified against the known relative pose
    "max_reproj_px": 4.0,  # every kept observation reprojects within this
    "min_tri_angle_deg": 1.5,  # a point's largest triangulation angle must exceed this
    "max_error_px": 12.0,  # query pose RANSAC threshold (hloc's for SfM maps)
    "descriptor_bytes": 2,  # fp16 descriptors in the size accounting
}


@dataclass
class PointCloud:
    """The structure-based map: 3D points and, per map image, the point index of each keypoint (-1: none)."""

    xyz: np.ndarray  # [P, 3] float64, world
    point_of_keypoint: list[np.ndarray]  # per map image [K_i] int64
    num_observations: int
    mean_track_length: float
    mean_reproj_px: float
    num_matches: int  # verified map-to-map matches fed to the triangulator
    pairs: list[tuple[int, int]]

    @property
    def num_points(self) -> int:
        return len(self.xyz)


def pycolmap_camera(camera: Camera, camera_id: int = 1) -> pycolmap.Camera:
    return pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                           params=list(map(float, camera.params)), camera_id=camera_id)


def view_neighbors(frames: list, k: int, deg_weight: float) -> list[tuple[int, int]]:
    """Unordered pairs (i < j): each frame with its `k` nearest frames by camera-centre distance plus
    `deg_weight` metres per degree of relative rotation."""
    centers = np.array([camera_center(f.R, f.t) for f in frames])
    rots = np.stack([f.R for f in frames])
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    cos = (np.einsum("aij,bij->ab", rots, rots) - 1) / 2
    dist = dist + deg_weight * np.degrees(np.arccos(np.clip(cos, -1, 1)))
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(len(frames)):
        for j in np.argsort(dist[i])[: min(k, len(frames) - 1)]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def epipolar_distance(x0: np.ndarray, x1: np.ndarray, f0, f1) -> np.ndarray:
    """Symmetric epipolar distance (px) of pixel matches x0 <-> x1 under the frames' known poses."""
    R = f1.R @ f0.R.T
    t = f1.t - R @ f0.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(f1.camera.K).T @ tx @ R @ np.linalg.inv(f0.camera.K)
    h0 = np.c_[x0, np.ones(len(x0))]
    h1 = np.c_[x1, np.ones(len(x1))]
    l1 = h0 @ F.T  # epipolar lines in image 1
    l0 = h1 @ F  # in image 0
    num = np.abs(np.sum(h1 * l1, axis=1))
    return 0.5 * num * (1 / np.hypot(l1[:, 0], l1[:, 1]) + 1 / np.hypot(l0[:, 0], l0[:, 1]))


def triangulate_map(frames: list, matcher, max_size: int, conf: dict | None = None,
                    progress: bool = False) -> PointCloud:
    """Triangulate the map frames' keypoints (`matcher.map_features`) into a `PointCloud`."""
    from tqdm import tqdm

    conf = merge_conf(default_conf, conf, "baseline.structure", name="baseline")
    feats = [matcher.map_features(i, max_size) for i in
             tqdm(range(len(frames)), desc="baseline map features", unit="image", disable=not progress)]
    lookups = [KeypointIndex(f["keypoints"]) for f in feats]
    pairs = view_neighbors(frames, conf["num_neighbors"], conf["view_deg_weight"])

    rec = pycolmap.Reconstruction()
    graph = pycolmap.CorrespondenceGraph()
    for k, (frame, f) in enumerate(zip(frames, feats)):
        rec.add_camera_with_trivial_rig(pycolmap_camera(frame.camera, k + 1))
        image = pycolmap.Image(name=frame.name, keypoints=f["keypoints"].astype(np.float64), camera_id=k + 1,
                               image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(frame.R), frame.t))
        graph.add_image(k + 1, len(f["keypoints"]))

    num_matches = 0
    for i, j in tqdm(pairs, desc="baseline map matches", unit="pair", disable=not progress):
        i0, i1, m = match_indices(matcher, feats[i], j, lookups[i], lookups[j], max_size)
        ok = epipolar_distance(m.query_xy.astype(np.float64), m.map_xy.astype(np.float64), frames[i],
                               frames[j]) < conf["max_epipolar_px"]
        if ok.sum() == 0:
            continue
        tvg = pycolmap.TwoViewGeometry()
        tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        tvg.inlier_matches = np.stack([i0[ok], i1[ok]], axis=1).astype(np.uint32)
        graph.add_two_view_geometry(i + 1, j + 1, tvg)
        num_matches += int(ok.sum())
    graph.finalize()

    options = pycolmap.IncrementalTriangulatorOptions()
    options.merge_max_reproj_error = options.complete_max_reproj_error = conf["max_reproj_px"]
    options.min_angle = conf["min_tri_angle_deg"]
    options.ignore_two_view_tracks = False  # a two-view point is still a 2D-3D match for localization
    triangulator = pycolmap.IncrementalTriangulator(graph, rec)
    for k in range(len(frames)):
        triangulator.triangulate_image(options, k + 1)
    triangulator.complete_all_tracks(options)
    triangulator.merge_all_tracks(options)
    return _filtered_cloud(rec, frames, feats, conf, num_matches, pairs)


def _filtered_cloud(rec, frames, feats, conf, num_matches, pairs) -> PointCloud:
    """Keep points whose observations all reproject within max_reproj_px and whose largest
    triangulation angle exceeds min_tri_angle_deg; index them densely."""
    centers = np.array([camera_center(f.R, f.t) for f in frames])
    pids, xyz, obs = [], [], []
    for pid, p in rec.points3D.items():
        pids.append(pid)
        xyz.append(p.xyz)
        obs.append([(el.image_id - 1, el.point2D_idx) for el in p.track.elements])
    xyz = np.array(xyz, dtype=np.float64).reshape(-1, 3)
    keep = np.zeros(len(xyz), bool)
    errors = []
    for n, (X, track) in enumerate(zip(xyz, obs)):
        imgs = np.array([a for a, _ in track])
        err = np.array([_reproj_error(frames[a], feats[a]["keypoints"][b], X) for a, b in track])
        rays = X - centers[imgs]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        max_angle = np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1, 1)))
        keep[n] = len(track) >= 2 and err.max() < conf["max_reproj_px"] and max_angle > conf["min_tri_angle_deg"]
        if keep[n]:
            errors.extend(err.tolist())
    point_of_keypoint = [np.full(len(f["keypoints"]), -1, dtype=np.int64) for f in feats]
    kept = np.nonzero(keep)[0]
    for new, n in enumerate(kept):
        for a, b in obs[n]:
            point_of_keypoint[a][b] = new
    num_obs = int(sum(len(obs[n]) for n in kept))
    return PointCloud(xyz=xyz[kept], point_of_keypoint=point_of_keypoint, num_observations=num_obs,
                      mean_track_length=num_obs / max(len(kept), 1),
                      mean_reproj_px=float(np.mean(errors)) if errors else float("nan"), num_matches=num_matches,
                      pairs=pairs)


def _reproj_error(frame, xy: np.ndarray, X: np.ndarray) -> float:
    x = frame.camera.K @ (frame.R @ X + frame.t)
    if x[2] <= 0:
        return np.inf
    return float(np.hypot(x[0] / x[2] - xy[0], x[1] / x[2] - xy[1]))


def map_bytes(cloud: PointCloud, feats: list[dict], num_images: int, retrieval_dim: int,
              descriptor_bytes: int = 2) -> dict:
    """Honest byte count of what the structure-based map needs at query time: 3D points (float32 xyz),
    tracks (uint32 image id + uint32 keypoint index per observation), every map keypoint (float32 x, y) and
    its descriptor (fp16), poses + intrinsics (float64), fp16 retrieval descriptors. `pruned_total` keeps
    only the keypoints that carry a 3D point (an hloc map could drop the others)."""
    num_kpts = sum(len(f["keypoints"]) for f in feats)
    dim = feats[0]["descriptors"].shape[1] if feats else 0
    with_point = sum(int((p >= 0).sum()) for p in cloud.point_of_keypoint)
    parts = {
        "points": cloud.num_points * 12,
        "tracks": cloud.num_observations * 8,
        "keypoints": num_kpts * 8,
        "descriptors": num_kpts * dim * descriptor_bytes,
        "poses_intrinsics": num_images * (7 + 4) * 8,
        "retrieval": num_images * retrieval_dim * 2,
    }
    parts["total"] = sum(parts.values())
    parts["pruned_total"] = (parts["points"] + parts["tracks"] + with_point * (8 + dim * descriptor_bytes)
                             + parts["poses_intrinsics"] + parts["retrieval"])
    return parts


def localize_2d3d(query_xy: np.ndarray, points: np.ndarray, camera: Camera, max_error_px: float) -> dict:
    """pycolmap LO-RANSAC + refinement. Returns {"status", "R", "t", "num_inliers", "num_matches"}."""
    out = {"status": "too_few_matches", "R": None, "t": None, "num_inliers": 0, "num_matches": len(points)}
    if len(points) < 4:
        return out
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(max_error_px)
    options.ransac.random_seed = 0
    ret = pycolmap.estimate_and_refine_absolute_pose(np.asarray(query_xy, np.float64), np.asarray(points, np.float64),
                                                    pycolmap_camera(camera), options)
    if ret is None:
        return out | {"status": "no_consensus"}
    pose = ret["cam_from_world"]
    return out | {"status": "ok", "R": np.asarray(pose.rotation.matrix()), "t": np.asarray(pose.translation),
                  "num_inliers": int(ret["num_inliers"])}


def lift_to_points(per_image: list[tuple[int, np.ndarray, np.ndarray]], cloud: PointCloud
                   ) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D matches from query matches [(map index, map keypoint indices [M], query xy [M, 2])]: the
    matches whose map keypoint carries a 3D point (all of them, as hloc keeps every match)."""
    xy, xyz = [], []
    for index, kp, qxy in per_image:
        pid = cloud.point_of_keypoint[index][kp]
        ok = pid >= 0
        xy.append(np.asarray(qxy, np.float64)[ok])
        xyz.append(cloud.xyz[pid[ok]])
    if not xy:
        return np.zeros((0, 2)), np.zeros((0, 3))
    return np.concatenate(xy), np.concatenate(xyz)
