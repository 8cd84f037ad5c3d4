"""``reloc-export``: torch networks -> self-describing ONNX files for the runtime.

Subcommands (each a function ``export_*(..., out) -> Path`` in its own module, with a thin CLI):
- ``xfeat``: the XFeat checkpoint -> local-feature model (dynamic H/W, multiples of 32; onnx_export).
- ``global``: a trained global branch checkpoint (``reloc-train global``) -> global-rgb / -depth.
- ``global-head``: the NetVLAD head of the XFeat-trunk global-rgb model, on XFeat's descriptors.
- ``superpoint``: a SuperPoint checkpoint in either public layout -> local-feature model.
- ``variants``: fp16 and static int8 (QDQ, per-channel) versions of an exported fp32 model.
- ``manifest``: check models/manifest.json against the files (each export command updates it).

This module is the export side's leaf: nothing else imports it.
"""
from __future__ import annotations

import argparse
import sys

from rgbd_reloc.runtime.core.errors import RelocError

from . import export_global, export_head, export_superpoint, manifest, quantize
from .onnx_export import cmd_xfeat
from .onnx_io import OPSET
from .paths import default_models_dir, kitchen_frames, xfeat_weights


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reloc-export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    x = sub.add_parser("xfeat", help="export the XFeat local-feature network")
    x.add_argument("--weights", default=str(xfeat_weights()),
                   help="XFeat state_dict (default: ../shared/weights/xfeat/xfeat.pt)")
    x.add_argument("--out", default=str(default_models_dir() / "xfeat.onnx"), help="output ONNX file")
    x.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")
    x.add_argument("--parity-frames", default=str(kitchen_frames()),
                   help="frames to measure torch/onnxruntime parity on, recorded in the manifest "
                        "('' to skip)")
    x.set_defaults(func=cmd_xfeat)
    for mod in (export_global, export_head, export_superpoint, quantize, manifest):     # each adds its own subcommand
        mod.add_command(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (RelocError, OSError, ValueError) as e:   # ValueError: torch and onnx report bad checkpoints so
        print(f"reloc-export: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
