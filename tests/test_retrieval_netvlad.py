"""NetVLAD: the official MATLAB struct layout (as hloc reads Pitts30K_struct.mat), .mat and .pth loading,
loader errors, and ORT parity on a real frame. Weights are random, written by the test in the official layout
(whitening to 64 instead of 4096 dims to keep the files small; the layout is the same)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
scipy_io = pytest.importorskip("scipy.io")

from imloc.core.errors import ModelError  # noqa: E402
from imloc.export.models.netvlad import NetVLAD, NetVLADLayer, convert_mat, load_netvlad  # noqa: E402
from imloc.export.onnx_export import export_model  # noqa: E402

WHITEN = 64
MEAN = np.array([122.7, 114.9, 101.6], np.float32)


def _cell(*arrays):
    cell = np.empty((len(arrays),), dtype=object)
    for i, a in enumerate(arrays):
        cell[i] = a
    return cell


def _random_state(seed=0):
    torch.manual_seed(seed)
    model = NetVLAD({"whiten_dim": WHITEN})
    state = {k: v.clone() for k, v in model.state_dict().items()}
    for k, v in state.items():  # conv weights keep their (Kaiming-uniform) init: activations stay in range
        if k.endswith("bias"):
            state[k] = 0.01 * torch.randn_like(v)
    state["netvlad.score_proj.weight"] = 3 * torch.randn_like(state["netvlad.score_proj.weight"])
    state["mean"] = torch.from_numpy(MEAN)
    return state


def write_official_mat(path, state, num_layers=35, drop_whiten=False):
    """net.layers as netvlad_tf_open's net_class2struct writes them: VGG16 to conv5_3 (29 layers),
    normalisation, NetVLAD (assignment D x K, negated centres D x K), normalisations, whitening conv
    1 x 1 x DK x OUT, normalisation."""
    layers = []
    trunk = NetVLAD({"whiten_dim": WHITEN}).backbone
    for i, m in enumerate(trunk):
        if isinstance(m, torch.nn.Conv2d):
            w = state[f"backbone.{i}.weight"].permute(2, 3, 1, 0).numpy()  # OUT IN S S -> S S IN OUT
            bias = state[f"backbone.{i}.bias"].numpy()
            layers.append({"name": f"conv{i}", "type": "conv", "weights": _cell(w, bias)})
        else:
            layers.append({"name": f"l{i}", "type": type(m).__name__.lower(), "weights": _cell()})
    layers.append({"name": "preL2", "type": "normalize", "weights": _cell()})
    score = state["netvlad.score_proj.weight"][:, :, 0].t().numpy()  # D x K
    layers.append({"name": "netvlad", "type": "netvlad", "weights": _cell(score, -state["netvlad.centers"].numpy())})
    layers += [{"name": "intranorm", "type": "normalize", "weights": _cell()},
               {"name": "postL2", "type": "normalize", "weights": _cell()}]
    if not drop_whiten:
        w = state["whiten.weight"].t().numpy()[None, None]  # 1 x 1 x DK x OUT
        layers.append({"name": "WPCA", "type": "conv", "weights": _cell(w, state["whiten.bias"].numpy())})
        layers.append({"name": "finalL2", "type": "normalize", "weights": _cell()})
    layers = layers[:num_layers]
    cells = np.empty((len(layers),), dtype=object)
    for i, layer in enumerate(layers):
        cells[i] = layer
    average = np.broadcast_to(MEAN, (4, 4, 3)).copy()  # averageImage: H x W x 3 (hloc reads [0, 0])
    scipy_io.savemat(str(path), {"net": {"layers": cells, "meta": {"normalization": {"averageImage": average}}}})


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    folder = tmp_path_factory.mktemp("netvlad")
    state = _random_state()
    write_official_mat(folder / "Pitts30K_struct.mat", state)
    return folder, state


def test_netvlad_layer_matches_explicit_residuals():
    torch.manual_seed(1)
    layer = NetVLADLayer(16, 8)
    x = torch.nn.functional.normalize(torch.randn(2, 16, 30), dim=1)
    soft = torch.softmax(layer.score_proj(x), dim=1)
    residuals = x.unsqueeze(2) - layer.centers.unsqueeze(0).unsqueeze(-1)  # [B, D, K, N], as hloc writes it
    ref = torch.nn.functional.normalize((soft.unsqueeze(1) * residuals).sum(-1), dim=1).flatten(1)
    ref = torch.nn.functional.normalize(ref, dim=1)
    assert torch.allclose(layer(x), ref, atol=1e-6)


def test_mat_loads_into_the_same_weights(official):
    folder, state = official
    model = load_netvlad(folder / "Pitts30K_struct.mat")
    assert model.descriptor_dim == WHITEN
    loaded = model.state_dict()
    for key in ("backbone.0.weight", "backbone.28.bias", "netvlad.score_proj.weight", "netvlad.centers",
                "whiten.weight", "whiten.bias", "mean"):
        assert torch.equal(loaded[key], state[key]), key
    # the .pth conversion round-trips
    convert_mat(folder / "Pitts30K_struct.mat", folder / "netvlad.pth")
    again = load_netvlad(folder / "netvlad.pth").state_dict()
    assert all(torch.equal(again[k], v) for k, v in loaded.items())


def test_bad_checkpoints(official, tmp_path):
    folder, state = official
    short = tmp_path / "short.mat"
    write_official_mat(short, state, num_layers=20)
    with pytest.raises(ModelError, match="20 layers"):
        load_netvlad(short)
    (tmp_path / "junk.mat").write_bytes(b"MATLAB 5.0 junk")
    with pytest.raises(ModelError, match="not a NetVLAD struct"):
        load_netvlad(tmp_path / "junk.mat")
    bad = dict(state)
    del bad["backbone.10.weight"]
    bad["extra.weight"] = torch.zeros(1)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(ModelError, match=r"missing keys: backbone\.10\.weight.*unexpected keys: extra\.weight"):
        load_netvlad(tmp_path / "bad.pth")
    with pytest.raises(ModelError, match="not found"):
        load_netvlad(tmp_path / "missing.mat")


def test_without_whitening(official, tmp_path):
    _, state = official
    write_official_mat(tmp_path / "nowhiten.mat", state, drop_whiten=True)
    model = load_netvlad(tmp_path / "nowhiten.mat")
    assert model.descriptor_dim == 512 * 64 and model.whiten is None


@pytest.mark.slow  # VGG16 export: ~25 s on 2 cores
def test_onnx_parity_on_real_frame(official, seven_scenes):
    from imloc.maps.readers.base import read_rgb
    from imloc.runtime.images import resize_image, to_tensor
    from imloc.runtime.retrieval import Retriever

    folder, _ = official
    ckpt = folder / "Pitts30K_struct.mat"
    model = load_netvlad(ckpt)
    export_model("netvlad", folder, weights=ckpt, log=lambda m: None)
    retriever = Retriever(folder, "netvlad")
    image = resize_image(read_rgb(seven_scenes / "frames" / "frame-000700.color.jpg"), 320, 240)
    x = to_tensor(image)  # the graph at a smaller size than the policy's, to keep the test short
    out = retriever.model(image=x)["descriptor"][0]
    with torch.no_grad():
        ref = model({"image": torch.from_numpy(x)})["descriptor"][0].numpy()
    assert out.shape == (WHITEN,)
    assert np.abs(out - ref).max() <= 1e-4
