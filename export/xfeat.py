"""XFeat (Potje et al., CVPR 2024, "XFeat: Accelerated Features for Lightweight Image Matching").

The network written from the paper's description and the parameter names/shapes of the public
Apache-2.0 checkpoint (``verlab/accelerated_features``), so that checkpoint loads with a strict
``load_state_dict``. Only the dense part is here: a grayscale image goes in; out come the 64-d
descriptor map at 1/8 resolution, the 65-channel keypoint logits (an 8x8 cell plus a dustbin) and
the reliability map. Sparse post-processing (NMS, top-k, sampling) lives in the runtime, in NumPy.

``XFeatDense`` wraps the network in the form that is exported to ONNX: full-resolution keypoint
probabilities (softmax over the cell, dustbin dropped, depth-to-space), reliability, and the
descriptor map L2-normalised per pixel.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from rgbd_reloc.runtime.inference.onnx_model import sha256_file  # noqa: F401  (one checksum for both sides)
from torch import nn

CELL = 8          # the keypoint head predicts one of 8x8 positions per cell (or "none")
DESC_DIM = 64


class BasicLayer(nn.Module):
    """Conv -> BatchNorm (no affine) -> ReLU, the only building block of XFeat."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, padding: int = 1):
        super().__init__()
        self.layer = nn.Sequential(
            nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False),
            nn.BatchNorm2d(cout, affine=False),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer(x)


def space_to_depth(x: torch.Tensor, cell: int = CELL) -> torch.Tensor:
    """(B, C, H, W) -> (B, C*cell*cell, H/cell, W/cell), channel index = c*cell^2 + dy*cell + dx."""
    b, c, h, w = x.shape
    x = x.reshape(b, c, h // cell, cell, w // cell, cell)
    x = x.permute(0, 1, 3, 5, 2, 4)
    return x.reshape(b, c * cell * cell, h // cell, w // cell)


def depth_to_space(x: torch.Tensor, cell: int = CELL) -> torch.Tensor:
    """(B, cell*cell, h, w) -> (B, 1, h*cell, w*cell), the inverse of ``space_to_depth`` for C = 1."""
    b, _, h, w = x.shape
    x = x.reshape(b, cell, cell, h, w).permute(0, 3, 1, 4, 2)
    return x.reshape(b, 1, h * cell, w * cell)


class XFeat(nn.Module):
    """The XFeat backbone and heads. Input (B, 1 or 3, H, W) in [0, 1], H and W multiples of 32."""

    def __init__(self):
        super().__init__()
        self.norm = nn.InstanceNorm2d(1)
        self.skip1 = nn.Sequential(nn.AvgPool2d(4, stride=4), nn.Conv2d(1, 24, 1))
        self.block1 = nn.Sequential(
            BasicLayer(1, 4), BasicLayer(4, 8, stride=2), BasicLayer(8, 8), BasicLayer(8, 24, stride=2))
        self.block2 = nn.Sequential(BasicLayer(24, 24), BasicLayer(24, 24))
        self.block3 = nn.Sequential(
            BasicLayer(24, 64, stride=2), BasicLayer(64, 64), BasicLayer(64, 64, kernel=1, padding=0))
        self.block4 = nn.Sequential(BasicLayer(64, 64, stride=2), BasicLayer(64, 64), BasicLayer(64, 64))
        self.block5 = nn.Sequential(
            BasicLayer(64, 128, stride=2), BasicLayer(128, 128), BasicLayer(128, 128),
            BasicLayer(128, 64, kernel=1, padding=0))
        self.block_fusion = nn.Sequential(BasicLayer(64, 64), BasicLayer(64, 64), nn.Conv2d(64, 64, 1))
        self.heatmap_head = nn.Sequential(
            BasicLayer(64, 64, kernel=1, padding=0), BasicLayer(64, 64, kernel=1, padding=0),
            nn.Conv2d(64, 1, 1), nn.Sigmoid())
        self.keypoint_head = nn.Sequential(
            BasicLayer(64, 64, kernel=1, padding=0), BasicLayer(64, 64, kernel=1, padding=0),
            BasicLayer(64, 64, kernel=1, padding=0), nn.Conv2d(64, 65, 1))
        # The matcher MLP of the semi-dense mode: kept so the checkpoint loads strictly; unused here.
        layers: list[nn.Module] = []
        dims = [128, 512, 512, 512, 512]
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.BatchNorm1d(b, affine=False), nn.ReLU(inplace=True)]
        layers.append(nn.Linear(512, 64))
        self.fine_matcher = nn.Sequential(*layers)

    def normalize_input(self, x: torch.Tensor) -> torch.Tensor:
        """Grayscale as the channel mean, then per-image instance normalisation."""
        if x.shape[1] != 1:
            x = x.mean(dim=1, keepdim=True)
        return self.norm(x)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """The fused 1/8-resolution feature map (B, 64, H/8, W/8), before any head."""
        x = self.normalize_input(x)
        return self._trunk(x)

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.block1(x)
        x2 = self.block2(x1 + self.skip1(x))
        x3 = self.block3(x2)
        x4 = self.block4(x3)
        x5 = self.block5(x4)
        size = (x3.shape[-2], x3.shape[-1])
        x4 = F.interpolate(x4, size, mode="bilinear", align_corners=False)
        x5 = F.interpolate(x5, size, mode="bilinear", align_corners=False)
        return self.block_fusion(x3 + x4 + x5)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (descriptor map B x 64 x H/8 x W/8 (not normalised), keypoint logits
        B x 65 x H/8 x W/8, reliability B x 1 x H/8 x W/8)."""
        x = self.normalize_input(x)
        feats = self._trunk(x)
        reliability = self.heatmap_head(feats)
        logits = self.keypoint_head(space_to_depth(x))
        return feats, logits, reliability


class XFeatDense(nn.Module):
    """The exported form: (keypoint probability B x 1 x H x W, reliability B x 1 x H/8 x W/8,
    descriptors B x 64 x H/8 x W/8 L2-normalised over channels)."""

    output_names = ("keypoint_prob", "reliability", "descriptors")

    def __init__(self, net: XFeat):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor):
        feats, logits, reliability = self.net(x)
        prob = torch.softmax(logits, dim=1)[:, :CELL * CELL]
        heat = depth_to_space(prob)
        desc = F.normalize(feats, p=2.0, dim=1, eps=1e-12)
        return heat, reliability, desc


def load_xfeat(weights) -> XFeat:
    """XFeat with the checkpoint at ``weights`` loaded strictly, in eval mode.

    The file must be a plain state_dict (loaded with ``weights_only=True``); a missing file, a
    pickle with code, or any missing/unexpected/mis-shaped key is a clear error naming the file.
    """
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: XFeat weights not found")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file named
        raise ValueError(f"{path}: not a loadable torch state_dict ({e})") from e
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: expected a state_dict, got {type(sd).__name__}")
    net = XFeat()
    try:
        net.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{path}: does not match the XFeat architecture: {e}") from e
    return net.eval()
