"""The command-line flags of the localizer's configuration, declared once and shared with ``parents=``.

    ap = argparse.ArgumentParser(parents=[models_options(), localizer_options()])
    conf = config_from_args(ap.parse_args())          # a LocalizerConfig, checked

and ``run_cli(prog, fn)``: the one wrapper that turns a ``RelocError`` (or a file-system error,
which names its path) into one line on stderr and exit status 2, and lets anything else surface
as the bug it is.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

from ..config import BUDGET_MS, DIVERSITY, LocalizerConfig, parse_alpha
from ..core.choices import (
    ENGINES,
    GLOBAL_KINDS,
    LOCAL_FEATURES,
    PRECISIONS,
    REFINEMENTS,
)
from ..core.errors import InputError, RelocError
from ..pose.config import POSE_PRESETS


def _parent() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(add_help=False)


def threads_options() -> argparse.ArgumentParser:
    """--threads: inference threads."""
    p = _parent()
    p.add_argument("--threads", type=positive_int, default=None,
                   help="inference threads (default: all usable cores)")
    return p


def models_options(precision_default: str | None = None) -> argparse.ArgumentParser:
    """--features, --global, --precision, --threads: which models a map is built with and run by."""
    p = argparse.ArgumentParser(add_help=False, parents=[threads_options()])
    p.add_argument("--features", choices=LOCAL_FEATURES, default=None,
                   help="local features; a map's must match (default: the map's, or for a frame directory xfeat "
                        "when its model is installed, else sift)")
    p.add_argument("--global", dest="global_desc", choices=GLOBAL_KINDS, default=None,
                   help="global descriptors when a map is built from frames: hybrid (NetVLAD RGB + depth "
                        "thumbnail; default when the ONNX RGB branch is installed), shared (as hybrid, the RGB "
                        "branch's head on XFeat's own pass: one network per frame, faster on one core), "
                        "netvlad, thumbnail")
    p.add_argument("--precision", choices=PRECISIONS, default=precision_default,
                   help="ONNX model variants (models/<stem>.<precision>.onnx); a map's must match (default: "
                        + (precision_default or "the map's; fp32 when a map is built from frames") + ")")
    return p


def localizer_options() -> argparse.ArgumentParser:
    """--engine, --alpha, --topk, --diversity, --pose, --refine: how a map is used per query."""
    p = _parent()
    p.add_argument("--engine", choices=list(ENGINES), default="auto",
                   help="what runs the ONNX models: auto (default: OpenVINO's CPU runtime when the openvino extra "
                        "is installed, in bf16 where the CPU computes bf16 natively, else onnxruntime), "
                        "onnxruntime, openvino (the same files in f32), or openvino-bf16 (BENCHMARKS.md compares "
                        "them per CPU)")
    p.add_argument("--alpha", type=_alpha, default="auto",
                   help="Net-AF weight of RGB in [0, 1], or 'auto' (default: per query from the map's calibration; "
                        "a map without one uses its stored default and says so)")
    p.add_argument("--budget-ms", type=_budget, default=BUDGET_MS, metavar="MS",
                   help="time budget per frame, decode included: past it no further stage starts and the "
                        "frame ends 'not localized (budget)' (0: none; default "
                        + (f"{BUDGET_MS:g}" if BUDGET_MS else "none") + ")")
    p.add_argument("--topk", type=positive_int, default=5, help="keyframes retrieved per query (default 5)")
    p.add_argument("--diversity", type=_diversity, default=DIVERSITY, metavar="METRES,DEGREES|none",
                   help="pass over retrieved keyframes this close to a better-ranked one, the metres scaled "
                        f"with the map's depth (default {','.join(f'{x:g}' for x in DIVERSITY)}; none: plain top-k)")
    p.add_argument("--pose", choices=POSE_PRESETS, default="default",
                   help="pose stage: default, or baseline (the plain pipeline: RANSAC-Kabsch, no refinement, no "
                        "depth-only fallback, a gate of the inlier count alone; for comparison)")
    p.add_argument("--refine", choices=["none"] + [r for r in REFINEMENTS if r], default=None,
                   help="pose refinement after RANSAC (default: the pose stage's)")
    p.add_argument("--camera-in-body", type=_pose7, default=None, metavar="'TX TY TZ QX QY QZ QW'",
                   help="the camera's optical frame in the robot's base_link (REP 103/105): each pose is also "
                        "reported as the robot's (results.jsonl body_pose, body_poses.txt, ROS base pose)")
    return p


def _pose7(text: str):
    """'tx ty tz qx qy qz qw' -> the same 7 numbers, the quaternion normalised (argparse type)."""
    from ..core.geometry import parse_pose7, quat_from_R
    try:
        T = parse_pose7(text, "--camera-in-body")
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return tuple(float(x) for x in (*T[:3, 3], *quat_from_R(T[:3, :3])))


def cache_options() -> argparse.ArgumentParser:
    """--cache-dir: where maps built from frame directories are kept."""
    from ..mapping.cache import default_cache_dir
    p = _parent()
    p.add_argument("--cache-dir", type=Path, default=None,
                   help=f"where maps built from frame directories are kept (default {default_cache_dir()})")
    return p


def source_options() -> argparse.ArgumentParser:
    """How a frame source is read: --tum-camera (a TUM RGB-D folder without intrinsics.json) and
    the ROS 2 bag flags (topics, the frames of the poses in /tf)."""
    p = _parent()
    p.add_argument("--tum-camera", choices=["fr1", "fr2", "fr3"], default=None,
                   help="TUM folders without intrinsics.json: the published freiburg camera")
    g = p.add_argument_group("ROS 2 bags (a rosbag2 folder in place of a frame directory)")
    g.add_argument("--color-topic", default=None, help="colour sensor_msgs/Image topic (default: the bag's one "
                                                       "image topic not named depth)")
    g.add_argument("--depth-topic", default=None, help="depth image topic, registered to the colour (default: the "
                                                       "one named depth)")
    g.add_argument("--info-topic", default=None, help="the colour's sensor_msgs/CameraInfo topic (default: the one "
                                                      "beside the colour topic)")
    g.add_argument("--pose-frames", default="map", metavar="WORLD[:BODY]",
                   help="poses from /tf: the camera's optical frame in WORLD at each frame's stamp (default map); "
                        "with BODY (e.g. map:base_link) the camera's place on BODY from /tf_static is also kept, "
                        "and reloc-run reports BODY's pose")
    return p


def source_kwargs(a: argparse.Namespace) -> dict:
    """``open_frames`` keyword arguments of parsed ``source_options`` flags."""
    world, _, body = str(getattr(a, "pose_frames", "map") or "map").partition(":")
    bag = {"color_topic": getattr(a, "color_topic", None), "depth_topic": getattr(a, "depth_topic", None),
           "info_topic": getattr(a, "info_topic", None), "world_frame": world or "map", "body_frame": body or None}
    return {"tum_camera": getattr(a, "tum_camera", None), "bag": bag}


def config_from_args(a: argparse.Namespace) -> LocalizerConfig:
    """The ``LocalizerConfig`` of parsed flags (those a parser does not have keep their defaults)."""
    keys = ("features", "global_desc", "precision", "threads", "engine", "alpha", "topk", "diversity", "budget_ms",
            "camera_in_body")
    conf = LocalizerConfig(**{k: getattr(a, k) for k in keys if hasattr(a, k)})
    changes = {}
    if getattr(a, "pose", None) is not None:
        changes["pose"] = a.pose
    if getattr(a, "refine", None) is not None:
        changes["refine"] = a.refine
    return conf.updated(**changes)


def run_cli(prog: str, fn: Callable[[], int]) -> int:
    """``fn()``, with a ``RelocError`` or ``OSError`` reported as ``prog: error: ...`` and exit 2, and
    argparse's exits returned as codes (``main(argv)`` returns, so that it can be called and tested).
    The library's log messages (``core.log``) are printed to stderr meanwhile."""
    from ..core.log import cli_logging
    cli_logging()
    try:
        return int(fn() or 0)
    except SystemExit as e:                  # argparse: --help (0) or a flag it refused (2, already said)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    except (RelocError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


# argparse types: a wrong value is reported by argparse itself (exit 2, the flag named)

def _argtype(fn):
    def parse(text):
        try:
            return fn(text)
        except (InputError, ValueError) as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    parse.__name__ = fn.__name__.lstrip("_")
    return parse


@_argtype
def _alpha(text: str):
    return parse_alpha(text)


@_argtype
def positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise ValueError(f"must be at least 1, got {v}")
    return v


@_argtype
def _budget(text: str):
    v = float(text)
    if not 0 <= v < float("inf"):
        raise ValueError(f"must be milliseconds >= 0 (0: no budget), got {text!r}")
    return v or None


@_argtype
def _diversity(text: str):
    if text.strip().lower() == "none":
        return None
    try:
        m, d = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"must be METRES,DEGREES or none, got {text!r}") from None
    return (m, d)
