"""Full-size NetVLAD (4096-D whitening, ~600 MB graph) and MegaLoc (8448-D, ~920 MB graph) through the user's
path (`export_model` from a checkpoint file), ORT vs torch on a real frame at the runtime's input size.
Random weights in the official layouts. Slow: minutes and ~4 GB of RAM."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def _netvlad_state():
    from imloc.export.models.netvlad import NetVLAD

    state = NetVLAD().state_dict()
    state["mean"] = torch.tensor([122.7, 114.9, 101.6])
    state["netvlad.score_proj.weight"] = 3 * state["netvlad.score_proj.weight"]
    return state


def _megaloc_state():
    from imloc.export.models.megaloc import MegaLoc

    state = MegaLoc().state_dict()
    for k, v in state.items():
        if k.endswith(("cls_token", "pos_embed", "gamma", "dust_bin")):
            state[k] = 0.1 * torch.randn_like(v) + (1.0 if k.endswith("gamma") else 0.0)
    return state


@pytest.mark.slow
@pytest.mark.parametrize("name", ["netvlad", "megaloc"])
def test_full_size_parity(name, tmp_path, seven_scenes):
    from imloc.export.models.megaloc import load_megaloc
    from imloc.export.models.netvlad import load_netvlad
    from imloc.export.onnx_export import export_model
    from imloc.maps.readers.base import read_rgb
    from imloc.runtime.images import resize_image, to_tensor
    from imloc.runtime.retrieval import Retriever

    torch.manual_seed(0)
    ckpt = tmp_path / f"{name}.pth"
    torch.save(_netvlad_state() if name == "netvlad" else _megaloc_state(), ckpt)
    export_model(name, tmp_path, weights=ckpt, log=lambda m: None)
    retriever = Retriever(tmp_path, name)
    image = read_rgb(seven_scenes / "frames" / "frame-000400.color.jpg")
    out = retriever.describe(image)
    model = load_netvlad(ckpt) if name == "netvlad" else load_megaloc(ckpt)
    with torch.no_grad():
        x = torch.from_numpy(to_tensor(resize_image(image, *retriever.input_size(640, 480))))
        ref = model({"image": x})["descriptor"][0].numpy()
    assert out.shape == ({"netvlad": 4096, "megaloc": 8448}[name],)
    assert np.abs(out - ref).max() <= 1e-4
