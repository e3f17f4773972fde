"""kapture (format 1.1, https://github.com/naver/kapture/blob/main/kapture_format.adoc).

Read: `sensors/sensors.txt` (camera and depth intrinsics: `id, name, type, MODEL, w, h, params...`),
`sensors/trajectories.txt` (`timestamp, device, qw, qx, qy, qz, tx, ty, tz`: world-to-device),
`sensors/rigs.txt` (`rig, sensor, q, t`: rig-to-sensor, so sensor_from_world =
sensor_from_rig @ rig_from_world, nested rigs allowed), `sensors/records_camera.txt`
(`timestamp, camera, path` under `sensors/records_data/`) and, when present,
`sensors/records_depth.txt` (raw little-endian float32 `.depth` files, metres, size from the depth
sensor's entry in sensors.txt).

Frames are named by their image path under records_data. A depth record is paired with the camera
record of the same timestamp (the depth sensor in the camera's rig, or the only depth record then);
when the depth sensor's pose or intrinsics differ from the camera's it is registered to the camera
(`registration.register_depth`). Intrinsics are COLMAP's (kapture copies them from COLMAP models), so
the principal point is shifted by -0.5 into imloc's pixel-centre convention.

Layouts and splits:
- `PATH/sensors/...`: one kapture. `split` is a text file (absolute or relative to PATH) listing
  query image paths; everything else is mapping. Without a split, posed records are mapping and
  records without a pose are queries (without ground truth).
- `PATH/mapping/sensors/...` + `PATH/query/sensors/...` (kapture-localization's layout): mapping
  and queries from the two kaptures; `split` must be None.

Rig queries (`read_kapture_rigs`): the query records of one timestamp whose cameras belong to one rig of
`rigs.txt` (the top rig, for nested ones) form one rig query named `TIMESTAMP/RIG`, with each camera's
rig_from_camera and, when trajectories.txt has the rig (or its cameras) at that timestamp, the world-to-rig
ground truth. A query camera in no rig is a rig of one (`TIMESTAMP/CAMERA`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, ImlocError
from imloc.core.geometry import CAMERA_MODELS, Camera
from imloc.core.textio import read_text
from imloc.maps.readers.base import Dataset, Frame, camera_from_colmap, read_name_list, rigid_from_qt, sort_frames
from imloc.maps.readers.protocols import GENERIC_THRESHOLDS
from imloc.maps.readers.registration import register_depth

MAX_RIG_DEPTH = 10


def _csv(path: Path, min_fields: int, root: Path) -> list[tuple[int, list[str]]]:
    rows = []
    rel = path.relative_to(root)
    for number, line in enumerate(read_text(path, str(rel), DatasetError).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < min_fields:
            raise DatasetError(f"{rel} line {number}: expected at least {min_fields} comma-separated fields")
        rows.append((number, fields))
    return rows


def _timestamp(text: str, where: str) -> int:
    """kapture timestamps are integers; "0001" and "1" are the same record time."""
    try:
        return int(text)
    except ValueError:
        raise DatasetError(f"{where}: timestamp {text!r} is not an integer") from None


def _se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


class _Kapture:
    """The sensors/ part of one kapture folder."""

    def __init__(self, root: Path):
        self.root = root
        sensors_dir = root / "sensors"
        sensors_txt = sensors_dir / "sensors.txt"
        if not sensors_txt.is_file():
            raise DatasetError(f"{sensors_txt.relative_to(root.parent)} is missing")
        self.cameras: dict[str, Camera] = {}
        self.depth_sensors: dict[str, Camera] = {}
        for number, f in _csv(sensors_txt, 3, root):
            sensor_id, sensor_type = f[0], f[2]
            if sensor_type not in ("camera", "depth"):
                continue
            where = f"sensors/sensors.txt line {number} ({sensor_id})"
            if len(f) < 6:
                raise DatasetError(f"{where}: camera needs MODEL, width, height and parameters")
            model = f[3]
            if model not in CAMERA_MODELS:
                raise DatasetError(
                    f"{where}: camera model {model} is not supported; supported: {', '.join(CAMERA_MODELS)}"
                )
            try:
                camera = camera_from_colmap(model, int(float(f[4])), int(float(f[5])), tuple(float(x) for x in f[6:]))
            except ValueError:
                raise DatasetError(f"{where}: camera parameters must be numbers") from None
            except ImlocError as e:
                raise DatasetError(f"{where}: {e}") from None
            (self.cameras if sensor_type == "camera" else self.depth_sensors)[sensor_id] = camera

        self.trajectories: dict[tuple[int, str], np.ndarray] = {}
        traj_txt = sensors_dir / "trajectories.txt"
        if traj_txt.is_file():
            for number, f in _csv(traj_txt, 9, root):
                R, t = rigid_from_qt(f[2:9], f"sensors/trajectories.txt line {number}")
                self.trajectories[_timestamp(f[0], f"sensors/trajectories.txt line {number}"), f[1]] = _se3(R, t)

        self.rig_of: dict[str, tuple[str, np.ndarray]] = {}  # sensor -> (rig, sensor_from_rig)
        rigs_txt = sensors_dir / "rigs.txt"
        if rigs_txt.is_file():
            for number, f in _csv(rigs_txt, 9, root):
                R, t = rigid_from_qt(f[2:9], f"sensors/rigs.txt line {number}")
                if f[1] in self.rig_of:
                    raise DatasetError(f"sensors/rigs.txt line {number}: sensor {f[1]} is in two rigs")
                self.rig_of[f[1]] = (f[0], _se3(R, t))

        records_txt = sensors_dir / "records_camera.txt"
        if not records_txt.is_file():
            raise DatasetError(f"{records_txt.relative_to(root.parent)} is missing")
        self.records = []
        for number, f in _csv(records_txt, 3, root):
            if f[1] not in self.cameras:
                raise DatasetError(f"sensors/records_camera.txt line {number}: camera {f[1]} is not in sensors.txt")
            self.records.append((_timestamp(f[0], f"sensors/records_camera.txt line {number}"), f[1], f[2]))

        self.depth_records: dict[int, list[tuple[str, str]]] = {}
        depth_txt = sensors_dir / "records_depth.txt"
        if depth_txt.is_file():
            for number, f in _csv(depth_txt, 3, root):
                if f[1] not in self.depth_sensors and f[1] not in self.cameras:
                    raise DatasetError(f"sensors/records_depth.txt line {number}: sensor {f[1]} is not in sensors.txt")
                ts = _timestamp(f[0], f"sensors/records_depth.txt line {number}")
                self.depth_records.setdefault(ts, []).append((f[1], f[2]))

    def pose(self, timestamp: int, device: str, depth: int = 0) -> np.ndarray | None:
        """device_from_world at `timestamp` (4x4), through rigs if needed; None when unknown."""
        if (timestamp, device) in self.trajectories:
            return self.trajectories[timestamp, device]
        if device in self.rig_of and depth < MAX_RIG_DEPTH:
            rig, device_from_rig = self.rig_of[device]
            rig_from_world = self.pose(timestamp, rig, depth + 1)
            if rig_from_world is not None:
                return device_from_rig @ rig_from_world
        return None

    def camera_from_depth(self, timestamp: int, camera: str, depth_sensor: str) -> np.ndarray | None:
        if camera == depth_sensor:
            return np.eye(4)
        cam_w, dep_w = self.pose(timestamp, camera), self.pose(timestamp, depth_sensor)
        if cam_w is not None and dep_w is not None:
            return cam_w @ np.linalg.inv(dep_w)
        if (
            camera in self.rig_of
            and depth_sensor in self.rig_of
            and self.rig_of[camera][0] == self.rig_of[depth_sensor][0]
        ):
            return self.rig_of[camera][1] @ np.linalg.inv(self.rig_of[depth_sensor][1])
        return None

    def depth_loader(self, timestamp: int, camera_id: str, image_name: str):
        candidates = self.depth_records.get(timestamp, [])
        if not candidates:
            return None
        rig = self.rig_of.get(camera_id, (None,))[0]
        same_rig = [c for c in candidates if c[0] == camera_id or (rig and self.rig_of.get(c[0], (None,))[0] == rig)]
        chosen = same_rig[0] if same_rig else (candidates[0] if len(candidates) == 1 else None)
        if chosen is None:
            return None
        sensor, rel = chosen
        depth_cam = self.depth_sensors.get(sensor, self.cameras.get(sensor))
        cam_from_depth = self.camera_from_depth(timestamp, camera_id, sensor)
        if cam_from_depth is None:
            raise DatasetError(
                f"depth {rel} of {image_name}: no pose or rig relates depth sensor {sensor} to {camera_id}"
            )
        path = self.root / "sensors" / "records_data" / rel
        return partial(_load_depth, path, depth_cam, self.cameras[camera_id], cam_from_depth)

    def frames(self) -> list[Frame]:
        out = []
        for timestamp, camera_id, rel in self.records:
            pose = self.pose(timestamp, camera_id)
            R, t = (pose[:3, :3].copy(), pose[:3, 3].copy()) if pose is not None else (None, None)
            path = self.root / "sensors" / "records_data" / rel
            out.append(Frame(rel, path, self.cameras[camera_id], R, t, self.depth_loader(timestamp, camera_id, rel)))
        return out


def _load_depth(path: Path, depth_cam: Camera, color_cam: Camera, cam_from_depth: np.ndarray) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"depth {path} is missing")
    raw = np.fromfile(path, dtype="<f4")
    if raw.size != depth_cam.width * depth_cam.height:
        raise DatasetError(f"depth {path} holds {raw.size} floats, its sensor is {depth_cam.width}x{depth_cam.height}")
    depth = raw.reshape(depth_cam.height, depth_cam.width).astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    same_grid = (depth_cam.width, depth_cam.height) == (color_cam.width, color_cam.height)
    if same_grid and np.allclose(depth_cam.K, color_cam.K) and np.allclose(cam_from_depth, np.eye(4), atol=1e-9):
        return depth
    return register_depth(depth, depth_cam.K, cam_from_depth, color_cam.K, (color_cam.width, color_cam.height))


def _check_unique(frames: list[Frame], what: str) -> None:
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise DatasetError(f"{what}: image {dup} is recorded twice")


def read_kapture(root: Path, split: str | None = None) -> Dataset:
    root = Path(root)
    if (root / "mapping" / "sensors").is_dir() and not (root / "sensors").is_dir():
        if split is not None:
            raise DatasetError("kapture mapping/ + query/ layout: the split is given by the folders, pass no split")
        mapping = _Kapture(root / "mapping").frames()
        queries = _Kapture(root / "query").frames() if (root / "query" / "sensors").is_dir() else []
        _check_unique(mapping + queries, "kapture mapping/ + query/")
    else:
        frames = _Kapture(root).frames()
        _check_unique(frames, "sensors/records_camera.txt")
        if split is None:
            mapping = [f for f in frames if f.has_pose]
            queries = [f for f in frames if not f.has_pose]
        else:
            split_path = Path(split) if Path(split).is_absolute() else root / split
            names = set(read_name_list(split_path, "query list"))
            known = {f.name for f in frames}
            unknown = sorted(names - known)
            if unknown:
                raise DatasetError(f"query list {split_path.name}: {unknown[0]} is not in sensors/records_camera.txt")
            mapping = [f for f in frames if f.name not in names]
            queries = [f for f in frames if f.name in names]
    unposed = [f.name for f in mapping if not f.has_pose]
    if unposed:
        raise DatasetError(f"mapping image {unposed[0]} has no pose in trajectories.txt (directly or through a rig)")
    return Dataset(root.name, "kapture", root, sort_frames(mapping), sort_frames(queries), list(GENERIC_THRESHOLDS))


@dataclass
class RigQuery:
    """One rig exposure: `frames` [C] (their own intrinsics), `rig_from_cameras` [C] 4x4, world-to-rig ground
    truth `R`, `t` (None when unknown)."""

    name: str
    frames: list[Frame]
    rig_from_cameras: list[np.ndarray]
    R: np.ndarray | None = None
    t: np.ndarray | None = None


def _top_rig(k: _Kapture, sensor: str) -> tuple[str, np.ndarray] | None:
    """(top rig id, sensor_from_rig 4x4) through nested rigs; None for a sensor in no rig."""
    if sensor not in k.rig_of:
        return None
    rig, T = k.rig_of[sensor]
    for _ in range(MAX_RIG_DEPTH):
        if rig not in k.rig_of:
            return rig, T
        parent, T_parent = k.rig_of[rig]
        rig, T = parent, T @ T_parent
    raise DatasetError(f"sensors/rigs.txt: rigs nested deeper than {MAX_RIG_DEPTH} levels (a cycle?) at {sensor}")


def _check_rig_sensors(k: _Kapture) -> None:
    rigs = {rig for rig, _ in k.rig_of.values()}
    for sensor in k.rig_of:
        if sensor not in k.cameras and sensor not in k.depth_sensors and sensor not in rigs:
            raise DatasetError(f"sensors/rigs.txt: sensor {sensor} is neither in sensors/sensors.txt nor a rig")


def read_kapture_rigs(root: Path, split: str | None = None) -> list[RigQuery]:
    """The queries of `read_kapture(root, split)` grouped into rig exposures (timestamp, top rig), in time order."""
    root = Path(root)
    dataset = read_kapture(root, split)
    query_names = {f.name for f in dataset.queries}
    frames = {f.name: f for f in dataset.queries}
    split_layout = (root / "mapping" / "sensors").is_dir() and not (root / "sensors").is_dir()
    if split_layout and not (root / "query" / "sensors").is_dir():
        return []
    k = _Kapture(root / "query" if split_layout else root)
    _check_rig_sensors(k)
    groups: dict[tuple[int, str], list[tuple[Frame, np.ndarray]]] = {}
    for timestamp, camera_id, rel in k.records:
        if rel not in query_names:
            continue
        top = _top_rig(k, camera_id)
        rig, cam_from_rig = top if top is not None else (camera_id, np.eye(4))
        groups.setdefault((timestamp, rig), []).append((frames[rel], np.linalg.inv(cam_from_rig)))
    out = []
    for (timestamp, rig), members in sorted(groups.items()):
        pose = k.pose(timestamp, rig)
        if pose is None:  # the rig pose from a camera's: rig_from_world = rig_from_camera @ camera_from_world
            f, rig_from_cam = members[0]
            if f.has_pose:
                pose = rig_from_cam @ _se3(f.R, f.t)
        R, t = (pose[:3, :3].copy(), pose[:3, 3].copy()) if pose is not None else (None, None)
        out.append(RigQuery(f"{timestamp}/{rig}", [f for f, _ in members], [T for _, T in members], R, t))
    return out
