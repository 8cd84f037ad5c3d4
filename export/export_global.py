"""``reloc-export global``: a global-branch checkpoint (``reloc-train global``) -> ONNX.

Fixed input size (the conf's, e.g. 224x224), dynamic batch; one output ``descriptor`` (B, D),
L2-normalised. The metadata carries the preprocessing (channels, normalisation, depth rule) the
runtime must apply, the conf, the training history and the checkpoint's sha256.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from .global_net import model_metadata
from .onnx_io import OPSET, export_settings, finalize, torch_to_onnx
from .train import load_checkpoint
from .xfeat import sha256_file


def export_global(checkpoint, out, opset: int = OPSET) -> Path:
    net, state = load_checkpoint(checkpoint)
    conf = state["conf"]
    c = 1 if conf["modality"] == "depth" else 3
    example = torch.rand(2, c, conf["height"], conf["width"], generator=torch.Generator().manual_seed(0))
    model = torch_to_onnx(net, example, "image", ["descriptor"], dynamic_hw=False, opset=opset)
    meta = model_metadata(conf)
    meta["outputs"] = {"descriptor": {"name": "descriptor", "dim": net.out_dim, "normalized": True}}
    meta["source_sha256"] = sha256_file(checkpoint)
    last = state["history"][-1] if state["history"] else {}
    meta["training"] = {"frames": Path(state["frames"]).name if state.get("frames") else None,
                        "epochs": int(state["epoch"]), "mining": state.get("mining"), "seed": state.get("seed"),
                        "final": last}
    meta["export"] = export_settings(opset, "fp32", dynamic=["batch"])
    return finalize(model, Path(out), meta)


def _cmd(args) -> int:
    from .manifest import update_manifest
    out = export_global(args.checkpoint, args.out, opset=args.opset)
    fields = {"command": f"reloc-export global --checkpoint CHECKPOINT --out {Path(args.out).name}"}
    if args.source:
        fields["source"] = args.source
    if args.licence:
        fields["licence"] = args.licence
    if args.trained_by:
        fields["command"] = f"{args.trained_by} && {fields['command']}"
    update_manifest(out, **fields)
    print(f"wrote {out} (sha256 {sha256_file(out)})")
    return 0


def add_command(sub) -> None:
    from .paths import default_models_dir
    p = sub.add_parser("global", help="export a trained global branch (global-rgb / global-depth)")
    p.add_argument("--checkpoint", required=True, help="OUT/checkpoint.pt of reloc-train global")
    p.add_argument("--out", default=None, help="output ONNX (default: models/global-<modality>.onnx)")
    p.add_argument("--opset", type=int, default=OPSET)
    p.add_argument("--source", default=None, help="provenance text for the manifest")
    p.add_argument("--licence", default=None, help="licence text for the manifest")
    p.add_argument("--trained-by", default=None, help="the training command, recorded in the manifest")

    def run(args):
        if args.out is None:
            st = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
            args.out = str(default_models_dir() / f"global-{st['conf']['modality']}.onnx")
        return _cmd(args)
    p.set_defaults(func=run)
    _ = json
