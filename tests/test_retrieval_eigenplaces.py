"""EigenPlaces: official key layout, loader errors, ONNX parity on a real frame (random-init weights from a file)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from imloc.core.errors import ModelError  # noqa: E402
from imloc.export.models.eigenplaces import EigenPlaces, load_eigenplaces  # noqa: E402
from imloc.export.models.resnet import build_resnet_trunk, torchvision_to_trunk_keys  # noqa: E402
from imloc.export.onnx_export import export_model  # noqa: E402

# Keys and shapes of the official `ResNet50_2048_eigenplaces.pth` (GeoLocalizationNet_: Sequential backbone of
# torchvision resnet50's children without avgpool/fc; aggregation = L2Norm, GeM, Flatten, Linear, L2Norm).
OFFICIAL = {
    "backbone.0.weight": (64, 3, 7, 7),
    "backbone.1.running_var": (64,),
    "backbone.4.0.downsample.0.weight": (256, 64, 1, 1),
    "backbone.5.0.conv2.weight": (128, 128, 3, 3),
    "backbone.7.2.conv3.weight": (2048, 512, 1, 1),
    "backbone.7.2.bn3.num_batches_tracked": (),
    "aggregation.1.p": (1,),
    "aggregation.3.weight": (2048, 2048),
    "aggregation.3.bias": (2048,),
}


def _random_state(seed=0):
    """A random-init EigenPlaces state dict, BatchNorm statistics randomised too (so they are really used)."""
    torch.manual_seed(seed)
    state = EigenPlaces().state_dict()
    for k, v in state.items():
        if k.endswith("running_mean"):
            state[k] = 0.1 * torch.randn_like(v)
        elif k.endswith("running_var"):
            state[k] = 0.5 + torch.rand_like(v)
        elif k.endswith("p"):
            state[k] = torch.tensor([2.5])
    return state


def test_key_layout_is_official():
    state = EigenPlaces().state_dict()
    assert len(state) == 318 + 3  # torchvision resnet50 has 320 keys, minus fc.weight/bias; plus GeM p and the FC
    for key, shape in OFFICIAL.items():
        assert tuple(state[key].shape) == shape, key


def test_torchvision_key_renaming():
    trunk = build_resnet_trunk(50)
    tv_names = {"conv1.weight": "0.weight", "layer3.1.bn2.bias": "6.1.bn2.bias", "layer4.0.downsample.1.weight":
                "7.0.downsample.1.weight"}
    renamed = torchvision_to_trunk_keys({k: torch.zeros(1) for k in [*tv_names, "fc.weight"]})
    assert renamed.keys() == set(tv_names.values())
    assert set(tv_names.values()) <= set(trunk.state_dict())


def test_bad_checkpoints_name_the_keys(tmp_path):
    state = _random_state()
    bad = dict(state)
    del bad["backbone.6.3.conv2.weight"]
    bad["aggregation.9.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save(bad, path)
    with pytest.raises(ModelError, match=r"missing keys: backbone\.6\.3\.conv2\.weight.*unexpected keys: aggregation"):
        load_eigenplaces(path)
    with pytest.raises(ModelError, match="not found"):
        load_eigenplaces(tmp_path / "none.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="not a readable torch file"):
        load_eigenplaces(tmp_path / "junk.pth")
    del bad["aggregation.3.weight"]
    torch.save(bad, path)
    with pytest.raises(ModelError, match="aggregation.3.weight"):
        load_eigenplaces(path)


def test_onnx_parity_on_real_frame(tmp_path, seven_scenes):
    from imloc.maps.readers.base import read_rgb
    from imloc.runtime.images import resize_image, to_tensor
    from imloc.runtime.retrieval import Retriever

    ckpt = tmp_path / "ResNet50_512_eigenplaces.pth"
    state = _random_state()
    state["aggregation.3.weight"] = state["aggregation.3.weight"][:512].clone()  # other released sizes load too
    state["aggregation.3.bias"] = state["aggregation.3.bias"][:512].clone()
    torch.save(state, ckpt)
    model = load_eigenplaces(ckpt)  # the path a user's file takes
    assert model.descriptor_dim == 512
    entry = export_model("eigenplaces", tmp_path, weights=ckpt, log=lambda m: None)  # `imloc export eigenplaces`
    assert entry["config"]["descriptor_dim"] == 512 and entry["outputs"][0]["shape"] == [1, 512]
    retriever = Retriever(tmp_path, "eigenplaces")
    image = read_rgb(seven_scenes / "frames" / "frame-000300.color.jpg")
    size = retriever.input_size(640, 480)
    assert size == (512, 384)
    out = retriever.describe(image)
    with torch.no_grad():
        ref = model({"image": torch.from_numpy(to_tensor(resize_image(image, *size)))})["descriptor"][0].numpy()
    assert out.shape == (512,)
    assert np.abs(out - ref).max() <= 1e-4
