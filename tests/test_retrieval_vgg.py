"""VGG trunks keep torchvision's `features.N` indices (official state dicts load unchanged)."""

import pytest

torch = pytest.importorskip("torch")

from imloc.export.models.vgg import build_vgg  # noqa: E402


def _conv_indices(model):
    return [i for i, m in enumerate(model) if isinstance(m, torch.nn.Conv2d)]


def test_vgg16_indices_match_torchvision():
    # torchvision vgg16.features: convs at these indices, 31 modules in total.
    model = build_vgg("vgg16", batch_norm=False)
    assert len(model) == 31
    assert _conv_indices(model) == [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]


def test_vgg19_bn_truncated_like_roma():
    model = build_vgg("vgg19", batch_norm=True, num_layers=40)
    assert len(model) == 40
    keys = model.state_dict().keys()
    # torchvision vgg19_bn: block 4 convs at 27, 30, 33, 36, each followed by its BatchNorm.
    assert {"36.weight", "37.running_var", "33.bias", "34.running_mean"} <= set(keys)
    assert model[39].__class__.__name__ == "MaxPool2d"
    assert model(torch.zeros(1, 3, 32, 32)).shape == (1, 512, 2, 2)


def test_vgg_rejects_unknown_cfg():
    with pytest.raises(ValueError, match="unknown VGG"):
        build_vgg("vgg17")
    with pytest.raises(ValueError, match="num_layers"):
        build_vgg("A", num_layers=99)
