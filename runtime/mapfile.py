"""The map: a versioned folder of .npy arrays and a JSON header, no pickles, memory-mappable.

Layout of a map folder (format ``rgbd-reloc-map/1``)::

    header.json          format, models and their sha256, preprocessing, descriptor sizes,
                         intrinsics, depth scale, fusion settings (alpha, auto-alpha calibration),
                         feature backend, keyframe selection, source
    names.npy            (K,) unicode   keyframe names (the source frames' names)
    timestamps.npy       (K,) float64
    T_wc.npy             (K, 4, 4) float64 camera-to-world
    global_rgb.npy       (K, Dr) float32 L2-normalised   -- retrieval is one matrix product
    global_depth.npy     (K, Dd) float32 L2-normalised
    kp_offsets.npy       (K + 1,) int64   keyframe k owns rows kp_offsets[k]:kp_offsets[k+1] below
    keypoints.npy        (N, 2) float32 pixels
    descriptors.npy      (N, D) float16 (L2-normalised; float32 once loaded) or uint8 (binary)
    scores.npy           (N,) float32
    points_w.npy         (N, 3) float32 world frame (0 where invalid)
    valid.npy            (N,) bool     the keypoint had valid depth
    depth_small.npy      (K, h, w) uint16 millimetres, 0 = invalid (for depth-only ICP)
    color_small.npy      (K, h, w, 3) uint8 BGR (for match pictures)

Every array is read with ``allow_pickle=False`` (memory-mapped), and ``load_map`` checks the
format, the shapes and the counts, naming the file at fault. Opening a map reads no array data:
the per-keypoint rows of one keyframe are read from the files when that keyframe is asked for
(``features(k)``, ``points(k)``, ``depth_m(k)``), through plain reads rather than the memory map,
so that a long run over a large map does not keep every keyframe it ever touched resident.

The header's ``precision`` (fp32, fp16, int8) names the precision of the ONNX models the map was
built with (models/<stem>.<precision>.onnx); the sha256 of each model is in the header too.
"""
from __future__ import annotations

import json
import mmap
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera import Intrinsics
from .features import Features
from .frames import read_json
from .geometry import lift_keypoints, rotation_error_deg, transform, translation_error

MAP_FORMAT = "rgbd-reloc-map/1"
SMALL_W, SMALL_H = 160, 120
PRECISIONS = ("fp32", "fp16", "int8")
ARRAYS = ("names", "timestamps", "T_wc", "global_rgb", "global_depth", "kp_offsets", "keypoints",
          "descriptors", "scores", "points_w", "valid", "depth_small", "color_small")


class MapFormatError(ValueError):
    """A map folder is malformed; the message names the file."""


class MapMismatchError(ValueError):
    """A map was built with other models or settings than the runtime has; the message says which."""


@dataclass
class RelocMap:
    path: Path
    header: dict
    names: np.ndarray
    timestamps: np.ndarray
    T_wc: np.ndarray
    global_rgb: np.ndarray
    global_depth: np.ndarray
    kp_offsets: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    points_w: np.ndarray
    valid: np.ndarray
    depth_small: np.ndarray
    color_small: np.ndarray
    _index: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_dict(self.header["intrinsics"])

    @property
    def small_intrinsics(self) -> Intrinsics:
        return Intrinsics.from_dict(self.header["depth_small"]["intrinsics"])

    def index_of(self, name: str) -> int:
        if not self._index:
            self._index.update({str(n): i for i, n in enumerate(self.names)})
        return self._index[name]

    @property
    def precision(self) -> str:
        """Precision of the ONNX models the map was built with (maps from before it was recorded: fp32)."""
        return str(self.header.get("precision") or "fp32")

    def features(self, k: int) -> Features:
        """Keyframe k's features; float descriptors come back as float32 (stored as float16)."""
        a, b = int(self.kp_offsets[k]), int(self.kp_offsets[k + 1])
        desc = read_rows(self.descriptors, a, b)
        if desc.dtype != np.uint8:
            desc = desc.astype(np.float32)
        return Features(read_rows(self.keypoints, a, b), desc, read_rows(self.scores, a, b))

    def points(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = int(self.kp_offsets[k]), int(self.kp_offsets[k + 1])
        return read_rows(self.points_w, a, b), read_rows(self.valid, a, b)

    def depth_m(self, k: int) -> np.ndarray:
        return read_rows(self.depth_small, k, k + 1)[0].astype(np.float32) / 1000.0

    def median_depth(self) -> float | None:
        """The median depth (metres) the map's keyframes see: the header's ``scene.median_depth``
        (measured on the full frames at build time), else measured on up to 64 of the small depth
        images (maps built before it was recorded); None without any valid depth."""
        med = (self.header.get("scene") or {}).get("median_depth")
        if med:
            return float(med)
        k = len(self)
        pick = np.unique(np.linspace(0, k - 1, min(k, 64)).astype(int)) if k else []
        meds = [np.median(d[d > 0]) for d in (self.depth_m(int(i)) for i in pick) if (d > 0).any()]
        return float(np.median(meds)) if meds else None


def read_rows(arr: np.ndarray, a: int, b: int) -> np.ndarray:
    """Rows ``a:b`` of an array (read-only when read from a file).

    For an array that is a whole memory-mapped ``.npy`` file the rows are read from the file with
    one ``pread`` instead of through the mapping: the bytes land in a private buffer that is freed
    with the array, and the file's pages stay in the page cache without counting as this process's
    resident memory. Any other array is sliced.
    """
    if (isinstance(arr, np.memmap) and isinstance(arr.base, mmap.mmap) and arr.filename
            and arr.flags.c_contiguous and hasattr(os, "pread")):
        a, b = max(0, int(a)), min(len(arr), int(b))
        if b <= a:
            return np.asarray(arr[a:a])
        row = arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
        n = (b - a) * row
        fd = os.open(arr.filename, os.O_RDONLY)
        try:
            buf = os.pread(fd, n, int(arr.offset) + a * row)
        finally:
            os.close(fd)
        if len(buf) != n:
            raise MapFormatError(f"{arr.filename}: truncated (rows {a}:{b} need {n} bytes, read {len(buf)})")
        return np.frombuffer(buf, dtype=arr.dtype).reshape((b - a,) + arr.shape[1:])
    return np.asarray(arr[a:b])


# --------------------------------------------------------------------------- small images


def small_depth(depth_m: np.ndarray, width: int = SMALL_W, height: int = SMALL_H,
                max_jump_rel: float = 0.03, max_jump_abs: float = 0.01) -> np.ndarray:
    """Block-averaged depth (metres) at a lower resolution, 0 where a block is mostly invalid or spans an edge.

    Block averaging keeps the pixel-centre convention of ``Intrinsics.scaled``; needs the size to
    divide the input's (otherwise the valid-aware area resize is used without the edge test).
    """
    d = np.asarray(depth_m, dtype=np.float32)
    H, W = d.shape
    if H % height == 0 and W % width == 0:
        fy, fx = H // height, W // width
        b = d.reshape(height, fy, width, fx).transpose(0, 2, 1, 3).reshape(height, width, fy * fx)
        v = b > 0
        cnt = v.sum(-1)
        mean = np.where(cnt > 0, (b * v).sum(-1) / np.maximum(cnt, 1), 0.0)
        hi = np.where(v, b, -np.inf).max(-1)
        lo = np.where(v, b, np.inf).min(-1)
        ok = (cnt * 2 >= fy * fx) & (hi - lo <= max_jump_abs + max_jump_rel * mean)
        return np.where(ok, mean, 0.0).astype(np.float32)
    v = (d > 0).astype(np.float32)
    s = cv2.resize(d * v, (width, height), interpolation=cv2.INTER_AREA)
    w = cv2.resize(v, (width, height), interpolation=cv2.INTER_AREA)
    return np.where(w >= 0.5, s / np.maximum(w, 1e-6), 0.0).astype(np.float32)


def to_mm(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(depth_m, np.float64) * 1000.0), 0, 65535).astype(np.uint16)


# --------------------------------------------------------------------------- writing and reading


def save_map(path, header: dict, arrays: dict) -> Path:
    """Write a map folder atomically (a temporary sibling renamed into place). A symbolic link is
    followed: the map is written where it points (even when that does not exist yet)."""
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    missing = [a for a in ARRAYS if a not in arrays]
    if missing:
        raise ValueError(f"save_map: missing arrays {missing}")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for name in ARRAYS:
        np.save(tmp / f"{name}.npy", np.asarray(arrays[name]), allow_pickle=False)
    (tmp / "header.json").write_text(json.dumps(header, indent=1) + "\n")
    if path.exists():
        if not (path / "header.json").is_file():
            shutil.rmtree(tmp)
            raise FileExistsError(f"{path}: exists and is not a map folder; refusing to overwrite it")
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def read_header(path) -> dict:
    path = Path(path)
    hp = path / "header.json"
    if not path.is_dir():
        raise MapFormatError(f"{path}: not a map folder (reloc-map build writes one)")
    if not hp.is_file():
        raise MapFormatError(f"{hp}: missing; {path} is not a map folder")
    header = read_json(hp, MapFormatError)
    if header.get("format") != MAP_FORMAT:
        raise MapFormatError(f"{hp}: format is {header.get('format')!r}, this runtime reads {MAP_FORMAT!r}")
    return header


def load_map(path, mmap: bool = True) -> RelocMap:
    """Open a map folder (arrays memory-mapped unless ``mmap=False``), checking its consistency."""
    path = Path(path)
    header = read_header(path)
    arr = {}
    for name in ARRAYS:
        f = path / f"{name}.npy"
        if not f.is_file():
            raise MapFormatError(f"{f}: missing")
        try:
            arr[name] = np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
        except ValueError as e:
            raise MapFormatError(f"{f}: cannot read ({e})") from None
    K = len(arr["names"])
    N = int(arr["kp_offsets"][-1]) if len(arr["kp_offsets"]) else -1

    def need(cond, name, what):
        if not cond:
            raise MapFormatError(f"{path / (name + '.npy')}: {what}")

    need(K == header.get("keyframes", K), "names", f"{K} names, header says {header.get('keyframes')} keyframes")
    for name, shape in (("timestamps", (K,)), ("T_wc", (K, 4, 4)), ("kp_offsets", (K + 1,))):
        need(arr[name].shape == shape, name, f"shape {arr[name].shape}, expected {shape}")
    g = header["global"]
    need(arr["global_rgb"].shape == (K, g["rgb"]["dim"]), "global_rgb",
         f"shape {arr['global_rgb'].shape}, expected {(K, g['rgb']['dim'])}")
    need(arr["global_depth"].shape == (K, g["depth"]["dim"]), "global_depth",
         f"shape {arr['global_depth'].shape}, expected {(K, g['depth']['dim'])}")
    for name, tail in (("keypoints", (2,)), ("descriptors", (header["features"]["dim"],)), ("scores", ()),
                       ("points_w", (3,)), ("valid", ())):
        need(arr[name].shape == (N,) + tail, name, f"shape {arr[name].shape}, expected {(N,) + tail}")
    ds = header["depth_small"]
    need(arr["depth_small"].shape == (K, ds["height"], ds["width"]), "depth_small",
         f"shape {arr['depth_small'].shape}, expected {(K, ds['height'], ds['width'])}")
    need(arr["color_small"].shape[:3] == (K, ds["height"], ds["width"]), "color_small",
         f"shape {arr['color_small'].shape}, expected {(K, ds['height'], ds['width'], 3)}")
    need(bool(np.all(np.diff(arr["kp_offsets"]) >= 0)) and int(arr["kp_offsets"][0]) == 0, "kp_offsets",
         "offsets must start at 0 and never decrease")
    return RelocMap(path=path, header=header, **arr)


def check_compatible(header: dict, map_path, features: dict | None, global_rgb: dict | None,
                     global_depth: dict | None, precision: str | None = None) -> None:
    """Refuse a map built with other models: compare backend names and sha256 against the runtime's.

    ``precision`` is the runtime's model precision; when the models differ and the map was built
    at another precision (its header says so, or its sha256 is that of a shipped variant), the
    message says which ``--precision`` opens the map.
    """
    problems = []
    mismatched = []
    for role, have in (("features", features), ("global rgb", global_rgb), ("global depth", global_depth)):
        if have is None:
            continue
        want = header["features"] if role == "features" else header["global"][role.split()[1]]
        if want.get("name") != have.get("name"):
            problems.append(f"{role}: map built with {want.get('name')!r}, runtime has {have.get('name')!r}")
        elif want.get("sha256") != have.get("sha256"):
            problems.append(f"{role} {want.get('name')!r}: map built with sha256 {str(want.get('sha256'))[:12]}..., "
                            f"runtime's model is {str(have.get('sha256'))[:12]}...")
            mismatched.append((role, want.get("sha256")))
    if problems:
        hint = " Rebuild it with reloc-map build."
        built = _built_precision(header, mismatched)
        if built is not None and built != (precision or "fp32"):
            hint = (f" The map was built with the {built} models and this runtime loaded the "
                    f"{precision or 'fp32'} ones: open it with --precision {built} (Localizer.from_map(..., "
                    f"precision={built!r})), or rebuild it with reloc-map build --precision {precision or 'fp32'}.")
        raise MapMismatchError(f"{map_path}: this map was built with other models than this runtime uses — "
                               + "; ".join(problems) + "." + hint)


def _built_precision(header: dict, mismatched: list) -> str | None:
    """The precision a map was built at: its header's, else the shipped variant whose sha256 it names."""
    if header.get("precision"):
        return str(header["precision"])
    if not mismatched:
        return None
    from .onnx_model import default_model_path, sha256_file
    kinds = {"features": header["features"].get("backend"), "global rgb": "global-rgb",
             "global depth": "global-depth"}
    for role, sha in mismatched:
        for prec in PRECISIONS:
            try:
                if sha256_file(default_model_path(kinds[role], prec)) == sha:
                    return prec
            except (FileNotFoundError, ValueError):
                continue
    return None


# --------------------------------------------------------------------------- building


def select_keyframes(poses: list[np.ndarray], motion_m: float | None, motion_deg: float | None) -> list[int]:
    """Indices kept when a frame must move ``motion_m`` metres or turn ``motion_deg`` degrees from the last kept one."""
    if not motion_m and not motion_deg:
        return list(range(len(poses)))
    keep = [0] if poses else []
    for i in range(1, len(poses)):
        last = poses[keep[-1]]
        if (motion_m and translation_error(poses[i], last) >= motion_m) or \
                (motion_deg and rotation_error_deg(poses[i], last) >= motion_deg):
            keep.append(i)
    return keep


def build_map(frames, out, features: str = "sift", global_desc: str = "thumbnail", max_features: int = 2000,
              keyframe_motion: tuple[float, float] | None = None, calibrate: bool = True,
              calib_frames: int = 40, seed: int = 0, threads: int | None = None, skip_unposed: bool = False,
              progress=None, log=None, precision: str = "fp32") -> Path:
    """Build a map folder from a frame directory (or an open FrameSource) with camera-to-world poses.

    ``features`` names the local backend (xfeat, superpoint, sift, asift, orb), ``global_desc`` the
    global descriptors (``thumbnail`` or ``netvlad``: the ONNX models in models/), ``precision``
    which of the shipped ONNX variants they use (fp32, fp16, int8; recorded in the header). With
    ``calibrate``, ``calib_frames`` keyframes (seeded choice) are degraded (``retrieval.degraded_copies``)
    to fit the auto-alpha table stored in the header.
    """
    from .frames import FrameSource, open_frames
    from .localizer import make_global_descriptors, make_local_extractor
    from .retrieval import calibrate_alpha, degraded_copies, query_stats

    src = frames if isinstance(frames, FrameSource) else open_frames(frames)
    unposed = [f for f in src if f.pose is None]
    if len(unposed) == len(src):
        raise ValueError(f"{src.root}: no frame has a pose; a map needs camera-to-world poses "
                         "(poses.txt in a native folder, groundtruth.txt for TUM, frame-*.pose.txt for 7-Scenes)")
    if unposed and not skip_unposed:
        raise ValueError(f"{src.root}: {len(unposed)} of {len(src)} frames have no pose (first: {unposed[0].name}); "
                         "give poses for every frame or pass --skip-unposed")
    posed = [f for f in src if f.pose is not None]
    motion = keyframe_motion or (None, None)
    keep = select_keyframes([f.pose for f in posed], motion[0], motion[1])
    kfs = [posed[i] for i in keep]
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; one of {', '.join(PRECISIONS)}")
    extractor = make_local_extractor(features, max_features=max_features, threads=threads, precision=precision)
    g_rgb, g_dep = make_global_descriptors(global_desc, threads=threads, precision=precision)
    intr = src.intrinsics
    sw, sh = SMALL_W, SMALL_H
    small_intr = intr.scaled(sw, sh)
    lists = {k: [] for k in ("names", "timestamps", "T_wc", "global_rgb", "global_depth", "keypoints",
                             "descriptors", "scores", "points_w", "valid", "depth_small", "color_small")}
    offsets = [0]
    valid_share = []
    median_depth = []
    t0 = time.perf_counter()
    it = kfs if progress is None else progress(kfs, desc="map", total=len(kfs))
    for fr in it:
        color, depth = fr.color(), fr.depth()
        T = np.asarray(fr.pose, dtype=np.float64)
        feats = extractor(color)
        pts_c, valid = lift_keypoints(feats.keypoints, depth, intr)
        pts_w = np.where(valid[:, None], transform(T, pts_c), 0.0)
        lists["names"].append(fr.name)
        lists["timestamps"].append(fr.timestamp)
        lists["T_wc"].append(T)
        lists["global_rgb"].append(g_rgb(color))
        lists["global_depth"].append(g_dep(depth))
        lists["keypoints"].append(feats.keypoints.astype(np.float32))
        lists["descriptors"].append(feats.descriptors)
        lists["scores"].append(feats.scores.astype(np.float32))
        lists["points_w"].append(pts_w.astype(np.float32))
        lists["valid"].append(valid)
        lists["depth_small"].append(to_mm(small_depth(depth, sw, sh)))
        lists["color_small"].append(cv2.resize(color, (sw, sh), interpolation=cv2.INTER_AREA))
        offsets.append(offsets[-1] + len(feats))
        valid_share.append(float((depth > 0).mean()))
        if (depth > 0).any():
            median_depth.append(float(np.median(depth[depth > 0])))
    build_s = time.perf_counter() - t0
    dim = int(lists["descriptors"][0].shape[1]) if lists["descriptors"] else 0
    desc_dtype = lists["descriptors"][0].dtype if lists["descriptors"] else np.float32
    arrays = {
        "names": np.array(lists["names"], dtype="<U128"),
        "timestamps": np.array(lists["timestamps"], np.float64),
        "T_wc": np.stack(lists["T_wc"]),
        "global_rgb": np.stack(lists["global_rgb"]).astype(np.float32),
        "global_depth": np.stack(lists["global_depth"]).astype(np.float32),
        "kp_offsets": np.array(offsets, np.int64),
        "keypoints": np.concatenate(lists["keypoints"]).reshape(-1, 2),
        "descriptors": np.concatenate(lists["descriptors"]).reshape(-1, dim).astype(
            np.uint8 if desc_dtype == np.uint8 else np.float16),
        "scores": np.concatenate(lists["scores"]),
        "points_w": np.concatenate(lists["points_w"]).reshape(-1, 3),
        "valid": np.concatenate(lists["valid"]).astype(bool),
        "depth_small": np.stack(lists["depth_small"]),
        "color_small": np.stack(lists["color_small"]),
    }
    calibration = None
    if calibrate and len(kfs) >= 3:
        rng = np.random.default_rng(seed)
        pick = np.sort(rng.choice(len(kfs), size=min(calib_frames, len(kfs)), replace=False))
        samples = []
        cit = pick if progress is None else progress(pick, desc="calibrate alpha", total=len(pick))
        for k in cit:
            color = kfs[k].color()
            for img, _note in degraded_copies(color, rng):
                samples.append((int(k), g_rgb(img), arrays["global_depth"][k], query_stats(img, None)))
        try:
            calibration = calibrate_alpha(arrays["global_rgb"], arrays["global_depth"], arrays["T_wc"], samples,
                                          valid_ref=float(np.percentile(valid_share, 10)) * 0.8)
        except ValueError as e:
            if log:
                log(f"auto-alpha not calibrated: {e}")
    median = round(float(np.median(median_depth)), 4) if median_depth else None
    header = {
        "format": MAP_FORMAT,
        "created_unix": time.time(),
        "keyframes": len(kfs),
        "source": {"path": str(Path(src.root).resolve()), "layout": src.layout, "frames": len(src),
                   "posed": len(posed)},
        "keyframe_selection": {"motion_m": motion[0], "motion_deg": motion[1]},
        "intrinsics": intr.to_dict(),
        "depth_scale": float(src.depth_scale),
        "precision": precision,
        "features": {"name": extractor.name, "backend": features, "max_features": int(max_features),
                     "dim": dim, "binary": bool(desc_dtype == np.uint8),
                     "sha256": getattr(extractor, "sha256", None), "precision": _model_precision(extractor),
                     "keypoints": int(offsets[-1]),
                     "valid_points": int(arrays["valid"].sum())},
        "global": {"type": global_desc, "rgb": _describe_global(g_rgb), "depth": _describe_global(g_dep)},
        "models": {"global-rgb": g_rgb.sha256, "global-depth": g_dep.sha256,
                   "local": getattr(extractor, "sha256", None)},
        "preprocessing": {"global-rgb": _json_safe(getattr(g_rgb, "meta", getattr(g_rgb, "settings", None))),
                          "global-depth": _json_safe(getattr(g_dep, "meta", getattr(g_dep, "settings", None))),
                          "local": _json_safe(getattr(extractor, "meta", getattr(extractor, "settings", None)))},
        "lift": {"rule": "bilinear, rejected across depth edges", "max_jump_rel": 0.03, "max_jump_abs": 0.01},
        "depth_small": {"width": sw, "height": sh, "units": "mm", "intrinsics": small_intr.to_dict(),
                        "rule": "block mean, 0 where under half valid or across an edge"},
        "fusion": {"default_alpha": 0.5, "auto": calibration, "seed": int(seed)},
        # the range the map's frames see: the scale of the pose stage's tolerances without query depth
        "scene": {"median_depth": median},
        "build_seconds": round(build_s, 2),
    }
    if calibrate:
        from .map_calibration import calibrate as calibrate_pose
        header.update(calibrate_pose(RelocMap(path=Path(out), header=header, **arrays), lambda k: kfs[k], extractor,
                                     seed=seed, progress=progress))
        for key in ("pose_reference", "pose_gate"):
            if log and header[key].get("reason"):
                log(f"{key.replace('_', ' ')}: {header[key]['reason']}")
    return save_map(out, header, arrays)


def write_header(path, header: dict) -> None:
    """Replace a map's header.json (atomically: a temporary file renamed into place)."""
    hp = Path(path) / "header.json"
    tmp = hp.with_name(f".header.json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(header, indent=1) + "\n")
    os.replace(tmp, hp)


def _json_safe(x):
    return None if x is None else json.loads(json.dumps(x, default=str))


def _model_precision(x) -> str | None:
    """The precision an ONNX-backed extractor's model says it was exported at (None: no ONNX model)."""
    meta = getattr(getattr(x, "model", None), "meta", None) or {}
    p = (meta.get("export") or {}).get("precision") if isinstance(meta, dict) else None
    return None if p is None else str(p)


def _describe_global(g) -> dict:
    return {"name": g.name, "kind": g.kind, "dim": int(g.dim), "sha256": g.sha256, "precision": _model_precision(g)}
