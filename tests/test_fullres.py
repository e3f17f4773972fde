"""Photos as cameras take them (issue 21): a large JPEG is reduced inside the decoder with its camera scaled exactly,
the working size follows from what the map stores, and a map from small images localizes large queries (and the other
way round) as well as images of its own size."""

import cv2
import numpy as np
import pytest
from imloc.core.geometry import Camera, pose_errors
from imloc.maps.readers import read_dataset
from imloc.runtime.imagefile import jpeg_reduction
from imloc.runtime.images import read_query
from imloc.runtime.matching import MAX_UPSAMPLING, working_side, working_side_cap
from photo_testdata import write_photo


def _texture(w: int, h: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    small = rng.integers(0, 255, (h // 16, w // 16, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def test_jpeg_reduction_divides_exactly_and_keeps_the_side():
    assert jpeg_reduction(4000, 3000, 768) == 4  # 1000 >= 768; 1/8 would give 500
    assert jpeg_reduction(4000, 3000, 500) == 8
    assert jpeg_reduction(4000, 3000, None) == 1
    assert jpeg_reduction(4000, 3000, 4001) == 1
    assert jpeg_reduction(4002, 3000, 500) == 2  # 4002 is not divisible by 4 or 8


@pytest.mark.parametrize("orientation", [1, 6])
def test_large_jpeg_is_decoded_reduced_with_its_camera(tmp_path, orientation):
    upright = _texture(4000, 3000)
    path = write_photo(tmp_path / "big.jpg", upright, focal_px=3000.0, orientation=orientation)
    full, full_cam = read_query(path)
    assert full.shape == (3000, 4000, 3)
    image, cam = read_query(path, min_side=768)
    assert image.shape == (750, 1000, 3)  # 1/4 in the decoder, as displayed
    assert (cam.width, cam.height) == (1000, 750)
    # exactly the full image's camera scaled by 1/4 with pixel centres at (x + 0.5) / 4 - 0.5
    np.testing.assert_allclose(cam.K, full_cam.scaled(1000, 750).K, atol=1e-9)
    assert cam.K[0, 0] == pytest.approx(750.0)
    # the decoder's reduction is the area average of the full decode, up to JPEG rounding
    ref = cv2.resize(full, (1000, 750), interpolation=cv2.INTER_AREA).astype(np.float32)
    assert np.abs(image.astype(np.float32) - ref).mean() < 2.0


def test_given_camera_is_checked_at_full_size_then_scaled(tmp_path):
    from imloc.core.errors import InputError

    path = write_photo(tmp_path / "big.jpg", _texture(4000, 3000), focal_px=None, orientation=1)
    cam = Camera("PINHOLE", 4000, 3000, (3100.0, 3100.0, 1999.5, 1499.5))
    image, small = read_query(path, cam, min_side=600)
    assert image.shape[1::-1] == (1000, 750)  # 1/8 would give 500 < 600
    assert small.K[0, 0] == pytest.approx(775.0) and small.K[0, 2] == pytest.approx(499.5)
    with pytest.raises(InputError, match="4000x3000"):
        read_query(path, Camera("PINHOLE", 640, 480, (500.0, 500.0, 319.5, 239.5)), min_side=600)


def test_working_side_from_what_the_map_stores():
    assert working_side_cap(560) == 1024 and working_side_cap(420) == 768  # full and micro RGB
    assert working_side(3072, 560) == 1024 and working_side(3072, 420) == 768
    assert working_side(640, 420) == 640  # a photo smaller than the cap is worked at its own size
    assert working_side(640, 640) == 640
    assert working_side_cap(320) == round(320 * MAX_UPSAMPLING / 32) * 32


def test_frame_at_size_decodes_reduced_and_scales_its_camera(tmp_path):
    from imloc.maps.readers.base import Frame

    path = tmp_path / "f.jpg"
    cv2.imwrite(str(path), cv2.cvtColor(_texture(3072, 2048), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cam = Camera("PINHOLE", 3072, 2048, (2759.5, 2764.2, 1520.7, 1006.8))
    frame = Frame("f", path, cam, np.eye(3), np.zeros(3), depth_loader=lambda: np.full((2048, 3072), 5.0, np.float32))
    small = frame.at_size(768)
    assert (small.camera.width, small.camera.height) == (768, 512) and small.file_size == (3072, 2048)
    np.testing.assert_allclose(small.camera.K, cam.scaled(768, 512).K)
    assert small.load_image().shape == (512, 768, 3)
    assert small.load_depth().shape == (512, 768)
    assert frame.at_size(4000) is frame
    assert frame.load_image(min_side=560).shape == (512, 768, 3)  # for the stored RGB: 1/4 in the decoder


# -- mixed resolutions on the synthetic room -------------------------------------------------------------------
# The room rendered at 4x the fixture's 320x240 (same trajectory and field of view): its images are the fixture's
# scene with 16x the pixels, like a camera's photo beside a benchmark-sized copy.
LARGE = (1280, 960)


@pytest.fixture(scope="module")
def large_room(tmp_path_factory):
    from imloc.tools.synthetic import make_synthetic_scene

    work = tmp_path_factory.mktemp("room-large")
    return make_synthetic_scene(work / "scene", seed=0, num_frames=32, size=LARGE, progress=False)


@pytest.fixture(scope="module")
def denser_rooms(tmp_path_factory):
    """(320x240, 1280x960) list files of an 80-frame room: 20 map images, dense enough for triangulated depth."""
    from imloc.tools.synthetic import make_synthetic_scene

    work = tmp_path_factory.mktemp("room-dense")
    return tuple(make_synthetic_scene(work / f"{w}", seed=0, num_frames=80, size=(w, h), progress=False)
                 for w, h in ((320, 240), LARGE))


def _localize_all(loc, queries, as_file=False) -> tuple[np.ndarray, np.ndarray]:
    """(translation errors, inlier counts) of `queries` (failures: inf, 0)."""
    errs, inliers = [], []
    for q in queries:
        res = loc.localize(q.image_path if as_file else q.load_image(), q.camera)
        errs.append(pose_errors(res.R, res.t, q.R, q.t)[0] if res.success else np.inf)
        inliers.append(res.num_inliers if res.success else 0)
    return np.array(errs), np.array(inliers)


def test_large_queries_against_a_map_of_small_images(room, large_room):
    """The room map (320x240 frames) localizes the 1280x960 queries as well as its own 320x240 ones: the query is
    brought to the map's working size, so the pixel thresholds are the same test."""
    from imloc.runtime.localizer import Localizer

    _, map_path, models = room
    loc = Localizer(map_path, models)
    small, large = read_dataset(room[0], "list").queries, read_dataset(large_room, "list").queries
    assert loc.query_side == 320
    e_small, n_small = _localize_all(loc, small)
    e_large, n_large = _localize_all(loc, large, as_file=True)
    ok = np.isfinite(e_small)  # the fixture's 8-image map localizes about half of its queries
    assert ok.sum() >= 3 and np.isfinite(e_large).sum() >= ok.sum() - 1
    both = ok & np.isfinite(e_large)
    assert np.median(e_large[both]) <= 1.5 * np.median(e_small[both]) + 0.005
    assert np.median(n_large[both]) >= 0.7 * np.median(n_small[both])  # not held to a 4x stricter threshold


def test_a_12_mp_jpeg_query_against_a_map_of_small_images(room, tmp_path):
    """A 4000x3000 JPEG (a room query upsampled, saved as a camera would) localizes as its 320x240 original does:
    decoded reduced in the decoder, the pose the same within the resampling's noise."""
    from imloc.runtime.localizer import Localizer

    _, map_path, models = room
    loc = Localizer(map_path, models)
    done = 0
    for q in read_dataset(room[0], "list").queries:
        native = loc.localize(q.load_image(), q.camera)
        if not native.success:
            continue
        big = cv2.resize(q.load_image(), (4000, 3000), interpolation=cv2.INTER_CUBIC)
        path = tmp_path / f"{q.name}.jpg"
        cv2.imwrite(str(path), cv2.cvtColor(big, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        res = loc.localize(path, q.camera.scaled(4000, 3000))
        assert res.success, res.message
        assert pose_errors(res.R, res.t, q.R, q.t)[0] <= 1.5 * pose_errors(native.R, native.t, q.R, q.t)[0] + 0.005
        done += 1
        if done == 2:
            break
    assert done == 2


def test_small_queries_against_a_map_of_large_images(denser_rooms, default_models, tmp_path):
    """A map packed (triangulated depth) from the 1280x960 frames localizes the 320x240 queries as well as a map
    from 320x240 frames does: map building works at a bounded size and records it."""
    from imloc.runtime.localizer import Localizer
    from imloc.runtime.mapfile.reader import open_map
    from imloc.tools.cli import main

    models = default_models
    maps = {}
    for name, listing in zip(("small", "large"), denser_rooms):
        maps[name] = tmp_path / f"{name}.imloc"
        assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--depth", "triangulate",
                     "--models", str(models), "--out", str(maps[name]), "--quiet"]) == 0
    with open_map(maps["large"]) as reader:
        assert reader.meta["created"]["mapping"]["max_image_side"] == 768
        assert tuple(reader.images[0].rgb_size) == (420, 315)
    queries = read_dataset(denser_rooms[0], "list").queries[::2]
    e_small, _ = _localize_all(Localizer(maps["small"], models), queries)
    loc = Localizer(maps["large"], models)
    assert loc.query_side == 768
    e_large, _ = _localize_all(loc, queries)
    assert np.isfinite(e_small).sum() >= 3 and np.isfinite(e_large).sum() >= np.isfinite(e_small).sum() - 1
    both = np.isfinite(e_small) & np.isfinite(e_large)
    assert np.median(e_large[both]) <= 1.5 * np.median(e_small[both]) + 0.005


def test_pack_max_image_side_is_checked(room, capsys):
    from imloc.tools.cli import main

    listing, _, models = room
    for extra, message in ((["--depth", "sensor"], "--max-image-side applies to --depth triangulate or fused"),
                           (["--depth", "triangulate"], "--max-image-side must be at least 32 px, got 16")):
        rc = main(["pack", str(listing), "--format", "list", "--preset", "micro", "--models", str(models),
                   "--max-image-side", "16", *extra, "--out", "/nonexistent/x.imloc", "--quiet"])
        assert rc == 2 and message in capsys.readouterr().err
