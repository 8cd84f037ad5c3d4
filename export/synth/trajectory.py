"""Camera paths through a room: smooth loops with a heading that looks out toward the walls.

A path is an ellipse inside the room's free rectangle, walked once, with a gentle wobble in
position, height, heading, pitch and roll (sums of sines with seeded phases), like a hand-held or
robot-mounted camera. ``LoopPath`` is configuration as data; ``poses(n)`` gives the ``T_wc``.
Query paths are drawn from the map path's parameters moved by a ``spread``: another radius, height,
heading offset and sometimes the other direction of travel, so queries see the same room from
other positions and headings.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .scene_model import Scene


@dataclass(frozen=True)
class LoopPath:
    center: tuple            # (x, y) of the ellipse
    radii: tuple             # (rx, ry), metres
    height: float = 1.4      # camera height above the floor, metres
    yaw_offset: float = 0.0  # heading relative to looking straight out from the centre, radians
    pitch: float = -0.2      # radians, negative looks down
    direction: int = 1       # +1 counter-clockwise, -1 clockwise
    phase: float = 0.0       # where on the ellipse the path starts, radians
    wobble: float = 1.0      # scales every sinusoidal wobble (0 = a perfect ellipse)
    wobble_phases: tuple = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)

    def poses(self, n: int) -> np.ndarray:
        """n camera-to-world poses (n x 4 x 4) along one walk around the loop."""
        return self.at(np.arange(n) / max(n, 1))

    def at(self, s, yaw_add=0.0, pitch_add=0.0) -> np.ndarray:
        """Poses (len(s) x 4 x 4) at the shares ``s`` of the loop (0 = start, 1 = once around).

        ``yaw_add`` and ``pitch_add`` (radians, scalars or one per share) turn the camera on top
        of the loop's own heading, which is how a hand-held sweep rides on a walk (``handheld``).
        """
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        th = self.phase + self.direction * 2 * np.pi * s
        ph = self.wobble_phases
        k = self.wobble
        r = 1.0 + 0.12 * k * np.sin(3 * 2 * np.pi * s + ph[0])
        x = self.center[0] + self.radii[0] * r * np.cos(th)
        y = self.center[1] + self.radii[1] * r * np.sin(th)
        z = self.height + 0.08 * k * np.sin(2 * 2 * np.pi * s + ph[1])
        yaw = th + self.yaw_offset + 0.35 * k * np.sin(4 * 2 * np.pi * s + ph[2]) + yaw_add
        pitch = self.pitch + 0.12 * k * np.sin(3 * 2 * np.pi * s + ph[3]) + pitch_add
        roll = 0.04 * k * np.sin(5 * 2 * np.pi * s + ph[4])
        return np.stack([camera_pose((xi, yi, zi), yw, pt, rl) for xi, yi, zi, yw, pt, rl
                         in zip(x, y, z, yaw, pitch, roll)])


def camera_pose(position, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """T_wc of an OpenCV camera (x right, y down, z forward) in a z-up world."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = right, down, fwd
    T[:3, 3] = position
    return T


def map_path(scene: Scene, rng: np.random.Generator) -> LoopPath:
    """The mapping walk: a wide loop through the free middle of the room, looking outwards."""
    (x0, y0), (x1, y1) = scene.free
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    rx, ry = max(0.25, 0.6 * (x1 - x0) / 2), max(0.25, 0.6 * (y1 - y0) / 2)
    # looking out and across the room (not square at the nearest wall): 20-50 degrees off radial
    yaw_offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.35, 0.9))
    return LoopPath((cx, cy), (rx, ry), height=float(rng.uniform(1.3, 1.6)),
                    yaw_offset=yaw_offset, pitch=float(rng.uniform(-0.3, -0.12)),
                    direction=1, phase=float(rng.uniform(0, 2 * np.pi)),
                    wobble_phases=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 6)))


def query_path(base: LoopPath, rng: np.random.Generator, spread: float = 1.0) -> LoopPath:
    """Another walk through the same room: other radius, height, heading (``spread`` scales how far)."""
    sign = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    radius = 1.0 + spread * sign() * rng.uniform(0.15, 0.35)
    return replace(base,
                   radii=(base.radii[0] * radius, base.radii[1] * radius),
                   height=base.height + spread * float(rng.uniform(-0.25, 0.2)),
                   yaw_offset=base.yaw_offset + spread * sign() * float(rng.uniform(0.15, 0.45)),
                   pitch=base.pitch + spread * float(rng.uniform(-0.1, 0.1)),
                   direction=int(rng.choice([-1, 1])) if spread > 0.5 else base.direction,
                   phase=float(rng.uniform(0, 2 * np.pi)),
                   wobble_phases=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 6)))
