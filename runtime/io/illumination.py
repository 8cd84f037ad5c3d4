"""Illumination-modified copies of colour frames: the seed report's recipe and a dark room.

``seed_modify`` is the seed report's modification (§4.1, DESIGN.md): 40 % of images unmodified,
the rest get a brightness factor from [0.4, 1.0], a gamma from [0.6, 1.4] and, chosen uniformly,
no tint, a warm tint or a cool tint blended with ``cv2.addWeighted``. ``dark_modify`` is a poorly
lit room: brightness 0.1-0.3, gamma 1.0-1.5, then shot and read noise. Both draw from the
generator they are given in a fixed order, so the same seed gives the same images (and the same
draws as the benchmark protocols ``*-im`` / ``*-dark`` of ``shared/tools/make_split.py``).

``illuminate_dir`` writes a modified copy of a frame directory; depth and poses are copied
untouched. Runtime code: NumPy and OpenCV only.
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..core.errors import InputError
from .frames import FrameSource, FrameWriter, open_frames

# The seed recipe's constants.
UNMODIFIED_SHARE = 0.4


BRIGHTNESS_RANGE = (0.4, 1.0)


GAMMA_RANGE = (0.6, 1.4)


TINTS = ("none", "warm", "cool")


TINT_BGR = {"warm": (40, 120, 255), "cool": (255, 150, 60)}


TINT_WEIGHT = 0.2  # cv2.addWeighted(image, 1 - w, tint layer, w, 0)


# The dark preset's constants.
DARK_BRIGHTNESS_RANGE = (0.1, 0.3)


DARK_GAMMA_RANGE = (1.0, 1.5)


SHOT_NOISE_GAIN = 0.5     # variance per unit of signal (DN)


READ_NOISE_VAR = 4.0      # DN^2


def _brightness_gamma(img: np.ndarray, brightness: float, gamma: float) -> np.ndarray:
    """brightness * (img / 255) ** gamma * 255 in float32 (not yet clipped or rounded)."""
    x = img.astype(np.float32) / np.float32(255.0)
    return np.float32(brightness) * np.power(x, np.float32(gamma)) * np.float32(255.0)


def _check_image(img: np.ndarray) -> None:
    if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
        raise InputError(f"expected an HxWx3 uint8 BGR image, got {getattr(img, 'dtype', type(img))} "
                         f"with shape {getattr(img, 'shape', None)}")


def seed_modify(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """The seed report's illumination modification of one BGR image; returns (image, note).

    The note is ``"none"`` for an unmodified image, else ``"b=... g=... tint=..."``.
    """
    _check_image(img)
    if rng.random() < UNMODIFIED_SHARE:
        return img.copy(), "none"
    brightness = float(rng.uniform(*BRIGHTNESS_RANGE))
    gamma = float(rng.uniform(*GAMMA_RANGE))
    tint = TINTS[int(rng.integers(len(TINTS)))]
    out = np.clip(_brightness_gamma(img, brightness, gamma), 0, 255).astype(np.uint8)
    if tint != "none":
        layer = np.empty_like(out)
        layer[:] = TINT_BGR[tint]
        out = cv2.addWeighted(out, 1.0 - TINT_WEIGHT, layer, TINT_WEIGHT, 0)
    return out, f"b={brightness:.3f} g={gamma:.3f} tint={tint}"


def dark_modify(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """A poorly lit room: brightness 0.1-0.3, gamma 1.0-1.5, then shot and read noise."""
    _check_image(img)
    brightness = float(rng.uniform(*DARK_BRIGHTNESS_RANGE))
    gamma = float(rng.uniform(*DARK_GAMMA_RANGE))
    x = _brightness_gamma(img, brightness, gamma)
    sigma = np.sqrt(np.maximum(x, 0.0) * SHOT_NOISE_GAIN + READ_NOISE_VAR)
    x = x + rng.normal(0.0, 1.0, x.shape) * sigma
    return np.clip(np.round(x), 0, 255).astype(np.uint8), f"dark b={brightness:.3f} g={gamma:.3f}"


PRESETS: dict[str, Callable[[np.ndarray, np.random.Generator], tuple[np.ndarray, str]]] = {
    "seed": seed_modify,
    "dark": dark_modify,
}


def illuminate_dir(src, dst, seed: int = 0, preset: str = "seed", progress=None) -> FrameSource:
    """Write ``dst``, a native copy of frame directory ``src`` with every colour image modified.

    Frames are modified in order with one generator ``np.random.default_rng(seed)``. Modified
    colour is written as PNG; an image the recipe leaves unmodified is copied as its file. Depth
    files and timestamps are copied untouched (a native source's ``poses.txt`` byte for byte; a
    TUM or 7-Scenes source's 65535 "invalid" depth becomes 0, the native convention). The note of
    every frame goes to ``dst/illumination.txt``. Returns the written directory opened.
    """
    if preset not in PRESETS:
        raise InputError(f"unknown illumination preset {preset!r}; one of {', '.join(PRESETS)}")
    modify = PRESETS[preset]
    source = open_frames(src)
    dst = Path(dst)
    if dst.resolve() == source.root.resolve():
        raise InputError(f"{dst}: destination is the source directory; choose another folder")
    rng = np.random.default_rng(seed)
    copy_poses = source.layout == "native" and (source.root / "poses.txt").is_file()
    notes = []
    frames = source if progress is None else progress(source)
    with FrameWriter(dst, source.intrinsics, depth_scale=source.depth_scale, color_ext=".png",
                     extra_meta={"illumination": {"preset": preset, "seed": int(seed)}}) as w:
        for fr in frames:
            img, note = modify(fr.color(), rng)
            colour = fr.color_path if note == "none" else img
            if fr.depth_path is None:
                depth, raw = None, False
            elif fr.invalid_values != (0,):
                d = fr.depth_raw()
                for v in fr.invalid_values:
                    if v != 0:
                        d = np.where(d == v, 0, d).astype(np.uint16)
                depth, raw = d, True
            else:
                depth, raw = fr.depth_path, False
            i = w.add(colour, depth, fr.timestamp, None if copy_poses else fr.pose, depth_is_raw=raw)
            notes.append(f"{i} {fr.name} {note}")
    if copy_poses:
        shutil.copyfile(source.root / "poses.txt", dst / "poses.txt")
    (dst / "illumination.txt").write_text(
        f"# preset {preset}, seed {seed}, source {source.root}\n# index source_name modification\n"
        + "\n".join(notes) + "\n")
    return open_frames(dst)
