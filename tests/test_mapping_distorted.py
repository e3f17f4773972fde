"""Maps from distorted cameras: the synthetic room seen through OPENCV and SIMPLE_RADIAL lenses (exact poses and
depth), undistorted once by `imloc pack` for sensor, triangulated and fused depth, recorded in the map, and
distorted queries localized against it as accurately as against the same set undistorted beforehand."""

import dataclasses

import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, pose_errors
from imloc.maps.codecs import resize_depth
from imloc.maps.readers import read_dataset
from imloc.maps.readers.base import Frame
from imloc.maps.readers.listfile import write_list
from imloc.maps.readers.undistort import undistort_dataset, undistort_frame
from imloc.runtime.mapfile.reader import open_map
from imloc.tools import synthetic
from imloc.tools.cli import main

SIZE = (320, 240)
LENSES = {  # a barrel OPENCV lens (a phone's wide camera) and a pincushion SIMPLE_RADIAL one (black map corners)
    "OPENCV": (-0.2, 0.05, 0.001, -0.0005),
    "SIMPLE_RADIAL": (0.08,),
}


@dataclasses.dataclass
class _ArrayFrame(Frame):
    image: np.ndarray | None = None

    def load_image(self, min_side=None) -> np.ndarray:
        return self.image


@pytest.fixture(scope="module")
def pinhole_list(tmp_path_factory):
    """40 trajectory frames at 320x240 over a quarter of the room's loop: 10 mapping images, 10 queries."""
    return synthetic.make_synthetic_scene(tmp_path_factory.mktemp("room"), seed=0, num_frames=40, size=SIZE,
                                          conf={"frames_per_loop": 160}, progress=False)


@pytest.fixture(scope="module")
def lens_lists(pinhole_list, tmp_path_factory):
    """{model: (distorted list, the same set undistorted beforehand as a PINHOLE list)}."""
    out = {}
    for model, coefficients in LENSES.items():
        root = tmp_path_factory.mktemp(model.lower())
        distorted = synthetic.make_distorted_scene(pinhole_list, root / "distorted", model, coefficients)
        before = write_list(undistort_dataset(read_dataset(distorted, "list")), root / "undistorted")
        out[model] = distorted, before
    return out


def test_lens_views_undistort_back_to_the_pinhole_render():
    """Distorting a render (inverse map) and undistorting it (forward map) gives the render of the lens's own
    pinhole: the two remaps and the camera conventions agree."""
    scene = synthetic.build_scene(seed=0)
    R, t = synthetic.trajectory(160, seed=0, room_size=scene.room_size)[8]
    pin = Camera("PINHOLE", *SIZE, (250.0, 250.0, 159.5, 119.5))
    rgb, depth = synthetic.render(scene, R, t, pin)
    for model, coefficients in LENSES.items():
        lens = synthetic.lens_camera(pin, model, coefficients)
        d_rgb, d_depth = synthetic.distort_views(rgb, depth, pin, lens)
        assert (d_depth > 0).mean() > 0.99  # the lens's image lies inside the pinhole's view
        back = undistort_frame(_ArrayFrame("f", None, lens, R, t, lambda d=d_depth: d, image=d_rgb))
        assert back.camera.model == "PINHOLE" and np.allclose(back.camera.K, lens.K)
        truth_rgb, truth = synthetic.render(scene, R, t, back.camera)
        got = back.load_depth()
        both = (got > 0) & (truth > 0)
        rel = np.abs(got[both] / truth[both] - 1)
        assert both.mean() > 0.8 and np.median(rel) < 2e-3 and np.mean(rel < 0.01) > 0.97
        diff = np.abs(back.load_image().astype(float) - truth_rgb)[both]
        assert np.median(diff) < 4  # two bilinear resamplings (measured 2-3; 5-11 without undistorting)


def test_undistorted_frame_takes_a_replaced_depth():
    """Depth estimates are attached with dataclasses.replace(frame, depth_loader=...): an undistorted frame must
    return them, not its source's depth."""
    lens = Camera("SIMPLE_RADIAL", 32, 24, (30.0, 15.5, 11.5, 0.1))
    frame = undistort_frame(Frame("f", None, lens, np.eye(3), np.zeros(3), lambda: np.ones((24, 32), np.float32)))
    assert frame.load_depth()[12, 16] == 1.0
    estimate = np.full((24, 32), 2.0, np.float32)
    assert dataclasses.replace(frame, depth_loader=lambda: estimate).load_depth() is estimate
    assert undistort_frame(Frame("g", None, lens, np.eye(3), np.zeros(3))).load_depth() is None


def test_builder_refuses_distorted_cameras():
    from imloc.maps.builder import encode_arrays
    from imloc.maps.presets import preset

    lens = Camera("OPENCV", 32, 24, (30.0, 30.0, 15.5, 11.5, -0.1, 0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="has distortion") as e:
        encode_arrays("f", lens, np.eye(3), np.zeros(3), np.zeros((24, 32, 3), np.uint8), None, preset("micro"))
    assert "\n" not in str(e.value)


def test_pack_sensor_depth_records_undistortion(lens_lists, tmp_path):
    distorted, before = lens_lists["SIMPLE_RADIAL"]
    out = tmp_path / "sensor.imloc"
    assert main(["pack", str(distorted), "--format", "list", "--preset", "micro", "--out", str(out), "--quiet"]) == 0
    truth = read_dataset(before, "list").mapping
    with open_map(out) as m:
        rec = m.meta["created"]["undistorted"]
        assert rec["frames"] == 10 and rec["from"] == {"SIMPLE_RADIAL": 10} and rec["cameras_not_listed"] == 0
        assert rec["cameras"][0]["camera"]["model"] == "SIMPLE_RADIAL" and rec["cameras"][0]["frames"] == 10
        assert {im.camera.model for im in m.images} == {"PINHOLE"}
        i = m.index(truth[4].name)
        stored = m.depth(i)
        expect = resize_depth(truth[4].load_depth(), stored.shape[1], stored.shape[0])
        ok = expect > 0
        assert ok.mean() > 0.9 and (stored[~ok] == 0).all()
        np.testing.assert_allclose(stored[ok], expect[ok], rtol=0.015)  # 8-bit log depth


def test_pack_pinhole_dataset_records_nothing(pinhole_list, tmp_path):
    out = tmp_path / "pinhole.imloc"
    assert main(["pack", str(pinhole_list), "--format", "list", "--preset", "nano", "--out", str(out), "--quiet"]) == 0
    with open_map(out) as m:
        assert "undistorted" not in m.meta["created"]


def test_unsupported_camera_model_is_a_one_line_error(pinhole_list, tmp_path, capsys):
    lines = pinhole_list.read_text().splitlines()
    first = next(k for k, line in enumerate(lines) if line.startswith("mapping"))
    fields = lines[first].split()
    fields[3:10] = ["OPENCV_FISHEYE", "320", "240", "250", "250", "159.5", "119.5", "0.1", "0", "0", "0"]
    lines[first] = " ".join(fields)
    bad = pinhole_list.parent / "fisheye.list"
    bad.write_text("\n".join(lines) + "\n")
    rc = main(["pack", str(bad), "--format", "list", "--preset", "nano", "--out", str(tmp_path / "x.imloc"),
               "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert "OPENCV_FISHEYE" in err and "SIMPLE_RADIAL" in err and "OPENCV" in err


def test_query_undistortion_inverts_the_lens_exactly():
    """The localizer's point undistortion meets the map's exact remap: converged, also in strong corners (OpenCV's
    default 5 iterations leave 0.4 px there) and for a query the localizer downscales first."""
    import cv2
    from imloc.runtime.images import resize_with_camera

    cam = Camera("OPENCV", 640, 480, (500.0, 500.0, 319.5, 239.5, -0.25, 0.05, 0.001, -0.001))
    rng = np.random.default_rng(0)
    rays = np.c_[rng.uniform(-0.75, 0.75, (200, 2)), np.ones(200)]
    xy = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)[0].reshape(-1, 2)
    und = cam.undistort_points(xy)
    np.testing.assert_allclose(und, rays[:, :2] * 500.0 + [319.5, 239.5], atol=1e-6)
    _, small = resize_with_camera(np.zeros((480, 640, 3), np.uint8), cam, 320, 240)
    scale = 0.5
    assert small.model == "OPENCV" and small.distortion == cam.distortion
    und_small = small.undistort_points((xy + 0.5) * scale - 0.5)
    np.testing.assert_allclose(und_small, (und + 0.5) * scale - 0.5, atol=1e-6)


def _localize(map_path, models_dir, list_path) -> np.ndarray:
    from imloc.runtime.localizer import Localizer

    loc = Localizer(map_path, models_dir, {"retrieval": {"topk": 5}})
    errors = []
    for q in read_dataset(list_path, "list").queries:
        r = loc.localize(q.load_image(), q.camera)
        errors.append(pose_errors(r.R, r.t, q.R, q.t) if r.success else (np.inf, np.inf))
    return np.array(errors)


@pytest.mark.parametrize("model", list(LENSES))
def test_triangulated_and_fused_maps_from_distorted_cameras(model, lens_lists, models_dir, tmp_path):
    from imloc.tools.bench_accuracy import reuse_depth_work

    distorted, before = lens_lists[model]
    maps = {}
    for tag, source, depth in (("distorted", distorted, "triangulate"), ("before", before, "triangulate"),
                               ("fused", distorted, "fused")):
        maps[tag] = tmp_path / f"{tag}.imloc"
        if tag == "fused":  # the same triangulation as the distorted map: its cached per-image estimates
            reuse_depth_work(maps["distorted"], maps[tag])
        rc = main(["pack", str(source), "--format", "list", "--preset", "full", "--depth", depth, "--models",
                   str(models_dir), "--out", str(maps[tag]), "--quiet", "--workers", "1", "--keep-cache"])
        assert rc == 0
    truth = read_dataset(before, "list").mapping[5]  # undistorted exact depth (the lens's sensor depth, remapped)
    exact = truth.load_depth()
    for tag in ("distorted", "fused"):
        with open_map(maps[tag]) as m:
            rec = m.meta["created"]["undistorted"]
            assert rec["frames"] == 10 and rec["from"] == {model: 10}
            assert m.meta["created"]["depth"] == ("triangulate" if tag == "distorted" else "fused")
            i = m.index(truth.name)
            assert m.images[i].camera == truth.camera  # the pinhole the map stores
            est = m.depth(i)
            ref = resize_depth(exact, est.shape[1], est.shape[0])
            both = (est > 0) & (ref > 0)
            rel = np.abs(est[both] / ref[both] - 1)
            completeness = both.sum() / (ref > 0).sum()
            print(f"{model} {tag}: depth median rel err {np.median(rel):.4f}, completeness {completeness:.2f}")
            assert np.median(rel) < 0.04  # measured 2.6-2.8 % (XFeat at 320x240; 1-1.8 % at 640x480)
            assert completeness > (0.3 if tag == "distorted" else 0.95)  # fused: sensor depth fills the holes
    with open_map(maps["before"]) as b, open_map(maps["distorted"]) as m:
        assert "undistorted" not in b.meta["created"]
        for i in range(m.num_images):  # undistorting in pack is undistorting beforehand: the same map content
            assert m.images[i].camera == b.images[i].camera
            np.testing.assert_array_equal(m.rgb(i), b.rgb(i))
            np.testing.assert_array_equal(m.depth(i), b.depth(i))

    err = {tag: _localize(maps[tag], models_dir, distorted if tag != "before" else before) for tag in maps}
    for tag, e in err.items():
        print(f"{model} {tag}: median {np.median(e[:, 0]) * 100:.2f} cm / {np.median(e[:, 1]):.3f} deg, "
              f"{np.isfinite(e[:, 0]).sum()}/{len(e)} localized")
    # Measured (320x240, 10 queries): distorted queries vs map 0.4-1.0 cm, the set undistorted beforehand 0.5-0.7 cm
    # in a room of 6 x 5 m; the bound leaves room for the 10-query median's noise.
    ref_t, ref_r = np.median(err["before"][:, 0]), np.median(err["before"][:, 1])
    for tag in ("distorted", "fused"):
        e = err[tag]
        assert np.isfinite(e[:, 0]).sum() >= 8
        assert np.median(e[:, 0]) < max(2.0 * ref_t, 0.01) and np.median(e[:, 1]) < max(2.0 * ref_r, 0.2)
