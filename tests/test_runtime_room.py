"""The runtime on the synthetic room's small map (no real data): warm-up serves queries of any size, one's own
photo (EXIF intrinsics and orientation) localizes, the localize CLI's exit status, pack's missing-descriptor warning."""

import json

import cv2
import numpy as np
import pytest
from imloc.core.errors import InputError, MapFormatError
from imloc.core.geometry import pose_errors
from imloc.maps.readers import read_dataset
from imloc.runtime.exif import apply_orientation, camera_from_exif, exif_orientation
from imloc.runtime.images import read_image, read_query
from imloc.runtime.localizer import Localizer
from imloc.tools.cli import main
from photo_testdata import write_photo


@pytest.fixture(scope="module")
def dataset(room):
    return read_dataset(room[0], "list")


class CountingExtractor:
    """Wraps the matcher's extractor, counting the images it extracts features from."""

    def __init__(self, model):
        self.model, self.calls = model, 0

    def __call__(self, **feeds):
        self.calls += 1
        return self.model(**feeds)


def test_after_warm_up_no_query_extracts_map_features(room, dataset):
    _, map_path, models = room
    loc = Localizer(map_path, models, {"retrieval": {"topk": 3}, "matching": {"persist_map_features": False}})
    counter = CountingExtractor(loc.matcher.extractor)
    loc.matcher.extractor = counter
    loc.warm_up()
    assert counter.calls == len(loc.names)
    q = dataset.queries[0]
    image = q.load_image()
    assert image.shape[:2] == (240, 320)
    for w, h in ((400, 300), (320, 240), (240, 180)):  # other sizes than the map images' 320x240
        res = loc.localize(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA), q.camera.scaled(w, h))
        assert res.success, (w, h, res.status, res.message)
        assert pose_errors(res.R, res.t, q.R, q.t)[0] < 0.05
    assert counter.calls == len(loc.names) + 3  # one extraction per query: its own


def test_persisted_map_features_serve_a_new_process(room, dataset, tmp_path, monkeypatch):
    """A Localizer's warm-up writes every map image's features to the store; a new Localizer (a fresh process on a
    device) then extracts only its queries, with the same poses; a damaged file is recomputed and rewritten."""
    _, map_path, models = room
    monkeypatch.setenv("IMLOC_FEATURE_CACHE", str(tmp_path / "features"))
    first = Localizer(map_path, models)
    first.warm_up()
    files = sorted((tmp_path / "features").glob("*.npz"))
    assert len(files) == len(first.names)
    q = dataset.queries[0]
    want = first.localize(q.load_image(), q.camera)
    second = Localizer(map_path, models)
    counter = CountingExtractor(second.matcher.extractor)
    second.matcher.extractor = counter
    got = second.localize(q.load_image(), q.camera)
    assert counter.calls == 1  # the query alone
    assert got.status == want.status and np.array_equal(got.R, want.R) and np.array_equal(got.t, want.t)
    data = bytearray(files[0].read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the middle of an array: its digest fails
    files[0].write_bytes(bytes(data))
    third = Localizer(map_path, models)
    counter = CountingExtractor(third.matcher.extractor)
    third.matcher.extractor = counter
    third.warm_up()
    assert counter.calls == 1  # that image alone is extracted again
    assert third.matcher.map_features(0, third.matcher.working_max_size)["descriptors"].shape[1] == 64
    assert np.load(files[0], allow_pickle=False)["_blake2b"].shape == (16,)  # rewritten whole


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_orientation_is_applied_to_queries_and_map_frames(tmp_path, orientation):
    from imloc.maps.readers.base import image_size, read_rgb

    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    rgb = cv2.GaussianBlur(rgb, (7, 7), 2)  # JPEG-friendly
    path = write_photo(tmp_path / "photo.jpg", rgb, focal_px=60.0, orientation=orientation)
    assert exif_orientation(path) == orientation
    query, mapped = read_image(path), read_rgb(path)
    assert query.shape == mapped.shape == rgb.shape and image_size(path) == (64, 48)  # as displayed
    assert np.array_equal(query, mapped)  # one rule on both sides
    assert np.abs(query.astype(int) - rgb).mean() < 4  # upright: JPEG noise only


def test_apply_orientation_matches_pillow(tmp_path):
    from PIL import Image, ImageOps

    raw = np.arange(6 * 4 * 3, dtype=np.uint8).reshape(6, 4, 3)
    for orientation in range(1, 9):
        im = Image.fromarray(raw)
        im.getexif()[0x0112] = orientation
        ref = np.asarray(ImageOps.exif_transpose(im))
        assert np.array_equal(apply_orientation(raw, orientation), ref), orientation


def test_exif_intrinsics(tmp_path):
    rgb = np.full((48, 64, 3), 128, np.uint8)
    cam = camera_from_exif(write_photo(tmp_path / "a.jpg", rgb, focal_px=70.0, orientation=6), 48, 64)
    assert cam.width == 48 and cam.height == 64
    np.testing.assert_allclose(cam.params, (70.0, 70.0, 23.5, 31.5))
    # 35 mm equivalent: compares diagonals (43.27 mm full frame)
    cam = camera_from_exif(write_photo(tmp_path / "b.jpg", rgb, None, 1, focal_35mm=28), 64, 48)
    np.testing.assert_allclose(cam.params[0], 28 * 80 / np.hypot(36, 24))
    with pytest.raises(InputError, match=r"no intrinsics.*FocalLengthIn35mmFilm.*--queries"):
        read_query(write_photo(tmp_path / "c.jpg", rgb, None, 1))


def test_own_rotated_photo_localizes_from_the_cli(room, dataset, tmp_path, capsys):
    """A query frame as a phone would store it (rotated pixels + orientation tag, EXIF focal length): upright
    and with the right intrinsics, it localizes; a photo without focal tags is bad input (exit status 1)."""
    _, map_path, models = room
    q = dataset.queries[1]
    photo = write_photo(tmp_path / "own.jpg", q.load_image(), q.camera.params[0], orientation=6)
    no_focal = write_photo(tmp_path / "nofocal.jpg", q.load_image(), None)
    base = ["localize", "--map", str(map_path), "--models", str(models), "--quiet"]
    out = tmp_path / "r.txt"
    assert main([*base, str(photo), "--out", str(out)]) == 0
    status = json.loads((tmp_path / "r.txt.json").read_text())
    res = status["queries"][str(photo)]
    assert res["status"] == "ok" and status["summary"]["num_invalid_input"] == 0
    assert pose_errors(np.array(res["R"]), np.array(res["t"]), q.R, q.t)[0] < 0.05
    capsys.readouterr()
    # without --out the results go to stdout alone; the missing and focal-less photos are reported on stderr
    (tmp_path / "empty.jpg").write_bytes(b"")
    rc = main([*base, str(photo), str(no_focal), str(tmp_path / "missing.jpg"), str(tmp_path / "empty.jpg"),
               "--warm-up"])
    captured = capsys.readouterr()
    assert rc == 1
    assert captured.out.split()[0] == str(photo) and len(captured.out.splitlines()) == 1
    assert "nofocal.jpg: no intrinsics" in captured.err and "not found" in captured.err
    assert "empty file" in captured.err
    assert "localized 1/4 queries (0 read but not localized, 3 invalid input)" in captured.err
    # too large (here: a pixel limit below the photo's 320x240) is bad input too
    assert main([*base, str(photo), "--config", '{"image": {"max_pixels": 50000}}']) == 1
    assert "above the limit" in capsys.readouterr().err


def test_not_localized_is_a_normal_outcome(room, tmp_path, capsys):
    """Read but not localized (here: an image of nothing) is counted, not an error: exit status 0."""
    _, map_path, models = room
    blank = write_photo(tmp_path / "blank.jpg", np.full((240, 320, 3), 90, np.uint8), 250.0, orientation=1)
    rc = main(["localize", "--map", str(map_path), "--models", str(models), str(blank), "--out",
               str(tmp_path / "r.txt"), "--quiet"])
    assert rc == 0
    assert "localized 0/1 queries (1 read but not localized, 0 invalid input)" in capsys.readouterr().out


def test_paths_are_photos_or_one_dataset(room, tmp_path, capsys):
    listing, map_path, models = room
    base = ["localize", "--map", str(map_path), "--models", str(models), "--quiet"]
    # a dataset given as a list file (not a folder) is still a dataset
    assert main([*base, str(listing), "--format", "list", "--limit", "2", "--out", str(tmp_path / "r.txt")]) == 0
    assert "localized 2/2 queries" in capsys.readouterr().out
    assert main([*base, str(tmp_path / "a.jpg"), "--split", "s25"]) == 2  # dataset options: a.jpg is no dataset
    assert main([*base, str(tmp_path / "a.jpg"), str(tmp_path)]) == 2  # a folder among image files
    assert "give one dataset" in capsys.readouterr().err


def test_pack_without_models_warns_and_localize_names_describe(room, tmp_path, capsys):
    listing, _, models = room
    out = tmp_path / "bare.imloc"
    assert main(["pack", str(listing), "--format", "list", "--preset", "nano", "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "no retrieval descriptors" in err and f"imloc describe {out} --models" in err
    with pytest.raises(MapFormatError, match=r"no retrieval descriptors; add them with `imloc describe"):
        Localizer(out, models)
    assert main(["describe", str(out), "--models", str(models)]) == 0
    Localizer(out, models)


def test_export_without_names_is_what_the_defaults_use(room, dataset, tmp_path):
    """`imloc export` with no MODEL exports the default set; a folder holding only it packs and localizes."""
    import shutil

    from imloc.runtime.manifest import read_manifest, update_manifest
    from imloc.tools.cmd_export import default_models

    listing, _, models = room
    names = default_models()
    # xfeat: queries and map building; disk + lightglue: map building's fallback matcher (mapping.fallback)
    assert names == ["xfeat", "disk", "lightglue", "xfeat_gem_pyr"]
    full = read_manifest(models)["models"]
    subset = tmp_path / "models"
    subset.mkdir()
    for name in names:
        shutil.copy(models / full[name]["file"], subset / full[name]["file"])
    update_manifest(subset, {n: full[n] for n in names})
    out = tmp_path / "m.imloc"
    assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--models", str(subset),
                 "--out", str(out), "--quiet"]) == 0
    loc, ref = Localizer(out, subset), Localizer(out, models)
    assert [loc.matcher.extractor.name, loc.retrieval_model] == ["xfeat", "xfeat_gem_pyr"]
    # the default set alone gives exactly what the full models folder gives on the same map
    results = [(loc.localize(q.load_image(), q.camera), ref.localize(q.load_image(), q.camera))
               for q in dataset.queries]
    assert sum(a.success for a, _ in results) >= len(results) // 2
    for a, b in results:
        assert a.status == b.status and a.num_inliers == b.num_inliers
        assert a.R is None or (np.allclose(a.R, b.R) and np.allclose(a.t, b.t))


def test_cold_start_is_timed_in_a_fresh_process(room, dataset):
    from imloc.tools.bench_runtime import measure_cold_start

    _, map_path, models = room
    q = dataset.queries[0]
    cold = measure_cold_start(map_path, models, {"retrieval": {"topk": 3}}, q.image_path, q.camera)
    assert cold["first_status"] == "ok"
    assert all(cold[k] > 0 for k in ("import_s", "sessions_s", "first_pose_s"))
    assert cold["process_s"] >= cold["total_s"] >= cold["import_s"] + cold["sessions_s"] + cold["first_pose_s"] - 1e-6
