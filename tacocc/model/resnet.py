"""ResNet-18/34/50/101/152 image backbones whose parameter names are torchvision's, without the classifier.

torchvision does not import beside the CPU build of torch we use, so the network is written here; its
``state_dict`` keys and shapes are torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
``layerN.0.downsample.0/1``), so a user's local ImageNet ``.pth`` loads with
:func:`load_backbone_weights` (which drops ``fc.*``). Blocks are torchvision's v1.5: in a Bottleneck the
stride sits on the 3x3 conv.

Outputs: the feature maps C2..C5 (strides 4, 8, 16, 32) selected by ``out_levels``.
``frozen_stages`` (mmdet's meaning): -1 trains everything, 0 freezes the stem (conv1, bn1), ``i >= 1``
also freezes layer1..layer_i (no gradients, their BatchNorms in eval mode). ``norm_eval`` keeps every
BatchNorm's running statistics fixed while training; ``frozen_bn`` also fixes the BatchNorm affine
parameters (the behaviour of torchvision's FrozenBatchNorm2d, with the plain BatchNorm2d keys).
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence, Tuple, Type, Union

import torch
from torch import Tensor, nn

from tacocc.errors import DataError

# depth -> (block, blocks per stage)
_ARCH: Dict[int, Tuple[str, Tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual; ``downsample`` (1x1 conv + BN) when the shape changes."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: Optional[nn.Module] = None) -> None:
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided), 1x1 expand (x4), with a residual."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: Optional[nn.Module] = None) -> None:
        super().__init__()
        self.conv1 = _conv1x1(inplanes, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet backbone: (B, 3, H, W) -> tuple of C_l for l in ``out_levels`` (C2 at H/4 ... C5 at H/32)."""

    def __init__(
        self,
        depth: int = 50,
        out_levels: Sequence[int] = (2, 3, 4, 5),
        frozen_stages: int = -1,
        norm_eval: bool = False,
        frozen_bn: bool = False,
    ) -> None:
        super().__init__()
        if depth not in _ARCH:
            raise ValueError(f"ResNet depth must be one of {sorted(_ARCH)}, got {depth}")
        levels = tuple(sorted(set(int(v) for v in out_levels)))
        if not levels or levels[0] < 2 or levels[-1] > 5:
            raise ValueError(f"out_levels must be a non-empty subset of (2, 3, 4, 5), got {tuple(out_levels)}")
        if not -1 <= frozen_stages <= 4:
            raise ValueError(f"frozen_stages must be in -1..4, got {frozen_stages}")
        kind, blocks = _ARCH[depth]
        block: Type[Union[BasicBlock, Bottleneck]] = BasicBlock if kind == "basic" else Bottleneck
        self.depth, self.out_levels, self.frozen_stages = depth, levels, frozen_stages
        self.norm_eval, self.frozen_bn = norm_eval or frozen_bn, frozen_bn

        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, 64, blocks[0], 1)
        self.layer2 = self._make_layer(block, 128, blocks[1], 2)
        self.layer3 = self._make_layer(block, 256, blocks[2], 2)
        self.layer4 = self._make_layer(block, 512, blocks[3], 2)
        self.stage_channels = tuple(p * block.expansion for p in (64, 128, 256, 512))  # C2..C5

        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        self._freeze()

    def _make_layer(self, block, planes: int, count: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                _conv1x1(self.inplanes, planes * block.expansion, stride), nn.BatchNorm2d(planes * block.expansion)
            )
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, count)]
        return nn.Sequential(*layers)

    @property
    def out_channels(self) -> Tuple[int, ...]:
        """Channels of each returned level, in the order of ``out_levels``."""
        return tuple(self.stage_channels[level - 2] for level in self.out_levels)

    def _frozen_modules(self) -> List[nn.Module]:
        mods: List[nn.Module] = []
        if self.frozen_stages >= 0:
            mods += [self.conv1, self.bn1]
        mods += [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        return mods

    def _freeze(self) -> None:
        for m in self._frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)
        if self.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    for p in m.parameters():
                        p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        super().train(mode)
        if mode:
            for m in self._frozen_modules():
                m.eval()
            if self.norm_eval:
                for m in self.modules():
                    if isinstance(m, nn.BatchNorm2d):
                        m.eval()
        return self

    def forward(self, x: Tensor) -> Tuple[Tensor, ...]:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"ResNet expects (B, 3, H, W) images, got {tuple(x.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for level, layer in zip((2, 3, 4, 5), (self.layer1, self.layer2, self.layer3, self.layer4)):
            x = layer(x)
            if level in self.out_levels:
                outs.append(x)
            if level == self.out_levels[-1]:
                break
        return tuple(outs)


def resnet(depth: int, **kwargs) -> ResNet:
    """``ResNet(depth, **kwargs)``; ``resnet(101)`` is the paper's backbone."""
    return ResNet(depth, **kwargs)


def _first(names: Sequence[str], n: int = 5) -> str:
    shown = ", ".join(list(names)[:n])
    return shown + (f", ... ({len(names)} in all)" if len(names) > n else "")


def load_backbone_weights(model: ResNet, path: Union[str, "os.PathLike[str]"], prefix: str = "") -> List[str]:
    """Loads a LOCAL torchvision-style checkpoint into ``model``; returns the keys it dropped (``fc.*``).

    Accepts a plain state dict or one wrapped under ``"state_dict"`` / ``"model"``; a ``"module."``
    prefix (DataParallel) is removed, and with ``prefix`` (e.g. ``"backbone."``) only keys under it are
    used. Never downloads. Raises :class:`tacocc.errors.DataError` naming the file and the first
    missing / unexpected keys, or the first shape mismatch.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(path, "no such checkpoint file (weights are never downloaded; pass a local .pth)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is reported the same way
        raise DataError(path, f"cannot read checkpoint: {type(exc).__name__}: {exc}") from exc
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DataError(path, "not a state dict of tensors")
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    if prefix:
        state = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    dropped = sorted(k for k in state if k.startswith("fc."))
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = model.state_dict()
    # checkpoints saved before BatchNorm counted its batches (e.g. torchvision's original ImageNet
    # files) lack these buffers; they only matter for momentum=None, so the model's own values stand in
    for k, v in own.items():
        if k.endswith("num_batches_tracked") and k not in state:
            state[k] = v
    missing = [k for k in own if k not in state]  # in the model's order
    unexpected = [k for k in state if k not in own]  # in the file's order
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys (first: {_first(missing)})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (first: {_first(unexpected)})")
        raise DataError(path, f"keys do not match ResNet-{model.depth}: " + "; ".join(parts))
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise DataError(
                path,
                f"shape mismatch for {k}: checkpoint {tuple(state[k].shape)}, ResNet-{model.depth} {tuple(v.shape)}",
            )
    model.load_state_dict(state, strict=True)
    return dropped
