"""reloc-map build: a map folder from a frame directory with poses."""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ..core.choices import ONNX_FEATURES, PRECISIONS
from ..core.errors import FrameError, InputError
from ..core.geometry import (
    lift_keypoints,
    rotation_error_deg,
    transform,
    translation_error,
)
from ..core.log import emitter
from ..map.format import (
    BUILD_RULES,
    MAP_FORMAT,
    SMALL_H,
    SMALL_W,
    RelocMap,
    _json_safe,
    save_map,
    small_depth,
    to_mm,
)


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


class _LocalLists:
    """One extractor's local features of every keyframe, lifted to world points, as map arrays;
    with a ``shared`` global head (``global_shared``), the keyframes' global RGB descriptors from the
    same network pass too (``global_rgb``)."""

    def __init__(self, extractor, intr, shared=None):
        self.extractor, self.intr, self.shared = extractor, intr, shared
        self.kp, self.desc, self.scores, self.pts, self.valid, self.offsets = [], [], [], [], [], [0]
        self.global_rgb = []

    def add(self, color, depth, T) -> None:
        if self.shared is None:
            feats = self.extractor(color)
        else:
            outs, rs = self.extractor.dense(color)
            feats = self.extractor.from_dense(outs, rs)
            self.global_rgb.append(self.shared.from_dense(outs))
        pts_c, valid = lift_keypoints(feats.keypoints, depth, self.intr)
        self.kp.append(feats.keypoints.astype(np.float32))
        self.desc.append(feats.descriptors)
        self.scores.append(feats.scores.astype(np.float32))
        self.pts.append(np.where(valid[:, None], transform(T, pts_c), 0.0).astype(np.float32))
        self.valid.append(valid)
        self.offsets.append(self.offsets[-1] + len(feats))

    @property
    def dim(self) -> int:
        return int(self.desc[0].shape[1]) if self.desc else 0

    def arrays(self) -> dict:
        binary = bool(self.desc) and self.desc[0].dtype == np.uint8
        return {"kp_offsets": np.array(self.offsets, np.int64),
                "keypoints": np.concatenate(self.kp).reshape(-1, 2),
                "descriptors": np.concatenate(self.desc).reshape(-1, self.dim).astype(
                    np.uint8 if binary else np.float16),
                "scores": np.concatenate(self.scores),
                "points_w": np.concatenate(self.pts).reshape(-1, 3),
                "valid": np.concatenate(self.valid).astype(bool)}

    def views(self, arrays: dict, small_intr) -> list:
        """Every keyframe as the pose stage sees it once the map is saved (``pose.view.keyframe_view``
        of these features with the other ``arrays``: float16 descriptors, the small depth)."""
        from ..pose.view import keyframe_view
        rmap = RelocMap(path=Path("."), header={}, **arrays, **self.arrays())
        return [keyframe_view(rmap, k, small_intr) for k in range(len(self.kp))]


def build_map(frames, out, features: str = "sift", global_desc: str = "thumbnail", max_features: int = 2000,
              keyframe_motion: tuple[float, float] | None = None, calibrate: bool = True,
              calib_frames: int = 40, seed: int = 0, threads: int | None = None, skip_unposed: bool = False,
              progress=None, log=None, precision: str = "fp32", max_side: int | str | None = "auto",
              engine: str = "auto") -> Path:
    """Build a map folder from a frame directory (or an open FrameSource) with camera-to-world poses.

    ``features`` names the local backend (xfeat, superpoint, sift, asift, orb), ``global_desc`` the
    global descriptors (``thumbnail``, ``netvlad``, ``hybrid`` or ``shared``: ``features.factory.
    make_global_descriptors``; ``shared`` reads each keyframe's XFeat pass), ``precision``
    which of the shipped ONNX variants they use (fp32, fp16, int8; recorded in the header). With
    ``calibrate``, ``calib_frames`` keyframes (seeded choice) are degraded (``retrieval.degraded_copies``)
    to fit the auto-alpha table stored in the header. ``max_side``: the longer side in pixels the
    learned local features see (None: the frames' size); ``"auto"`` (with ``calibrate``, learned
    features, frames larger than ``resolution.AUTO_SIDE``): the smaller size where the map's own
    keyframes show no loss (``resolution.choose_side``), else the frames' size. ``log``: where the
    build's notes go (None: the ``rgbd_reloc.mapping`` logger, ``core.log``). ``engine`` runs the
    ONNX models (``inference.onnx_model.resolve_engine``; the one it resolves to is in the header:
    bf16 rounds the keyframes' descriptors differently from f32).
    """
    from ..features.factory import make_global_descriptors, make_local_extractor
    from ..inference.onnx_model import resolve_engine
    from ..io.frames import FrameSource, open_frames
    from ..retrieval.alpha import calibrate_alpha, degraded_copies, query_stats

    log = emitter(log, "mapping")
    src = frames if isinstance(frames, FrameSource) else open_frames(frames)
    unposed = [f for f in src if f.pose is None]
    if len(unposed) == len(src):
        raise FrameError(f"{src.root}: no frame has a pose; a map needs camera-to-world poses "
                         "(poses.txt in a native folder, groundtruth.txt for TUM, frame-*.pose.txt for 7-Scenes)")
    if unposed and not skip_unposed:
        raise FrameError(f"{src.root}: {len(unposed)} of {len(src)} frames have no pose (first: {unposed[0].name}); "
                         "give poses for every frame, or build the map from the posed ones with "
                         "reloc-map build --skip-unposed (build_map(..., skip_unposed=True))")
    posed = [f for f in src if f.pose is not None]
    motion = keyframe_motion or (None, None)
    keep = select_keyframes([f.pose for f in posed], motion[0], motion[1])
    kfs = [posed[i] for i in keep]
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}; one of {', '.join(PRECISIONS)}")
    intr = src.intrinsics
    if max_side == "auto":
        from .resolution import candidate_side
        fixed = None
        trial = candidate_side(intr.width, intr.height) if calibrate and features in ONNX_FEATURES else None
    elif max_side is None or (isinstance(max_side, int) and max_side > 0):
        fixed, trial = max_side, None
    else:
        raise InputError(f"max_side must be a number of pixels, None or 'auto', got {max_side!r}")
    extractor = make_local_extractor(features, max_features=max_features, threads=threads, precision=precision,
                                     engine=engine, max_side=fixed)
    small = (make_local_extractor(features, max_features=max_features, threads=threads, precision=precision,
                                  engine=engine, max_side=trial) if trial else None)
    g_rgb, g_dep = make_global_descriptors(global_desc, threads=threads, precision=precision, engine=engine,
                                           extractor=extractor)
    # ``shared``: each extractor's own pass makes the keyframes' RGB descriptors (the map keeps those
    # of the resolution it chooses)
    shared = global_desc == "shared"
    g_small = (make_global_descriptors(global_desc, threads=threads, precision=precision, engine=engine,
                                       extractor=small)[0]
               if shared and small is not None else None)
    sw, sh = SMALL_W, SMALL_H
    small_intr = intr.scaled(sw, sh)
    lists = {k: [] for k in ("names", "timestamps", "T_wc", "global_rgb", "global_depth", "depth_small",
                             "color_small")}
    local = _LocalLists(extractor, intr, g_rgb if shared else None)
    local_small = _LocalLists(small, intr, g_small) if small is not None else None
    valid_share = []
    median_depth = []
    t0 = time.perf_counter()
    it = kfs if progress is None else progress(kfs, desc="map", total=len(kfs))
    for fr in it:
        color, depth = fr.color(), fr.depth()
        T = np.asarray(fr.pose, dtype=np.float64)
        local.add(color, depth, T)
        if local_small is not None:
            local_small.add(color, depth, T)
        lists["names"].append(fr.name)
        lists["timestamps"].append(fr.timestamp)
        lists["T_wc"].append(T)
        if not shared:
            lists["global_rgb"].append(g_rgb(color))
        lists["global_depth"].append(g_dep(depth))
        lists["depth_small"].append(to_mm(small_depth(depth, sw, sh)))
        lists["color_small"].append(cv2.resize(color, (sw, sh), interpolation=cv2.INTER_AREA))
        valid_share.append(float((depth > 0).mean()))
        if (depth > 0).any():
            median_depth.append(float(np.median(depth[depth > 0])))
    build_s = time.perf_counter() - t0
    arrays = {
        "names": np.array(lists["names"], dtype="<U128"),
        "timestamps": np.array(lists["timestamps"], np.float64),
        "T_wc": np.stack(lists["T_wc"]),
        "global_rgb": np.stack(local.global_rgb if shared else lists["global_rgb"]).astype(np.float32),
        "global_depth": np.stack(lists["global_depth"]).astype(np.float32),
        "depth_small": np.stack(lists["depth_small"]),
        "color_small": np.stack(lists["color_small"]),
    }
    median = round(float(np.median(median_depth)), 4) if median_depth else None
    side_choice = None
    if local_small is not None:
        from ..pose.config import pose_preset, scale_factor, scaled
        from .resolution import choose_side
        ref = pose_preset("default").ref_depth
        confs = [replace(scaled(pose_preset(name), scale_factor(median or ref, ref)), refine_check=True,
                         disagreement_fallback="search") for name in ("default", "baseline")]
        side_choice = choose_side(local.views(arrays, small_intr), local_small.views(arrays, small_intr),
                                  lambda k: (kfs[k].color(), kfs[k].depth()), intr, extractor, small, confs,
                                  median or ref, small.max_side, seed=seed, progress=progress)
        if side_choice["max_side"] is not None:
            local, extractor = local_small, small
            if shared:
                g_rgb = g_small
                arrays["global_rgb"] = np.stack(local.global_rgb).astype(np.float32)
        at = f"{side_choice['max_side']} px" if side_choice["max_side"] else "the frames' own size"
        why = side_choice.get("reason") or (
            f"correct held-out poses {side_choice['correct_full']} at the frames' size, "
            f"{side_choice['correct_small']} at {side_choice['candidate']} px (pose stage, then baseline: "
            "as recorded, darkened)")
        log(f"local features at {at}: {why}")
    arrays.update(local.arrays())
    dim, binary = local.dim, arrays["descriptors"].dtype == np.uint8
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
            log(f"auto-alpha not calibrated: {e}")
    header = {
        "format": MAP_FORMAT,
        "build_rules": BUILD_RULES,
        "created_unix": time.time(),
        "keyframes": len(kfs),
        "source": {"path": str(Path(src.root).resolve()), "layout": src.layout, "frames": len(src),
                   "posed": len(posed)},
        "keyframe_selection": {"motion_m": motion[0], "motion_deg": motion[1]},
        "intrinsics": intr.to_dict(),
        "depth_scale": float(src.depth_scale),
        "precision": precision,
        "engine": resolve_engine(engine),
        "features": {"name": extractor.name, "backend": features, "max_features": int(max_features),
                     "max_side": getattr(extractor, "max_side", None),
                     "dim": dim, "binary": bool(binary),
                     "sha256": extractor.sha256, "precision": extractor.describe()["precision"],
                     "keypoints": int(arrays["kp_offsets"][-1]),
                     "valid_points": int(arrays["valid"].sum()), "side_choice": side_choice},
        "global": {"type": global_desc, "rgb": g_rgb.describe(), "depth": g_dep.describe()},
        "models": {"global-rgb": g_rgb.sha256, "global-depth": g_dep.sha256,
                   "local": extractor.sha256},
        "preprocessing": {"global-rgb": _json_safe(g_rgb.preprocessing),
                          "global-depth": _json_safe(g_dep.preprocessing),
                          "local": _json_safe(extractor.preprocessing)},
        "lift": {"rule": "bilinear, rejected across depth edges", "max_jump_rel": 0.03, "max_jump_abs": 0.01},
        "depth_small": {"width": sw, "height": sh, "units": "mm", "intrinsics": small_intr.to_dict(),
                        "rule": "block mean, 0 where under half valid or across an edge"},
        "fusion": {"default_alpha": 0.5, "auto": calibration, "seed": int(seed)},
        # the range the map's frames see: the scale of the pose stage's tolerances without query depth
        "scene": {"median_depth": median},
        "build_seconds": round(build_s, 2),
    }
    if calibrate:
        from .calibrate import calibrate as calibrate_pose
        header.update(calibrate_pose(RelocMap(path=Path(out), header=header, **arrays), lambda k: kfs[k], extractor,
                                     seed=seed, progress=progress))
        for key in ("pose_reference", "pose_gate", "pose_covariance"):
            if header[key].get("reason"):
                log(f"{key.replace('_', ' ')}: {header[key]['reason']}")
    return save_map(out, header, arrays)
