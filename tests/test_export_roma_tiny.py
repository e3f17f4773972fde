"""tiny RoMa v1: checkpoint loading (official layout) and ONNX export parity on real 7-Scenes pairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("cv2")

from imloc.core.errors import ModelError  # noqa: E402
from imloc.export.models.roma_export import (  # noqa: E402
    conv_channel_report,
    export_dense_matcher,
    float64_report,
    run_ort,
)
from imloc.export.models.tiny_roma import build_tiny_roma, load_tiny_roma  # noqa: E402
from imloc.runtime.sessions import create_session  # noqa: E402
from roma_helpers import load_frames, random_state  # noqa: E402


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """tiny_roma_v1_outdoor.pth layout, random weights, written to a file like a user's download."""
    state = random_state(build_tiny_roma())
    path = tmp_path_factory.mktemp("tiny_roma") / "tiny_roma_v1_outdoor.pth"
    torch.save(state, path)
    return path


def argmax_reliable(model, images: np.ndarray, eps: float = 2e-4, reach: int = 4) -> dict[str, np.ndarray]:
    """Pixels whose output cannot depend on a near-tie of the coarse best match (the one discrete step in
    tiny RoMa: an argmax over the global correlation). A coarse cell is a near-tie when its best and second-best
    correlations differ by less than `eps` (float32 noise between torch and ORT is ~1e-6 there); cells within
    `reach` coarse cells (the coarse and fine refiners' receptive field) of one are masked.
    -> {"fwd": [B, H, W] bool on the query grid, "rev": [B, H, W] on the ref grid}, True = comparable."""
    import torch.nn.functional as F

    x = torch.from_numpy(images)
    with torch.no_grad():
        coarse = model.extract(x)["coarse"]
    b = x.shape[0] - 1
    q, r = coarse[:1].expand(b, -1, -1, -1), coarse[1:]
    out = {}
    for name, (f0, f1) in {"fwd": (q, r), "rev": (r, q)}.items():
        corr = torch.einsum("bci,bcj->bji", f0.flatten(2), f1.flatten(2)) / f0.shape[1] ** 0.5
        top2 = corr.topk(2, dim=1).values
        tie = ((top2[:, 0] - top2[:, 1]) < eps).float().reshape(b, 1, *f0.shape[-2:])
        tie = F.max_pool2d(tie, 2 * reach + 1, stride=1, padding=reach)
        out[name] = F.interpolate(tie, size=x.shape[-2:], mode="nearest")[:, 0].numpy() == 0
    return out


def test_checkpoint_roundtrip(tiny_checkpoint):
    model = load_tiny_roma(tiny_checkpoint)
    saved = torch.load(tiny_checkpoint, weights_only=True)
    own = model.state_dict()
    assert set(own) == set(saved)
    assert all(torch.equal(own[k], saved[k]) for k in saved)
    assert not model.training


def test_checkpoint_errors_name_the_keys(tiny_checkpoint, tmp_path):
    state = torch.load(tiny_checkpoint, weights_only=True)
    broken = dict(state)
    del broken["fine_matcher.4.weight"]
    broken["coarse_matcher.9.weight"] = torch.zeros(1)
    broken["coarse_matcher.0.layer.0.weight"] = torch.zeros(3, 3)
    path = tmp_path / "broken.pth"
    torch.save(broken, path)
    with pytest.raises(ModelError) as err:
        load_tiny_roma(path)
    msg = str(err.value)
    assert "fine_matcher.4.weight" in msg and "coarse_matcher.9.weight" in msg
    assert "coarse_matcher.0.layer.0.weight (3, 3)" in msg
    with pytest.raises(ModelError, match="not found"):
        load_tiny_roma(tmp_path / "missing.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="not a readable torch file"):
        load_tiny_roma(tmp_path / "junk.pth")


def test_onnx_parity_on_7scenes(tiny_checkpoint, seven_scenes, tmp_path):
    """ORT vs torch on real image pairs (query 100 against map frames 110, 125), both directions, B=2.
    Small resolution for CI (the same graph code as the 560 x 560 export)."""
    size = (160, 224)
    images = load_frames(seven_scenes, ["frame-000100", "frame-000110", "frame-000125"], size)
    model = load_tiny_roma(tiny_checkpoint)
    onnx_path = tmp_path / "tiny_roma.onnx"
    padded = export_dense_matcher(model, onnx_path, *size)
    assert padded > 0  # tiny RoMa has 1-, 3-, 50- and 130-channel convs
    assert conv_channel_report(onnx_path) == []  # the padded graph is checked against torch below
    assert float64_report(onnx_path) == []

    got = run_ort(create_session(onnx_path), images[:1], images[1:])
    with torch.no_grad():
        want = model({"query": torch.from_numpy(images[:1]), "refs": torch.from_numpy(images[1:])})
    reliable = argmax_reliable(model, images)
    for key in ("warp", "certainty", "warp_rev", "certainty_rev"):
        assert got[key].shape == tuple(want[key].shape)
        diff = np.abs(got[key] - want[key].numpy())
        diff = diff.max(axis=-1) if diff.ndim == 4 else diff
        mask = reliable["rev" if key.endswith("_rev") else "fwd"]
        assert mask.mean() > 0.75, f"{key}: only {mask.mean():.3f} of the pixels are away from argmax near-ties"
        assert diff[mask].max() <= 1e-4, f"{key}: max abs diff {diff[mask].max()}"
    assert got["warp"].shape == (2, *size, 4)
    # the query grid half of warp is the constant pixel-centre grid
    h, w = size
    assert np.allclose(got["warp"][0, 0, 0, :2], [-1 + 1 / w, -1 + 1 / h], atol=1e-6)
    # a different batch size runs through the same graph (B is dynamic)
    one = run_ort(create_session(onnx_path), images[:1], images[2:3])
    assert np.abs(one["warp"][0] - got["warp"][1]).max() <= 1e-4


@pytest.mark.slow
def test_registry_export_at_560(tiny_checkpoint, seven_scenes, tmp_path):
    """`imloc export tiny_roma --weights tiny_roma_v1_outdoor.pth --out DIR` at the default 560 x 560 (CLI,
    registry, padding on): manifest entry, every Conv aligned to 8, ORT vs torch on real pairs (B = 2, masked
    as in test_onnx_parity_on_7scenes)."""
    import onnx
    from imloc.export.padding import misaligned_convs
    from imloc.runtime.manifest import model_entry, read_manifest
    from imloc.tools.cli import main

    out = tmp_path / "models"
    assert main(["export", "tiny_roma", "--weights", str(tiny_checkpoint), "--out", str(out)]) == 0
    entry = model_entry(read_manifest(out), "tiny_roma")
    assert entry["kind"] == "dense_matcher" and entry["resolution"] == [560, 560] and entry["padded_convs"] > 0
    assert entry["config"]["internal_multiple"] == 32 and entry["config"]["exact_softmax"] is False
    assert [io["shape"] for io in entry["inputs"]] == [[1, 3, 560, 560], ["B", 3, 560, 560]]
    path = out / entry["file"]
    assert misaligned_convs(onnx.load(str(path))) == []

    images = load_frames(seven_scenes, ["frame-000100", "frame-000110", "frame-000125"], (560, 560))
    model = load_tiny_roma(tiny_checkpoint)
    got = run_ort(create_session(path), images[:1], images[1:])
    with torch.no_grad():
        want = model({"query": torch.from_numpy(images[:1]), "refs": torch.from_numpy(images[1:])})
    reliable = argmax_reliable(model, images)
    stats = {}
    for key in ("warp", "certainty", "warp_rev", "certainty_rev"):
        diff = np.abs(got[key] - want[key].numpy())
        diff = diff.max(axis=-1) if diff.ndim == 4 else diff
        mask = reliable["rev" if key.endswith("_rev") else "fwd"]
        stats[key] = {"all": float(diff.max()), "masked": float(diff[mask].max()), "kept": float(mask.mean())}
    print("tiny RoMa via `imloc export`, ORT vs torch at 560:", stats)
    for key, s in stats.items():
        assert s["kept"] > 0.3 and s["masked"] <= 1e-4, (key, s)
