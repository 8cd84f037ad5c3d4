"""Hand-held query walks as functions of time: a fast sweep along a loop, and turns in place.

A map is recorded carefully (slow, sharp, colour and depth of one instant); a camera that has lost
its pose is often moving fast. The walks here give the pose at any instant ``t`` (seconds), so that
a frame can take its colour at one instant, blur it over the exposure that follows, and take its
depth ``depth_delay`` later, as an RGB-D camera with unsynchronised streams does (a TUM freiburg1
Kinect's colour and depth are about 12 ms apart). The ground truth of a frame is the pose at its
colour instant.

- ``SweepLoop`` (kind ``fast``): a query loop walked at a hand-held pace while yaw and pitch
  sweep back and forth quickly (sines on top of the loop's heading).
- ``TurnInPlace`` (kind ``rotation``): a few stands near the map walk; at each the camera only
  turns (yaw sweep of a large amplitude, some pitch), its centre fixed.

Frames are taken at instants of a stream at ``fps`` (``times(n)``), spread over the whole walk, so a
query walk is a subsample of a continuous recording. Everything is in the unscaled room; the scene
scales translations (``SceneConfig.scale``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .trajectory import LoopPath, camera_pose, query_path

# median |cos| of a sine's phase: a sweep A sin(w t) turns at A w |cos(w t)|, median 0.707 A w
_MEDIAN_ABS_COS = float(np.cos(np.pi / 4))


@dataclass(frozen=True)
class HandHeld:
    """How the hand-held query walks move and when the sensor samples them (configuration as data)."""
    exposure: float = 0.5           # colour exposure as a share of the frame interval (motion blur)
    depth_delay: float = 0.012      # seconds from the colour instant to the depth instant
    walk_speed: float = 0.4         # fast: metres per second along the loop (unscaled room)
    sweep_yaw_deg: float = 30.0     # fast: amplitude of the yaw sweep
    sweep_yaw_hz: float = 0.6
    sweep_pitch_deg: float = 10.0   # fast: amplitude of the pitch sweep
    sweep_pitch_hz: float = 0.9
    stands: int = 4                 # rotation: places the camera turns at
    turn_yaw_deg: tuple = (60.0, 90.0)   # rotation: range of the yaw sweep's amplitude (one per stand)
    turn_pitch_deg: float = 10.0    # rotation: amplitude of the pitch sweep
    turn_speed_dps: float = 60.0    # rotation: median yaw speed, degrees per second
    stand_gap: float = 1.0          # rotation: seconds between stands (walking to the next one)


def _fwd_angles(T: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch of a camera's optical axis (z-up world)."""
    f = T[:3, 2]
    return float(np.arctan2(f[1], f[0])), float(np.arcsin(np.clip(f[2], -1.0, 1.0)))


def _frame_instants(t: np.ndarray, fps: float) -> np.ndarray:
    """Instants of a stream at fps nearest to t; two frames on one instant would share a timestamp
    (poses.txt is matched by timestamp), so that is refused."""
    k = np.round(np.asarray(t, dtype=np.float64) * fps)
    if len(np.unique(k)) < len(k):
        raise ValueError(f"{len(k)} frames do not fit this walk's stream at {fps:g} fps; ask for fewer")
    return k / fps


@dataclass(frozen=True)
class SweepLoop:
    """A loop walked in ``duration`` seconds while the camera's yaw and pitch sweep (kind ``fast``)."""
    path: LoopPath
    duration: float
    yaw_amp: float          # radians
    yaw_hz: float
    pitch_amp: float        # radians
    pitch_hz: float
    yaw_phase: float = 0.0
    pitch_phase: float = 0.0
    fps: float = 30.0

    def pose_at(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        yaw = self.yaw_amp * np.sin(2 * np.pi * self.yaw_hz * t + self.yaw_phase)
        pitch = self.pitch_amp * np.sin(2 * np.pi * self.pitch_hz * t + self.pitch_phase)
        return self.path.at(t / self.duration, yaw, pitch)

    def times(self, n: int) -> np.ndarray:
        """n colour instants spread over one loop, each an instant of the ``fps`` stream."""
        return _frame_instants(np.arange(n) * self.duration / max(n, 1), self.fps)


@dataclass(frozen=True)
class Stand:
    position: tuple         # (x, y, z)
    yaw: float              # heading the sweep swings about, radians
    pitch: float
    yaw_amp: float          # radians
    yaw_hz: float
    yaw_phase: float
    pitch_phase: float


@dataclass(frozen=True)
class TurnInPlace:
    """Stands visited one after the other; at each the camera turns about its own centre (kind ``rotation``)."""
    stands: tuple           # Stand, ...
    pitch_amp: float        # radians
    gap: float = 1.0        # seconds between one stand's sweep and the next
    fps: float = 30.0

    def period(self, k: int) -> float:
        return 1.0 / self.stands[k].yaw_hz

    @property
    def starts(self) -> np.ndarray:
        lengths = [self.period(k) + self.gap for k in range(len(self.stands))]
        return np.concatenate([[0.0], np.cumsum(lengths)[:-1]])

    def pose_at(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        starts = self.starts
        out = []
        for ti in t:
            k = int(np.clip(np.searchsorted(starts, ti, side="right") - 1, 0, len(self.stands) - 1))
            st, tl = self.stands[k], ti - starts[k]
            # pitch sweeps 1.5 times as fast as yaw, so the two do not retrace one curve
            yaw = st.yaw + st.yaw_amp * np.sin(2 * np.pi * st.yaw_hz * tl + st.yaw_phase)
            pitch = st.pitch + self.pitch_amp * np.sin(2 * np.pi * 1.5 * st.yaw_hz * tl + st.pitch_phase)
            out.append(camera_pose(st.position, yaw, pitch))
        return np.stack(out) if out else np.zeros((0, 4, 4))

    def times(self, n: int) -> np.ndarray:
        """n colour instants: shared out over the stands (the first ones take the remainder), each
        stand's spread over one period of its sweep."""
        k_n = len(self.stands)
        counts = [n // k_n + (1 if k < n % k_n else 0) for k in range(k_n)]
        starts = self.starts
        t = [starts[k] + (j + 0.5) * self.period(k) / c for k, c in enumerate(counts) for j in range(c)]
        return _frame_instants(np.array(t, dtype=np.float64), self.fps)


def loop_duration(path: LoopPath, speed: float, samples: int = 720) -> float:
    """Seconds to walk once around ``path`` at ``speed`` metres per second."""
    p = path.at(np.arange(samples + 1) / samples)[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() / speed)


def sweep_loop(base: LoopPath, rng: np.random.Generator, hand: HandHeld, fps: float,
               spread: float = 1.0) -> SweepLoop:
    """The ``fast`` walk: another query loop (as ``query_path`` draws it) with a quick sweep on top."""
    path = query_path(base, rng, spread)
    return SweepLoop(path, loop_duration(path, hand.walk_speed), np.radians(hand.sweep_yaw_deg), hand.sweep_yaw_hz,
                     np.radians(hand.sweep_pitch_deg), hand.sweep_pitch_hz,
                     yaw_phase=float(rng.uniform(0, 2 * np.pi)), pitch_phase=float(rng.uniform(0, 2 * np.pi)),
                     fps=fps)


def turn_in_place(base: LoopPath, rng: np.random.Generator, hand: HandHeld, fps: float) -> TurnInPlace:
    """The ``rotation`` walk: ``hand.stands`` places along the map walk (one in each share of it,
    pulled a little toward the middle), each with a yaw sweep whose median speed is
    ``hand.turn_speed_dps``."""
    if hand.stands < 1:
        raise ValueError(f"a rotation walk needs at least one stand, got {hand.stands}")
    stands = []
    lo, hi = hand.turn_yaw_deg
    for k in range(hand.stands):
        s = (k + rng.uniform(0.1, 0.9)) / hand.stands
        T = base.at([s])[0]
        pull = rng.uniform(0.0, 0.2)
        x = T[0, 3] + pull * (base.center[0] - T[0, 3])
        y = T[1, 3] + pull * (base.center[1] - T[1, 3])
        z = T[2, 3] + rng.uniform(-0.1, 0.1)
        yaw, pitch = _fwd_angles(T)
        amp = np.radians(rng.uniform(lo, hi))
        hz = np.radians(hand.turn_speed_dps) / (_MEDIAN_ABS_COS * amp) / (2 * np.pi)
        stands.append(Stand((float(x), float(y), float(z)), yaw + float(rng.uniform(-0.3, 0.3)),
                            pitch + float(rng.uniform(-0.05, 0.05)), float(amp), float(hz),
                            float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))))
    return TurnInPlace(tuple(stands), np.radians(hand.turn_pitch_deg), gap=hand.stand_gap, fps=fps)


def angular_speed_deg(walk, t: np.ndarray, dt: float) -> np.ndarray:
    """Rotation of the camera between t and t + dt, in degrees (for checking a walk's pace)."""
    A, B = walk.pose_at(t), walk.pose_at(np.asarray(t) + dt)
    R = np.einsum("nji,njk->nik", A[:, :3, :3], B[:, :3, :3])
    c = (np.trace(R, axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
