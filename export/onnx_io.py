"""Writing ONNX files the runtime can trust: torch.onnx export, ``rgbd_reloc.*`` metadata,
onnx.checker (full check), and a guard that only standard-domain operators are used."""
from __future__ import annotations

import json
import platform
import warnings
from pathlib import Path

import onnx
import torch
from rgbd_reloc.runtime.inference.onnx_model import PREFIX

OPSET = 18
STANDARD_DOMAINS = ("", "ai.onnx")


def export_settings(opset: int, precision: str, **extra) -> dict:
    import onnxruntime
    d = {"opset": opset, "precision": precision, "torch": torch.__version__, "onnx": onnx.__version__,
         "onnxruntime": onnxruntime.__version__, "python": platform.python_version()}
    d.update(extra)
    return d


def set_metadata(model: onnx.ModelProto, meta: dict) -> None:
    """Write ``meta`` (key -> value; non-strings as JSON) as ``rgbd_reloc.<key>`` metadata_props."""
    keep = [p for p in model.metadata_props if not p.key.startswith(PREFIX)]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key = PREFIX + k
        p.value = v if isinstance(v, str) else json.dumps(v, sort_keys=True)


def check_standard_ops(model: onnx.ModelProto, path="model") -> None:
    """Raise if any node uses a non-standard domain (contrib ops would tie us to one runtime)."""
    bad = sorted({f"{n.domain}::{n.op_type}" for n in model.graph.node if n.domain not in STANDARD_DOMAINS})
    funcs = {f.domain for f in model.functions}
    if bad and not all(b.split("::")[0] in funcs for b in bad):
        raise ValueError(f"{path}: non-standard operators {bad}")


def finalize(model: onnx.ModelProto, out: Path, meta: dict, allow_domains: tuple = ()) -> Path:
    """Attach metadata, check fully, save to ``out`` (one file, no external data)."""
    set_metadata(model, meta)
    onnx.checker.check_model(model, full_check=True)
    if not allow_domains:
        check_standard_ops(model, str(out))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    onnx.save_model(model, str(tmp), save_as_external_data=False)
    tmp.replace(out)
    return out


def torch_to_onnx(module: torch.nn.Module, example: torch.Tensor, input_name: str,
                  output_names: list[str], dynamic_hw: bool, opset: int = OPSET,
                  hw_multiple: int = 32) -> onnx.ModelProto:
    """Export ``module(example)`` with the dynamo exporter; batch is dynamic, and H/W too when
    ``dynamic_hw`` (constrained to multiples of ``hw_multiple``)."""
    module = module.eval()
    batch = torch.export.Dim("batch", min=1, max=64)
    dims = {0: batch}
    if dynamic_hw:
        dims[2] = hw_multiple * torch.export.Dim("h_blocks", min=1, max=4096 // hw_multiple)
        dims[3] = hw_multiple * torch.export.Dim("w_blocks", min=1, max=4096 // hw_multiple)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prog = torch.onnx.export(module, (example,), None, input_names=[input_name],
                                 output_names=list(output_names), opset_version=opset, dynamo=True, verbose=False,
                                 dynamic_shapes=(dims,), external_data=False, optimize=True)
    model = prog.model_proto
    return model
