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

import hashlib
import json
import mmap
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core.camera import Intrinsics
from ..core.choices import GLOBAL_KINDS, LOCAL_FEATURES, PRECISIONS
from ..core.errors import FrameError, MapError, MismatchError
from ..core.jsonfile import read_json
from ..features.base import Features

MAP_FORMAT = "rgbd-reloc-map/1"
# The version of how a map is built and calibrated, raised whenever a change makes a newly built map
# differ from one built before (a calibration's rule, the features' resolution choice): written into
# the header as ``build_rules`` and part of the map cache's key (mapping/cache.py), so that a cached
# map is rebuilt once rather than kept with an older calibration; the Localizer warns of a map of
# older rules. 2: the calibrations of session 11 (BENCHMARKS.md "Session 12"); 3: the depth-only
# search's second opinion, which the gate's calibration meets in its held-out attempts (one suite
# map's icp gate changed, BENCHMARKS.md "Session 13"); 4: the depth-only search's grid reaches two
# steps along each axis (``IcpConfig.search_reach``), met by the same held-out attempts
# (BENCHMARKS.md "Session 14"); 5: the gate's inlier ratio at 0.05 (``PoseConfig.min_inlier_ratio``),
# which the gate's calibration applies to its held-out attempts (BENCHMARKS.md "Session 16"); 6: the
# ICP refinement on 3000 points (``IcpConfig.refine_points``), which the held-out attempts meet too
# (BENCHMARKS.md "Session 18"); 7: no mixed pose where the refinement moved the feature inliers'
# reprojection more than ``PoseConfig.mixed_max_growth`` times, which the held-out attempts meet
# too (BENCHMARKS.md "Session 20").
BUILD_RULES = 7


SMALL_W, SMALL_H = 160, 120


ARRAYS = ("names", "timestamps", "T_wc", "global_rgb", "global_depth", "kp_offsets", "keypoints",
          "descriptors", "scores", "points_w", "valid", "depth_small", "color_small")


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
            raise MapError(f"{arr.filename}: truncated (rows {a}:{b} need {n} bytes, read {len(buf)})")
        return np.frombuffer(buf, dtype=arr.dtype).reshape((b - a,) + arr.shape[1:])
    return np.asarray(arr[a:b])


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
    header = dict(header)
    header["checksums"] = {"algorithm": "sha256",
                           "arrays": {name: _file_sha256(tmp / f"{name}.npy") for name in ARRAYS}}
    (tmp / "header.json").write_text(json.dumps(header, indent=1) + "\n")
    if path.exists():
        if not (path / "header.json").is_file():
            shutil.rmtree(tmp)
            raise FileExistsError(f"{path}: exists and is not a map folder; refusing to overwrite it")
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


# Arrays whose checksum every load verifies: the ones retrieval reads whole anyway (small); the
# per-keypoint arrays are verified by ``reloc-map verify`` (``load_map(verify=True)``), so that a
# large map opens without reading every byte.
CHECKED_ON_LOAD = ("names", "timestamps", "T_wc", "kp_offsets", "global_rgb", "global_depth")


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def verify_checksums(path, header: dict, names=ARRAYS) -> int:
    """Compare the arrays' files with the header's sha256; returns how many were checked (0 for a
    map written before checksums). A difference raises ``MapError`` naming the file."""
    sums = (header.get("checksums") or {}).get("arrays") or {}
    n = 0
    for name in names:
        want = sums.get(name)
        if want is None:
            continue
        f = Path(path) / f"{name}.npy"
        if f.is_file() and _file_sha256(f) != want:
            raise MapError(f"{f}: its sha256 differs from the header's: the file changed after the map was built "
                           "(rebuild the map)")
        n += 1
    return n


def _is_dim(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0


def _is_str(v) -> bool:
    return isinstance(v, str) and bool(v)


def _is_opt_dict(v) -> bool:
    return v is None or isinstance(v, dict)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _is_alpha_table(v) -> bool:
    """An auto-alpha calibration (``retrieval.alpha.calibrate_alpha``) that ``auto_alpha`` can read, or null."""
    if v is None:
        return True
    if not isinstance(v, dict):
        return False
    xs, ys = v.get("log_contrast"), v.get("alpha")
    return (isinstance(xs, list) and isinstance(ys, list) and len(xs) == len(ys)
            and all(_is_number(x) for x in xs) and all(_is_number(y) and 0.0 <= y <= 1.0 for y in ys)
            and _is_number(v.get("valid_ref", 0.0)))


# What the runtime reads of a header, each with the rule its value must meet (a path of keys, the
# test, what the test asks for): a header that fails one is refused naming the field, instead of a
# KeyError or AttributeError somewhere later.
HEADER_RULES = (
    (("features",), lambda v: isinstance(v, dict), "a section"),
    (("features", "backend"), lambda v: v in LOCAL_FEATURES, f"one of {', '.join(LOCAL_FEATURES)}"),
    (("features", "name"), _is_str, "a name"),
    (("features", "dim"), _is_dim, "a positive whole number"),
    (("features", "max_features"), _is_dim, "a positive whole number"),
    (("global",), lambda v: isinstance(v, dict), "a section"),
    (("global", "type"), lambda v: v in GLOBAL_KINDS, f"one of {', '.join(GLOBAL_KINDS)}"),
    (("global", "rgb"), lambda v: isinstance(v, dict), "a section"),
    (("global", "rgb", "name"), _is_str, "a name"),
    (("global", "rgb", "dim"), _is_dim, "a positive whole number"),
    (("global", "depth"), lambda v: isinstance(v, dict), "a section"),
    (("global", "depth", "name"), _is_str, "a name"),
    (("global", "depth", "dim"), _is_dim, "a positive whole number"),
    (("intrinsics",), lambda v: isinstance(v, dict), "a section"),
    (("depth_small",), lambda v: isinstance(v, dict), "a section"),
    (("depth_small", "width"), _is_dim, "a positive whole number"),
    (("depth_small", "height"), _is_dim, "a positive whole number"),
    (("depth_small", "intrinsics"), lambda v: isinstance(v, dict), "a section"),
)
OPTIONAL_RULES = (
    (("keyframes",), lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "a whole number"),
    (("precision",), lambda v: v in PRECISIONS, f"one of {', '.join(PRECISIONS)}"),
    (("fusion",), _is_opt_dict, "a section"),
    # read per query by alpha auto, the default (retrieval.alpha.auto_alpha)
    (("fusion", "auto"), _is_alpha_table, "an auto-alpha table (log_contrast and alpha lists) or null"),
    # the weight alpha auto falls back to on a map without its calibration (localizer.Localizer)
    (("fusion", "default_alpha"), lambda v: _is_number(v) and 0.0 <= v <= 1.0, "a number in [0, 1]"),
    (("scene",), _is_opt_dict, "a section"),
    (("scene", "median_depth"), lambda v: v is None or (_is_number(v) and v > 0), "a positive number or null"),
    (("pose_reference",), _is_opt_dict, "a section"),
    (("pose_gate",), _is_opt_dict, "a section"),
    (("checksums",), _is_opt_dict, "a section"),
    (("checksums", "arrays"), lambda v: isinstance(v, dict) and all(isinstance(x, str) for x in v.values()),
     "file name -> sha256"),
)


def check_header(header: dict, hp) -> None:
    """Refuse (``MapError``, naming the field) a header the runtime cannot read: ``HEADER_RULES``
    must hold, ``OPTIONAL_RULES`` where the field is present, and both intrinsics must be sound."""
    def lookup(keys):
        d = header
        for k in keys:
            if not isinstance(d, dict) or k not in d:
                return False, None
            d = d[k]
        return True, d
    for rules, required in ((HEADER_RULES, True), (OPTIONAL_RULES, False)):
        for keys, ok, what in rules:
            present, v = lookup(keys)
            if not present:
                if required:
                    raise MapError(f"{hp}: no {'.'.join(keys)}; this is not a map reloc-map build wrote")
                continue
            if not ok(v):
                raise MapError(f"{hp}: {'.'.join(keys)} is {v!r}, expected {what}")
    for keys in (("intrinsics",), ("depth_small", "intrinsics")):
        try:
            Intrinsics.from_dict(lookup(keys)[1], f"{hp} ({'.'.join(keys)})")
        except FrameError as e:
            raise MapError(str(e)) from None


def read_header(path) -> dict:
    path = Path(path)
    hp = path / "header.json"
    if not path.is_dir():
        raise MapError(f"{path}: not a map folder (reloc-map build writes one)")
    if not hp.is_file():
        raise MapError(f"{hp}: missing; {path} is not a map folder")
    header = read_json(hp, MapError)
    if header.get("format") != MAP_FORMAT:
        raise MapError(f"{hp}: format is {header.get('format')!r}, this runtime reads {MAP_FORMAT!r}")
    return header


def load_map(path, mmap: bool = True, verify: bool = False) -> RelocMap:
    """Open a map folder (arrays memory-mapped unless ``mmap=False``), checking its consistency:
    the header's sections, every array's shape and dtype, finite poses and global descriptors, and
    the checksums of the arrays read whole for retrieval (``CHECKED_ON_LOAD``; every array with
    ``verify=True``, as ``reloc-map verify`` does). Maps from before the checksums open unchecked."""
    path = Path(path)
    header = read_header(path)
    check_header(header, path / "header.json")
    verify_checksums(path, header, ARRAYS if verify else CHECKED_ON_LOAD)
    arr = {}
    for name in ARRAYS:
        f = path / f"{name}.npy"
        if not f.is_file():
            raise MapError(f"{f}: missing")
        try:
            arr[name] = np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
        except ValueError as e:
            raise MapError(f"{f}: cannot read ({e})") from None
    K = len(arr["names"])
    N = int(arr["kp_offsets"][-1]) if len(arr["kp_offsets"]) else -1

    def need(cond, name, what):
        if not cond:
            raise MapError(f"{path / (name + '.npy')}: {what}")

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
    for name, kinds in DTYPES.items():
        need(arr[name].dtype.kind in kinds and (name not in ITEMSIZE or arr[name].dtype.itemsize in ITEMSIZE[name]),
             name, f"dtype {arr[name].dtype} is not one this runtime reads ({_dtype_rule(name)})")
    need(bool(np.all(np.diff(arr["kp_offsets"]) >= 0)) and int(arr["kp_offsets"][0]) == 0, "kp_offsets",
         "offsets must start at 0 and never decrease")
    # read whole for retrieval anyway; the per-keypoint arrays stay unread until a keyframe is used
    for name in ("T_wc", "timestamps", "global_rgb", "global_depth"):
        need(bool(np.isfinite(arr[name]).all()), name, "holds NaN or infinite values")
    return RelocMap(path=path, header=header, **arr)


# What each array's dtype may be (numpy kind letters and, where it matters, item sizes): a map
# written with other dtypes (float64 points, int8 descriptors, float offsets) is refused, not
# silently read into other results.
DTYPES = {"names": "U", "timestamps": "f", "T_wc": "f", "global_rgb": "f", "global_depth": "f", "kp_offsets": "iu",
          "keypoints": "f", "descriptors": "fu", "scores": "f", "points_w": "f", "valid": "b", "depth_small": "u",
          "color_small": "u"}
ITEMSIZE = {"T_wc": (8,), "timestamps": (8,), "global_rgb": (4,), "global_depth": (4,), "kp_offsets": (8,),
            "keypoints": (4,), "descriptors": (1, 2), "scores": (4,), "points_w": (4,), "depth_small": (2,),
            "color_small": (1,)}


def _dtype_rule(name: str) -> str:
    kinds = {"U": "unicode", "f": "float", "i": "int", "u": "uint", "b": "bool"}
    sizes = ITEMSIZE.get(name)
    return " or ".join(f"{kinds[k]}{'' if sizes is None else '/'.join(str(8 * b) for b in sizes)}"
                       for k in DTYPES[name])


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
        raise MismatchError(f"{map_path}: this map was built with other models than this runtime uses — "
                               + "; ".join(problems) + "." + hint)


def _built_precision(header: dict, mismatched: list) -> str | None:
    """The precision a map was built at: its header's, else the shipped variant whose sha256 it names."""
    if header.get("precision"):
        return str(header["precision"])
    if not mismatched:
        return None
    from ..inference.onnx_model import default_model_path, sha256_file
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


def write_header(path, header: dict) -> None:
    """Replace a map's header.json (atomically: a temporary file renamed into place)."""
    hp = Path(path) / "header.json"
    tmp = hp.with_name(f".header.json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(header, indent=1) + "\n")
    os.replace(tmp, hp)


def _json_safe(x):
    return None if x is None else json.loads(json.dumps(x, default=str))
