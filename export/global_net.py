"""The global branch: backbone -> NetVLAD (K = 64) -> optional whitening -> L2-normalised vector.

Configuration is data (``CONFS``); a branch is rebuilt from its ``conf`` alone, so checkpoints and
exported models carry the conf they were made with. Backbones:
- ``xfeat``: the pretrained XFeat trunk (fused 1/8-resolution, 64-channel map), frozen; RGB.
- ``resnet18``: torchvision-compatible ResNet-18 (``resnet.py``), 3 channels for RGB, 1 for depth;
  ``last_stage`` 3 stops after layer3 (256 channels). ``train_from`` k freezes the stem and the
  layers before layer k (their outputs are computed once and cached during training); None trains
  the whole backbone. The default depth conf trains layer3 and NetVLAD on 128x160 inputs (the
  CPU budget of this project: see docs/training.md for the measured costs).
The depth input rule (``depth``) is the one the runtime applies (``runtime/preprocess.py``):
inverse depth min_m / z, clipped to [min_m, max_m], invalid pixels 0.
"""
from __future__ import annotations

import copy

import torch
from torch import nn

from .netvlad import NetVLAD, Whitening
from .resnet import ResNet18
from .xfeat import XFeat, load_xfeat

IMAGENET = {"scale": 1.0 / 255.0, "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}

CONFS = {
    "rgb": {
        "modality": "rgb", "backbone": "xfeat", "height": 224, "width": 224, "clusters": 64,
        "whiten": None, "normalize": {"scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]},
    },
    "rgb-resnet18": {
        "modality": "rgb", "backbone": "resnet18", "last_stage": 3, "height": 224, "width": 224,
        "clusters": 64, "whiten": None, "normalize": IMAGENET,
    },
    "depth": {
        "modality": "depth", "backbone": "resnet18", "last_stage": 3, "height": 128, "width": 160,
        "train_from": 3, "clusters": 64, "whiten": None,
        "depth": {"rule": "inverse", "min_m": 0.3, "max_m": 8.0},
        "normalize": {"scale": 1.0, "mean": [0.3], "std": [0.25]},
    },
}


def make_conf(name: str = "rgb", **overrides) -> dict:
    if name not in CONFS:
        raise ValueError(f"unknown global conf {name!r}; one of {', '.join(CONFS)}")
    conf = copy.deepcopy(CONFS[name])
    conf.update({k: v for k, v in overrides.items() if v is not None})
    return conf


class XFeatTrunk(nn.Module):
    """XFeat's fused feature map as a frozen backbone (always in eval mode, no gradients)."""
    out_channels = 64
    stride = 8

    def __init__(self, net: XFeat):
        super().__init__()
        self.net = net
        for p in self.net.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        self.net.eval()
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.trunk(x)


def make_backbone(conf: dict, xfeat_weights=None) -> nn.Module:
    if conf["backbone"] == "xfeat":
        if conf["modality"] != "rgb":
            raise ValueError("the xfeat backbone is an RGB backbone")
        return XFeatTrunk(load_xfeat(xfeat_weights) if xfeat_weights else XFeat().eval())
    if conf["backbone"] == "resnet18":
        cin = 1 if conf["modality"] == "depth" else 3
        return ResNet18(in_channels=cin, last_stage=int(conf.get("last_stage", 4)))
    raise ValueError(f"unknown backbone {conf['backbone']!r}")


class GlobalNet(nn.Module):
    """forward(x) = head(frozen(x)): ``frozen`` is the part that never trains (the XFeat trunk, or
    a ResNet's stem and first layers under ``train_from``; identity when everything trains), so
    training can cache its output once; ``head`` is the rest of the backbone, NetVLAD, whitening."""

    def __init__(self, conf: dict, xfeat_weights=None):
        super().__init__()
        self.conf = conf
        self.backbone = make_backbone(conf, xfeat_weights)
        self.netvlad = NetVLAD(self.backbone.out_channels, int(conf["clusters"]))
        w = conf.get("whiten")
        self.whiten = Whitening(self.netvlad.out_dim, int(w)) if w else None
        self.split = 0          # ResNet stages 0..split-1 are frozen (0: none)
        if isinstance(self.backbone, ResNet18) and conf.get("train_from"):
            self.split = int(conf["train_from"])
            if not 1 <= self.split <= self.backbone.last_stage:
                raise ValueError(f"train_from {self.split} outside 1..{self.backbone.last_stage}")
            for m in self.backbone.stage_modules(self.split - 1):
                for p in m.parameters():
                    p.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.split:
            for m in self.backbone.stage_modules(self.split - 1):
                m.eval()
        return self

    @property
    def out_dim(self) -> int:
        return self.whiten.fc.out_features if self.whiten is not None else self.netvlad.out_dim

    @property
    def frozen_backbone(self) -> bool:
        """True when part of the backbone is frozen (its output is worth caching)."""
        return isinstance(self.backbone, XFeatTrunk) or self.split > 0

    def frozen(self, x: torch.Tensor) -> torch.Tensor:
        if isinstance(self.backbone, XFeatTrunk):
            return self.backbone(x)
        if self.split:
            return self.backbone.stages(x, 0, self.split - 1)
        return x

    def local_features(self, f: torch.Tensor) -> torch.Tensor:
        """The backbone's output map from the frozen part's output."""
        if isinstance(self.backbone, XFeatTrunk):
            return f
        if self.split:
            return self.backbone.stages(f, self.split, self.backbone.last_stage)
        return self.backbone(f)

    def head(self, f: torch.Tensor) -> torch.Tensor:
        d = self.netvlad(self.local_features(f))
        return self.whiten(d) if self.whiten is not None else d

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.frozen(x))


def model_metadata(conf: dict) -> dict:
    """The ``rgbd_reloc.*`` metadata (minus export settings) of a global branch with ``conf``."""
    depth = conf["modality"] == "depth"
    meta = {
        "kind": "global-depth" if depth else "global-rgb",
        "name": f"netvlad-{conf['backbone']}-{conf['modality']}",
        "input": {"name": "image", "layout": "NCHW", "channels": "depth" if depth else "rgb", "dtype": "float32"},
        "size_rule": {"mode": "fixed", "height": int(conf["height"]), "width": int(conf["width"])},
        "normalize": conf["normalize"],
        "conf": conf,
    }
    if depth:
        meta["depth"] = dict(conf["depth"], invalid="0 before normalisation; downsampling averages valid pixels only")
    return meta
