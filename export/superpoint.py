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
A third layout, ``bn``, is the one ``reloc-train superpoint`` trains: conv -> BatchNorm -> ReLU,
and the two 1x1 output layers plain convolutions. A BatchNorm on the output logits (``open``)
holds every logit channel at the scale of its affine parameters, which Adam moves by about the
learning rate per step: with it the detector loss fell from 4.35 to 3.8 in 120 steps, without it
to 0.18 (docs/training.md).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .checkpoint import read_state
from .xfeat import depth_to_space

# Channel widths (conv1, conv2, conv3, conv4, head, descriptor): the paper's, and the narrower
# network the project trains on a 2-core CPU (6.7x the paper's training images per second at
# 120x160 on this machine; docs/training.md). Both public checkpoints have the paper's.
WIDTHS = {"paper": (64, 64, 128, 128, 256, 256), "cpu": (16, 32, 64, 64, 128, 256)}
LAYOUTS = ("magicleap", "open", "bn")
PUBLIC_LAYOUTS = ("magicleap", "open")
OUTPUT_LAYERS = ("Pb", "Db")
TRAINED_FORMAT = "rgbd-reloc-superpoint/1"      # the checkpoints reloc-train superpoint writes


def layers(widths=WIDTHS["paper"]) -> tuple[list, list]:
    """(encoder [(name, in, out)], heads [(name, in, out, kernel)]) for the given widths."""
    c1, c2, c3, c4, ch, d = (int(v) for v in widths)
    enc = [("1a", 1, c1), ("1b", c1, c1), ("2a", c1, c2), ("2b", c2, c2),
           ("3a", c2, c3), ("3b", c3, c3), ("4a", c3, c4), ("4b", c4, c4)]
    heads = [("Pa", c4, ch, 3), ("Pb", ch, 65, 1), ("Da", c4, ch, 3), ("Db", ch, d, 1)]
    return enc, heads


ENCODER, HEADS = layers()


class SuperPoint(nn.Module):
    """Dense SuperPoint: forward(x) -> (keypoint_prob B x 1 x H x W, descriptors B x 256 x H/8 x W/8)."""

    output_names = ("keypoint_prob", "descriptors")

    def __init__(self, layout: str = "magicleap", widths=WIDTHS["paper"]):
        super().__init__()
        if layout not in LAYOUTS:
            raise ValueError(f"unknown SuperPoint layout {layout!r}; one of {LAYOUTS}")
        self.layout = layout
        self.trained: dict | None = None      # stage, conf, step of a reloc-train checkpoint
        self.widths = tuple(int(v) for v in widths)
        encoder, heads = layers(self.widths)
        for name, cin, cout in encoder:
            setattr(self, f"conv{name}", nn.Conv2d(cin, cout, 3, padding=1))
            if self._has_bn(name):
                setattr(self, f"bn{name}", nn.BatchNorm2d(cout, eps=1e-3))
        for name, cin, cout, k in heads:
            setattr(self, f"conv{name}", nn.Conv2d(cin, cout, k, padding=(k - 1) // 2))
            if self._has_bn(name):
                setattr(self, f"bn{name}", nn.BatchNorm2d(cout, eps=1e-3))

    def _has_bn(self, name: str) -> bool:
        return self.layout == "open" or (self.layout == "bn" and name not in OUTPUT_LAYERS)

    def _layer(self, name: str, x: torch.Tensor, relu: bool = True) -> torch.Tensor:
        x = getattr(self, f"conv{name}")(x)
        if self.layout == "bn" and self._has_bn(name):
            x = getattr(self, f"bn{name}")(x)
        if relu:
            x = F.relu(x)
        if self.layout == "open":
            x = getattr(self, f"bn{name}")(x)
        return x

    def heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(detector logits B x 65 x H/8 x W/8, raw descriptors B x D x H/8 x W/8): what training uses."""
        if x.shape[1] == 3:   # RGB in [0, 1] -> gray (ITU-R 601 weights)
            w = torch.tensor([0.299, 0.587, 0.114], dtype=x.dtype).view(1, 3, 1, 1)
            x = (x * w).sum(1, keepdim=True)
        for i, (name, _, _) in enumerate(ENCODER):
            x = self._layer(name, x)
            if name.endswith("b") and i < len(ENCODER) - 1:
                x = F.max_pool2d(x, 2, 2)
        return self._layer("Pb", self._layer("Pa", x), relu=False), self._layer("Db", self._layer("Da", x), relu=False)

    def forward(self, x: torch.Tensor):
        logits, desc = self.heads(x)
        prob = depth_to_space(torch.softmax(logits, dim=1)[:, :64])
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
    raise ValueError(f"unknown public SuperPoint layout {layout!r}; one of {PUBLIC_LAYOUTS}")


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


def trained_network(state: dict, source: str = "checkpoint") -> SuperPoint:
    """The network of a ``reloc-train superpoint`` checkpoint dict (its layout and widths), with
    ``trained`` set to its stage, conf and step."""
    net = SuperPoint(state["layout"], state["widths"])
    try:
        net.load_state_dict(state["state_dict"], strict=True)
    except RuntimeError as e:
        raise ValueError(f"{source}: state_dict does not fit its widths {state['widths']}: {e}") from e
    net.trained = {k: state[k] for k in ("stage", "conf", "step")}
    return net


def load_superpoint(weights, layout: str | None = None) -> SuperPoint:
    """SuperPoint with a checkpoint in either public layout, or one ``reloc-train superpoint``
    wrote (its own layout and widths), loaded strictly, eval mode."""
    sd = read_state(weights, "SuperPoint checkpoint")
    if isinstance(sd, dict) and sd.get("format") == TRAINED_FORMAT:
        return trained_network(sd, str(weights)).eval()
    ours, layout = convert_state_dict(sd, layout, str(weights))
    net = SuperPoint(layout)
    net.load_state_dict(ours, strict=True)
    return net.eval()
