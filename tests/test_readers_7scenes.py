"""7-Scenes reader on the real redkitchen data, depth registration, and error messages on broken copies."""

import shutil
import time

import cv2
import numpy as np
import pytest
from imloc.core.errors import DatasetError
from imloc.core.geometry import camera_center
from imloc.maps.readers import detect_format, read_dataset
from imloc.maps.readers.base import read_depth_file
from imloc.maps.readers.registration import depth_agreement, register_depth


def test_split_s25(seven_scenes):
    ds = read_dataset(seven_scenes, "7scenes", "s25")
    assert (len(ds.mapping), len(ds.queries)) == (40, 40)
    assert [f.name for f in ds.mapping] == sorted(f.name for f in ds.mapping)
    assert ds.queries[0].name == "frame-000012"
    assert ds.recall_thresholds == [(0.05, 5.0)]
    f = ds.queries[0]
    assert f.camera.model == "PINHOLE" and f.camera.params == (525.0, 525.0, 320.0, 240.0)
    assert (f.camera.width, f.camera.height) == (640, 480)
    # pose.txt is camera-to-world: its translation column is the camera centre
    cam_to_world = np.loadtxt(seven_scenes / "frames" / "frame-000012.pose.txt")
    np.testing.assert_allclose(camera_center(f.R, f.t), cam_to_world[:3, 3], atol=1e-6)
    np.testing.assert_allclose(f.R.T, cam_to_world[:3, :3], atol=1e-4)
    np.testing.assert_allclose(f.R @ f.R.T, np.eye(3), atol=1e-9)
    image = f.load_image()
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8


def test_no_split_is_all_frames_as_mapping(seven_scenes):
    ds = read_dataset(seven_scenes, "auto")
    assert ds.format == "7scenes" and detect_format(seven_scenes) == "7scenes"
    assert len(ds.mapping) == 1000 and ds.queries == []


def test_unknown_split_lists_available(seven_scenes):
    with pytest.raises(DatasetError, match=r"split file splits/s99/mapping.txt not found; available: s10, s25, s50"):
        read_dataset(seven_scenes, "7scenes", "s99")


def _lift_and_compare(fi, di, fj, dj):
    """Median relative disagreement of frame i's depth, moved into frame j, with frame j's depth."""
    out = depth_agreement(fi.camera.K, fi.R, fi.t, di, fj.camera.K, fj.R, fj.t, dj)
    return out["median_rel"], out["num"]


@pytest.fixture(scope="module")
def all_frames(seven_scenes):
    return {f.name: f for f in read_dataset(seven_scenes, "7scenes").mapping}


@pytest.mark.parametrize("i,j", [(100, 105), (400, 412)])
def test_registered_depth_is_consistent_across_frames(all_frames, i, j):
    fi, fj = all_frames[f"frame-{i:06d}"], all_frames[f"frame-{j:06d}"]
    di, dj = fi.load_depth(), fj.load_depth()
    assert di.shape == (480, 640) and di.dtype == np.float32
    assert 0.5 < (di > 0).mean() < 0.95  # the depth camera sees a narrower field than the colour one
    assert di[di > 0].min() > 0.2 and di.max() < 10
    rel, n = _lift_and_compare(fi, di, fj, dj)
    assert n > 50_000
    assert rel < 0.03


def test_registration_is_better_than_raw_depth(all_frames):
    """Registration must matter: raw depth-camera pixels read as colour pixels agree worse across frames."""
    fi, fj = all_frames["frame-000100"], all_frames["frame-000105"]
    registered, _ = _lift_and_compare(fi, fi.load_depth(), fj, fj.load_depth())
    raw_i = read_depth_file(fi.image_path.with_name("frame-000100.depth.png"))
    raw_j = read_depth_file(fj.image_path.with_name("frame-000105.depth.png"))
    raw, _ = _lift_and_compare(fi, raw_i, fj, raw_j)
    assert registered < raw


def test_register_depth_plane():
    """A fronto-parallel plane stays at its depth through a sideways baseline and a focal change."""
    K_d = np.array([[585.0, 0, 32], [0, 585.0, 24], [0, 0, 1]])
    K_c = np.array([[525.0, 0, 32], [0, 525.0, 24], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -0.025
    depth = np.full((48, 64), 2.0, np.float32)
    out = register_depth(depth, K_d, T, K_c, (64, 48))
    valid = out > 0
    assert valid.mean() > 0.7
    np.testing.assert_allclose(out[valid], 2.0, atol=1e-6)
    # the z-buffer keeps the nearer surface where two project onto one pixel
    depth[:, 40:] = 1.0
    out = register_depth(depth, K_d, np.eye(4), K_c, (64, 48), fill="splat")
    assert out[24, 32 + int((40 - 32) * 525 / 585) + 1] == pytest.approx(1.0)


def _fake_scene(seven_scenes, tmp_path, names=("frame-000000", "frame-000001", "frame-000002")):
    root = tmp_path / "scene"
    (root / "frames").mkdir(parents=True)
    (root / "splits" / "a").mkdir(parents=True)
    for f in ("color-intrinsics.txt", "depth-intrinsics.txt", "depth-to-color.txt"):
        shutil.copy(seven_scenes / f, root / f)
    for n in names:
        for ext in ("color.jpg", "pose.txt"):
            shutil.copy(seven_scenes / "frames" / f"{n}.{ext}", root / "frames" / f"{n}.{ext}")
    (root / "splits" / "a" / "mapping.txt").write_text("frame-000000\nframe-000002\n")
    (root / "splits" / "a" / "queries.txt").write_text("frame-000001\n")
    return root


def test_broken_copies_are_named(seven_scenes, tmp_path):
    root = _fake_scene(seven_scenes, tmp_path)
    ds = read_dataset(root, "7scenes", "a")
    assert [f.name for f in ds.mapping] == ["frame-000000", "frame-000002"]
    assert ds.queries[0].load_depth() is None  # no depth files in this copy

    (root / "frames" / "frame-000002.pose.txt").unlink()
    with pytest.raises(DatasetError, match=r"frames/frame-000002.pose.txt is missing"):
        read_dataset(root, "7scenes", "a")

    (root / "frames" / "frame-000002.pose.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"pose of frame-000002 is not a rigid transform"):
        read_dataset(root, "7scenes", "a")

    (root / "frames" / "frame-000002.pose.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(DatasetError, match=r"frames/frame-000002.pose.txt holds a 2x3 matrix, expected 4x4"):
        read_dataset(root, "7scenes", "a")

    (root / "depth-to-color.txt").unlink()
    with pytest.raises(DatasetError, match=r"depth-to-color.txt is missing"):
        read_dataset(root, "7scenes", "a")


def test_unreadable_image_is_named(seven_scenes, tmp_path):
    root = _fake_scene(seven_scenes, tmp_path)
    (root / "frames" / "frame-000001.color.jpg").write_bytes(b"not a jpeg")
    ds = read_dataset(root, "7scenes", "a")
    with pytest.raises(DatasetError, match=r"frame-000001.color.jpg cannot be decoded"):
        ds.queries[0].load_image()


def _measure_fill(seven_scenes, all_frames, fill):
    """Cross-frame agreement, interior holes and time of one fill over 40 pairs 5 and 12 frames apart."""
    K_c = np.loadtxt(seven_scenes / "color-intrinsics.txt")
    K_d = np.loadtxt(seven_scenes / "depth-intrinsics.txt")
    T = np.loadtxt(seven_scenes / "depth-to-color.txt")
    cache, seconds = {}, []

    def registered(name):
        if name not in cache:
            raw = read_depth_file(seven_scenes / "frames" / f"{name}.depth.png")
            t0 = time.perf_counter()
            cache[name] = register_depth(raw, K_d, T, K_c, (640, 480), fill)
            seconds.append(time.perf_counter() - t0)
        return cache[name]

    rel, within, holes = [], [], []
    for i in range(0, 1000, 50):
        for k in (5, 12):
            a, b = all_frames[f"frame-{i:06d}"], all_frames[f"frame-{i + k:06d}"]
            out = depth_agreement(K_c, a.R, a.t, registered(a.name), K_c, b.R, b.t, registered(b.name))
            rel.append(out["median_rel"])
            within.append(out["within_2pct"])
        valid = (registered(f"frame-{i:06d}") > 0).astype(np.float32)
        interior = cv2.blur(valid, (7, 7)) > 0.5
        holes.append(1 - valid[interior].mean())
    return dict(
        median_rel=np.median(rel), within_2pct=np.mean(within), holes=np.mean(holes), ms=1e3 * np.median(seconds)
    )


@pytest.mark.slow
def test_hole_fill_choice(seven_scenes, all_frames):
    """The measurement behind the default fill (docs/COMPONENTS.md, "Formats", 7scenes).
    Run with `pytest -m slow tests/test_readers_7scenes.py -k hole_fill -s` to print the numbers."""
    stats = {fill: _measure_fill(seven_scenes, all_frames, fill) for fill in ("nearest", "splat")}
    for fill, st in stats.items():
        print(fill, {k: round(float(v), 5) for k, v in st.items()})
    assert stats["nearest"]["median_rel"] < 0.01
    assert stats["nearest"]["within_2pct"] >= stats["splat"]["within_2pct"]
    assert stats["splat"]["holes"] < stats["nearest"]["holes"]


def test_official_png_frames_are_read(seven_scenes, tmp_path):
    """The official download ships frame-NNNNNN.color.png: read when no .color.jpg is there."""
    import cv2

    root = _fake_scene(seven_scenes, tmp_path)
    for jpg in (root / "frames").glob("*.color.jpg"):
        cv2.imwrite(str(jpg.with_name(jpg.name.replace(".jpg", ".png"))), cv2.imread(str(jpg)))
        jpg.unlink()
    ds = read_dataset(root, "7scenes", "a")
    assert ds.queries[0].image_path.name == "frame-000001.color.png"
    assert ds.queries[0].load_image().shape == (480, 640, 3)
