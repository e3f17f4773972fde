"""The synthetic room: exact depth (checked by reprojection between views), determinism, sane content."""

import numpy as np
import pytest
from imloc.core.geometry import Camera, camera_center
from imloc.tools import synthetic

SMALL = {"texels_per_metre": 150}  # coarser textures: the geometry checks do not need detail
TINY = {"texels_per_metre": 60, "num_boxes": 2}  # for checks that build several scenes
CAMERA = Camera("PINHOLE", 320, 240, (250.0, 250.0, 159.5, 119.5))


@pytest.fixture(scope="module")
def scene():
    return synthetic.build_scene(seed=3, conf=SMALL)


def _backproject(depth, K, R, t, xy):
    d = depth[xy[:, 1], xy[:, 0]]  # integer pixel centres
    rays = np.linalg.inv(K) @ np.c_[xy, np.ones(len(xy))].T
    return (R.T @ (rays * d - t[:, None])).T, d


def _project(X, K, R, t):
    x = K @ (R @ X.T + t[:, None])
    return (x[:2] / x[2]).T, x[2]


def _bilinear(img, xy):
    x0 = np.floor(xy[:, 0]).astype(int)
    y0 = np.floor(xy[:, 1]).astype(int)
    ax, ay = xy[:, 0] - x0, xy[:, 1] - y0
    if img.ndim == 2:
        img = img[..., None]
    ax, ay = ax[:, None], ay[:, None]
    v = (
        img[y0, x0] * (1 - ax) * (1 - ay)
        + img[y0, x0 + 1] * ax * (1 - ay)
        + img[y0 + 1, x0] * (1 - ax) * ay
        + img[y0 + 1, x0 + 1] * ax * ay
    )
    return v.squeeze(-1) if v.shape[-1] == 1 else v


def test_depth_is_z_depth_of_the_wall(scene):
    """Facing the wall x = +3 m squarely from x = 1, every pixel that sees the bare wall has depth 2 m."""
    bare = synthetic.build_scene(seed=3, conf={**TINY, "num_boxes": 0})
    R = synthetic.look_rotation(np.array([1.0, 0.0, 0.0]))
    t = -R @ np.array([1.0, 0.0, 1.5])
    _, depth = synthetic.render(bare, R, t, CAMERA)
    # The wall fills the view (the frustum reaches z = 1.5 -/+ 0.96 m and y = -/+ 1.28 m at 2 m distance).
    np.testing.assert_allclose(depth, 2.0, rtol=0, atol=1e-5)


def test_depth_reprojects_exactly_between_views(scene):
    """Lift every pixel of view A through its depth, project into view B, read B's depth there:
    the surface point it gives projects back onto the A pixel within 0.5 px."""
    poses = synthetic.trajectory(80, seed=3)
    (Ra, ta), (Rb, tb) = poses[0], poses[2]
    assert np.linalg.norm(camera_center(Ra, ta) - camera_center(Rb, tb)) > 0.05  # a real baseline
    rgb_a, depth_a = synthetic.render(scene, Ra, ta, CAMERA)
    rgb_b, depth_b = synthetic.render(scene, Rb, tb, CAMERA)
    K = CAMERA.K
    ys, xs = np.mgrid[0:240:3, 0:320:3]
    xy_a = np.c_[xs.ravel(), ys.ravel()]
    X, d = _backproject(depth_a, K, Ra, ta, xy_a)
    assert np.all(d > 0.25)  # closed room: every pixel sees a surface
    xy_b, z_b = _project(X, K, Rb, tb)
    inside = (xy_b[:, 0] >= 0) & (xy_b[:, 0] < 319) & (xy_b[:, 1] >= 0) & (xy_b[:, 1] < 239) & (z_b > 0)
    assert inside.mean() > 0.6
    xy_b, z_b, xy_a, X = xy_b[inside], z_b[inside], xy_a[inside], X[inside]
    # Inverse depth is affine in pixels on a plane, so its bilinear lookup is exact away from edges.
    inv_b = _bilinear(1.0 / depth_b, xy_b)
    visible = np.abs(1.0 / inv_b - z_b) < 0.05 * z_b  # occluded in B or on an edge otherwise
    assert visible.mean() > 0.9
    rays_b = np.linalg.inv(K) @ np.c_[xy_b, np.ones(len(xy_b))].T
    Y = (Rb.T @ (rays_b / inv_b - tb[:, None])).T
    xy_back, _ = _project(Y, K, Ra, ta)
    err = np.linalg.norm(xy_back - xy_a, axis=1)[visible]
    assert np.quantile(err, 0.99) < 0.5, np.quantile(err, [0.5, 0.9, 0.99])
    assert np.median(err) < 0.01
    # The texture moves with the surface: colours agree at corresponding points (this fails if the
    # colour pass and the depth pass disagreed about the geometry).
    col_a = rgb_a[xy_a[visible, 1], xy_a[visible, 0]].astype(np.float32)
    col_b = _bilinear(rgb_b.astype(np.float32), xy_b[visible])
    same = np.abs(col_a - col_b).mean()
    shuffled = np.abs(col_a - np.roll(col_b, 97, axis=0)).mean()
    assert same < 0.25 * shuffled, (same, shuffled)


def test_deterministic_and_seed_dependent():
    R, t = synthetic.trajectory(12, seed=3)[5]
    a = synthetic.render(synthetic.build_scene(seed=3, conf=TINY), R, t, CAMERA)
    b = synthetic.render(synthetic.build_scene(seed=3, conf=TINY), R, t, CAMERA)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    other = synthetic.render(synthetic.build_scene(seed=4, conf=TINY), R, t, CAMERA)
    assert np.abs(other[0].astype(int) - a[0]).mean() > 20
    poses = synthetic.trajectory(12, seed=3)
    for (R1, t1), (R2, t2) in zip(poses, synthetic.trajectory(12, seed=3)):
        np.testing.assert_array_equal(R1, R2)
        np.testing.assert_array_equal(t1, t2)


def test_trajectory_is_smooth_handheld_loop():
    poses = synthetic.trajectory(120, seed=0)
    centres = np.array([camera_center(R, t) for R, t in poses])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert 0.005 < steps.min() and steps.max() < 0.12  # a walk, no jumps
    angles = [np.degrees(np.arccos(np.clip((np.trace(R2 @ R1.T) - 1) / 2, -1, 1)))
              for (R1, _), (R2, _) in zip(poses, poses[1:])]
    assert max(angles) < 6.0  # at most 2 x the mean yaw rate of one loop
    for R, _ in poses:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
    sx, sy, sz = synthetic.default_conf["room_size"]
    assert np.all(np.abs(centres[:, 0]) < sx / 2 - 1.0) and np.all(np.abs(centres[:, 1]) < sy / 2 - 1.0)


def test_image_is_textured_and_antialiased(scene):
    R, t = synthetic.trajectory(12, seed=3)[0]
    rgb, depth = synthetic.render(scene, R, t, CAMERA)
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
    assert depth.shape == (240, 320) and depth.dtype == np.float32
    assert rgb.std() > 30  # rich texture, not flat colour
    # Supersampling leaves intermediate values at edges: many distinct grey levels.
    assert len(np.unique(rgb[..., 1])) > 150
    assert 0.25 < depth.min() and depth.max() < 128.0


def test_bad_arguments(tmp_path):
    from imloc.core.errors import InputError

    with pytest.raises(InputError, match="too small"):
        synthetic.make_synthetic_scene(tmp_path, num_frames=2)
    with pytest.raises(InputError, match="distortion"):
        synthetic.render(None, np.eye(3), np.zeros(3), Camera("SIMPLE_RADIAL", 32, 32, (30.0, 16.0, 16.0, 0.1)))


def test_list_dataset_round_trip(tmp_path):
    """The folder reads back through the `list` reader with the rendered poses, camera and exact depth."""
    from imloc.maps.readers import read_dataset

    conf = TINY
    path = synthetic.make_synthetic_scene(tmp_path / "s", seed=5, num_frames=12, size=(160, 120), conf=conf,
                                          progress=False)
    data = read_dataset(path, "list")
    assert [f.name for f in data.mapping] == ["frame-0000", "frame-0004", "frame-0008"]
    assert [f.name for f in data.queries] == ["frame-0002", "frame-0006", "frame-0010"]
    scene = synthetic.build_scene(seed=5, conf=conf)
    poses = synthetic.trajectory(12, seed=5, room_size=scene.room_size)
    for frame in data.mapping + data.queries:
        R, t = poses[int(frame.name.split("-")[1])]
        np.testing.assert_allclose(frame.R, R, atol=1e-9)
        np.testing.assert_allclose(frame.t, t, atol=1e-9)
    frame = data.queries[1]
    assert frame.camera.width == 160 and frame.camera.K[0, 0] == 125.0
    rgb, depth = synthetic.render(scene, frame.R, frame.t, frame.camera)
    np.testing.assert_allclose(frame.load_depth(), depth, rtol=0, atol=1e-6)
    assert np.abs(frame.load_image().astype(int) - rgb).max() <= 1  # lossless PNG, up to pose rounding
    stamp = (tmp_path / "s" / "synthetic.json").stat().st_mtime_ns
    assert synthetic.make_synthetic_scene(tmp_path / "s", seed=5, num_frames=12, size=(160, 120), conf=conf,
                                          progress=False) == path
    assert (tmp_path / "s" / "synthetic.json").stat().st_mtime_ns == stamp  # cached, not rendered again


def test_imloc_pack_reads_the_folder(tmp_path):
    from imloc.runtime.mapfile.reader import open_map
    from imloc.tools.cli import main

    path = synthetic.make_synthetic_scene(tmp_path / "s", seed=1, num_frames=8, size=(160, 120), conf=TINY,
                                          progress=False)
    out = tmp_path / "micro.imloc"
    assert main(["pack", str(path), "--format", "list", "--preset", "micro", "--out", str(out), "--quiet"]) == 0
    with open_map(out) as reader:
        assert [im.name for im in reader.images] == ["frame-0000", "frame-0004"]
        assert reader.depth(0).max() > 0.25
