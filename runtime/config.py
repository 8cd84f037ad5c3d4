"""One typed configuration of the localizer: what ``Localizer.from_map``, ``run_queries``, the live
loop, the benchmarks and the command-line flags (``cli/options.py``) all take.

    conf = LocalizerConfig(alpha="auto", topk=5, pose=pose_preset("baseline"))
    loc = Localizer.from_map("kitchen.map", conf)          # or from_map(path, alpha="auto", ...)

A field left at ``None`` means "what the map says" (features, precision, the number of features)
or "what the machine has" (threads, parallel stages). Values are checked when the configuration is
made: a wrong one raises ``InputError`` naming the field.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Literal, Union

from .core.choices import (
    ENGINES,
    GLOBAL_KINDS,
    LOCAL_FEATURES,
    PRECISIONS,
    SEARCH_BACKENDS,
    Engine,
    GlobalKind,
    LocalFeatures,
    Precision,
    SearchBackend,
    check_choice,
)
from .core.errors import InputError
from .core.geometry import parse_pose7, quat_from_R
from .pose.config import POSE_PRESETS, PoseConfig, pose_preset

# Retrieved keyframes within 10 cm and 10 degrees of a better-ranked one are passed over (scaled
# with the map's median depth): BENCHMARKS.md, "Code choices".
DIVERSITY = (0.10, 10.0)
# Keyframe views kept between queries, least recently used first out; what one costs is measured
# in docs/bench_memory.md.
VIEW_CACHE = 16
# Milliseconds a frame may take, decode included, before it ends "not localized (budget)": chosen
# where it cost no accuracy on the protocols (BENCHMARKS.md, "Session 7").
BUDGET_MS = 1000.0

Alpha = Union[float, Literal["auto"]]


def parse_alpha(value) -> Alpha:
    """``"auto"`` or a number in [0, 1] (a string such as ``"0.5"`` is read as one)."""
    if value == "auto":
        return "auto"
    try:
        a = float(value)
    except (TypeError, ValueError):
        a = -1.0
    if not 0.0 <= a <= 1.0:
        raise InputError(f"alpha must be 'auto' or a number in [0, 1], got {value!r}")
    return a


@dataclass(frozen=True)
class LocalizerConfig:
    """Everything that decides how a map is used; ``pose`` holds the pose stage's thresholds."""
    features: LocalFeatures | None = None    # local features; must be the map's (None: the map's)
    global_desc: GlobalKind | None = None    # global pair when a map is built from frames (None: default_global)
    precision: Precision | None = None       # ONNX variants; must be the map's (None: the map's)
    engine: Engine = "auto"                  # what runs the ONNX models (inference.onnx_model.resolve_engine)
    threads: int | None = None               # inference threads (None: all usable cores)
    # Net-AF weight of RGB, or "auto": per query from the map's calibration (a map without one: its
    # stored default weight); auto is the default because it wins on every protocol (BENCHMARKS.md, "Session 11")
    alpha: Alpha = "auto"
    topk: int = 5                            # keyframes retrieved and pooled by the pose stage
    diversity: tuple[float, float] | None = DIVERSITY   # (metres, degrees); None: the plain top-k
    max_features: int | None = None          # local features per frame (None: the map's)
    search: SearchBackend = "auto"           # retrieval index (retrieval.index.FusedIndex)
    view_cache: int = VIEW_CACHE             # keyframe views kept between queries
    parallel: bool | None = None             # local features beside retrieval (None: with two or more cores)
    budget_ms: float | None = BUDGET_MS      # per frame; past it no stage starts (None or 0: no budget)
    # the camera's optical frame in the robot's body frame (base_link), 'tx ty tz qx qy qz qw'; set,
    # every pose is also reported as the body's (LocalizationResult.body_pose)
    camera_in_body: tuple[float, ...] | None = None
    pose: PoseConfig = field(default_factory=PoseConfig)

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen: normalise in place)
        if self.features is not None:
            set_("features", check_choice(str(self.features).lower(), LOCAL_FEATURES, "feature backend"))
        if self.global_desc is not None:
            check_choice(self.global_desc, GLOBAL_KINDS, "global descriptor")
        if self.precision is not None:
            check_choice(self.precision, PRECISIONS, "precision")
        check_choice(self.engine, ENGINES, "engine")
        check_choice(self.search, SEARCH_BACKENDS, "search backend")
        set_("alpha", parse_alpha(self.alpha))
        if int(self.topk) < 1:
            raise InputError(f"topk must be at least 1, got {self.topk}")
        if self.threads is not None and int(self.threads) < 1:
            raise InputError(f"threads must be at least 1 (or None: all cores), got {self.threads}")
        if self.max_features is not None and int(self.max_features) < 1:
            raise InputError(f"max_features must be at least 1, got {self.max_features}")
        if self.budget_ms is not None:
            b = float(self.budget_ms)
            if not b >= 0 or b == float("inf"):
                raise InputError(f"budget_ms must be a number of milliseconds >= 0 (0 or None: no budget), "
                                 f"got {self.budget_ms!r}")
            set_("budget_ms", b or None)
        if self.diversity is not None:
            m, d = (float(x) for x in self.diversity)
            if m < 0 or d < 0:
                raise InputError(f"diversity must be (metres, degrees) >= 0, got {self.diversity!r}")
            set_("diversity", (m, d))
        if self.camera_in_body is not None:
            T = parse_pose7(self.camera_in_body, "camera_in_body")
            set_("camera_in_body", tuple(float(x) for x in (*T[:3, 3], *quat_from_R(T[:3, :3]))))
        if not isinstance(self.pose, PoseConfig):
            raise InputError(f"pose must be a PoseConfig (pose.config.pose_preset(name) gives one), got "
                             f"{type(self.pose).__name__}")

    def updated(self, **changes) -> "LocalizerConfig":
        """A copy with some fields changed; ``pose`` may also be a preset name, and ``refine`` changes
        the pose stage's refinement ("none" or "" for none). An unknown field is refused."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known - {"refine"})
        if unknown:
            raise TypeError(f"LocalizerConfig has no field {', '.join(unknown)}; fields: {', '.join(sorted(known))}")
        refine = changes.pop("refine", None)
        if isinstance(changes.get("pose"), str):
            changes["pose"] = pose_preset(changes["pose"])
        conf = replace(self, **changes)
        if refine is not None:
            conf = replace(conf, pose=replace(conf.pose, refine="" if refine == "none" else refine))
        return conf

    @property
    def pose_name(self) -> str:
        """The preset the pose stage is (its refinement aside), or ``custom``."""
        for name in POSE_PRESETS:
            preset = pose_preset(name)
            if replace(self.pose, refine=preset.refine) == preset:
                return name
        return "custom"


def localizer_config(config: LocalizerConfig | None = None, **changes) -> LocalizerConfig:
    """``config`` (None: the defaults) with ``changes`` applied (``LocalizerConfig.updated``)."""
    return (config or LocalizerConfig()).updated(**changes)
