"""Textures for synthetic rooms: real photographs bundled with scikit-image, and procedural ones.

Only images that ship inside the scikit-image wheel are used (no download), and only those whose
notes say CC0 or public domain: see ``PHOTOS``. Procedural textures (wood, plaster, tiles, fabric,
wallpaper, carpet) are drawn from a seeded generator. Every texture is a BGR uint8 image whose sides
are multiples of 16, so that its mip pyramid (``mip_pyramid``, by ``cv2.pyrDown``) halves exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

# name -> (scikit-image loader, licence note). All are files inside the scikit-image package.
PHOTOS = {
    "astronaut": ("astronaut", "public domain (NASA)"),
    "brick": ("brick", "CC0 (CC0Textures Bricks25)"),
    "camera": ("camera", "CC0 (Lav Varshney)"),
    "chelsea": ("chelsea", "CC0 (Stefan van der Walt)"),
    "coffee": ("coffee", "CC0 (Rachel Michetti)"),
    "coins": ("coins", "no known copyright restrictions (Brooklyn Museum)"),
    "grass": ("grass", "CC0 (DeviantArt linolafett)"),
    "gravel": ("gravel", "CC0 (CC0Textures Gravel04)"),
    "rocket": ("rocket", "public domain (SpaceX)"),
    "text": ("text", "public domain (Wikipedia)"),
    "hubble": ("hubble_deep_field", "public domain (NASA)"),
    "retina": ("retina", "CC0 (Mikael Haggstrom)"),
}
# Photographs hung as pictures/posters, and those that tile as surface material.
POSTER_PHOTOS = ("astronaut", "camera", "chelsea", "coffee", "coins", "rocket", "text", "hubble", "retina")
MATERIAL_PHOTOS = ("brick", "gravel", "grass")


@dataclass(frozen=True)
class Texture:
    """A texture and how large one texel is on the surface."""
    image: np.ndarray           # BGR uint8, sides multiples of 16
    texel_m: float              # metres per texel
    tiled: bool = True          # repeats across the surface (else stretched once over it)


def _round16(n: int) -> int:
    return max(16, int(round(n / 16.0)) * 16)


@lru_cache(maxsize=None)
def photo(name: str) -> np.ndarray:
    """A bundled photograph as BGR uint8, resized so that both sides are multiples of 16."""
    if name not in PHOTOS:
        raise KeyError(f"unknown photo {name!r}; one of {', '.join(PHOTOS)}")
    import skimage.data  # export-side dependency, imported only when a photo is needed
    img = getattr(skimage.data, PHOTOS[name][0])()
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    else:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR)
    h, w = img.shape[:2]
    scale = min(1.0, 640.0 / max(h, w))
    size = (_round16(w * scale), _round16(h * scale))
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    img.setflags(write=False)
    return img


def _noise(rng: np.random.Generator, h: int, w: int, cells: int, periodic: bool = True) -> np.ndarray:
    """Smooth value noise in [0, 1], tileable: a random grid of ``cells`` per side, cubic-upsampled."""
    g = rng.random((cells, cells)).astype(np.float32)
    if periodic:
        g = np.pad(g, 2, mode="wrap")
        big = cv2.resize(g, ((cells + 4) * w // cells, (cells + 4) * h // cells), interpolation=cv2.INTER_CUBIC)
        oy, ox = 2 * h // cells, 2 * w // cells
        return np.clip(big[oy:oy + h, ox:ox + w], 0, 1)
    return np.clip(cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC), 0, 1)


def fractal_noise(rng: np.random.Generator, size: int = 256, octaves: int = 5, base: int = 4) -> np.ndarray:
    """Tileable fractal noise in [0, 1] (octaves of value noise, each half the amplitude)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base * 2 ** o
        if cells > size // 2:
            break
        out += amp * _noise(rng, size, size, cells)
        total += amp
        amp *= 0.5
    out /= total
    return (out - out.min()) / max(float(np.ptp(out)), 1e-6)


def _colourise(gray: np.ndarray, dark_bgr, light_bgr) -> np.ndarray:
    d = np.asarray(dark_bgr, np.float32)
    l = np.asarray(light_bgr, np.float32)
    return np.clip(d + gray[..., None] * (l - d), 0, 255).astype(np.uint8)


def _random_colour(rng: np.random.Generator, sat=(0.1, 0.5), val=(0.4, 0.9)) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


def wood(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Wood grain: long streaks along the rows with gently wavy growth lines, in a random brown."""
    streaks = cv2.resize(rng.random((size, 8)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.random((size, 32)).astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
    warp = fractal_noise(rng, size, octaves=3, base=2)
    y = np.linspace(0, 1, size, endpoint=False, dtype=np.float32)[:, None]
    lines = 0.5 + 0.5 * np.sin(2 * np.pi * (y * rng.integers(10, 24) + 0.6 * warp))
    g = np.clip(0.35 * lines + 0.4 * streaks + 0.25 * fine, 0, 1)
    base = np.array([rng.uniform(30, 70), rng.uniform(70, 120), rng.uniform(120, 180)], np.float32)  # BGR brown
    k = rng.uniform(0.7, 1.25)
    return _colourise(g, base * 0.6 * k, np.minimum(base * 1.35 * k, 255))


def plaster(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Painted plaster: a light random colour with blotches and speckle."""
    c = _random_colour(rng, sat=(0.05, 0.35), val=(0.6, 0.95))
    g = 0.45 * fractal_noise(rng, size, 5, 4) + 0.35 * fractal_noise(rng, size, 3, 32) \
        + 0.2 * rng.random((size, size), dtype=np.float32)
    return _colourise(g, c * 0.62, np.minimum(c * 1.18, 255))


def tiles(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Square tiles with grout lines; each tile's shade varies."""
    n = int(rng.choice([2, 4]))
    c1, c2 = _random_colour(rng, val=(0.5, 0.95)), _random_colour(rng, val=(0.3, 0.8))
    step = size // n
    yy, xx = np.mgrid[0:size, 0:size]
    cell = (yy // step) * n + (xx // step)
    shade = rng.random(n * n).astype(np.float32)[cell]
    checker = ((yy // step + xx // step) % 2).astype(np.float32) if rng.random() < 0.5 else 0.0
    g = np.clip(0.25 * shade + 0.5 * checker + 0.25 * fractal_noise(rng, size, 4, 8), 0, 1)
    img = _colourise(g, c2, c1)
    grout = ((xx % step) < max(2, step // 24)) | ((yy % step) < max(2, step // 24))
    img[grout] = (0.45 * c1).astype(np.uint8)
    return img


def fabric(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Woven fabric or carpet: fine cross weave over a blotchy random colour."""
    c = _random_colour(rng, sat=(0.2, 0.7), val=(0.3, 0.8))
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    period = float(rng.choice([4, 8]))
    weave = 0.5 + 0.25 * np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period)
    g = np.clip(0.4 * weave + 0.35 * fractal_noise(rng, size, 5, 4) + 0.25 * rng.random((size, size)), 0, 1)
    return _colourise(g.astype(np.float32), c * 0.5, np.minimum(c * 1.3, 255))


def wallpaper(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Striped or dotted wallpaper over plaster."""
    img = plaster(rng, size).astype(np.float32)
    c = _random_colour(rng, sat=(0.3, 0.8), val=(0.3, 0.7))
    yy, xx = np.mgrid[0:size, 0:size]
    k = int(rng.choice([4, 8, 16]))
    if rng.random() < 0.5:
        mask = (xx % (size // k)) < (size // k) // 3
    else:
        s = size // k
        mask = ((xx % s - s / 2) ** 2 + (yy % s - s / 2) ** 2) < (s / 4) ** 2
    img[mask] = 0.4 * img[mask] + 0.6 * c
    return img.astype(np.uint8)


def tinted_photo(rng: np.random.Generator, name: str) -> np.ndarray:
    """A material photograph (brick, gravel, grass) recoloured by a random tint, contrast kept."""
    img = photo(name).astype(np.float32)
    if name == "brick":   # the bundled brick image has its courses vertical: turn them horizontal
        img = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
    gray = img.mean(axis=2, keepdims=True)
    gray = (gray - gray.mean()) / max(float(gray.std()), 1.0)
    if name == "brick":
        c = np.array([rng.uniform(60, 100), rng.uniform(80, 120), rng.uniform(150, 210)], np.float32)
    else:
        c = _random_colour(rng, sat=(0.05, 0.4), val=(0.45, 0.8))
    out = c * (1.0 + 0.3 * gray)
    return np.clip(out, 0, 255).astype(np.uint8)


PROCEDURAL = {"wood": wood, "plaster": plaster, "tiles": tiles, "fabric": fabric, "wallpaper": wallpaper}


def material(rng: np.random.Generator, kind: str) -> Texture:
    """A surface material of the given kind, with a plausible texel size."""
    if kind == "brick":
        return Texture(tinted_photo(rng, "brick"), texel_m=rng.uniform(1.2, 1.8) / 512)
    if kind in ("gravel", "grass"):
        return Texture(tinted_photo(rng, kind), texel_m=rng.uniform(0.8, 1.5) / 512)
    if kind == "wood":
        return Texture(wood(rng), texel_m=rng.uniform(0.4, 0.9) / 256)
    if kind == "tiles":
        return Texture(tiles(rng), texel_m=rng.uniform(0.5, 1.2) / 256)
    if kind == "plaster":
        return Texture(plaster(rng), texel_m=rng.uniform(0.6, 1.2) / 256)
    if kind == "fabric":
        return Texture(fabric(rng), texel_m=rng.uniform(0.3, 0.6) / 256)
    if kind == "wallpaper":
        return Texture(wallpaper(rng), texel_m=rng.uniform(0.5, 1.0) / 256)
    raise KeyError(f"unknown material {kind!r}")


def poster(name: str) -> Texture:
    """A photograph hung once over its surface (texel size set by the surface)."""
    return Texture(photo(name), texel_m=0.0, tiled=False)


def mip_pyramid(img: np.ndarray, levels: int = 5) -> list[np.ndarray]:
    """The image and its successive halvings by cv2.pyrDown (stops at 16 px or an odd side)."""
    out = [img]
    while len(out) < levels:
        h, w = out[-1].shape[:2]
        if h < 32 or w < 32 or h % 2 or w % 2:
            break
        out.append(cv2.pyrDown(out[-1]))
    return out
