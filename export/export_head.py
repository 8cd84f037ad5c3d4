"""``reloc-export global-head``: the NetVLAD head of an XFeat-trunk global-rgb model as a model of
its own, run on the descriptor map XFeat's local pass already made (one network pass per frame).

The global-rgb branch is NetVLAD on XFeat's frozen trunk (``global_net``), and NetVLAD first
L2-normalises its input over channels, which is exactly XFeat's exported ``descriptors`` output. So
``head(xfeat(image).descriptors)`` is the global-rgb descriptor of the image at the size XFeat saw it;
at the global model's own 224x224 input it is the global-rgb model's output (checked at export, on
frames of the kitchen when given, else on seeded noise). The head's input size is free (dynamic
H/W): the runtime feeds it the map at the map's local-feature resolution.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from .netvlad import NetVLAD
from .onnx_io import OPSET, export_settings, finalize, torch_to_onnx
from .xfeat import sha256_file

KIND = "global-rgb-head"
# the head's output against the global-rgb model's at its own input size: the same network, so a
# float32 rounding apart
PARITY_COS = 0.9999


def netvlad_from_onnx(path) -> NetVLAD:
    """The NetVLAD layer of an exported global-rgb model (its assignment conv and centroids)."""
    m = onnx.load(str(path))
    w = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    if "netvlad.assign.weight" not in w or "netvlad.assign.bias" not in w:
        raise ValueError(f"{path}: no NetVLAD assignment weights (netvlad.assign.*): not a NetVLAD global model")
    a = w["netvlad.assign.weight"]
    k, d = int(a.shape[0]), int(a.shape[1])
    # the centroids enter the graph once, as the (1, K, D) constant the soft counts multiply
    cands = [v for v in w.values() if v.shape == (1, k, d)]
    if len(cands) != 1:
        raise ValueError(f"{path}: expected one (1, {k}, {d}) centroid tensor, found {len(cands)}")
    net = NetVLAD(d, k)
    with torch.no_grad():
        net.assign.weight.copy_(torch.from_numpy(a.astype(np.float32)))
        net.assign.bias.copy_(torch.from_numpy(w["netvlad.assign.bias"].astype(np.float32)))
        net.centroids.copy_(torch.from_numpy(cands[0][0].astype(np.float32)))
    return net.eval()


def parity(head_path, global_path, local_path, images: list[np.ndarray]) -> float:
    """The smallest cosine between the head on the local model's descriptors at the global model's
    input size and the global model itself, over ``images`` (BGR uint8)."""
    from rgbd_reloc.runtime.features.global_onnx import OnnxGlobalDescriptor
    from rgbd_reloc.runtime.inference.onnx_model import OnnxModel
    from rgbd_reloc.runtime.inference.preprocess import prepare

    glob = OnnxGlobalDescriptor(global_path, threads=1)
    local, head = OnnxModel(local_path, threads=1), OnnxModel(head_path, threads=1)
    out = local.meta["outputs"]["descriptors"]["name"]
    worst = 1.0
    for img in images:
        x, _ = prepare(img, glob.model.meta)          # the global model's own input
        d = head.run(np.asarray(local.run(x)[out], np.float32))["descriptor"][0]
        worst = min(worst, float(d @ glob(img) / max(np.linalg.norm(d), 1e-12)))
    return worst


def export_global_head(global_path, local_path, out, images: list[np.ndarray],
                       opset: int = OPSET) -> tuple[Path, float]:
    """The head of ``global_path`` (an XFeat-trunk global-rgb model) for the descriptors of
    ``local_path`` (the XFeat local model whose trunk it was trained on) -> ``out``, and its worst
    ``parity`` on ``images``."""
    from rgbd_reloc.runtime.inference.onnx_model import OnnxModel
    g, loc = OnnxModel(global_path), OnnxModel(local_path)
    if g.kind != "global-rgb" or (g.meta.get("conf") or {}).get("backbone") != "xfeat":
        raise ValueError(f"{global_path}: a head needs a global-rgb model on the XFeat trunk "
                         f"(conf backbone xfeat), got {g.kind} / {(g.meta.get('conf') or {}).get('backbone')}")
    if loc.kind != "local" or loc.name != "xfeat":
        raise ValueError(f"{local_path}: the head reads XFeat's descriptors, got a {loc.kind} model {loc.name!r}")
    net = netvlad_from_onnx(global_path)
    example = torch.nn.functional.normalize(
        torch.rand(2, net.dim, 28, 36, generator=torch.Generator().manual_seed(0)) - 0.5, dim=1)
    model = torch_to_onnx(net, example, "descriptors", ["descriptor"], dynamic_hw=True, opset=opset, hw_multiple=4)
    dim = int(g.meta["outputs"]["descriptor"]["dim"])
    meta = {"kind": KIND, "name": f"{g.name}-head",
            "input": {"name": "descriptors", "layout": "NCHW", "dtype": "float32",
                      "of": {"model": loc.name, "output": "descriptors", "sha256": loc.sha256}},
            "size_rule": {"mode": "input", "note": "the local model's descriptor map, any size"},
            "outputs": {"descriptor": {"name": "descriptor", "dim": dim, "normalized": True}},
            "derived_from": {"model": Path(global_path).name, "sha256": g.sha256},
            "source_sha256": g.sha256, "conf": g.meta.get("conf"),
            "export": export_settings(opset, "fp32", dynamic=["batch", "height", "width"])}
    out = finalize(model, Path(out), meta)
    worst = parity(out, global_path, local_path, images)
    if worst < PARITY_COS:
        out.unlink()
        raise ValueError(f"{global_path}: the exported head gives cosine {worst:.6f} < {PARITY_COS} against the "
                         "global model at its own input size: the head was not read right")
    return out, worst


def _parity_images(frames: str | None, n: int = 8) -> list[np.ndarray]:
    if frames:
        from rgbd_reloc.runtime.io.frames import open_frames
        src = open_frames(frames)
        step = max(len(src) // n, 1)
        return [src[i].color() for i in range(0, len(src), step)][:n]
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(n)]


def _cmd(args) -> int:
    from .manifest import update_manifest
    images = _parity_images(args.parity_frames or None)
    out, worst = export_global_head(args.global_model, args.local_model, args.out, images, opset=args.opset)
    update_manifest(out, command=f"reloc-export global-head --global-model {Path(args.global_model).name} "
                                 f"--local-model {Path(args.local_model).name}",
                    derived_from=Path(args.global_model).name, licence="Apache-2.0 (rgbd-reloc)",
                    source=f"the NetVLAD layer of {Path(args.global_model).name}, for the descriptors of "
                           f"{Path(args.local_model).name}",
                    parity={"min_cosine_vs_global_model": round(worst, 7), "images": len(images),
                            "frames": Path(args.parity_frames).name if args.parity_frames else "seeded noise"})
    print(f"wrote {out} (sha256 {sha256_file(out)}; cosine against {Path(args.global_model).name} at its own "
          f"input, worst of {len(images)} images: {worst:.7f})")
    return 0


def add_command(sub) -> None:
    from .paths import default_models_dir, kitchen_frames
    p = sub.add_parser("global-head", help="the NetVLAD head of the XFeat-trunk global-rgb model, on XFeat's "
                                           "own descriptor map (one network pass per frame)")
    p.add_argument("--global-model", default=str(default_models_dir() / "global-rgb.onnx"),
                   help="the global-rgb model on the XFeat trunk (default: models/global-rgb.onnx)")
    p.add_argument("--local-model", default=str(default_models_dir() / "xfeat.onnx"),
                   help="the XFeat local model whose descriptors the head reads (default: models/xfeat.onnx)")
    p.add_argument("--out", default=str(default_models_dir() / "global-rgb-head.onnx"), help="output ONNX file")
    p.add_argument("--opset", type=int, default=OPSET)
    p.add_argument("--parity-frames", default=str(kitchen_frames()),
                   help="frames whose colour images check the head against the global model ('' : seeded noise)")
    p.set_defaults(func=_cmd)
