"""Pinhole intrinsics at a stored resolution."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .errors import FrameError

# Published TUM RGB-D intrinsics (distortion ignored), chosen by name.
TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


SEVEN_SCENES_DEFAULT = (585.0, 585.0, 320.0, 240.0)


# Horizontal field of view (degrees) and fx / fy that ``Intrinsics.implausible`` accepts.
FOV_RANGE = (20.0, 150.0)


FOCAL_RATIO = (0.5, 2.0)


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera seen at another resolution (pixel-centre convention: (c + 0.5) * s - 0.5)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(int(width), int(height), self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        return (float(np.degrees(2 * np.arctan2(self.width / 2, self.fx))),
                float(np.degrees(2 * np.arctan2(self.height / 2, self.fy))))

    def implausible(self) -> str | None:
        """Why these cannot be the intrinsics of an RGB-D camera, or None. A field of view outside
        FOV_RANGE (RGB-D cameras have about 45 to 120 degrees; the range leaves room around
        both), a focal ratio fx/fy outside FOCAL_RATIO, or a principal point outside the image:
        depth lifted with such intrinsics is a distorted copy of the scene that can still fit a
        plane of the map, so poses from it would be wrong and look right."""
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals):
            return f"intrinsics are not finite (fx {self.fx}, fy {self.fy}, cx {self.cx}, cy {self.cy})"
        if self.width <= 0 or self.height <= 0:
            return f"image size {self.width}x{self.height} is empty"
        if self.fx <= 0 or self.fy <= 0:
            return f"focal lengths must be positive (fx {self.fx:g}, fy {self.fy:g})"
        fx_deg, fy_deg = self.fov_deg()
        lo, hi = FOV_RANGE
        if not (lo <= fx_deg <= hi):
            return (f"fx {self.fx:g} px at width {self.width} is a {fx_deg:.1f} degree field of view, outside the "
                    f"{lo:g}-{hi:g} degrees of RGB-D cameras: check the intrinsics (and their resolution)")
        r = self.fx / self.fy
        if not (FOCAL_RATIO[0] <= r <= FOCAL_RATIO[1]):
            return f"fx / fy = {r:.2f} (fx {self.fx:g}, fy {self.fy:g}): check the intrinsics"
        if not (0 <= self.cx < self.width and 0 <= self.cy < self.height):
            return f"principal point ({self.cx:g}, {self.cy:g}) lies outside the {self.width}x{self.height} image"
        return None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "intrinsics") -> "Intrinsics":
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise FrameError(f"{source}: missing {', '.join(missing)}")
        vals = {}
        for k in ("width", "height", "fx", "fy", "cx", "cy"):
            try:
                v = float(d[k])
            except (TypeError, ValueError):
                raise FrameError(f"{source}: {k} is {d[k]!r}, not a number") from None
            if not np.isfinite(v):
                raise FrameError(f"{source}: {k} is {d[k]!r}, not a finite number")
            vals[k] = v
        for k in ("width", "height"):
            if vals[k] < 1 or vals[k] != int(vals[k]):
                raise FrameError(f"{source}: {k} must be a positive whole number of pixels, got {d[k]!r}")
        for k in ("fx", "fy"):
            if vals[k] <= 0:
                raise FrameError(f"{source}: {k} must be positive (pixels), got {d[k]!r}")
        return cls(int(vals["width"]), int(vals["height"]), vals["fx"], vals["fy"], vals["cx"], vals["cy"])
