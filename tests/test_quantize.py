"""int8 variants (`imloc export --int8`, imloc.export.quantize): recorded in the manifest next to the fp32 graph,
loadable, close to fp32 on a synthetic image, and picked by the Localizer config `precision`."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from imloc.core.digest import sha256_file
from imloc.core.errors import InputError, ModelError
from imloc.runtime.manifest import read_manifest


def textured_image(seed: int, width: int = 320, height: int = 224) -> np.ndarray:
    """uint8 RGB with corners and blobs at several scales (XFeat finds hundreds of keypoints on it)."""
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (0, 0), 2.0)
    for _ in range(40):
        x, y = int(rng.integers(0, width - 20)), int(rng.integers(0, height - 20))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(image, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), colour, -1)
    return image


def copy_models(src: Path, dst: Path, names: list[str]) -> Path:
    """A models folder with only the fp32 entries `names` of `src` (the fixture folder is read-only)."""
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["models"] = {n: manifest["models"][n] for n in names}
    dst.mkdir(parents=True, exist_ok=True)
    for entry in manifest["models"].values():
        shutil.copy(src / entry["file"], dst / entry["file"])
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


@pytest.fixture(scope="module")
def int8_models(models_dir, tmp_path_factory) -> Path:
    from imloc.export.quantize import quantize_model

    folder = copy_models(models_dir, tmp_path_factory.mktemp("int8") / "models", ["xfeat", "xfeat_gem_pyr"])
    images = [(textured_image(s), (320, 224)) for s in range(4)]
    for name in ("xfeat", "xfeat_gem_pyr"):
        quantize_model(folder, name, images, {"max_images": 4}, source="synthetic test images", log=lambda m: None)
    return folder


def test_int8_entry_is_recorded_beside_fp32(int8_models):
    models = read_manifest(int8_models)["models"]  # verifies every sha256
    for name in ("xfeat", "xfeat_gem_pyr"):
        entry, base = models[f"{name}_int8"], models[name]
        assert entry["precision"] == "int8" and entry["base"] == name and entry["kind"] == base["kind"]
        assert entry["sha256"] == sha256_file(int8_models / entry["file"]) != base["sha256"]
        assert entry["base_sha256"] == base["sha256"]
        q = entry["quantization"]
        assert q["calibration"] == {"source": "synthetic test images", "images": 4}
        assert q["format"] == "qdq" and q["per_channel"] and q["quantized_convs"] > 0
        assert (int8_models / entry["file"]).stat().st_size < 0.5 * (int8_models / base["file"]).stat().st_size
    # the full-resolution narrow convolutions and XFeat's detection heads stay fp32
    kept = models["xfeat_int8"]["quantization"]["fp32_convs"]
    assert any("block1" in n for n in kept) and any("keypoint_head" in n for n in kept)
    assert not any("block4" in n for n in kept)


def test_int8_extractor_keypoints_close_to_fp32(int8_models):
    from imloc.runtime.images import to_tensor
    from imloc.runtime.models import load_model

    image = to_tensor(textured_image(99))
    full = load_model(int8_models, "xfeat", device="cpu", threads=1)(image=image)
    low = load_model(int8_models, "xfeat_int8", device="cpu", threads=1)(image=image)
    k0, k1 = full["keypoints"][0][full["scores"][0] > 0], low["keypoints"][0][low["scores"][0] > 0]
    assert len(k0) > 100 and abs(len(k1) - len(k0)) <= 0.1 * len(k0)
    d = np.linalg.norm(k1[:, None] - k0[None], axis=2).min(1)
    assert np.mean(d < 1.0) > 0.9  # int8 moves few detections (the heads stay fp32)


def test_int8_retrieval_descriptor_close_to_fp32(int8_models):
    from imloc.runtime.retrieval import Retriever

    image = textured_image(7)
    a = Retriever(int8_models, "xfeat_gem_pyr", providers="cpu").describe(image)
    b = Retriever(int8_models, "xfeat_gem_pyr_int8", providers="cpu").describe(image)
    assert float(a @ b) > 0.98


def test_localizer_precision_picks_the_manifest_variant(int8_models, room):
    from imloc.runtime.localizer import Localizer

    _, map_path, _ = room
    loc = Localizer(map_path, int8_models, {"precision": "int8", "device": "cpu"})
    assert loc.matcher.extractor.path.name == "xfeat_int8.onnx"
    assert loc.retriever.model.path.name == "xfeat_gem_pyr_int8.onnx"
    assert loc.retrieval_model == "xfeat_gem_pyr"  # the map's descriptor set keeps the base name
    assert Localizer(map_path, int8_models, {"device": "cpu"}).matcher.extractor.path.name == "xfeat.onnx"


def test_missing_or_unknown_precision_is_one_line(int8_models, room):
    from imloc.runtime.localizer import Localizer, precision_variant

    manifest = read_manifest(int8_models)
    with pytest.raises(ModelError, match=r"no fp16 graph of 'xfeat_gem_pyr'.*imloc export xfeat_gem_pyr --fp16"):
        precision_variant(manifest, "xfeat_gem_pyr", "fp16", int8_models)
    with pytest.raises(InputError, match="precision must be one of fp32, int8, fp16"):
        Localizer(room[1], int8_models, {"precision": "int4"})
    fp32_only = read_manifest(room[2])
    with pytest.raises(ModelError, match="imloc export xfeat --int8 --calibration"):
        precision_variant(fp32_only, "xfeat", "int8")


def test_export_int8_needs_calibration(tmp_path, capsys):
    from imloc.tools.cli import main

    assert main(["export", "xfeat", "--int8", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--int8 needs --calibration" in err
    assert main(["export", "xfeat", "--int8", "--fp16", "--calibration", str(tmp_path), "--out", str(tmp_path)]) == 2


def test_export_int8_from_the_cli_quantizes_the_fp32_graph(models_dir, room, tmp_path, capsys):
    from imloc.tools.cli import main

    folder = copy_models(models_dir, tmp_path / "models", ["xfeat"])
    rc = main(["export", "xfeat", "--int8", "--calibration", str(room[1]), "--calibration-images", "2",
               "--quant-format", "qoperator", "--out", str(folder)])
    assert rc == 0
    entry = read_manifest(folder)["models"]["xfeat_int8"]
    assert entry["quantization"]["format"] == "qoperator"
    assert entry["quantization"]["calibration"] == {"source": str(room[1]), "images": 2}
    assert "already in" in capsys.readouterr().out  # the fp32 graph was reused, not re-exported
