"""``reloc-export superpoint``: a SuperPoint checkpoint (Magic Leap or "SuperPoint open" layout)
-> a local-feature ONNX model with dynamic H/W (multiples of 8), run by ``OnnxLocalExtractor``."""
from __future__ import annotations

from pathlib import Path

import torch

from .onnx_io import OPSET, export_settings, finalize, torch_to_onnx
from .superpoint import WIDTHS, SuperPoint, load_superpoint
from .xfeat import sha256_file


# The detection threshold the runtime applies before its top-k: Magic Leap's demo value for the
# public checkpoints. A network trained for minutes is less sure of its peaks than theirs: at 0.005
# the project's own gave a median of 96 keypoints per 320x240 keyframe of the ci suite (XFeat 1973),
# so for it the top-k alone decides (BENCHMARKS.md, "Session 10").
PUBLIC_THRESHOLD = 0.005
TRAINED_THRESHOLD = 0.0


def superpoint_metadata(layout: str, name: str | None = None, threshold: float = PUBLIC_THRESHOLD) -> dict:
    return {
        "kind": "local",
        "name": name or f"superpoint-{layout}",
        "input": {"name": "image", "layout": "NCHW", "channels": "gray", "dtype": "float32"},
        "size_rule": {"mode": "multiple", "of": 8},
        "normalize": {"scale": 1.0 / 255.0, "mean": [0.0], "std": [1.0]},
        "outputs": {
            "keypoint_prob": {"name": "keypoint_prob", "shape": "B x 1 x H x W", "stride": 1},
            "descriptors": {"name": "descriptors", "shape": "B x 256 x H/8 x W/8", "stride": 8, "dim": 256,
                            "normalized": True},
        },
        "postprocess": {"nms_radius": 4, "threshold": float(threshold), "top_k": 4096, "cell": 8, "use_reliability": False,
                        "subpixel": "quadratic", "descriptor_sampling": "bilinear"},
    }


def export_superpoint_module(net: SuperPoint, out, source_sha256: str, opset: int = OPSET,
                             threshold: float | None = None) -> Path:
    """``threshold`` None: ``PUBLIC_THRESHOLD`` for a public checkpoint, ``TRAINED_THRESHOLD`` for ours."""
    example = torch.rand(1, 1, 240, 320, generator=torch.Generator().manual_seed(0))
    model = torch_to_onnx(net.eval(), example, "image", list(SuperPoint.output_names), dynamic_hw=True,
                          opset=opset, hw_multiple=8)
    name = None
    if net.trained is not None:      # ours: the widths' name and the stage it was trained to
        widths = next((k for k, v in WIDTHS.items() if tuple(v) == net.widths), "custom")
        name = f"superpoint-rgbd-reloc-{widths}"
        meta_trained = {**net.trained, "widths": list(net.widths)}
    if threshold is None:
        threshold = PUBLIC_THRESHOLD if net.trained is None else TRAINED_THRESHOLD
    meta = superpoint_metadata(net.layout, name, threshold)
    if net.trained is not None:
        meta["trained"] = meta_trained
    meta["source_sha256"] = source_sha256
    meta["export"] = export_settings(opset, "fp32", dynamic=["batch", "height", "width"], layout=net.layout)
    return finalize(model, Path(out), meta)


def export_superpoint(weights, out, layout: str | None = None, opset: int = OPSET,
                      threshold: float | None = None) -> Path:
    return export_superpoint_module(load_superpoint(weights, layout), out, sha256_file(weights), opset, threshold)


def _cmd(args) -> int:
    from .manifest import update_manifest
    net = load_superpoint(args.weights, args.layout)
    out = export_superpoint_module(net, args.out, sha256_file(args.weights), args.opset, args.threshold)
    ours = net.trained is not None
    default_licence = ("Apache-2.0 (rgbd-reloc: trained by the project on its own synthetic data)" if ours
                       else "that of the checkpoint (Magic Leap: non-commercial; open: MIT)")
    update_manifest(out, command=f"reloc-export superpoint --weights {Path(args.weights).name}",
                    source=args.source or Path(args.weights).name, licence=args.licence or default_licence)
    print(f"wrote {out} (sha256 {sha256_file(out)})")
    return 0


def add_command(sub) -> None:
    from .paths import default_models_dir
    p = sub.add_parser("superpoint", help="export a SuperPoint checkpoint (reloc-train's or a public layout)")
    p.add_argument("--weights", required=True,
                   help="a reloc-train superpoint checkpoint.pt, superpoint_v1.pth or a SuperPoint-open state_dict")
    p.add_argument("--layout", choices=["magicleap", "open"], default=None, help="default: detected from the keys")
    p.add_argument("--out", default=str(default_models_dir() / "superpoint.onnx"))
    p.add_argument("--opset", type=int, default=OPSET)
    p.add_argument("--threshold", type=float, default=None,
                   help=f"detection threshold before the runtime's top-k (default: {PUBLIC_THRESHOLD} for a public "
                        f"checkpoint, {TRAINED_THRESHOLD} for a reloc-train one)")
    p.add_argument("--source", default=None)
    p.add_argument("--licence", default=None)
    p.set_defaults(func=_cmd)
