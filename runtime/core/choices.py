"""The named choices of the runtime's options, as ``Literal`` types and the tuples that list them.

One place for each: the configuration (``config.LocalizerConfig``), the command-line flags
(``cli/options.py``), the factories and the map header all read them from here.
"""
from __future__ import annotations

from typing import Literal, get_args

from .errors import InputError

Precision = Literal["fp32", "fp16", "int8"]
PRECISIONS: tuple[str, ...] = get_args(Precision)

# What runs the ONNX models: "auto" resolves to one of RUNTIMES (inference.onnx_model.resolve_engine);
# "openvino-bf16" is OpenVINO with bf16 inference precision: on CPUs with native bf16 (AVX512-BF16 / AMX)
# it computes in bf16, elsewhere OpenVINO keeps f32.
Engine = Literal["auto", "onnxruntime", "openvino", "openvino-bf16"]
ENGINES: tuple[str, ...] = get_args(Engine)
RUNTIMES = ("onnxruntime", "openvino")

ONNX_FEATURES = ("xfeat", "superpoint")
OPENCV_FEATURES = ("sift", "asift", "orb")
LocalFeatures = Literal["xfeat", "superpoint", "sift", "asift", "orb"]
LOCAL_FEATURES: tuple[str, ...] = ONNX_FEATURES + OPENCV_FEATURES

GlobalKind = Literal["thumbnail", "netvlad", "hybrid", "shared"]
GLOBAL_KINDS: tuple[str, ...] = get_args(GlobalKind)

# Pose refinement after RANSAC ("" for none).
Refinement = Literal["", "pnp", "icp", "pnp+icp"]
REFINEMENTS: tuple[str, ...] = get_args(Refinement)

SearchBackend = Literal["auto", "numpy", "faiss-flat", "faiss-ivf", "faiss-ivfpq", "faiss-hnsw"]
SEARCH_BACKENDS: tuple[str, ...] = get_args(SearchBackend)


def check_choice(value: str, choices: tuple[str, ...], what: str) -> str:
    """``value`` when it is one of ``choices``, else an ``InputError`` that lists them."""
    if value not in choices:
        raise InputError(f"unknown {what} {value!r}; one of {', '.join(choices)}")
    return value
