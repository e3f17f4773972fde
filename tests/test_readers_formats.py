"""COLMAP, kapture, Cambridge and list readers on small fake datasets written into tmp_path."""

import warnings

import cv2
import numpy as np
import pycolmap
import pytest
from imloc.core.errors import DatasetError
from imloc.core.geometry import Camera, camera_center, qvec_to_rotmat, rotmat_to_qvec
from imloc.maps.readers import detect_format, read_dataset

W, H = 32, 24


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * np.sign(q[0])
        out.append((qvec_to_rotmat(q), rng.normal(size=3)))
    return out


def _write_image(path, w=W, h=H, seed=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))


def _qt(R, t):
    return [*rotmat_to_qvec(R), *t]


# ---------------------------------------------------------------- COLMAP


def _colmap_scene(root, binary=True, names=("seq/a.png", "seq/b.png", "c.png", "d.png")):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[30, 31, 16, 12], camera_id=1)
    )
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[28, 16, 12, 0.05], camera_id=2)
    )
    poses = _poses(len(names))
    for i, (name, (R, t)) in enumerate(zip(names, poses), start=1):
        image = pycolmap.Image(name=name, camera_id=1 + i % 2, image_id=i)
        q = rotmat_to_qvec(R)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[q[1:], q[0]]), t))
        _write_image(root / "images" / name, seed=i)
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write_binary(str(model)) if binary else rec.write_text(str(model))
    return dict(zip(names, poses))


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model(tmp_path, binary):
    poses = _colmap_scene(tmp_path, binary)
    assert detect_format(tmp_path) == "colmap"
    ds = read_dataset(tmp_path, "colmap")
    assert [f.name for f in ds.mapping] == sorted(poses) and ds.queries == []
    for f in ds.mapping:
        np.testing.assert_allclose(f.R, poses[f.name][0], atol=1e-9)
        np.testing.assert_allclose(f.t, poses[f.name][1], atol=1e-9)
        assert f.load_image().shape == (H, W, 3)
        assert f.load_depth() is None
    cams = {f.name: f.camera for f in ds.mapping}
    # COLMAP principal points are shifted into imloc's pixel-centre convention; distortion is kept
    assert cams["c.png"] == Camera("SIMPLE_RADIAL", W, H, (28.0, 15.5, 11.5, 0.05))
    assert cams["seq/b.png"] == Camera("PINHOLE", W, H, (30.0, 31.0, 15.5, 11.5))


def test_colmap_split_depth_and_errors(tmp_path):
    _colmap_scene(tmp_path)
    (tmp_path / "queries.txt").write_text(
        "# hloc query list with intrinsics works too\nc.png SIMPLE_PINHOLE 32 24 28 16 12\n"
    )
    ds = read_dataset(tmp_path, "colmap", "queries.txt")
    assert [f.name for f in ds.queries] == ["c.png"] and len(ds.mapping) == 3

    depth = np.random.default_rng(1).uniform(1, 5, (H, W)).astype(np.float32)
    path = tmp_path / "stereo" / "depth_maps" / "seq" / "a.png.geometric.bin"
    path.parent.mkdir(parents=True)
    path.write_bytes(f"{W}&{H}&1&".encode() + np.asfortranarray(depth.T).tobytes(order="F"))
    ds = read_dataset(tmp_path, "colmap")
    np.testing.assert_array_equal(ds.frame("seq/a.png").load_depth(), depth)

    (tmp_path / "queries.txt").write_text("nope.png\n")
    with pytest.raises(DatasetError, match=r"query list queries.txt: nope.png is not a registered image of the model"):
        read_dataset(tmp_path, "colmap", "queries.txt")
    with pytest.raises(DatasetError, match=r"query list .*missing.txt not found"):
        read_dataset(tmp_path, "colmap", "missing.txt")
    (tmp_path / "images" / "d.png").unlink()
    with pytest.raises(DatasetError, match=r"image .*d.png is missing"):
        read_dataset(tmp_path, "colmap").frame("d.png").load_image()
    (tmp_path / "sparse" / "0" / "images.bin").unlink()
    with pytest.raises(DatasetError, match=r"images.bin is missing"):
        read_dataset(tmp_path, "colmap")


def test_colmap_unsupported_camera_model(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="OPENCV_FISHEYE", width=W, height=H, params=[30, 30, 16, 12, 0, 0, 0, 0], camera_id=7)
    )
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=7, image_id=1), pycolmap.Rigid3d())
    (tmp_path / "sparse").mkdir()
    rec.write_text(str(tmp_path / "sparse"))
    with pytest.raises(DatasetError, match=r"camera 7: camera model OPENCV_FISHEYE is not supported"):
        read_dataset(tmp_path, "colmap")


# ---------------------------------------------------------------- kapture


def _csv_line(*values):
    return ", ".join(str(v) for v in values)


def _kapture_scene(root, with_depth=True):
    """Rig 'rig' holds camera 'cam' and depth sensor 'dep' (2 cm apart); 'cam' at t=0..2 through the rig,
    'cam' directly at t=3, and one record at t=4 without any pose."""
    s = root / "sensors"
    s.mkdir(parents=True)
    (s / "sensors.txt").write_text(
        "# kapture format: 1.1\n# sensor_device_id, name, sensor_type, [sensor_params]+\n"
        + _csv_line("cam", "phone", "camera", "PINHOLE", W, H, 30, 30, 16, 12)
        + "\n"
        + _csv_line("dep", "", "depth", "PINHOLE", 16, 12, 17, 17, 8, 6)
        + "\n"
        + _csv_line("wifi0", "", "wifi")
        + "\n"
    )
    truth = _poses(4, seed=3)
    # the camera sits 10 cm off the rig origin, rotated by 10 deg about y, so rig and camera poses differ;
    # the depth sensor shares the camera's orientation, 2 cm to its side
    cam_from_rig = (qvec_to_rotmat([np.cos(0.0873), 0, np.sin(0.0873), 0]), np.array([0.1, 0, 0]))
    dep_from_rig = (cam_from_rig[0], cam_from_rig[1] + [-0.02, 0.0, 0.0])
    (s / "rigs.txt").write_text(
        "# kapture format: 1.1\n"
        + _csv_line("rig", "cam", *_qt(*cam_from_rig))
        + "\n"
        + _csv_line("rig", "dep", *_qt(*dep_from_rig))
        + "\n"
    )
    lines = ["# kapture format: 1.1"]
    for ts, (R, t) in enumerate(truth[:3]):
        R_rig = cam_from_rig[0].T @ R  # rig_from_world = inv(cam_from_rig) @ cam_from_world
        t_rig = cam_from_rig[0].T @ (t - cam_from_rig[1])
        lines.append(_csv_line(f"{ts:04d}", "rig", *_qt(R_rig, t_rig)))  # "0001" and "1" are one time
    lines.append(_csv_line(3, "cam", *_qt(*truth[3])))
    (s / "trajectories.txt").write_text("\n".join(lines) + "\n")
    records = ["# kapture format: 1.1"] + [_csv_line(ts, "cam", f"cam/{ts:03d}.png") for ts in range(5)]
    (s / "records_camera.txt").write_text("\n".join(records) + "\n")
    for ts in range(5):
        _write_image(s / "records_data" / "cam" / f"{ts:03d}.png", seed=ts)
    if with_depth:
        (s / "records_depth.txt").write_text("# kapture format: 1.1\n" + _csv_line(0, "dep", "dep/000.depth") + "\n")
        (s / "records_data" / "dep").mkdir()
        np.full((12, 16), 3.0, dtype="<f4").tofile(s / "records_data" / "dep" / "000.depth")
    return truth


def test_kapture_rig_poses_and_depth(tmp_path):
    truth = _kapture_scene(tmp_path)
    assert detect_format(tmp_path) == "kapture"
    ds = read_dataset(tmp_path, "kapture")
    assert [f.name for f in ds.mapping] == ["cam/000.png", "cam/001.png", "cam/002.png", "cam/003.png"]
    assert [f.name for f in ds.queries] == ["cam/004.png"] and not ds.queries[0].has_pose
    for f, (R, t) in zip(ds.mapping, truth):
        np.testing.assert_allclose(f.R, R, atol=1e-9)
        np.testing.assert_allclose(f.t, t, atol=1e-9)
    assert ds.mapping[0].camera == Camera("PINHOLE", W, H, (30.0, 30.0, 15.5, 11.5))
    # depth of a half-resolution sensor 2 cm beside the camera, registered onto the camera's grid
    depth = ds.mapping[0].load_depth()
    assert depth.shape == (H, W)
    assert (
        (depth > 0).mean() > 0.65
    )  # its field of view is ~78 % of the camera's; a coarser sensor is upsampled, not left as sparse dots
    np.testing.assert_allclose(depth[depth > 0], 3.0, atol=1e-5)  # a fronto-parallel plane keeps its z
    assert ds.mapping[1].load_depth() is None


def test_kapture_split_layouts_and_errors(tmp_path):
    _kapture_scene(tmp_path, with_depth=False)
    (tmp_path / "q.txt").write_text("cam/001.png\ncam/004.png\n")
    ds = read_dataset(tmp_path, "kapture", "q.txt")
    assert [f.name for f in ds.queries] == ["cam/001.png", "cam/004.png"] and ds.queries[0].has_pose
    (tmp_path / "q.txt").write_text("cam/002.png\n")  # leaves the unposed record among the mapping images
    with pytest.raises(DatasetError, match=r"mapping image cam/004.png has no pose in trajectories.txt"):
        read_dataset(tmp_path, "kapture", "q.txt")

    # kapture-localization layout: mapping/ and query/ kaptures
    both = tmp_path / "both"
    truth = _kapture_scene(both / "mapping", with_depth=False)
    records = both / "mapping" / "sensors" / "records_camera.txt"
    records.write_text("\n".join(records.read_text().splitlines()[:-1]) + "\n")  # drop the unposed record
    _kapture_scene(both / "query", with_depth=False)
    q_records = both / "query" / "sensors" / "records_camera.txt"
    q_records.write_text("# kapture format: 1.1\n4, cam, query/004.png\n")
    _write_image(both / "query" / "sensors" / "records_data" / "query" / "004.png")
    ds = read_dataset(both, "auto")
    assert len(ds.mapping) == 4 and [f.name for f in ds.queries] == ["query/004.png"]
    np.testing.assert_allclose(ds.mapping[2].R, truth[2][0], atol=1e-9)
    with pytest.raises(DatasetError, match=r"split is given by the folders"):
        read_dataset(both, "kapture", "q.txt")

    (tmp_path / "sensors" / "records_camera.txt").write_text("0, ghost, x.png\n")
    with pytest.raises(DatasetError, match=r"records_camera.txt line 1: camera ghost is not in sensors.txt"):
        read_dataset(tmp_path, "kapture")
    traj = tmp_path / "sensors" / "trajectories.txt"
    traj.write_text(
        traj.read_text().replace("# kapture format: 1.1\n", "# kapture format: 1.1\n9, cam, 2, 0, 0, 0, 0, 0, 0\n")
    )
    with pytest.raises(DatasetError, match=r"sensors/trajectories.txt line 2: quaternion is not unit"):
        read_dataset(tmp_path, "kapture")


# ---------------------------------------------------------------- Cambridge


def _cambridge_scene(root, nvm=True):
    truth = {}
    names = {
        "train": ["seq1/frame00001.png", "seq1/frame00002.png"],
        "test": ["seq2/frame00001.png", "seq2/frame00009.png"],
    }
    poses = iter(_poses(4, seed=5))
    for split, files in names.items():
        lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
        for name in files:
            R, t = next(poses)
            truth[name] = (R, t)
            lines.append(" ".join([name, *map(str, camera_center(R, t)), *map(str, rotmat_to_qvec(R))]))
            _write_image(root / name, w=64, h=36)
        (root / f"dataset_{split}.txt").write_text("\n".join(lines) + "\n")
    if nvm:
        cams = [
            "seq1/frame00001.jpg 50.5 1 0 0 0 0 0 0 0 0",
            "seq1/frame00002.jpg 51 1 0 0 0 0 0 0 0 0",
            "seq2/frame00001.jpg 49 1 0 0 0 0 0 0 0 0",
        ]  # seq2/frame00009 is not in the reconstruction
        (root / "reconstruction.nvm").write_text("NVM_V3\n\n" + f"{len(cams)}\n" + "\n".join(cams) + "\n0\n")
    return truth


def test_cambridge_nvm(tmp_path):
    truth = _cambridge_scene(tmp_path)
    assert detect_format(tmp_path) == "cambridge"
    with pytest.warns(UserWarning, match="skipped 1 images outside the reconstruction"):
        ds = read_dataset(tmp_path, "cambridge")
    assert [f.name for f in ds.mapping] == ["seq1/frame00001.png", "seq1/frame00002.png"]
    assert [f.name for f in ds.queries] == ["seq2/frame00001.png"]
    for f in ds.mapping + ds.queries:
        np.testing.assert_allclose(f.R, truth[f.name][0], atol=1e-6)
        np.testing.assert_allclose(f.t, truth[f.name][1], atol=1e-6)
    assert ds.mapping[0].camera == Camera("PINHOLE", 64, 36, (50.5, 50.5, 31.5, 17.5))
    assert ds.queries[0].load_image().shape == (36, 64, 3)
    assert ds.recall_thresholds[0] == (0.25, 2.0)


def test_cambridge_colmap_intrinsics_and_errors(tmp_path):
    _cambridge_scene(tmp_path, nvm=False)
    with pytest.raises(DatasetError, match=r"no intrinsics: reconstruction.nvm is missing"):
        read_dataset(tmp_path, "cambridge")
    # hloc's Cambridge models: SIMPLE_RADIAL at a lower resolution, rescaled to the files
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="SIMPLE_RADIAL", width=32, height=18, params=[25, 16, 9, 0.01], camera_id=1)
    )
    for i, name in enumerate(
        ["seq1/frame00001.png", "seq1/frame00002.png", "seq2/frame00001.png", "seq2/frame00009.png"]
    ):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1), pycolmap.Rigid3d())
    (tmp_path / "sparse").mkdir()
    rec.write_text(str(tmp_path / "sparse"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = read_dataset(tmp_path, "cambridge")
    assert len(ds.queries) == 2
    assert ds.queries[0].camera == Camera("SIMPLE_RADIAL", 64, 36, (50.0, 31.5, 17.5, 0.01))
    with pytest.raises(DatasetError, match=r"one split"):
        read_dataset(tmp_path, "cambridge", "s1")
    (tmp_path / "dataset_test.txt").write_text("a\nb\nc\nseq2/frame00001.png 1 2 3 0.5 0.5 0.5\n")
    with pytest.raises(
        DatasetError, match=r"dataset_test.txt line 4: expected 'name X Y Z W P Q R' \(8 fields\), got 7"
    ):
        read_dataset(tmp_path, "cambridge")
    (tmp_path / "dataset_test.txt").unlink()
    with pytest.raises(DatasetError, match=r"dataset_test.txt is missing"):
        read_dataset(tmp_path, "cambridge")


# ---------------------------------------------------------------- list


def test_list_format(tmp_path):
    (R0, t0), (R1, t1) = _poses(2, seed=9)
    _write_image(tmp_path / "img" / "0.png")
    _write_image(tmp_path / "img" / "1.png")
    _write_image(tmp_path / "img" / "q.png")
    depth_mm = np.full((H, W), 2500, np.uint16)
    depth_mm[0, 0] = 65535
    cv2.imwrite(str(tmp_path / "d0.png"), depth_mm)
    np.save(tmp_path / "d1.npy", np.full((H, W), 1.25, np.float32))
    listing = tmp_path / "scene.txt"
    listing.write_text(
        "# role name image model w h params... pose [depth]\n"
        + " ".join(
            [
                "mapping",
                "m0",
                "img/0.png",
                "PINHOLE",
                str(W),
                str(H),
                "30 30 15.5 11.5",
                *map(str, _qt(R0, t0)),
                "d0.png",
            ]
        )
        + "\n"
        + " ".join(
            [
                "mapping",
                "m1",
                "img/1.png",
                "SIMPLE_PINHOLE",
                str(W),
                str(H),
                "30 15.5 11.5",
                *map(str, _qt(R1, t1)),
                "d1.npy",
            ]
        )
        + "\n"
        + "\n"
        + " ".join(
            ["query", "q", str(tmp_path / "img" / "q.png"), "SIMPLE_RADIAL", str(W), str(H), "30 15.5 11.5 0.1", "-"]
        )
        + "\n"
    )
    assert detect_format(listing) == "list"
    ds = read_dataset(listing, "list")
    assert [f.name for f in ds.mapping] == ["m0", "m1"] and [f.name for f in ds.queries] == ["q"]
    np.testing.assert_allclose(ds.mapping[1].R, R1, atol=1e-12)
    np.testing.assert_allclose(ds.mapping[1].t, t1, atol=1e-12)
    assert ds.mapping[0].camera == Camera("PINHOLE", W, H, (30.0, 30.0, 15.5, 11.5))  # imloc convention as written
    d0 = ds.mapping[0].load_depth()
    assert d0[0, 0] == 0 and d0[1, 1] == pytest.approx(2.5)
    assert ds.mapping[1].load_depth()[3, 3] == pytest.approx(1.25)
    assert not ds.queries[0].has_pose and ds.queries[0].load_depth() is None
    assert ds.queries[0].load_image().shape == (H, W, 3)


@pytest.mark.parametrize(
    "line,message",
    [
        ("map m0 img/0.png PINHOLE 32 24 30 30 15.5 11.5 1 0 0 0 0 0 0", r"line 1: role must be 'mapping' or 'query'"),
        ("mapping m0 img/0.png PINHOLE 32 24 30 30 15.5 11.5 -", r"line 1: mapping image m0 needs a pose"),
        ("mapping m0 img/0.png PINHOLE 32 24 30 30 15.5", r"line 1: PINHOLE needs 4 parameters, then the pose"),
        ("mapping m0 img/0.png PINHOLE 32 24 30 30 15.5 11.5 1 0 0 0 0 0", r"line 1: after the camera expected 7 pose"),
        (
            "mapping m0 img/0.png PINHOLE 32 24 30 30 15.5 11.5 2 0 0 0 0 0 0",
            r"line 1: pose of m0: quaternion is not unit",
        ),
        ("mapping m0 img/0.png FISHEYE 32 24 30", r"line 1: unknown camera model 'FISHEYE'"),
        (
            "mapping m0 img/0.png PINHOLE 32 24 30 -30 15.5 11.5 1 0 0 0 0 0 0",
            r"line 1: camera of m0: focal length must",
        ),
    ],
)
def test_list_format_errors(tmp_path, line, message):
    (tmp_path / "l.txt").write_text(line + "\n")
    with pytest.raises(DatasetError, match=message):
        read_dataset(tmp_path / "l.txt", "list")


def test_list_duplicate_name_and_depth_size(tmp_path):
    good = "mapping m0 img/0.png PINHOLE 32 24 30 30 15.5 11.5 1 0 0 0 0 0 0"
    (tmp_path / "l.txt").write_text(good + "\n" + good + "\n")
    with pytest.raises(DatasetError, match=r"l.txt line 2: name m0 appears twice"):
        read_dataset(tmp_path / "l.txt", "list")
    np.save(tmp_path / "d.npy", np.ones((10, 10), np.float32))
    (tmp_path / "l.txt").write_text(good + " d.npy\n")
    with pytest.raises(DatasetError, match=r"depth of m0 is 10x10 but its camera is 32x24"):
        read_dataset(tmp_path / "l.txt", "list").mapping[0].load_depth()


def test_unknown_format_and_missing_path(tmp_path):
    with pytest.raises(DatasetError, match=r"unknown dataset format 'nope'; known: 7scenes, colmap"):
        read_dataset(tmp_path, "nope")
    with pytest.raises(DatasetError, match=r"dataset .*missing not found"):
        read_dataset(tmp_path / "missing", "colmap")
    with pytest.raises(DatasetError, match=r"cannot tell the dataset format"):
        read_dataset(tmp_path, "auto")


def test_undistort_distorted_frames(tmp_path):
    """A checkerboard seen through SIMPLE_RADIAL distortion comes back straight."""
    from imloc.maps.readers.undistort import undistort_dataset

    w, h, f, k = 96, 72, 80.0, -0.3
    cam = Camera("SIMPLE_RADIAL", w, h, (f, (w - 1) / 2, (h - 1) / 2, k))
    # render a distorted image of a vertical edge at normalized x = 0.5: colour by undistorted x
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xd, yd = (u - cam.params[1]) / f, (v - cam.params[2]) / f
    xu = xd.copy()
    yu = yd.copy()
    for _ in range(20):  # invert x_d = x_u (1 + k r_u^2)
        r2 = xu**2 + yu**2
        xu, yu = xd / (1 + k * r2), yd / (1 + k * r2)
    image = np.where(xu > 0.5, 255, 0).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([image] * 3))
    listing = tmp_path / "l.txt"
    listing.write_text(f"mapping a a.png SIMPLE_RADIAL {w} {h} {f} {(w - 1) / 2} {(h - 1) / 2} {k} 1 0 0 0 0 0 0\n")
    ds = undistort_dataset(read_dataset(listing, "list"))
    frame = ds.mapping[0]
    assert frame.camera == Camera("PINHOLE", w, h, (f, f, (w - 1) / 2, (h - 1) / 2))
    out = frame.load_image()[..., 0]
    edge_col = (w - 1) / 2 + 0.5 * f  # a straight column once undistorted
    rows = range(8, h - 8)
    cols = np.array([np.argmax(out[r] > 127) for r in rows])
    assert np.abs(cols - edge_col).max() <= 1.5  # first pixel past the edge, +-1 px of resampling
    raw_cols = np.array([np.argmax(image[r] > 127) for r in rows])
    assert np.abs(raw_cols - edge_col).max() >= 4  # the distorted edge was far off and bent
    assert frame.load_depth() is None


@pytest.mark.parametrize("scale", [0.01, 1.0, 100.0])
def test_list_datasets_named_by_folder_with_scene_relative_thresholds(tmp_path, scale):
    """`imloc.list` files are named by their folder (caches and results are keyed by the name), and their recall
    thresholds follow the scene depth of the poses, whatever the unit."""
    from imloc.maps.readers.protocols import SCENE_RELATIVE_THRESHOLDS
    from imloc.tools.synthetic import look_rotation

    folder = tmp_path / "my-object"
    _write_image(folder / "img.png")
    lines = []
    for k, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False)):
        c = scale * np.array([np.cos(a), np.sin(a), 0.3])  # a ring looking at the origin: scene depth |c|
        R = look_rotation(-c)
        lines.append(" ".join(["mapping", f"m{k}", "img.png", "PINHOLE", str(W), str(H), "30 30 15.5 11.5",
                               *map(str, _qt(R, -R @ c))]))
    (folder / "imloc.list").write_text("\n".join(lines) + "\n")
    ds = read_dataset(folder / "imloc.list", "list")
    assert ds.name == "my-object"
    depth = scale * np.hypot(1, 0.3)
    assert ds.recall_thresholds == [(pytest.approx(f * depth, rel=1e-2), deg) for f, deg in SCENE_RELATIVE_THRESHOLDS]
