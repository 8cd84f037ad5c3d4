"""Image -> network input, configured only from a model's metadata (``rgbd_reloc.*`` props).

The export side imports this module to build its reference inputs, so torch and onnxruntime see
the same tensors. Nothing here has a constant of its own about a particular network: channel order,
size rule, normalisation and the depth rule all come from the model.

Size rules (``rgbd_reloc.size_rule``):
- ``{"mode": "fixed", "height": H, "width": W}``: resized to exactly H x W.
- ``{"mode": "multiple", "of": M, "max_side": S?}``: optionally scaled down so the longer side is
  at most S, then resized to the nearest lower multiple of M in each axis (at least M).

Depth rules (``rgbd_reloc.depth``), depth in metres with 0 = invalid:
- ``{"rule": "inverse", "min_m": a, "max_m": b}``: valid z is clipped to [a, b] and mapped to a / z
  (1 at a, a/b at b); invalid pixels become 0, so "no measurement" is a value of its own that no
  valid pixel takes. Downsampling averages valid pixels only (a pixel with no valid source is 0).
- ``{"rule": "clip", "min_m": a, "max_m": b}``: z clipped to [a, b] and scaled to (z - a)/(b - a)
  in [0, 1], invalid -> 0 likewise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.errors import InputError, ModelError


@dataclass(frozen=True)
class Resize:
    """How a network input relates to the original image: ``orig = (net + 0.5) * s - 0.5``."""
    orig_w: int
    orig_h: int
    net_w: int
    net_h: int

    @property
    def sx(self) -> float:
        return self.orig_w / self.net_w

    @property
    def sy(self) -> float:
        return self.orig_h / self.net_h

    def to_original(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates in the network input -> pixel coordinates in the original image."""
        uv = np.asarray(uv, dtype=np.float32).reshape(-1, 2)
        s = np.array([self.sx, self.sy], np.float32)
        return (uv + 0.5) * s - 0.5


def _network_size(height: int, width: int, size_rule: dict) -> tuple[int, int]:
    """(net_h, net_w) of an image of the given size under ``size_rule``."""
    mode = size_rule.get("mode")
    if mode == "fixed":
        return int(size_rule["height"]), int(size_rule["width"])
    if mode == "multiple":
        m = int(size_rule.get("of", 1))
        h, w = float(height), float(width)
        cap = size_rule.get("max_side")
        if cap and max(h, w) > cap:
            s = float(cap) / max(h, w)
            h, w = h * s, w * s
        return max(m, int(h) // m * m), max(m, int(w) // m * m)
    raise ModelError(f"unknown size rule {size_rule!r}")


def _resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    if img.shape[0] == h and img.shape[1] == w:
        return img
    shrink = h < img.shape[0] and w < img.shape[1]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def prepare_color(image_bgr: np.ndarray, meta: dict) -> tuple[np.ndarray, Resize]:
    """A BGR uint8 (or gray) image -> (1, C, H, W) float32 input and its ``Resize``."""
    img = np.asarray(image_bgr)
    if img.dtype != np.uint8:
        raise InputError(f"colour image must be uint8, got {img.dtype}")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3):
        raise InputError(f"colour image must be HxW, HxWx1 or HxWx3, got shape {img.shape}")
    inp = meta["input"]
    channels = inp.get("channels", "rgb")
    h0, w0 = img.shape[:2]
    hn, wn = _network_size(h0, w0, meta["size_rule"])
    if channels not in ("gray", "rgb", "bgr"):
        raise ModelError(f"model input channels {channels!r} is not a colour layout")
    if channels == "gray" and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    # resize (per channel, so the channel order does not matter), then one plane per channel:
    # splitting planes costs a tenth of flipping and transposing the interleaved image
    img = _resize(np.ascontiguousarray(img), hn, wn)
    if img.ndim == 2:
        img = img[:, :, None]
    if channels == "gray":
        planes = [img[:, :, 0]]
    elif img.shape[2] == 1:
        planes = [img[:, :, 0]] * 3
    else:
        planes = list(cv2.split(img))             # B, G, R
        if channels == "rgb":
            planes.reverse()
    x = _normalize_chw(planes, meta.get("normalize", {}))
    return x[None], Resize(w0, h0, wn, hn)


def _normalize_chw(img, norm: dict) -> np.ndarray:
    """(C, H, W) (or a list of C planes) -> float32 (x * scale - mean) / std per channel, in one
    pass per channel."""
    c = len(img)
    scale = float(norm.get("scale", 1.0))
    mean = np.asarray(norm.get("mean", [0.0] * c), np.float64).reshape(-1)
    std = np.asarray(norm.get("std", [1.0] * c), np.float64).reshape(-1)
    if mean.size == 1 and c > 1:
        mean, std = np.repeat(mean, c), np.repeat(std, c)
    if mean.size != c or std.size != c:
        raise ModelError(f"normalisation {norm!r} does not fit {c} channels")
    out = np.empty((c,) + tuple(np.shape(img[0])), np.float32)
    for i in range(c):
        a, b = scale / std[i], -mean[i] / std[i]
        np.multiply(img[i], np.float32(a), out=out[i], casting="unsafe")
        if b != 0.0:
            out[i] += np.float32(b)
    return out


def depth_to_unit(depth_m: np.ndarray, rule: dict) -> tuple[np.ndarray, np.ndarray]:
    """Depth in metres -> (values in [0, 1] by the depth rule, valid mask); invalid -> 0."""
    z = np.asarray(depth_m, dtype=np.float32)
    valid = np.isfinite(z) & (z > 0)
    a, b = float(rule["min_m"]), float(rule["max_m"])
    zc = np.clip(np.where(valid, z, b), a, b)
    name = rule.get("rule")
    if name == "inverse":
        v = a / zc
    elif name == "clip":
        v = (zc - a) / (b - a)
    else:
        raise ModelError(f"unknown depth rule {rule!r}")
    return np.where(valid, v, 0.0).astype(np.float32), valid


def prepare_depth(depth_m: np.ndarray, meta: dict) -> tuple[np.ndarray, Resize]:
    """A depth image in metres (0 = invalid) -> (1, 1, H, W) float32 input and its ``Resize``."""
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise InputError(f"depth image must be HxW, got shape {d.shape}")
    h0, w0 = d.shape
    hn, wn = _network_size(h0, w0, meta["size_rule"])
    v, valid = depth_to_unit(d, meta["depth"])
    if (hn, wn) != (h0, w0):
        # Average valid pixels only, so invalid holes do not bleed into their neighbours.
        num = cv2.resize(v, (wn, hn), interpolation=cv2.INTER_AREA)
        den = cv2.resize(valid.astype(np.float32), (wn, hn), interpolation=cv2.INTER_AREA)
        v = np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    x = _normalize_chw(v[None], meta.get("normalize", {}))
    return x[None], Resize(w0, h0, wn, hn)


def prepare(image: np.ndarray, meta: dict) -> tuple[np.ndarray, Resize]:
    """The input of the model described by ``meta``: depth for a depth model, colour otherwise."""
    if meta["input"].get("channels") == "depth":
        return prepare_depth(image, meta)
    return prepare_color(image, meta)
