"""ResNet-18 (He et al. 2016) with torchvision's parameter names, so an ImageNet ``state_dict``
saved from ``torchvision.models.resnet18`` loads strictly (torchvision itself is not needed).

For the depth branch the first convolution takes one channel: ``to_single_channel`` sums a
3-channel checkpoint's ``conv1.weight`` over its input channels (a gray image through the sum of
the RGB filters gives the response of the colour network to that image replicated in R, G, B).
``ResNet18(..., last_stage=3)`` stops after ``layer3`` (256 channels, stride 16) for a cheaper,
finer feature map; its state_dict is torchvision's without ``layer4.*`` and ``fc.*``.
"""
from __future__ import annotations

import torch
from torch import nn


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + idt)


class ResNet18(nn.Module):
    """Feature extractor: returns the map after ``layer{last_stage}`` (B, C, H/s, W/s).
    With ``with_fc=True`` the classifier ``fc`` exists too, so a full ImageNet checkpoint loads."""

    widths = (64, 128, 256, 512)

    def __init__(self, in_channels: int = 3, last_stage: int = 4, with_fc: bool = False):
        super().__init__()
        if last_stage not in (1, 2, 3, 4):
            raise ValueError(f"last_stage must be 1..4, got {last_stage}")
        self.last_stage = last_stage
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = 64
        for i, w in enumerate(self.widths[:last_stage], start=1):
            stride = 1 if i == 1 else 2
            setattr(self, f"layer{i}", nn.Sequential(BasicBlock(cin, w, stride), BasicBlock(w, w)))
            cin = w
        self.out_channels = cin
        self.stride = 4 * 2 ** (last_stage - 1)
        if with_fc:
            if last_stage != 4:
                raise ValueError("with_fc needs last_stage=4")
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(512, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(x, 0, self.last_stage)

    def stages(self, x: torch.Tensor, first: int, last: int) -> torch.Tensor:
        """Run stages first..last inclusive, where stage 0 is the stem (conv1, bn1, relu,
        maxpool) and stage i the layer i: ``stages(x, 0, 2)`` is the map after layer2 and
        ``stages(f, 3, 3)`` continues it through layer3."""
        if first == 0:
            x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for i in range(max(first, 1), last + 1):
            x = getattr(self, f"layer{i}")(x)
        return x

    def stage_modules(self, upto: int) -> list[nn.Module]:
        """The modules of stages 0..upto (0 = stem)."""
        mods: list[nn.Module] = [self.conv1, self.bn1]
        return mods + [getattr(self, f"layer{i}") for i in range(1, upto + 1)]


def to_single_channel(state_dict: dict) -> dict:
    """A 3-channel ResNet state_dict with ``conv1.weight`` summed over its input channels."""
    sd = dict(state_dict)
    w = sd["conv1.weight"]
    if w.shape[1] == 3:
        sd["conv1.weight"] = w.sum(dim=1, keepdim=True)
    return sd


def load_imagenet(net: ResNet18, state_dict: dict, source: str = "checkpoint") -> ResNet18:
    """Load a torchvision ResNet-18 state_dict strictly into ``net`` (keys beyond ``net``'s last
    stage and the classifier are dropped first; a 1-channel net gets the summed first conv)."""
    keep = set(net.state_dict())
    sd = {k: v for k, v in state_dict.items()
          if k in keep or not (k.startswith("fc.") or any(k.startswith(f"layer{i}.") for i in range(net.last_stage + 1, 5)))}
    if net.conv1.in_channels == 1:
        sd = to_single_channel(sd)
    try:
        net.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{source}: not a ResNet-18 state_dict in torchvision's layout: {e}") from e
    return net
