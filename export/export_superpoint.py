"""``reloc-export superpoint``: a SuperPoint checkpoint (Magic Leap or "SuperPoint open" layout)
-> a local-feature ONNX model with dynamic H/W (multiples of 8), run by ``OnnxLocalExtractor``."""
from __future__ import annotations

from pathlib import Path

import torch

from .onnx_io import OPSET, export_settings, finalize, torch_to_onnx
from .superpoint import SuperPoint, load_superpoint
from .xfeat import sha256_file


def superpoint_metadata(layout: str) -> dict:
    return {
        "kind": "local",
        "name": f"superpoint-{layout}",
        "input": {"name": "image", "layout": "NCHW", "channels": "gray", "dtype": "float32"},
        "size_rule": {"mode": "multiple", "of": 8},
        "normalize": {"scale": 1.0 / 255.0, "mean": [0.0], "std": [1.0]},
        "outputs": {
            "keypoint_prob": {"name": "keypoint_prob", "shape": "B x 1 x H x W", "stride": 1},
            "descriptors": {"name": "descriptors", "shape": "B x 256 x H/8 x W/8", "stride": 8, "dim": 256,
                            "normalized": True},
        },
        "postprocess": {"nms_radius": 4, "threshold": 0.005, "top_k": 4096, "cell": 8, "use_reliability": False,
                        "subpixel": "quadratic", "descriptor_sampling": "bilinear"},
    }


def export_superpoint_module(net: SuperPoint, out, source_sha256: str, opset: int = OPSET) -> Path:
    example = torch.rand(1, 1, 240, 320, generator=torch.Generator().manual_seed(0))
    model = torch_to_onnx(net.eval(), example, "image", list(SuperPoint.output_names), dynamic_hw=True,
                          opset=opset, hw_multiple=8)
    meta = superpoint_metadata(net.layout)
    meta["source_sha256"] = source_sha256
    meta["export"] = export_settings(opset, "fp32", dynamic=["batch", "height", "width"], layout=net.layout)
    return finalize(model, Path(out), meta)


def export_superpoint(weights, out, layout: str | None = None, opset: int = OPSET) -> Path:
    return export_superpoint_module(load_superpoint(weights, layout), out, sha256_file(weights), opset)


def _cmd(args) -> int:
    from .manifest import update_manifest
    out = export_superpoint(args.weights, args.out, args.layout, args.opset)
    update_manifest(out, command=f"reloc-export superpoint --weights {Path(args.weights).name}",
                    source=args.source or Path(args.weights).name,
                    licence=args.licence or "that of the checkpoint (Magic Leap: non-commercial; open: MIT)")
    print(f"wrote {out} (sha256 {sha256_file(out)})")
    return 0


def add_command(sub) -> None:
    from .paths import default_models_dir
    p = sub.add_parser("superpoint", help="export a SuperPoint checkpoint (either public layout)")
    p.add_argument("--weights", required=True, help="superpoint_v1.pth or a SuperPoint-open state_dict")
    p.add_argument("--layout", choices=["magicleap", "open"], default=None, help="default: detected from the keys")
    p.add_argument("--out", default=str(default_models_dir() / "superpoint.onnx"))
    p.add_argument("--opset", type=int, default=OPSET)
    p.add_argument("--source", default=None)
    p.add_argument("--licence", default=None)
    p.set_defaults(func=_cmd)
