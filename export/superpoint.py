"""SuperPoint (DeTone, Malisiewicz, Rabinovich, CVPRW 2018): a VGG-style encoder to 1/8
resolution (conv1a..conv4b, three 2x2 max-pools), a detector head (convPa 3x3 -> convPb 1x1, 65
channels: an 8x8 cell plus a dustbin) and a descriptor head (convDa 3x3 -> convDb 1x1, 256-d,
L2-normalised). Gray input in [0, 1].

Two public checkpoint layouts load into this one module by an explicit key/shape mapping, strictly:
- ``magicleap``: Magic Leap's ``superpoint_v1.pth`` (keys ``conv1a.weight`` ... ``convDb.bias``;
  conv -> ReLU, no normalisation).
- ``open``: the MIT-licensed "SuperPoint open" re-implementation (rpautrat/SuperPoint, glue-factory
  ``superpoint_open``; keys ``backbone.{i}.{j}.conv|bn.*``, ``detector.{0,1}.*``,
  ``descriptor.{0,1}.*``; each layer conv -> ReLU -> BatchNorm(eps 1e-3), the two 1x1 head layers
  conv -> BatchNorm without ReLU).
The module's own parameter names are Magic Leap's, plus ``bn<name>`` BatchNorms for ``open``.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .xfeat import depth_to_space

ENCODER = [("1a", 1, 64), ("1b", 64, 64), ("2a", 64, 64), ("2b", 64, 64),
           ("3a", 64, 128), ("3b", 128, 128), ("4a", 128, 128), ("4b", 128, 128)]
HEADS = [("Pa", 128, 256, 3), ("Pb", 256, 65, 1), ("Da", 128, 256, 3), ("Db", 256, 256, 1)]
LAYOUTS = ("magicleap", "open")


class SuperPoint(nn.Module):
    """Dense SuperPoint: forward(x) -> (keypoint_prob B x 1 x H x W, descriptors B x 256 x H/8 x W/8)."""

    output_names = ("keypoint_prob", "descriptors")

    def __init__(self, layout: str = "magicleap"):
        super().__init__()
        if layout not in LAYOUTS:
            raise ValueError(f"unknown SuperPoint layout {layout!r}; one of {LAYOUTS}")
        self.layout = layout
        bn = layout == "open"
        for name, cin, cout in ENCODER:
            setattr(self, f"conv{name}", nn.Conv2d(cin, cout, 3, padding=1))
            if bn:
                setattr(self, f"bn{name}", nn.BatchNorm2d(cout, eps=1e-3))
        for name, cin, cout, k in HEADS:
            setattr(self, f"conv{name}", nn.Conv2d(cin, cout, k, padding=(k - 1) // 2))
            if bn:
                setattr(self, f"bn{name}", nn.BatchNorm2d(cout, eps=1e-3))

    def _layer(self, name: str, x: torch.Tensor, relu: bool = True) -> torch.Tensor:
        x = getattr(self, f"conv{name}")(x)
        if relu:
            x = F.relu(x)
        if self.layout == "open":
            x = getattr(self, f"bn{name}")(x)
        return x

    def forward(self, x: torch.Tensor):
        if x.shape[1] == 3:   # RGB in [0, 1] -> gray (ITU-R 601 weights)
            w = torch.tensor([0.299, 0.587, 0.114], dtype=x.dtype).view(1, 3, 1, 1)
            x = (x * w).sum(1, keepdim=True)
        for i, (name, _, _) in enumerate(ENCODER):
            x = self._layer(name, x)
            if name.endswith("b") and i < len(ENCODER) - 1:
                x = F.max_pool2d(x, 2, 2)
        logits = self._layer("Pb", self._layer("Pa", x), relu=False)
        prob = depth_to_space(torch.softmax(logits, dim=1)[:, :64])
        desc = self._layer("Db", self._layer("Da", x), relu=False)
        return prob, F.normalize(desc, p=2.0, dim=1)


def _open_names() -> dict[str, str]:
    """Our layer name -> the "SuperPoint open" module prefix."""
    m = {}
    for i, (name, _, _) in enumerate(ENCODER):
        m[name] = f"backbone.{i // 2}.{i % 2}"
    m.update({"Pa": "detector.0", "Pb": "detector.1", "Da": "descriptor.0", "Db": "descriptor.1"})
    return m


def key_mapping(layout: str) -> dict[str, str]:
    """Checkpoint key -> our parameter/buffer name, for every key the layout must contain."""
    names = [n for n, _, _ in ENCODER] + [n for n, _, _, _ in HEADS]
    if layout == "magicleap":
        return {f"conv{n}.{p}": f"conv{n}.{p}" for n in names for p in ("weight", "bias")}
    if layout == "open":
        out = {}
        for n, pre in _open_names().items():
            for p in ("weight", "bias"):
                out[f"{pre}.conv.{p}"] = f"conv{n}.{p}"
            for p in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
                out[f"{pre}.bn.{p}"] = f"bn{n}.{p}"
        return out
    raise ValueError(f"unknown SuperPoint layout {layout!r}")


def detect_layout(state_dict: dict) -> str:
    if "conv1a.weight" in state_dict:
        return "magicleap"
    if "backbone.0.0.conv.weight" in state_dict:
        return "open"
    raise ValueError("neither the Magic Leap (conv1a...) nor the SuperPoint-open (backbone.0.0.conv...) layout")


def convert_state_dict(state_dict: dict, layout: str | None = None, source: str = "checkpoint") -> tuple[dict, str]:
    """Rename a public checkpoint to our names; every key must be mapped and every shape match."""
    sd = state_dict.get("model", state_dict) if isinstance(state_dict, dict) else state_dict
    try:
        layout = layout or detect_layout(sd)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from e
    mapping = key_mapping(layout)
    extra = sorted(set(sd) - set(mapping))
    missing = sorted(set(mapping) - set(sd))
    if extra or missing:
        raise ValueError(f"{source}: not a complete {layout} SuperPoint checkpoint "
                         f"(missing {missing[:4]}{'...' if len(missing) > 4 else ''}, "
                         f"unexpected {extra[:4]}{'...' if len(extra) > 4 else ''})")
    ref = SuperPoint(layout).state_dict()
    out = {}
    for k, ours in mapping.items():
        if tuple(sd[k].shape) != tuple(ref[ours].shape):
            raise ValueError(f"{source}: {k} has shape {tuple(sd[k].shape)}, SuperPoint needs {tuple(ref[ours].shape)}")
        out[ours] = sd[k]
    return out, layout


def load_superpoint(weights, layout: str | None = None) -> SuperPoint:
    """SuperPoint with a checkpoint in either public layout, loaded strictly, eval mode."""
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: SuperPoint weights not found")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{path}: not a loadable torch state_dict ({e})") from e
    ours, layout = convert_state_dict(sd, layout, str(path))
    net = SuperPoint(layout)
    net.load_state_dict(ours, strict=True)
    return net.eval()
