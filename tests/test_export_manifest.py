"""Manifest reading/writing and `imloc export` error handling (no heavy exports here)."""

import json
import shutil

import pytest
from imloc.core.errors import ModelError
from imloc.runtime.manifest import empty_manifest, model_entry, read_manifest, update_manifest
from imloc.tools.cli import main


def test_fixture_manifest_is_complete(models_dir):
    manifest = read_manifest(models_dir)
    for name, kind in [("xfeat", "extractor"), ("lighterglue", "matcher"), ("disk", "extractor"),
                       ("lightglue", "matcher")]:
        entry = model_entry(manifest, name)
        assert entry["kind"] == kind and entry["opset"] >= 17 and entry["precision"] == "fp32"
        assert len(entry["sha256"]) == 64 and len(entry["weights_sha256"]) == 64
        assert entry["resolution"] == [480, 640]
        assert entry["config"]["pairs_with"] in manifest["models"]
    assert model_entry(manifest, "xfeat")["config"]["num_keypoints"] == 4096
    assert model_entry(manifest, "xfeat")["outputs"][2]["shape"] == [1, 4096, 64]
    assert model_entry(manifest, "disk")["config"]["size_multiple"] == 16


def copy_models(models_dir, tmp_path, names=("xfeat",)):
    manifest = read_manifest(models_dir, verify=False)
    manifest["models"] = {n: manifest["models"][n] for n in names}
    for n in names:
        shutil.copy(models_dir / manifest["models"][n]["file"], tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return manifest


def test_tampered_graph_is_rejected(models_dir, tmp_path):
    manifest = copy_models(models_dir, tmp_path)
    read_manifest(tmp_path)
    graph = tmp_path / manifest["models"]["xfeat"]["file"]
    data = bytearray(graph.read_bytes())
    data[len(data) // 2] ^= 0xFF
    graph.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256"):
        read_manifest(tmp_path)
    read_manifest(tmp_path, verify=False)  # structure alone is fine
    graph.unlink()
    with pytest.raises(ModelError, match="missing"):
        read_manifest(tmp_path)


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not valid JSON"),
        ('{"format": "other", "version": 1, "models": {}}', "not an imloc models manifest"),
        ('{"format": "imloc-models", "version": 9, "models": {}}', "unsupported manifest version"),
        ('{"format": "imloc-models", "version": 1, "models": {"a": {"kind": "extractor"}}}', "lacks file"),
    ],
)
def test_bad_manifests_are_named(tmp_path, text, match):
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(ModelError, match=match):
        read_manifest(tmp_path)


def test_missing_manifest(tmp_path):
    with pytest.raises(ModelError, match="imloc export"):
        read_manifest(tmp_path)


def test_update_keeps_other_entries(tmp_path):
    entry = {"kind": "retrieval", "file": "r.onnx", "opset": 17, "inputs": [], "outputs": [], "config": {},
             "sha256": "0" * 64}
    update_manifest(tmp_path, {"r1": entry})
    update_manifest(tmp_path, {"r2": dict(entry, file="r2.onnx")})
    manifest = read_manifest(tmp_path, verify=False)
    assert set(manifest["models"]) == {"r1", "r2"}
    assert manifest["format"] == empty_manifest()["format"]
    assert not list(tmp_path.glob("*.tmp"))


def test_update_refuses_to_overwrite_garbage(tmp_path):
    (tmp_path / "manifest.json").write_text("garbage")
    with pytest.raises(ModelError):
        update_manifest(tmp_path, {})
    assert (tmp_path / "manifest.json").read_text() == "garbage"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["export", "nosuchmodel"], "unknown model 'nosuchmodel'"),
        (["export", "--weights", "a.pt"], "--weights gives 1 paths for "),  # no name: the defaults
        (["export", "xfeat", "lighterglue", "--weights", "a.pt"], "--weights gives 1 paths for 2 models"),
        (["export", "xfeat", "--weights", "/nonexistent/xfeat.pt"], "weights file not found"),
        (["export", "lighterglue", "--num-keypoints", "100"], "--num-keypoints does not apply"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, argv, message):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_cli_wrong_checkpoint_is_a_model_error(tmp_path, capsys):
    from imloc.export.models.lighterglue import shipped_weights

    assert main(["export", "xfeat", "--weights", str(shipped_weights()), "--out", str(tmp_path)]) == 2
    assert "is not an XFeat checkpoint" in capsys.readouterr().err


def test_cli_list(capsys):
    assert main(["export", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("xfeat", "lighterglue", "disk", "lightglue"):
        assert name in out


def test_cli_export_writes_graph_and_manifest(tmp_path, capsys):
    import onnx
    from imloc.export.padding import misaligned_convs

    assert main(["export", "xfeat", "--num-keypoints", "512", "--no-pad", "--out", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    entry = model_entry(read_manifest(tmp_path), "xfeat")
    assert entry["config"]["num_keypoints"] == 512 and entry["padded_convs"] == 0
    assert entry["outputs"][0]["shape"] == [1, 512, 2] and entry["inputs"][0]["shape"] == [1, 3, "H", "W"]
    assert entry["dynamic_axes"] == {"image": {"2": "H", "3": "W"}}
    assert misaligned_convs(onnx.load(str(tmp_path / entry["file"])))  # --no-pad left them as they were
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".xfeat")]  # no temp files left behind
