"""What a synthetic scene is made of: textured rectangles, boxes built from them, point lights.

World frame: metres, z up, the floor at z = 0. A ``Rect`` is visible from the side its ``normal``
points to; its texture's columns run along ``u`` and its rows along ``v`` (for a wall: u to the
viewer's right, v downwards, so pictures hang upright).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .textures import Texture, mip_pyramid

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Rect:
    origin: np.ndarray       # corner where texel (0, 0) lies
    u: np.ndarray            # unit vector along texture columns
    v: np.ndarray            # unit vector along texture rows
    size: tuple              # (extent along u, extent along v), metres
    texture: int             # index into Scene.textures
    texel_m: float           # metres per texel (tiled textures)
    tiled: bool = True
    tint: float = 1.0        # brightness multiplier of the texture on this rectangle
    label: str = ""

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.v, self.u)   # toward a viewer who sees u to the right and v downwards
        return n / np.linalg.norm(n)


@dataclass
class Scene:
    rects: list = field(default_factory=list)
    textures: list = field(default_factory=list)       # Texture
    lights: list = field(default_factory=list)         # (position (3,), power)
    ambient: float = 0.35
    bounds: tuple = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # room box (min, max)
    free: tuple = ((0.0, 0.0), (1.0, 1.0))             # xy rectangle free of tall furniture
    description: dict = field(default_factory=dict)
    _pyramids: list | None = None

    def add_texture(self, tex: Texture) -> int:
        self.textures.append(tex)
        self._pyramids = None
        return len(self.textures) - 1

    @property
    def pyramids(self) -> list:
        if self._pyramids is None:
            self._pyramids = [mip_pyramid(t.image) for t in self.textures]
        return self._pyramids

    def facing_rect(self, center, normal, width: float, height: float, texture: int, up=UP,
                    tint: float = 1.0, label: str = "", tiled: bool | None = None) -> Rect:
        """A rectangle centred at ``center`` seen from the side of ``normal``, ``up`` its top."""
        normal = np.asarray(normal, float) / np.linalg.norm(normal)
        fwd = -normal
        up = np.asarray(up, float)
        right = np.cross(fwd, up)
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("up must not be parallel to the normal")
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        tex = self.textures[texture]
        origin = np.asarray(center, float) - right * width / 2 - down * height / 2
        r = Rect(origin, right, down, (float(width), float(height)), texture, tex.texel_m,
                 tex.tiled if tiled is None else tiled, tint, label)
        self.rects.append(r)
        return r

    def box(self, center, size, yaw: float, textures, tint: float = 1.0, label: str = "",
            bottom: bool = False, front_texture: int | None = None) -> None:
        """An upright box (size = (sx, sy, sz) before the yaw about z); its front faces local +x."""
        c = np.asarray(center, float)
        sx, sy, sz = size
        ca, sa = np.cos(yaw), np.sin(yaw)
        ex, ey = np.array([ca, sa, 0.0]), np.array([-sa, ca, 0.0])
        tex = textures if isinstance(textures, (list, tuple)) else [textures] * 6
        faces = [(ex, sx / 2, sy, sz, ex, UP), (-ex, sx / 2, sy, sz, -ex, UP),
                 (ey, sy / 2, sx, sz, ey, UP), (-ey, sy / 2, sx, sz, -ey, UP),
                 (UP, sz / 2, sy, sx, UP, ex)]
        if bottom:
            faces.append((-UP, sz / 2, sy, sx, -UP, ex))
        for k, (n, off, w, h, nn, up) in enumerate(faces):
            t = tex[k % len(tex)]
            if k == 0 and front_texture is not None:
                t = front_texture
            self.facing_rect(c + n * off, nn, w, h, t, up=up, tint=tint, label=f"{label}:{k}",
                             tiled=None if not (k == 0 and front_texture is not None) else False)
