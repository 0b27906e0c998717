"""ResNet: torchvision's parameter counts and key names, checkpoint loading, multi-scale outputs."""

from __future__ import annotations

import pytest
import torch

from tacocc.errors import DataError
from tacocc.model.resnet import ResNet, load_backbone_weights


@pytest.fixture(scope="module")
def r18():
    return ResNet(18)


@pytest.fixture(scope="module")
def r50():
    return ResNet(50)


def n_params(m):
    return sum(p.numel() for p in m.parameters())


def test_parameter_counts_without_classifier(r18, r50):
    # torchvision's totals (11,689,512 / 25,557,032 / 44,549,160) minus fc (512*1000+1000, 2048*1000+1000)
    assert n_params(r18) == 11_176_512
    assert n_params(r50) == 23_508_032
    assert n_params(ResNet(101)) == 42_500_160


def test_key_names_follow_torchvision(r18, r50):
    keys50 = r50.state_dict()
    shapes = {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.running_var": (64,),
        "layer1.0.conv1.weight": (64, 64, 1, 1),
        "layer1.0.conv2.weight": (64, 64, 3, 3),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer1.0.downsample.1.running_mean": (256,),
        "layer1.2.conv3.weight": (256, 64, 1, 1),
        "layer2.3.bn2.bias": (128,),
        "layer3.5.conv2.weight": (256, 256, 3, 3),
        "layer4.2.conv3.weight": (2048, 512, 1, 1),
        "layer4.0.downsample.1.num_batches_tracked": (),
    }
    for k, shape in shapes.items():
        assert tuple(keys50[k].shape) == shape, k
    assert len(keys50) == 318 and not any(k.startswith("fc.") for k in keys50)  # torchvision: 320 with fc
    assert r50.layer2[0].conv2.stride == (2, 2) and r50.layer2[0].conv1.stride == (1, 1)  # v1.5
    keys18 = r18.state_dict()
    assert len(keys18) == 120  # torchvision: 122 with fc
    for k in ("layer1.1.conv2.weight", "layer2.0.downsample.0.weight", "layer4.1.bn2.running_mean"):
        assert k in keys18
    assert "layer1.0.downsample.0.weight" not in keys18 and "layer1.0.conv3.weight" not in keys18


def test_loads_torchvision_style_checkpoint(tmp_path, r18):
    state = {
        k: torch.randn_like(v.float()).to(v.dtype) if v.dtype.is_floating_point else v
        for k, v in r18.state_dict().items()
    }
    state["fc.weight"] = torch.zeros(1000, 512)
    state["fc.bias"] = torch.zeros(1000)
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(state, path)
    model = ResNet(18)
    assert load_backbone_weights(model, path) == ["fc.bias", "fc.weight"]
    assert torch.equal(model.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    # an old checkpoint without BatchNorm batch counters, wrapped and DataParallel-prefixed, also loads
    old = {"state_dict": {"module." + k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}}
    torch.save(old, tmp_path / "old.pth")
    load_backbone_weights(ResNet(18), tmp_path / "old.pth")


def test_mismatching_checkpoint_names_file_and_keys(tmp_path, r18, r50):
    path = tmp_path / "r18.pth"
    torch.save(r18.state_dict(), path)
    with pytest.raises(DataError) as err:
        load_backbone_weights(ResNet(50), path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: keys do not match ResNet-50: missing 165 keys (first: layer1.0.conv3.weight, ")
    torch.save(r50.state_dict(), tmp_path / "r50.pth")
    with pytest.raises(DataError, match=r"ResNet-18: unexpected 198 keys \(first: layer1.0.conv3.weight, "):
        load_backbone_weights(ResNet(18), tmp_path / "r50.pth")
    bad = dict(r18.state_dict())
    bad["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
    torch.save(bad, tmp_path / "shape.pth")
    with pytest.raises(DataError, match="shape mismatch for layer1.0.conv1.weight"):
        load_backbone_weights(ResNet(18), tmp_path / "shape.pth")
    with pytest.raises(DataError, match="no such checkpoint"):
        load_backbone_weights(ResNet(18), tmp_path / "absent.pth")


def test_multiscale_output_shapes(r18, r50):
    x = torch.randn(1, 3, 64, 96)
    r50.eval()
    with torch.no_grad():
        outs = r50(x)
    assert [tuple(o.shape) for o in outs] == [(1, 256, 16, 24), (1, 512, 8, 12), (1, 1024, 4, 6), (1, 2048, 2, 3)]
    r = ResNet(18, out_levels=(3, 5)).eval()
    with torch.no_grad():
        outs = r(x)
    assert [tuple(o.shape) for o in outs] == [(1, 128, 8, 12), (1, 512, 2, 3)] and r.out_channels == (128, 512)


def test_frozen_stages_and_frozen_bn():
    m = ResNet(18, frozen_stages=1, frozen_bn=True)
    assert not m.conv1.weight.requires_grad and not m.layer1[0].conv1.weight.requires_grad
    assert m.layer2[0].conv1.weight.requires_grad and not m.layer2[0].bn1.weight.requires_grad
    m.train()
    assert not m.bn1.training and not m.layer4[1].bn2.training and m.layer4[1].training
    before = m.layer3[0].bn1.running_mean.clone()
    m(torch.randn(2, 3, 32, 32))
    assert torch.equal(m.layer3[0].bn1.running_mean, before)  # statistics fixed
    n = ResNet(18, frozen_stages=0).train()
    assert not n.bn1.training and n.layer1[0].bn1.training and n.layer1[0].conv1.weight.requires_grad
    with pytest.raises(ValueError, match="depth"):
        ResNet(42)
