"""End to end on real data: 7-Scenes s25 micro map (sensor depth), the exported small models, the
product's own retrieval and matcher; 5 queries spread over the trajectory. Also: the CLI, several
threads sharing one Localizer, and the clear errors for bad maps, models and queries."""

import shutil
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from imloc.core.errors import ImlocError, InputError, MapFormatError, ModelError
from imloc.core.geometry import Camera, pose_errors
from imloc.maps.readers import read_dataset

QUERY_INDICES = (2, 10, 18, 26, 34)  # of the 40 s25 queries


@pytest.fixture(scope="module")
def s25(seven_scenes):
    return read_dataset(seven_scenes, "7scenes", "s25")


@pytest.fixture(scope="module")
def micro_map(tmp_path_factory, seven_scenes, models_dir):
    from imloc.tools.cli import main

    out = tmp_path_factory.mktemp("runtime_e2e") / "s25-micro.imloc"
    rc = main(["pack", str(seven_scenes), "--format", "7scenes", "--split", "s25", "--preset", "micro",
               "--depth", "sensor", "--out", str(out), "--models", str(models_dir), "--quiet"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def localizer(micro_map, models_dir):
    from imloc.runtime.localizer import Localizer

    return Localizer(micro_map, models_dir, {"retrieval": {"topk": 5}})


@pytest.fixture(scope="module")
def first_pass(localizer, s25):
    queries = [s25.queries[i] for i in QUERY_INDICES]
    return queries, [localizer.localize(q.load_image(), q.camera) for q in queries]


def test_localizes_real_queries(first_pass):
    queries, results = first_pass
    errors = [pose_errors(r.R, r.t, q.R, q.t) if r.success else (np.inf, np.inf) for q, r in zip(queries, results)]
    ok = [r.success for r in results]
    assert sum(ok) >= 4, [(r.status, r.message) for r in results]
    assert np.median([e[0] for e in errors]) < 0.10
    assert np.median([e[1] for e in errors]) < 5.0
    for r in results:
        assert set(r.times) == {"retrieval", "decode", "matching", "lifting", "ransac", "total"}
        assert len(r.retrieved) == 5 and r.num_correspondences == sum(r.correspondences_per_image.values())
        assert r.num_inliers <= r.num_correspondences


def test_threads_share_one_localizer(localizer, first_pass):
    queries, results = first_pass
    jobs = [0, 1, 2, 0, 1, 2]
    with ThreadPoolExecutor(3) as pool:
        again = list(pool.map(lambda k: localizer.localize(queries[k].load_image(), queries[k].camera), jobs))
    for k, r in zip(jobs, again):  # seeded and deterministic: the same answer as alone
        assert r.status == results[k].status
        if r.R is not None:
            np.testing.assert_allclose(r.R, results[k].R, atol=1e-9)
            np.testing.assert_allclose(r.t, results[k].t, atol=1e-9)


def test_prior_restricts_retrieval(localizer, s25):
    from imloc.runtime.result import Prior

    q = s25.queries[QUERY_INDICES[1]]
    center = -q.R.T @ q.t
    far = localizer.localize(q.load_image(), q.camera, prior=Prior(tuple(center + 100.0), 1.0))
    assert far.status == "no_retrieval_match" and far.R is None
    near = localizer.localize(q.load_image(), q.camera, prior=Prior(tuple(center), 0.3))
    names = [n for n, _ in near.retrieved]
    cams = {im.name: -im.R.T @ im.t for im in localizer.reader.images}
    assert names and all(np.linalg.norm(cams[n] - center) <= 0.3 for n in names)


def test_bad_queries(localizer, first_pass, tmp_path):
    q, plain = first_pass[0][0], first_pass[1][0]
    image = q.load_image()
    with pytest.raises(InputError, match="too small"):
        localizer.localize(np.zeros((1, 1, 3), np.uint8), q.camera)
    with pytest.raises(InputError, match="640x480 but the image is 320x240"):
        localizer.localize(image[::2, ::2], q.camera)
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    with pytest.raises(InputError, match="cannot decode"):
        localizer.localize(tmp_path / "broken.jpg", q.camera)
    with pytest.raises(InputError, match="camera must be"):
        localizer.localize(image, "525 320 240")
    gray = localizer.localize(image.mean(axis=2).astype(np.uint8), q.camera)  # handled, not an error
    deep = localizer.localize(image.astype(np.uint16) * 257, q.camera)
    assert deep.status == plain.status
    assert gray.status in ("ok", "low_inlier_support", "no_consensus", "too_few_matches")


def test_bad_maps_and_models(micro_map, models_dir, tmp_path):
    from imloc.maps.writer import MapWriter
    from imloc.runtime.localizer import Localizer
    from imloc.runtime.mapfile.reader import open_map

    with pytest.raises(MapFormatError, match="no descriptors for retrieval model 'netvlad'"):
        Localizer(micro_map, models_dir, {"retrieval": {"model": "netvlad"}})
    bare = tmp_path / "bare.imloc"
    shutil.copy(micro_map, bare)
    with open_map(bare) as reader:
        sets = list(reader.descriptor_sets)
    editor = MapWriter.edit(bare)
    for name in sets:
        editor.remove_descriptor_set(name)
    editor.commit()
    with pytest.raises(MapFormatError, match="descriptors"):
        Localizer(bare, models_dir)
    broken = tmp_path / "models"
    shutil.copytree(models_dir, broken)
    victim = next(p for p in sorted(broken.glob("*.onnx")) if "xfeat" in p.name)
    victim.write_bytes(victim.read_bytes()[:1000])
    with pytest.raises(ModelError):
        Localizer(micro_map, broken)
    with pytest.raises(InputError, match="unknown option"):
        Localizer(micro_map, models_dir, {"retrieval": {"k": 5}})
    with pytest.raises(ImlocError, match="unknown matcher"):
        Localizer(micro_map, models_dir, {"matcher": "sift"})


def test_cli_localize_and_eval(micro_map, models_dir, seven_scenes, tmp_path, capsys):
    import json

    from imloc.tools.cli import main
    from imloc.tools.evaluation.results import read_results, write_query_list

    out = tmp_path / "results.txt"
    rc = main(["localize", str(seven_scenes), "--format", "7scenes", "--split", "s25", "--map", str(micro_map),
               "--models", str(models_dir), "--out", str(out), "--topk", "3", "--limit", "2", "--workers", "2",
               "--quiet"])
    assert rc == 0
    status = json.loads((tmp_path / "results.txt.json").read_text())
    assert len(status["queries"]) == 2 and status["summary"]["num_queries"] == 2
    assert len(read_results(out)) == status["summary"]["num_localized"]
    # hloc query list, images relative to PATH; one bad camera line and a missing image are reported
    listing = tmp_path / "queries.txt"
    write_query_list(listing, [("frames/frame-000012.color.jpg", Camera("PINHOLE", 640, 480, (525, 525, 319.5, 239.5))),
                               ("frames/missing.jpg", Camera("PINHOLE", 640, 480, (525, 525, 319.5, 239.5)))])
    rc = main(["localize", str(seven_scenes), "--queries", str(listing), "--map", str(micro_map),
               "--models", str(models_dir), "--out", str(tmp_path / "r2.txt"), "--topk", "3", "--quiet"])
    assert rc == 1  # a query image that cannot be read is bad input: non-zero, the others still localized
    status = json.loads((tmp_path / "r2.txt.json").read_text())
    assert status["queries"]["frames/missing.jpg"]["status"] == "invalid_input"
    assert status["summary"]["num_invalid_input"] == 1 and "missing.jpg" in capsys.readouterr().err
    assert main(["localize", str(seven_scenes), "--queries", str(listing), "--map", str(micro_map),
                 "--models", str(models_dir), "--out", str(tmp_path / "r3.txt"), "--topk", "0"]) == 2


def test_own_jpeg_with_exif_localizes_against_a_7scenes_map(micro_map, models_dir, s25, tmp_path):
    """A 7-Scenes query written as a phone would: pixels stored rotated with an EXIF orientation tag, focal
    length in EXIF, no intrinsics file. Given as an image path, it localizes like the dataset query."""
    import json

    from imloc.tools.cli import main
    from photo_testdata import write_photo

    q = s25.queries[QUERY_INDICES[1]]
    photo = write_photo(tmp_path / "IMG_0001.jpg", q.load_image(), q.camera.params[0], orientation=6)
    out = tmp_path / "photo.txt"
    rc = main(["localize", "--map", str(micro_map), "--models", str(models_dir), str(photo), "--out", str(out),
               "--topk", "5", "--quiet"])
    assert rc == 0
    res = json.loads((tmp_path / "photo.txt.json").read_text())["queries"][str(photo)]
    assert res["status"] == "ok", res["message"]
    dt, dr = pose_errors(np.array(res["R"]), np.array(res["t"]), q.R, q.t)
    assert dt < 0.05 and dr < 2.0
