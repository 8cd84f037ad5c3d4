"""The Python API a robot calls once per frame: load a map and its models once, then ``localize``.

    loc = Localizer.from_map("kitchen.map", alpha="auto", topk=5)
    res = loc.localize(color_bgr, depth_m, intrinsics)
    if res.ok: use(res.pose)            # 4x4 camera-to-world
    else:      print(res.status, res.reason)

Stages: global descriptors (RGB and depth) -> Net-AF retrieval (``retrieval``) of the top-k
keyframes -> local features of the query -> ``pose.estimate_pose`` against the retrieved keyframes'
``KeyframeView``s (matching, 3D-3D RANSAC-Kabsch, PnP or ICP fallbacks, confidence gate). A view is
read from the memory-mapped map when its keyframe is first retrieved and kept in a small LRU cache,
so the resident memory does not grow with the map beyond its global descriptors (docs/bench_memory.md).
A ``Localizer`` holds no global state; one lock makes ``localize`` safe to call from any thread
(one call at a time).

On a machine with two or more cores (``parallel``, the default there) the query's local features
are extracted in a worker thread while the calling thread runs the global descriptors, retrieval,
reads the retrieved keyframes' views and prepares their depth for the pose stage (``icp.DepthQuery``),
and the worker then takes half of each descriptor matching. With a ``shared`` global RGB descriptor
(``features.global_shared``: the NetVLAD head on the local network's own descriptor map) there is
one network pass per frame: the worker hands its outputs over as soon as the network has run and
goes on to the keypoints, while the calling thread, having made the query's ICP points meanwhile,
runs the head and the retrieval. The networks' runtimes, OpenCV and NumPy's products release the
GIL while they compute. Results are the same as
sequential; the stage timings then overlap, and ``total`` is the wall time. NumPy's BLAS is held to
one thread during ``localize`` then: its idle threads spin and take the second core from the
worker (BENCHMARKS.md, "Code choices").
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .config import LocalizerConfig, localizer_config
from .core.budget import BudgetExceeded, Deadline
from .core.camera import Intrinsics
from .core.cpu import usable_cores
from .core.errors import InputError, MismatchError
from .core.geometry import inv_se3, pose_from_tum
from .core.log import get_logger
from .features.base import GlobalDescriptor, LocalExtractor
from .features.factory import make_global_descriptors, map_local_extractor
from .inference.onnx_model import resolve_engine
from .map.format import BUILD_RULES, RelocMap, check_compatible, load_map
from .pose.config import PoseConfig, scale_factor, scaled
from .pose.covariance import calibrated, covariance_calibration, in_body, pose_kind, raw_covariance
from .pose.estimate import estimate_pose
from .pose.gate import apply_gate, gate_multipliers
from .pose.icp import DepthQuery
from .pose.view import KeyframeView, keyframe_view
from .retrieval.alpha import auto_alpha, query_stats
from .retrieval.fusion import topk_diverse
from .retrieval.index import FusedIndex

_log = get_logger("localizer")


def _count(x) -> int:
    """An inlier count given as a number or as a boolean mask / index array."""
    if x is None:
        return 0
    a = np.asarray(x)
    if a.ndim == 0:
        return int(a)
    return int(a.sum()) if a.dtype == bool else int(a.size)


@dataclass
class LocalizationResult:
    ok: bool
    status: str                       # "ok" or "not_localized"
    reason: str                       # why not localized ("" when ok)
    pose: np.ndarray | None           # T_wc 4x4 in the map's world frame
    confidence: float
    inliers: int
    retrieved: list[str]              # top-k keyframe names, nearest first
    timings: dict[str, float]         # stage -> milliseconds
    alpha: float = 0.5
    method: str = ""
    num_correspondences: int = 0
    retrieval_distances: list[float] = field(default_factory=list)
    query_stats: dict = field(default_factory=dict)
    # how the pose was decided beyond the method: the scale of the tolerances, whether the depth
    # refinement was taken and why, the feature pose when the refined one is reported
    decision: dict = field(default_factory=dict)
    # 6x6 covariance of ``pose`` (ROS order x y z roll pitch yaw, map frame; ``pose.covariance``),
    # calibrated on the map's own keyframes; None unless ok
    covariance: np.ndarray | None = None
    # with ``LocalizerConfig.camera_in_body``: the robot body's pose T_map_body and its covariance
    body_pose: np.ndarray | None = None
    body_covariance: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {"ok": self.ok, "status": self.status, "reason": self.reason,
                "pose": None if self.pose is None else np.asarray(self.pose).round(9).tolist(),
                "confidence": round(float(self.confidence), 4), "inliers": int(self.inliers),
                "correspondences": int(self.num_correspondences), "method": self.method,
                "alpha": round(float(self.alpha), 4), "retrieved": list(self.retrieved),
                "retrieval_distances": [round(float(d), 5) for d in self.retrieval_distances],
                "query_stats": {k: round(float(v), 4) for k, v in self.query_stats.items()},
                "decision": {k: (np.asarray(v).round(9).tolist() if isinstance(v, np.ndarray)
                                 else round(v, 5) if isinstance(v, float) else v) for k, v in self.decision.items()},
                "timings_ms": {k: round(float(v), 2) for k, v in self.timings.items()},
                **({"covariance": _six_digits(self.covariance)} if self.covariance is not None else {}),
                **({"body_pose": np.asarray(self.body_pose).round(9).tolist()} if self.body_pose is not None else {}),
                **({"body_covariance": _six_digits(self.body_covariance)}
                   if self.body_covariance is not None else {})}


def _six_digits(cov) -> list[float]:
    """A covariance as ROS stores it: 36 numbers, row-major, six significant digits each."""
    return [float(f"{v:.6g}") for v in np.asarray(cov, np.float64).ravel()]


# A query depth whose median exceeds this is not in metres (an RGB-D camera sees a few metres; a
# millimetre image of a room has a median in the thousands).
MAX_MEDIAN_DEPTH_M = 100.0


# Keyframes turned more than this from a pose see other surfaces than a camera there
# (``Localizer.views_near``): the largest turn at which a 60-degree field of view still overlaps by half.
NEAR_TURN_DEG = 30.0
# ... and this many of them judge a depth-only pose against its rival (``icp._rejudged``)
NEAR_VIEWS = 5


# A query colour image whose structure (``retrieval.alpha.query_stats``: the grey levels' standard
# deviation over 16x16-pixel cells) is below this many grey levels is blank: nothing in it can be
# matched, and the depth-only pose is tried straight away. A quarter of the 8-bit quantum; the
# darkest lit protocol's images (-black) have 1.4 and more, a blind camera's (-nocolor) 0.07
# (BENCHMARKS.md, "Session 9").
BLANK_CONTRAST = 0.25
# ... and one whose pixels, every 8th in each direction, span more than this many grey levels is
# taken as not blank without the statistic (a cheap look first; such an image is matched as ever)
BLANK_SPREAD = 32


def blank_colour(color_bgr: np.ndarray) -> bool:
    """Whether a colour image is blank: structure (``query_stats`` contrast) under ``BLANK_CONTRAST``.
    A strided look first: an image whose pixels spread over more than ``BLANK_SPREAD`` grey levels
    is not blank, and the full statistic (0.9 ms at 640x480) is made only for the others."""
    sample = np.asarray(color_bgr)[::8, ::8]
    if int(sample.max()) - int(sample.min()) > BLANK_SPREAD:
        return False
    return query_stats(color_bgr, None)["contrast"] < BLANK_CONTRAST


class Localizer:
    """Relocalizes RGB-D frames in one map. Build with ``from_map``; call ``localize`` per frame."""

    def __init__(self, rmap: RelocMap, extractor: LocalExtractor, global_rgb: GlobalDescriptor,
                 global_depth: GlobalDescriptor, config: LocalizerConfig | None = None, **changes):
        """A localizer over an opened map and its extractors (``from_map`` makes them from the map's
        header). ``config`` and ``changes`` as ``from_map``; ``config.precision`` None: the map's."""
        config = localizer_config(config, **changes)
        self.config = config
        self.map = rmap
        self.extractor = extractor
        self.global_rgb, self.global_depth = global_rgb, global_depth
        self.topk = int(config.topk)
        self.calibration = (rmap.header.get("fusion") or {}).get("auto")
        self.alpha = config.alpha
        if config.alpha == "auto" and not self.calibration:
            # a map built with --no-calibrate, or too small to calibrate: its stored default weight
            self.alpha = float((rmap.header.get("fusion") or {}).get("default_alpha", 0.5))
            _log.warning("%s: alpha auto needs the map's calibration and it has none; alpha %.2f is used "
                         "(reloc-map calibrate MAP makes one)", rmap.path, self.alpha)
        # The pose stage pools as many candidates as are retrieved.
        self.pose_config = replace(config.pose, topk=self.topk)
        self.intrinsics = rmap.intrinsics
        self.precision = config.precision or rmap.precision
        self._small = rmap.small_intrinsics
        # the map's own range over the pose stage's reference range: the tolerances' scale for a
        # query without depth, and the scale of the retrieval's diversity radius
        self.map_scale = map_scale(rmap, self.pose_config.ref_depth)
        if self.pose_config.scale is None:
            self.pose_config = scaled(self.pose_config, self.map_scale)
        # which instant the map's poses are (mapping.calibrate): the depth camera's -> report the
        # refined pose without the colour check; the colour camera's, or not known -> check it
        self.pose_reference = (rmap.header.get("pose_reference") or {}).get("instant")
        if self.pose_config.refine_check is None:
            self.pose_config = replace(self.pose_config, refine_check=self.pose_reference != "depth")
        # the gate as the map's own keyframes made it (never looser than the shipped one)
        if self.pose_config.gate == "full":
            self.pose_config = apply_gate(self.pose_config, gate_multipliers(rmap.header))
        # the covariance's scale and floor per kind of pose as the map's own keyframes made them
        # (pose.covariance)
        self.covariance_calibration = covariance_calibration(rmap.header, rmap.median_depth() or
                                                             self.pose_config.ref_depth)
        self.T_cam_body = (None if config.camera_in_body is None
                           else inv_se3(pose_from_tum(config.camera_in_body)))
        diversity = config.diversity
        self.diversity = None if diversity is None else (float(diversity[0]) * self.map_scale, float(diversity[1]))
        # Retrieval reads every keyframe's global descriptors and pose per query: these stay the
        # map's memory-mapped float32 arrays (no copy). A keyframe's local features, points and
        # depth are read only when it is retrieved, into a bounded cache of views (``view``).
        self._poses = np.asarray(rmap.T_wc, dtype=np.float64)
        self.index = FusedIndex(np.asarray(rmap.global_rgb), np.asarray(rmap.global_depth), backend=config.search)
        self.view_cache = max(int(config.view_cache), self.topk)
        self._views: OrderedDict[int, KeyframeView] = OrderedDict()
        self._near = None               # the keyframes' centres, rotations and median depth (views_near)
        self._lock = threading.Lock()
        self.parallel = (usable_cores() >= 2) if config.parallel is None else bool(config.parallel)
        self._worker: ThreadPoolExecutor | None = None
        # what runs the ONNX models: the engine of the first of them (None when all are classical)
        models = [getattr(x, "model", None) for x in (extractor, global_rgb, global_depth)]
        self.engine = next((m.engine for m in models if m is not None), None)
        # the global RGB descriptor reads the local features' network pass (``global_shared``): the
        # same network at the same resolution, or its descriptors would not be the map's
        self.shared = hasattr(global_rgb, "from_dense")
        if self.shared and any(getattr(global_rgb.extractor, k, None) != getattr(extractor, k, None)
                               for k in ("name", "max_side", "out_desc")):
            raise MismatchError("the shared global RGB descriptor reads another local extractor than the "
                                "localizer's (a different network or resolution); make it from this one")
        self._blas = None
        if self.parallel:
            from threadpoolctl import ThreadpoolController
            self._blas = ThreadpoolController()

    def views_near(self, T_wc: np.ndarray, n: int = NEAR_VIEWS) -> list[KeyframeView]:
        """The views of the ``n`` keyframes that best see what a camera at ``T_wc``
        sees: the nearest in position over the map's median depth plus rotation in radians, turned
        less than ``NEAR_TURN_DEG`` from it (scale-free: a median depth of offset weighs as much as a
        radian of turn)."""
        if self._near is None:
            T = np.asarray(self.map.T_wc, np.float64)
            self._near = (T[:, :3, 3].copy(), T[:, :3, :3].copy(), float(self.map.median_depth() or 1.0))
        C, R, med = self._near
        T_wc = np.asarray(T_wc, np.float64)
        cos = (np.einsum("kij,ij->k", R, T_wc[:3, :3]) - 1.0) / 2.0      # trace(R_k^T R) = 1 + 2 cos
        ang = np.arccos(np.clip(cos, -1.0, 1.0))
        score = np.linalg.norm(C - T_wc[:3, 3], axis=1) / med + ang
        score[ang > np.radians(NEAR_TURN_DEG)] = np.inf
        order = np.argsort(score, kind="stable")[:n]
        return [self.view(int(k)) for k in order if np.isfinite(score[k])]

    def view(self, k: int) -> KeyframeView:
        """Keyframe k's ``KeyframeView``, read from the map on first use and kept in the LRU cache
        (with its ``cache``, the ICP target) until ``view_cache`` more recent ones push it out."""
        k = int(k)
        v = self._views.get(k)
        if v is not None:
            self._views.move_to_end(k)
            return v
        v = keyframe_view(self.map, k, self._small)
        self._views[k] = v
        while len(self._views) > self.view_cache:
            self._views.popitem(last=False)
        return v

    @classmethod
    def from_map(cls, map_path, config: LocalizerConfig | None = None, **changes) -> "Localizer":
        """Load a map and the models it was built with; refuse it if the installed models differ.

        ``config`` (None: ``LocalizerConfig()``) with ``changes`` applied, field by field
        (``Localizer.from_map(path, alpha="auto", topk=5)``). Of its fields: ``features`` must name
        the backend the map was built with (None: the map's); ``precision`` (fp32, fp16, int8; None:
        the map's) another than the map's is refused; ``engine`` runs the ONNX models (``auto``:
        OpenVINO when the optional extra is installed, else onnxruntime; ``.engine`` says which ran);
        ``diversity`` = (metres, degrees) passes over retrieved keyframes this close to a
        better-ranked one (``retrieval.fusion.topk_diverse``); ``parallel`` runs the local features
        in a worker thread beside retrieval (module doc).
        """
        config = localizer_config(config, **changes)
        rmap = load_map(map_path)
        h = rmap.header
        rules = h.get("build_rules", 1)
        if not isinstance(rules, int) or rules < BUILD_RULES:
            _log.warning("%s was built by an older rgbd-reloc (build rules %s < %d): its calibration may differ "
                         "from what this version would choose; rebuild it with reloc-map build (reloc-map "
                         "calibrate redoes its pose calibrations only)", map_path, rules, BUILD_RULES)
        precision = config.precision or rmap.precision
        engine = resolve_engine(config.engine)
        backend = h["features"]["backend"]
        if config.features is not None and config.features != backend:
            raise MismatchError(f"{map_path}: map built with {backend!r} features, asked for {config.features!r}; "
                                f"rebuild it with reloc-map build --features {config.features}")
        extractor = map_local_extractor(h, max_features=config.max_features, threads=config.threads,
                                        precision=precision, engine=engine)
        g_rgb, g_dep = make_global_descriptors(h["global"]["type"], threads=config.threads, precision=precision,
                                               engine=engine, extractor=extractor)
        check_compatible(h, map_path, extractor.describe(), g_rgb.describe(), g_dep.describe(), precision=precision)
        loc = cls(rmap, extractor, g_rgb, g_dep, replace(config, precision=precision))
        loc.warm_up()
        return loc

    def describe_runtime(self) -> str:
        """One line: what runs the networks, at which precision and resolution, with what budget."""
        side = getattr(self.extractor, "max_side", None)
        budget = self.config.budget_ms
        return (f"engine {self.engine or 'none (classical features)'}, models {self.precision}, local features "
                f"{self.map.header['features']['backend']} at "
                + (f"{side} px (longer side)" if side else "the frames' size")
                + (", alpha auto (the map's calibration)" if self.alpha == "auto" else
                   f", alpha {self.alpha:g} (the map has no auto-alpha calibration, so its default)"
                   if self.config.alpha == "auto" else f", alpha {self.alpha:g} (fixed)")
                + f", {'parallel stages' if self.parallel else 'one stage after the other'}, budget "
                + (f"{budget:g} ms per frame" if budget else "none"))

    def warm_up(self) -> float:
        """One pass of each network on a blank frame of the map's size, so that the first query is
        as fast as the others (a runtime allocates and picks its kernels on its first call; without
        this the first frame can take several times its budget). Returns the milliseconds it took."""
        t = time.perf_counter()
        W, H = self.intrinsics.width, self.intrinsics.height
        blank = np.zeros((H, W, 3), np.uint8)
        self.extractor(blank)
        self.global_rgb(blank)          # shared: the network again, then the head
        self.global_depth(np.zeros((H, W), np.float32))
        return (time.perf_counter() - t) * 1e3

    # ----------------------------------------------------------------- per frame

    def _color_in(self, color_bgr, intr: Intrinsics):
        """The checked colour image at the map's resolution and its intrinsics."""
        if not isinstance(intr, Intrinsics):
            raise TypeError(f"intrinsics must be an Intrinsics, got {type(intr).__name__}")
        why = intr.implausible()
        if why:
            raise InputError(f"query intrinsics refused: {why}")
        color = np.asarray(color_bgr)
        if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
            raise InputError(f"colour must be HxWx3 uint8 BGR, got {color.dtype} {color.shape}")
        if color.shape[:2] != (intr.height, intr.width):
            raise InputError(f"colour is {color.shape[1]}x{color.shape[0]}, intrinsics say {intr.width}x{intr.height}")
        W, H = self.intrinsics.width, self.intrinsics.height
        if (intr.width, intr.height) == (W, H):
            return color, intr
        if abs(intr.width / intr.height - W / H) > 0.01 * W / H:
            raise InputError(f"query is {intr.width}x{intr.height}, the map's frames are {W}x{H}: the aspect "
                             "ratios differ, so the query cannot be rescaled to the map; rebuild the map "
                             "with frames of this camera")
        color = cv2.resize(color, (W, H), interpolation=cv2.INTER_AREA if intr.width > W else cv2.INTER_LINEAR)
        return color, intr.scaled(W, H)

    def _depth_in(self, depth_m, intr: Intrinsics):
        """The checked depth (float32 metres, 0 invalid) at the map's resolution, or None when there
        is none or none of it is valid. ``intr``: the query's (the colour's) intrinsics."""
        if depth_m is None:
            return None
        depth = np.asarray(depth_m)
        if depth.ndim != 2 or depth.shape != (intr.height, intr.width):
            raise InputError(f"depth must be HxW like the colour ({intr.width}x{intr.height}), got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise InputError(f"depth must be float metres (0 invalid), got {depth.dtype}: a raw sensor image counts "
                             "in its depth scale's units; divide by it (1000 for millimetres)")
        # NaN, negative and -inf -> 0 in one pass (fmax ignores NaN), +inf -> 0 where there is any:
        # several times faster than nan_to_num and a masked assignment (BENCHMARKS.md, "Code choices")
        depth = np.fmax(depth.astype(np.float32, copy=False), np.float32(0.0))
        inf = np.isinf(depth)
        if inf.any():
            depth[inf] = 0.0
        sample = depth[::16, ::16]
        sample = sample[sample > 0]
        if sample.size and float(np.median(sample)) > MAX_MEDIAN_DEPTH_M:
            raise InputError(f"depth's median is {float(np.median(sample)):.0f}: that is millimetres or raw sensor "
                             "units, not metres; divide by the depth scale (1000 for millimetres)")
        W, H = self.intrinsics.width, self.intrinsics.height
        if (intr.width, intr.height) != (W, H):
            depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
        return depth if depth.any() else None

    def _timed_features(self, color, dense: Future | None = None):
        """The local features of a colour image and the milliseconds they took; None for a blank
        image (``blank_colour``), which is not matched. ``dense`` (a shared global descriptor): the
        network's outputs are handed over there as soon as they exist, before the keypoints are made
        from them; None for a blank image, which the network does not see."""
        t = time.perf_counter()
        if dense is None:
            feats = None if blank_colour(color) else self.extractor(color)
            return feats, (time.perf_counter() - t) * 1e3
        try:
            blank = blank_colour(color)
            outs, rs = (None, None) if blank else self.extractor.dense(color)
        except BaseException as e:
            dense.set_exception(e)
            raise
        dense.set_result(outs)
        feats = None if blank else self.extractor.from_dense(outs, rs)
        return feats, (time.perf_counter() - t) * 1e3

    def _submit(self, fn, *args):
        """``fn(*args)`` started in the worker thread when ``parallel``, else None (run it inline)."""
        if not self.parallel:
            return None
        if self._worker is None:
            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reloc-worker")
        return self._worker.submit(fn, *args)

    def close(self) -> None:
        """Stop the worker thread (a later ``localize`` starts it again)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def query_alpha(self, stats: dict) -> float:
        return auto_alpha(stats, self.calibration) if self.alpha == "auto" else float(self.alpha)

    def retrieve(self, color_bgr, depth_m, dense: Future | None = None) -> tuple[np.ndarray, np.ndarray, float,
                                                                                  dict, dict]:
        """Top-k keyframe indices, their fused distances, alpha, the query stats and stage timings.
        ``dense``: the local network's outputs to come (a shared global RGB descriptor reads them;
        None: the RGB descriptor runs its own network, or the whole pass runs here); when they are
        None (a blank colour image, not run through the network) the retrieval is by depth alone."""
        tm = {}
        t = time.perf_counter()
        dep = depth_m if depth_m is not None else np.zeros(color_bgr.shape[:2], np.float32)
        f_dep = self.global_depth(dep)
        tm["global_depth"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        stats = query_stats(color_bgr, depth_m)        # before the wait below; counted in retrieval
        stats_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        if dense is None:
            f_rgb = self.global_rgb(color_bgr)
        else:
            outs = dense.result()
            tm["global_rgb_wait"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            f_rgb = None if outs is None else self.global_rgb.from_dense(outs)
        tm["global_rgb"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        if f_rgb is None:
            # a blank colour image the shared pass did not run on: retrieval is by depth alone
            f_rgb, a = np.zeros(self.global_rgb.dim, np.float32), 0.0
        else:
            # Without depth the depth branch holds nothing: retrieval is by colour alone, whatever alpha says.
            a = 1.0 if depth_m is None else self.query_alpha(stats)
        if self.diversity is None:
            dist, idx = self.index.search(f_rgb, f_dep, a, self.topk)
        else:
            pool = min(len(self.index), max(64, 16 * self.topk))
            dist, idx = self.index.search(f_rgb, f_dep, a, pool)
            keep = topk_diverse(idx, self.topk, self._poses, *self.diversity)
            where = {int(j): i for i, j in enumerate(idx)}
            dist, idx = dist[[where[int(j)] for j in keep]], keep
        tm["retrieval"] = stats_ms + (time.perf_counter() - t) * 1e3
        return idx, dist, a, stats, tm

    def localize(self, color_bgr: np.ndarray, depth_m: np.ndarray | None, intrinsics: Intrinsics) -> LocalizationResult:
        """Pose of one RGB-D frame in the map's world frame, or ``ok=False`` with the reason."""
        with self._lock, (self._blas.limit(limits=1, user_api="blas") if self._blas else nullcontext()):
            t_all = time.perf_counter()
            color, intr = self._color_in(color_bgr, intrinsics)
            depth = self._depth_in(depth_m, intrinsics)
            dense = Future() if self.shared and self.parallel else None
            return self._localize(color, depth, intr, t_all, self._submit(self._timed_features, color, dense), {},
                                  dense)

    def localize_frame(self, frame) -> LocalizationResult:
        """``localize`` of a ``frames.Frame`` read from disk, the decode included in the timings
        (``decode``, and ``total`` from before it). With parallel stages the worker decodes the
        colour image and goes straight on to its local features while this thread decodes the
        depth, so the depth's decode (a 16-bit PNG, the slower of the two) is off the features' path."""
        with self._lock, (self._blas.limit(limits=1, user_api="blas") if self._blas else nullcontext()):
            t_all = time.perf_counter()
            if not self.parallel:
                color_bgr, depth_m = frame.rgbd()
                tm0 = {"decode": (time.perf_counter() - t_all) * 1e3}
                color, intr = self._color_in(color_bgr, frame.intrinsics)
                depth = self._depth_in(depth_m, frame.intrinsics)
                return self._localize(color, depth, intr, t_all, None, tm0)
            colour: Future = Future()
            dense = Future() if self.shared else None

            def decode_and_extract():
                try:
                    c = self._color_in(frame.color(), frame.intrinsics)
                except BaseException as e:
                    colour.set_exception(e)
                    raise
                colour.set_result(c)
                return self._timed_features(c[0], dense)

            local = self._submit(decode_and_extract)
            depth = self._depth_in(frame.depth() if frame.depth_path is not None else None, frame.intrinsics)
            color, intr = colour.result()
            tm0 = {"decode": (time.perf_counter() - t_all) * 1e3}
            return self._localize(color, depth, intr, t_all, local, tm0, dense)

    def _localize(self, color, depth, intr: Intrinsics, t_all: float, local, tm0: dict,
                  dense: Future | None = None) -> LocalizationResult:
        """The stages after the inputs: ``local`` is the worker's features future (None: extract
        here), ``dense`` the worker's network outputs for a shared global descriptor. Past
        ``config.budget_ms`` (from ``t_all``) no further stage starts: the frame ends not localized
        with the reason ``budget (...)``."""
        deadline = Deadline(self.config.budget_ms, t_all)
        tm = dict(tm0)
        try:
            return self._stages(color, depth, intr, t_all, local, tm, deadline, dense)
        except BudgetExceeded as e:
            tm["total"] = (time.perf_counter() - t_all) * 1e3
            return LocalizationResult(ok=False, status="not_localized", reason=str(e), pose=None, confidence=0.0,
                                      inliers=0, retrieved=[], timings=tm, decision={"budget_stage": e.stage})

    def _stages(self, color, depth, intr: Intrinsics, t_all: float, local, tm: dict,
                deadline: Deadline, dense: Future | None = None) -> LocalizationResult:
        first = self.shared and local is None
        if first:
            # one stage after the other: the one network pass first, for the retrieval and the features
            dense = Future()
            feats, tm["local_features"] = self._timed_features(color, dense)
        conf = self.pose_config
        query_depth = None
        if local is not None and depth is not None:
            # while the worker runs the network: the query's points (they need no candidate)
            t = time.perf_counter()
            query_depth = DepthQuery(depth, intr, (), conf.icp).prepare(conf.icp.strides)
            tm["pose_prep"] = (time.perf_counter() - t) * 1e3
        deadline.check("retrieval")
        idx, dist, a, stats, tm_r = self.retrieve(color, depth, dense)
        tm.update(tm_r)
        deadline.check("the keyframe views")
        t = time.perf_counter()
        views = [self.view(i) for i in idx]
        tm["views"] = (time.perf_counter() - t) * 1e3
        scene = None
        if query_depth is not None:
            # while the worker extracts features: the candidates' ICP targets
            t = time.perf_counter()
            scene = query_depth.against(views).prepare()
            tm["pose_prep"] += (time.perf_counter() - t) * 1e3
        if local is None:
            if not first:
                feats, tm["local_features"] = self._timed_features(color)
        else:
            t = time.perf_counter()
            feats, tm["local_features"] = local.result()
            tm["local_features_wait"] = (time.perf_counter() - t) * 1e3
        deadline.check("the pose stage")
        t = time.perf_counter()
        est = estimate_pose(feats, depth, intr, views, conf, scene=scene, executor=self._worker, deadline=deadline,
                            neighbours=self.views_near)
        tm["pose"] = (time.perf_counter() - t) * 1e3
        if feats is None:
            # a colour image with no structure (a covered or blind camera, the lights off): nothing was
            # extracted or matched, the pose is the depth's alone
            why = f"colour image blank (contrast {stats['contrast']:.2f} < {BLANK_CONTRAST:g} grey levels): not matched"
            est.details["colour"] = why
            if not est.ok:
                est.reason = f"{why}; {est.reason}"
        for k, v in (getattr(est, "timings", None) or {}).items():
            tm[f"pose.{k}"] = float(v)
        tm["total"] = (time.perf_counter() - t_all) * 1e3
        ok = bool(est.ok and est.T_wc is not None)
        cov = body = body_cov = None
        if ok and est.information is not None:
            cal = self.covariance_calibration[pose_kind(est.method, est.disagreement)]
            cov = calibrated(raw_covariance(est.information), cal, est.disagreement)
        if ok and self.T_cam_body is not None:
            body = np.asarray(est.T_wc) @ self.T_cam_body
            body_cov = None if cov is None else in_body(cov, est.T_wc, self.T_cam_body)
        return LocalizationResult(
            ok=ok, status="ok" if ok else "not_localized", reason="" if ok else (est.reason or "rejected"),
            pose=np.asarray(est.T_wc) if ok else None, confidence=float(est.confidence or 0.0),
            inliers=_count(est.inliers), retrieved=[v.name for v in views], timings=tm,
            alpha=a, method=str(getattr(est, "method", "")), num_correspondences=int(
                getattr(est, "num_correspondences", 0) or 0),
            retrieval_distances=[float(x) for x in dist], query_stats=stats, decision=_decision(est, conf),
            covariance=cov, body_pose=body, body_covariance=body_cov)


def _decision(est, conf: PoseConfig) -> dict:
    """What results.jsonl says of how the pose was decided (``LocalizationResult.decision``)."""
    d = {"scale": float(conf.scale or 1.0)}
    det = getattr(est, "details", None) or {}
    if "refine_why" in det:
        d["refined"] = bool(det.get("icp_refined"))
        d["refinement"] = det["refine_why"]
    if "colour" in det:
        d["colour"] = det["colour"]
    if est.method in ("kabsch", "pnp") and est.T_attempt is not None:   # the share the gate tested
        d["inlier_ratio"] = float(est.inlier_ratio)
    if det.get("rival") is not None:    # the strongest pose elsewhere of one keyframe's matches
        d["rival"] = dict(det["rival"])
    if det.get("spread_waived") is not None:    # reported although its inliers are concentrated
        d["spread_waived"] = dict(det["spread_waived"])
    if "depth_fitness" in det:          # the depth check of a feature pose (the gate's evidence)
        d["depth_check"] = {"fitness": float(det["depth_fitness"]), "violation": float(det["depth_violation"])}
        if det.get("depth_views") is not None:  # judged again with the keyframes near the pose
            d["depth_check"].update(det["depth_views"])
    if est.method == "icp":
        d["depth_only"] = {k: det[k] for k in ("fitness", "rmse", "violation", "constraint", "constraint_rot",
                                                "agreeing", "rival_margin", "rival_margin_near", "rival_keyframes",
                                                "own_constraint", "source")
                           if det.get(k) is not None}
    if det.get("icp_refined") and det.get("T_unrefined") is not None:
        d["pose_unrefined"] = np.asarray(det["T_unrefined"])
    return d


def map_scale(rmap: RelocMap, ref_depth: float) -> float:
    """The map's median keyframe depth (``RelocMap.median_depth``) over ``ref_depth``."""
    return scale_factor(rmap.median_depth(), ref_depth)
