"""The default retrieval model (pooled XFeat features, shipped weights): ONNX parity and real recall.
`models_dir` (tests/fixtures_models.py) exports it with `export_model`, as `imloc export xfeat_gem_pyr` does."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from imloc.export.models.default_retrieval import DEFAULT_NAME, VARIANTS, build  # noqa: E402
from imloc.runtime.images import resize_image, to_tensor  # noqa: E402
from imloc.runtime.retrieval import Retriever, retrieve  # noqa: E402
from imloc.tools.bench_retrieval import pose_distances, recall_at_k  # noqa: E402


def _read(seven_scenes, stem):
    from imloc.maps.readers.base import read_rgb

    return read_rgb(seven_scenes / "frames" / f"{stem}.color.jpg")


def test_default_variant_dims():
    assert build(DEFAULT_NAME).descriptor_dim == 640
    assert {"xfeat_gem", "xfeat_mean_pyr"} <= set(VARIANTS)


def test_ort_matches_torch_on_real_images(models_dir, seven_scenes):
    retriever = Retriever(models_dir)  # the manifest's default
    assert retriever.name == DEFAULT_NAME and retriever.dim == 640
    model = build(DEFAULT_NAME)
    # the native size, and a crop whose network input (640 x 416) differs from the traced 640 x 480
    for stem, crop in (("frame-000012", None), ("frame-000500", (slice(40, 440), slice(20, 620)))):
        image = _read(seven_scenes, stem)
        image = np.ascontiguousarray(image[crop]) if crop else image
        net_input = resize_image(image, *retriever.input_size(image.shape[1], image.shape[0]))
        with torch.no_grad():
            ref = model({"image": torch.from_numpy(to_tensor(net_input))})["descriptor"][0].numpy()
        out = retriever.describe(image)
        assert out.shape == (640,)
        assert np.abs(out - ref).max() <= 1e-4
        assert abs(np.linalg.norm(out) - 1) < 1e-5


def test_map_images_are_described_at_their_original_aspect(models_dir, seven_scenes):
    retriever = Retriever(models_dir)
    image = _read(seven_scenes, "frame-000100")
    stored = resize_image(image, 280, 280)  # a micro map stores square RGB
    d_orig = retriever.describe(image)
    d_stored = retriever.describe(stored, original_size=(640, 480))
    d_squashed = retriever.describe(stored)  # treated as a square image: other geometry
    assert retriever.input_size(280, 280) == (640, 640)
    assert float(d_orig @ d_stored) > float(d_orig @ d_squashed)
    assert float(d_orig @ d_stored) > 0.9


def test_recall_on_7scenes_s25(models_dir, seven_scenes):
    from imloc.maps.readers.seven_scenes import read_7scenes

    ds = read_7scenes(seven_scenes, "s25")
    retriever = Retriever(models_dir)
    M = np.stack([retriever.describe(f.load_image()) for f in ds.mapping])
    Q = np.stack([retriever.describe(f.load_image()) for f in ds.queries])
    ranking = np.stack([retrieve(q, M, 10)[0] for q in Q])
    D = pose_distances([(f.R, f.t) for f in ds.queries], [(f.R, f.t) for f in ds.mapping])
    recall = recall_at_k(ranking, D)
    # measured: 1.0 / 1.0 / 1.0 (imloc bench retrieval); a broken descriptor gives ~0.05 at k=1 (2 of 40)
    assert recall["recall@1"] >= 0.9 and recall["recall@5"] >= 0.97


def test_describe_map_adds_a_set_in_place(models_dir, seven_scenes, tmp_path):
    from imloc.maps.builder import pack
    from imloc.maps.describe import describe_map
    from imloc.maps.presets import MapSettings
    from imloc.maps.readers.seven_scenes import read_7scenes
    from imloc.runtime.mapfile.reader import open_map

    ds = read_7scenes(seven_scenes, "s50")
    frames = ds.mapping[:6]
    path = tmp_path / "small.imloc"
    pack(frames, path, MapSettings(rgb_size=280, quality=30, depth_size=70), workers=1, progress=False)
    assert describe_map(path, models_dir, progress=False) == DEFAULT_NAME
    with open_map(path) as reader:
        assert reader.descriptor_sets == [DEFAULT_NAME]
        descs = reader.descriptors(DEFAULT_NAME)
        names = reader.names
        assert reader.descriptor_info(DEFAULT_NAME)["model"] == DEFAULT_NAME
    assert descs.shape == (6, 640)
    # a stored (280 x 280, quality 30) map image scores close to its original described as a query
    retriever = Retriever(models_dir)
    for i in (0, 3):
        frame = next(f for f in frames if f.name == names[i])
        idx, scores = retrieve(retriever.describe(frame.load_image()), descs, 2)
        assert idx[0] == i and scores[0] > 0.9


def test_bench_cli(models_dir, seven_scenes, tmp_path, capsys):
    import json

    from imloc.tools.cli import main

    out = tmp_path / "bench.json"
    rc = main(["bench", "retrieval", "--models", str(models_dir), "--data", str(seven_scenes), "--split", "s50",
               "--limit", "6", "--quiet", "--json", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["default"] == DEFAULT_NAME
    s50 = result["results"][DEFAULT_NAME]["s50"]
    assert s50["num_map"] == 20 and s50["num_queries"] == 6 and s50["descriptor_dim"] == 640
    assert 0 <= s50["strict_recall@1"] <= s50["recall@1"] <= s50["recall@5"] <= 1
    assert s50["recall@5"] >= 0.8
    # a models folder without retrieval models: one clear line, exit 2
    capsys.readouterr()
    assert main(["bench", "retrieval", "--models", str(tmp_path / "none"), "--data", str(seven_scenes)]) == 2
    assert "manifest" in capsys.readouterr().err
