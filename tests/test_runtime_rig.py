"""Camera rigs on the synthetic room: one generalized LO-RANSAC over all cameras (incl. a camera facing a blank wall),
a rig of one camera is `localize()`, bad rig input is a one-line error; rig queries from a rig list and a kapture."""

import json

import cv2
import numpy as np
import pytest
from imloc.core.errors import DatasetError, InputError
from imloc.core.geometry import Camera, pose_errors, rotmat_to_qvec
from imloc.tools.cli import main
from imloc.tools.synthetic import build_scene, render

SIDE = Camera("PINHOLE", 256, 200, (200.0, 210.0, 127.5, 99.5))  # other intrinsics and size than the queries'


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # about camera y


# camera_from_rig of a three-camera rig: the rig frame is camera 0's, the side cameras look 70 deg left and right
CAMERAS_FROM_RIG = [(np.eye(3), np.zeros(3)), (_yaw(70), np.array([0.1, 0.0, 0.0])),
                    (_yaw(-70), np.array([-0.1, 0.0, 0.02]))]


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture(scope="module")
def scene():
    return build_scene(0)


def render_rig(scene, q):
    """(images, cameras, rig_from_cameras) of the three-camera rig whose rig frame is query q's camera."""
    images, cameras, rig_from = [], [], []
    for k, (Rk, tk) in enumerate(CAMERAS_FROM_RIG):
        cam = q.camera if k != 1 else SIDE
        images.append(q.load_image() if k == 0 else render(scene, Rk @ q.R, Rk @ q.t + tk, cam)[0])
        cameras.append(cam)
        rig_from.append(np.linalg.inv(_T(Rk, tk)))
    return images, cameras, rig_from


def test_rig_localizes_with_all_cameras(room_loc, room_dataset, scene):
    q = room_dataset.queries[1]  # frame-0006
    images, cameras, rig_from = render_rig(scene, q)
    res = room_loc.localize_rig(images, cameras, rig_from)
    assert res.success, (res.status, res.message)
    assert res.solver == "gp3p"
    dt, dr = pose_errors(res.R, res.t, q.R, q.t)
    assert dt < 0.02 and dr < 0.5
    assert sum(c.num_inliers > 30 for c in res.cameras) >= 2  # evidence from several cameras
    assert res.num_inliers == sum(c.num_inliers for c in res.cameras)
    for c, (Rk, tk) in zip(res.cameras, CAMERAS_FROM_RIG):  # per-camera poses through the calibration
        assert np.allclose(c.R, Rk @ res.R) and np.allclose(c.t, Rk @ res.t + tk)
    names = [n for n, _ in res.retrieved]
    assert len(set(names)) == len(names) and {n for c in res.cameras for n, _ in c.retrieved} == set(names)
    json.dumps(res.to_dict())


def test_rig_with_a_blank_camera_localizes_from_the_others(room_loc, room_dataset, scene):
    q = room_dataset.queries[1]
    images, cameras, rig_from = render_rig(scene, q)
    images[0] = np.full_like(images[0], 128)  # the rig frame's own camera sees a uniform wall
    res = room_loc.localize_rig(images, cameras, rig_from)
    assert res.success, (res.status, res.message)
    dt, dr = pose_errors(res.R, res.t, q.R, q.t)
    assert dt < 0.03 and dr < 0.5
    assert res.cameras[0].num_inliers <= 5 and res.cameras[1].num_inliers > 30 and res.cameras[2].num_inliers > 30


def test_rig_localizes_where_its_first_camera_alone_does_not(room_loc, room_dataset, scene):
    q = room_dataset.queries[3]  # frame-0014: camera 0 alone has too little support in this map
    images, cameras, rig_from = render_rig(scene, q)
    assert not room_loc.localize(images[0], cameras[0]).success
    res = room_loc.localize_rig(images, cameras, rig_from)
    assert res.success, (res.status, res.message)
    dt, dr = pose_errors(res.R, res.t, q.R, q.t)
    assert dt < 0.05 and dr < 1.0


def test_rig_of_one_camera_is_localize(room_loc, room_dataset):
    q = room_dataset.queries[0]
    image = q.load_image()
    single = room_loc.localize(image, q.camera)
    R_off, t_off = _yaw(30), np.array([0.2, -0.1, 0.05])  # any calibration: the rig pose is the camera's moved
    rig = room_loc.localize_rig([image], [q.camera], [_T(R_off, t_off)])
    assert single.success and rig.success and rig.solver == "p3p"
    # x_rig = R_off x_cam + t_off
    assert np.allclose(rig.R, R_off @ single.R, atol=1e-12) and np.allclose(rig.t, R_off @ single.t + t_off, atol=1e-12)
    assert rig.num_inliers == single.num_inliers and rig.num_correspondences == single.num_correspondences
    assert rig.cameras[0].inliers_per_image == single.inliers_per_image
    assert [n for n, _ in rig.retrieved] == [n for n, _ in single.retrieved]


@pytest.mark.parametrize("case, match", [
    ("lengths", "2 images, 1 cameras and 2 rig_from_cameras"),
    ("scale", r"rig_from_cameras\[1\] is not a rigid transform"),
    ("shape", r"rig_from_cameras\[0\] must be a 4x4 matrix"),
    ("camera", r"cameras\[1\] must be an imloc.core.geometry.Camera"),
    ("empty", "a rig has 1 to 16 cameras"),
])
def test_bad_rig_input_is_a_one_line_error(room_loc, room_dataset, case, match):
    q = room_dataset.queries[0]
    image = q.load_image()
    images, cameras, calib = [image, image], [q.camera, q.camera], [np.eye(4), np.eye(4)]
    if case == "lengths":
        cameras = cameras[:1]
    elif case == "scale":
        calib[1] = np.diag([2.0, 2.0, 2.0, 1.0])
    elif case == "shape":
        calib[0] = np.eye(3)
    elif case == "camera":
        cameras[1] = q.camera.K
    else:
        images, cameras, calib = [], [], []
    with pytest.raises(InputError, match=match) as e:
        room_loc.localize_rig(images, cameras, calib)
    assert "\n" not in str(e.value)


def _write_rig_images(tmp_path, scene, q) -> tuple[list[str], list[Camera], list[np.ndarray]]:
    images, cameras, rig_from = render_rig(scene, q)
    names = []
    for k, im in enumerate(images):
        names.append(f"cam{k}.png")
        cv2.imwrite(str(tmp_path / names[-1]), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    return names, cameras, rig_from


def _colmap_params(cam: Camera) -> str:
    fx, fy, cx, cy = cam.params
    return f"PINHOLE {cam.width} {cam.height} {fx:.10g} {fy:.10g} {cx + 0.5:.10g} {cy + 0.5:.10g}"


def test_cli_localizes_a_rig_list(room, room_dataset, scene, tmp_path):
    q = room_dataset.queries[1]
    names, cameras, rig_from = _write_rig_images(tmp_path, scene, q)
    lines = ["# RIG IMAGE MODEL W H PARAMS... QW QX QY QZ TX TY TZ (camera_from_rig)"]
    for name, cam, T in zip(names, cameras, rig_from):
        C = np.linalg.inv(T)
        pose = " ".join(f"{v:.12g}" for v in [*rotmat_to_qvec(C[:3, :3]), *C[:3, 3]])
        lines.append(f"rig-0006 {name} {_colmap_params(cam)} {pose}")
    listing = tmp_path / "rigs.txt"
    listing.write_text("\n".join(lines) + "\n")
    out = tmp_path / "results.txt"
    rc = main(["localize", str(listing), "--rigs", "--map", str(room[1]), "--models", str(room[2]),
               "--out", str(out), "--quiet"])
    assert rc == 0
    fields = out.read_text().split()
    assert fields[0] == "rig-0006"
    from imloc.core.geometry import qvec_to_rotmat

    R, t = qvec_to_rotmat(np.array(fields[1:5], float)), np.array(fields[5:8], float)
    assert pose_errors(R, t, q.R, q.t)[0] < 0.02
    sidecar = json.loads((tmp_path / "results.txt.json").read_text())
    assert len(sidecar["rigs"]["rig-0006"]["cameras"]) == 3

    bad = tmp_path / "bad.txt"  # a scaled quaternion is no rigid transform
    fields = lines[1].split()
    fields[-7] = "2"
    bad.write_text(" ".join(fields) + "\n")
    assert main(["localize", str(bad), "--rigs", "--map", str(room[1]), "--models", str(room[2]), "--quiet"]) == 2


def _write_kapture(root, names, cameras, rig_from, extra_rig_line: str = ""):
    (root / "sensors" / "records_data").mkdir(parents=True)
    sensors, rigs, records = ["# sensor_id, name, sensor_type, [sensor_params]+"], ["# rig, sensor, qw..tz"], []
    for k, (name, cam, T) in enumerate(zip(names, cameras, rig_from)):
        fx, fy, cx, cy = cam.params
        sensors.append(f"cam{k}, cam{k}, camera, PINHOLE, {cam.width}, {cam.height}, {fx}, {fy}, {cx + 0.5}, "
                       f"{cy + 0.5}")
        C = np.linalg.inv(T)  # kapture's rigs.txt holds sensor_from_rig
        rigs.append(f"rig, cam{k}, " + ", ".join(f"{v:.12g}" for v in [*rotmat_to_qvec(C[:3, :3]), *C[:3, 3]]))
        records.append(f"5, cam{k}, {name}")
        (root / "sensors" / "records_data" / name).write_bytes((root.parent / name).read_bytes())
    (root / "sensors" / "sensors.txt").write_text("\n".join(sensors) + "\n")
    (root / "sensors" / "rigs.txt").write_text("\n".join(rigs + [extra_rig_line]) + "\n")
    (root / "sensors" / "records_camera.txt").write_text("\n".join(records) + "\n")


def test_kapture_rig_queries(room, room_dataset, scene, tmp_path):
    from imloc.maps.readers.kapture import read_kapture_rigs

    q = room_dataset.queries[1]
    names, cameras, rig_from = _write_rig_images(tmp_path, scene, q)
    root = tmp_path / "kapture"
    _write_kapture(root, names, cameras, rig_from)
    rigs = read_kapture_rigs(root)
    assert [r.name for r in rigs] == ["5/rig"] and len(rigs[0].frames) == 3 and rigs[0].R is None
    for got, want in zip(rigs[0].rig_from_cameras, rig_from):
        assert np.allclose(got, want, atol=1e-9)
    assert [f.camera.width for f in rigs[0].frames] == [c.width for c in cameras]
    out = tmp_path / "k.txt"
    rc = main(["localize", str(root), "--rigs", "--map", str(room[1]), "--models", str(room[2]), "--out", str(out),
               "--quiet"])
    assert rc == 0 and out.read_text().startswith("5/rig ")

    bad = tmp_path / "bad"
    _write_kapture(bad, names, cameras, rig_from, "rig, cam9, 1, 0, 0, 0, 0, 0, 0")
    with pytest.raises(DatasetError, match="sensor cam9 is neither in sensors/sensors.txt nor a rig"):
        read_kapture_rigs(bad)
