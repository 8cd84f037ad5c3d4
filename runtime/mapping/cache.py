"""Maps built from frame directories on first use and kept in a cache folder."""
from __future__ import annotations

import hashlib
from pathlib import Path

from ..core.choices import PRECISIONS
from ..core.errors import InputError, MapError
from ..core.log import emitter
from ..core.paths import cache_root
from ..core.progress import progress
from ..features.factory import default_features, default_global
from ..io.frames import open_frames
from ..map.format import BUILD_RULES, read_header
from .build import build_map


def default_cache_dir() -> Path:
    return cache_root() / "maps"


def _fingerprint(root: Path) -> str:
    """What identifies a frame directory's content cheaply: its index and pose files, sizes and times."""
    h = hashlib.sha256(str(root.resolve()).encode())
    for name in ("frames.csv", "poses.txt", "meta.json", "intrinsics.json", "rgb.txt", "depth.txt",
                 "groundtruth.txt"):
        p = root / name
        if p.is_file():
            h.update(name.encode() + p.read_bytes())
    if not (root / "frames.csv").is_file() and not (root / "rgb.txt").is_file():  # 7-Scenes: list the files
        for p in sorted(root.glob("frame-*.pose.txt")):
            st = p.stat()
            h.update(f"{p.name}{st.st_size}{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def _model_kinds(features: str, global_desc: str) -> list[str]:
    """The ONNX model kinds a map of these settings is built with (none for OpenCV features with
    thumbnail retrieval)."""
    return ([features] if features in ("xfeat", "superpoint") else []) + \
        {"netvlad": ["global-rgb", "global-depth"], "hybrid": ["global-rgb"],
         "shared": ["global-rgb-head"]}.get(global_desc, [])


def _models_tag(features: str, global_desc: str, precision: str = "fp32") -> str:
    """Short hash of the installed ONNX models (of this precision) a map of these settings is built
    with, so that a cached map is rebuilt, not refused, after the models change."""
    from ..inference.onnx_model import default_model_path, sha256_file
    h = hashlib.sha256()
    for kind in _model_kinds(features, global_desc):
        try:
            # the global head is fp32 at every precision (it reads the local model's float output)
            prec = "fp32" if kind == "global-rgb-head" else precision
            h.update(sha256_file(default_model_path(kind, prec)).encode())
        except (FileNotFoundError, ValueError):
            h.update(b"missing")
    return h.hexdigest()[:8]


def cache_key(frames_root: Path, features: str, global_desc: str, max_features: int, precision: str,
              engine: str = "auto") -> str:
    """The cache folder's name of a map of these frames and settings: the frames' fingerprint, the
    settings, the models' hash and ``BUILD_RULES``, so that a map is rebuilt once after any of them
    changes. An engine that computes in bf16 names itself (its keyframe descriptors round
    differently); the f32 engines share their maps."""
    from ..inference.onnx_model import resolve_engine
    p = Path(frames_root)
    bf16 = "-bf16" if _model_kinds(features, global_desc) and resolve_engine(engine).endswith("bf16") else ""
    return (f"{p.resolve().name}-{_fingerprint(p)}-{features}-{global_desc}-{max_features}-{precision}{bf16}-"
            f"{_models_tag(features, global_desc, precision)}-r{BUILD_RULES}")


def resolve_map(map_arg, features: str | None, global_desc: str | None, cache_dir: Path,
                max_features: int = 2000, threads: int | None = None, log=None,
                precision: str | None = None, bag: dict | None = None, engine: str | None = None) -> Path:
    """A map folder as it is, or a frame directory (or ROS 2 bag) built into a cached map (reused
    when already built).

    A map is built with the ``precision`` ONNX variants (None: fp32) run by ``engine`` (None:
    ``auto``); the cache key names the precision (and a bf16 engine) and hashes those models, so
    each has its own cached map."""
    log = emitter(log, "mapping")
    p = Path(map_arg)
    if (p / "header.json").is_file():
        return p
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such map folder or frame directory")
    # reports a malformed frame directory with the file at fault; a ROS 2 bag is read (once) into
    # the frame directory the map is built from (``bag``: its options)
    p = Path(open_frames(p, bag=bag).root)
    features = features or default_features()
    global_desc = global_desc or default_global()
    precision = precision or "fp32"
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}; one of {', '.join(PRECISIONS)}")
    engine = engine or "auto"
    key = cache_key(p, features, global_desc, max_features, precision, engine)
    out = Path(cache_dir) / key
    if (out / "header.json").is_file():
        try:
            read_header(out)
            log(f"map: cached {out}")
            return out
        except MapError:
            pass
    log(f"map: building {out} from {p} ({features}, {global_desc}, {precision}); done once, then cached")
    out.parent.mkdir(parents=True, exist_ok=True)
    return build_map(p, out, features=features, global_desc=global_desc, max_features=max_features,
                     threads=threads, progress=progress, log=log, precision=precision, engine=engine)
