"""Local and global extractors by name: the one place a backend name becomes a model."""
from __future__ import annotations

from pathlib import Path

from ..core.choices import GLOBAL_KINDS, LOCAL_FEATURES, ONNX_FEATURES, OPENCV_FEATURES, PRECISIONS
from ..core.errors import InputError, ModelError


def _check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}; one of {', '.join(PRECISIONS)}")
    return precision


def _local_model_path(name: str, precision: str = "fp32") -> Path | None:
    """The installed ONNX file of a learned local backend (models/), or None when it is not installed."""
    from ..inference.onnx_model import default_model_path
    try:
        return Path(default_model_path(name, _check_precision(precision)))
    except (ValueError, FileNotFoundError):
        return None


def default_features() -> str:
    """``xfeat`` when its ONNX model is installed, else OpenCV ``sift``."""
    return "xfeat" if _local_model_path("xfeat") is not None else "sift"


def make_local_extractor(name: str, max_features: int = 2000, threads: int | None = None,
                         precision: str = "fp32", engine: str = "auto", max_side: int | None = None):
    """A ``LocalExtractor`` by backend name; each carries ``.name`` and ``.sha256`` (None for OpenCV).

    ``precision`` picks the shipped ONNX variant of a learned backend (models/<stem>.<precision>.onnx);
    ``engine`` runs it: ``auto`` (default: OpenVINO when installed, else onnxruntime),
    ``onnxruntime`` or ``openvino`` (the optional ``openvino`` extra; ``onnx_model.resolve_engine``).
    ``max_side`` (learned backends): the longer side in pixels the network sees (None: the
    image's own size). The OpenCV backends have no model and ignore ``precision`` and ``engine``;
    they take no ``max_side``.
    """
    name = name.lower()
    _check_precision(precision)
    if name in OPENCV_FEATURES:
        if max_side is not None:
            raise InputError(f"local backend {name!r} runs at the image's own size: max_side is for the learned "
                             f"backends ({', '.join(ONNX_FEATURES)})")
        from .opencv import make_opencv_extractor
        return make_opencv_extractor(name, max_features)
    if name in ONNX_FEATURES:
        path = _local_model_path(name, precision)
        if path is None:
            raise ModelError(f"local backend {name!r}: no {precision} ONNX model installed in models/ "
                             f"(reloc-export writes it); OpenCV backends need none: {', '.join(OPENCV_FEATURES)}")
        from .local_onnx import OnnxLocalExtractor
        return OnnxLocalExtractor(path, top_k=max_features, threads=threads, engine=engine, max_side=max_side)
    raise InputError(f"unknown feature backend {name!r}; one of {', '.join(LOCAL_FEATURES)}")


def map_local_extractor(header: dict, max_features: int | None = None, threads: int | None = None,
                        precision: str | None = None, engine: str = "auto"):
    """The local extractor a map's header names: its backend, number of features (``max_features``
    overrides it) and the resolution its keyframes were seen at (``features.max_side``; absent in a
    map built before it was recorded: the image's own size). ``precision`` None: the map's."""
    f = header["features"]
    return make_local_extractor(f["backend"], max_features=int(max_features or f["max_features"]), threads=threads,
                                precision=precision or header.get("precision") or "fp32", engine=engine,
                                max_side=f.get("max_side"))


def make_global_descriptors(kind: str = "thumbnail", threads: int | None = None, precision: str = "fp32",
                            engine: str = "auto", extractor=None):
    """The (rgb, depth) global descriptor pair: ``thumbnail`` (classical), ``netvlad`` (ONNX models/,
    the ``precision`` variant: fp32, fp16 or int8, run by ``engine``; ``thumbnail`` ignores both),
    ``hybrid``: the NetVLAD RGB branch with the classical depth thumbnail (BENCHMARKS.md), or
    ``shared``: as ``hybrid``, the RGB branch's NetVLAD head run on the descriptor map of the local
    ``extractor``'s own pass (XFeat; ``global_shared``), one network pass per frame."""
    _check_precision(precision)
    if kind == "shared":
        from .global_shared import SharedGlobalRGB
        from .thumbnail import ThumbnailDepth
        if extractor is None:
            raise InputError("global shared reads the local features' network pass: give the extractor")
        return SharedGlobalRGB(extractor, threads=threads, engine=engine), ThumbnailDepth()
    if kind == "thumbnail":
        from .thumbnail import ThumbnailDepth, ThumbnailRGB
        return ThumbnailRGB(), ThumbnailDepth()
    if kind == "netvlad":
        from ..inference.onnx_model import default_model_path
        from .global_onnx import OnnxGlobalDescriptor
        # default_model_path names the missing file and how to regenerate it.
        return tuple(OnnxGlobalDescriptor(default_model_path(k, precision), threads=threads, engine=engine)
                     for k in ("global-rgb", "global-depth"))
    if kind == "hybrid":
        from ..inference.onnx_model import default_model_path
        from .global_onnx import OnnxGlobalDescriptor
        from .thumbnail import ThumbnailDepth
        return (OnnxGlobalDescriptor(default_model_path("global-rgb", precision), threads=threads, engine=engine),
                ThumbnailDepth())
    raise InputError(f"unknown global descriptor {kind!r}; one of {', '.join(GLOBAL_KINDS)}")


def default_global() -> str:
    """``hybrid`` (NetVLAD RGB + depth thumbnail) when the ONNX RGB branch is installed, else ``thumbnail``.

    It is chosen over ``netvlad`` (both branches learned) because the learned depth branch loses
    where retrieval rests on depth alone (-nocolor), and over ``shared`` (its RGB head on XFeat's own
    pass) because on two cores the separate RGB network runs beside XFeat at no latency while the
    shared head waits for it, and at 640 pixels it retrieves worse on fast walks; one core gains from
    ``shared``. The comparisons are in BENCHMARKS.md ("Session 17" for ``shared``)."""
    from ..inference.onnx_model import default_model_path
    try:
        default_model_path("global-rgb")
    except (FileNotFoundError, ValueError):
        return "thumbnail"
    return "hybrid"
