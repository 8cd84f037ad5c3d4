"""The generalization suite: one room at three scales, three kinds of query walk, and a real sample.

The pose stage must not depend on the scale of one scene or on slow, synchronised frames. The suite
renders one room (``SUITE_SEED``) as a desk (scale 0.25), a room (1.0) and a hall (2.0), each with
a careful map walk and three query walks (``QUERY_KINDS``: loop, fast, rotation), and splits the TUM
freiburg1 rpy sample from ``../shared`` (when it is there) into a real-data protocol::

    OUT/suite.json                 the protocols: name, map and query folders, what each tests
    OUT/desk/map, OUT/desk/query-loop, OUT/desk/query-fast, OUT/desk/query-rotation
    OUT/room/..., OUT/hall/...
    OUT/tum-rpy/map, OUT/tum-rpy/query      even and odd frames of the TUM sample

Sensors: the desk and the room keep the Kinect model (``DepthNoise()``: no depth nearer than
0.4 m); the hall gets the kitchen sensor model scaled with the room (``DepthNoise().scaled(2)``), a
longer-range sensor. Every folder is resumable as ``render_scene`` is; ``reloc-bench suite OUT``
runs the runtime on it.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from rgbd_reloc.runtime.core.log import emitter
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames

from .noise import DepthNoise
from .scene import QUERY_KINDS, SceneConfig, make_config, render_scene

SUITE_FORMAT = "rgbd-reloc-suite/1"
# one of the larger rooms of the generator (7.5 m by 5 m), so that at scale 1 its walks see
# depths like those of the 7-Scenes kitchen the pose stage was tuned on
SUITE_SEED = 8
TUM_SAMPLE = "tum-fr1-rpy-30"


@dataclass(frozen=True)
class SuiteScale:
    name: str
    scale: float
    sensor: str           # "kinect": the sensor model as it is; "scaled": scaled with the room

    def depth_noise(self) -> DepthNoise:
        return DepthNoise() if self.sensor == "kinect" else DepthNoise().scaled(self.scale)


SCALES = (SuiteScale("desk", 0.25, "kinect"), SuiteScale("room", 1.0, "kinect"),
          SuiteScale("hall", 2.0, "scaled"))


@dataclass(frozen=True)
class SuiteSize:
    width: int
    height: int
    map_frames: int
    query_frames: int     # per query walk
    jpeg_quality: int = 92


SIZES = {
    # the suite to measure on: 640x480 like the kitchen
    "full": SuiteSize(640, 480, 120, 60),
    # a few seconds of rendering, for tests
    "ci": SuiteSize(320, 240, 30, 8),
}


def suite_config(scale: SuiteScale, size: SuiteSize, walks=QUERY_KINDS) -> SceneConfig:
    """The scene configuration of one scale of the suite: map walk plus the query walks ``walks``."""
    f = 525.0 * size.width / 640
    return make_config("default", width=size.width, height=size.height, fx=f, fy=f, map_frames=size.map_frames,
                       query_frames=size.query_frames, queries=0, query_kinds=tuple(walks), scale=scale.scale,
                       depth_noise=scale.depth_noise(), color_ext=".jpg", jpeg_quality=size.jpeg_quality,
                       motion_blur=0.0)


def shared_dir() -> Path:
    """../shared beside the project (or $RELOC_SHARED), where the real samples lie."""
    return Path(os.environ.get("RELOC_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))


def default_tum_sample() -> Path | None:
    p = shared_dir() / "data" / TUM_SAMPLE
    return p if (p / "rgb.txt").is_file() else None


def write_tum_split(src, out, tum_camera: str = "fr1") -> dict[str, Path]:
    """A TUM sequence split into ``out/map`` (even frames) and ``out/query`` (odd frames), native.

    Frames are the TUM reader's (colour associated with the nearest depth, ground truth interpolated
    to the colour instant); frames without ground truth are left out. Images are copied as they are
    (depth stays at 5000 units per metre). A complete folder is kept, a partial one continued.
    """
    source = open_frames(src, tum_camera=tum_camera)
    posed = [fr for fr in source if fr.pose is not None]
    if len(posed) < 4:
        raise ValueError(f"{src}: {len(posed)} frames with ground truth; a split needs at least 4")
    out = Path(out)
    written = {}
    for part, frames in (("map", posed[0::2]), ("query", posed[1::2])):
        root = out / part
        meta = {"split": {"source": str(Path(src).resolve()), "part": part,
                          "rule": "even frames" if part == "map" else "odd frames"}}
        done = 0
        if (root / "frames.csv").is_file():
            old = json.loads((root / "meta.json").read_text()).get("split")
            if old != meta["split"]:
                raise FileExistsError(f"{root}: holds other frames ({old}); choose another folder")
            done = len(open_frames(root))
        if done < len(frames):
            with FrameWriter(root, source.intrinsics, depth_scale=source.depth_scale, append=done > 0,
                             extra_meta=meta) as w:
                for fr in frames[done:]:
                    w.add(fr.color_path, fr.depth_path, fr.timestamp, fr.pose)
        written[part] = root
    return written


def _protocol(scale: SuiteScale, walk: str, conf: SceneConfig) -> dict:
    delay = 0.0 if walk == "loop" else conf.hand.depth_delay
    return {"name": f"{scale.name}-{walk}", "map": f"{scale.name}/map", "query": f"{scale.name}/query-{walk}",
            "kind": "synthetic", "scale": scale.scale, "walk": walk, "sensor": scale.sensor,
            "depth_delay_s": delay, "motion_blur": 0.0 if walk == "loop" else conf.hand.exposure}


def render_suite(out, size: str = "full", seed: int = SUITE_SEED, scales=None, walks=QUERY_KINDS,
                 tum="auto", progress=None, log=None) -> dict:
    """Render the suite into ``out`` and write ``out/suite.json``; returns its content.

    ``scales``: names of ``SCALES`` (None: all); ``walks``: query kinds; ``tum``: "auto" (the
    sample in ../shared when it is there), None (none) or a TUM folder. A suite.json already there
    for the same size and seed keeps its other protocols.
    """
    log = emitter(log, "synth")
    if size not in SIZES:
        raise ValueError(f"unknown suite size {size!r}; one of {', '.join(SIZES)}")
    by_name = {s.name: s for s in SCALES}
    chosen = list(SCALES) if scales is None else [by_name[n] if n in by_name else _bad_scale(n) for n in scales]
    walks = tuple(walks)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    info_path = out / "suite.json"
    head = {"format": SUITE_FORMAT, "size": size, "seed": int(seed)}
    protocols: dict[str, dict] = {}
    if info_path.is_file():
        old = json.loads(info_path.read_text())
        if {k: old.get(k) for k in head} != head:
            raise FileExistsError(f"{out}: holds a suite of another size or seed "
                                  f"({old.get('size')}, seed {old.get('seed')}); choose another folder")
        protocols = {p["name"]: p for p in old.get("protocols", [])}
    for sc in chosen:
        conf = suite_config(sc, SIZES[size], walks)
        log(f"suite: {sc.name} (scale {sc.scale:g}, {sc.sensor} sensor) -> {out / sc.name}")
        render_scene(out / sc.name, seed=seed, conf=conf, progress=progress)
        for w in walks:
            p = _protocol(sc, w, conf)
            protocols[p["name"]] = p
    src = default_tum_sample() if tum == "auto" else (None if tum is None else Path(tum))
    if src is not None:
        log(f"suite: tum-rpy from {src} -> {out / 'tum-rpy'}")
        write_tum_split(src, out / "tum-rpy")
        protocols["tum-rpy"] = {"name": "tum-rpy", "map": "tum-rpy/map", "query": "tum-rpy/query", "kind": "real",
                                "source": str(Path(src).resolve()), "split": "map: even frames, query: odd frames"}
    order = [f"{s.name}-{w}" for s in SCALES for w in QUERY_KINDS] + ["tum-rpy"]
    listed = sorted(protocols.values(), key=lambda p: order.index(p["name"]) if p["name"] in order else len(order))
    info = {**head, "protocols": listed}
    info_path.write_text(json.dumps(info, indent=1) + "\n")
    return info


def _bad_scale(name: str):
    raise ValueError(f"unknown suite scale {name!r}; one of {', '.join(s.name for s in SCALES)}")

