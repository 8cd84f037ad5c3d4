"""models/manifest.json: one entry per model file (sha256, source, licence, the command that
regenerates it, parity and accuracy figures). Entries are merged in place, so each export or
measurement command adds its own fields without losing the others'."""
from __future__ import annotations

import json
from pathlib import Path

from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, sha256_file

FORMAT = "rgbd-reloc-models/1"


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_manifest(models_dir) -> dict:
    p = Path(models_dir) / "manifest.json"
    if not p.is_file():
        return {"format": FORMAT, "models": {}}
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from e
    d.setdefault("models", {})
    return d


def update_manifest(model_path, **fields) -> Path:
    """Merge ``fields`` into the entry of ``model_path`` in the manifest of its folder, refreshing
    sha256, size, kind and source from the file itself."""
    model_path = Path(model_path)
    d = read_manifest(model_path.parent)
    m = OnnxModel(model_path)
    base = {"sha256": sha256_file(model_path), "bytes": model_path.stat().st_size, "kind": m.kind,
            "name": m.name, "source_sha256": m.meta.get("source_sha256"),
            "precision": m.meta.get("export", {}).get("precision"),
            "opset": m.meta.get("export", {}).get("opset")}
    entry = _deep_merge(d["models"].get(model_path.name, {}), base)
    d["models"][model_path.name] = _deep_merge(entry, fields)
    d["format"] = FORMAT
    out = model_path.parent / "manifest.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(d, indent=1, sort_keys=True) + "\n")
    tmp.replace(out)
    return out


def check_manifest(models_dir) -> list[str]:
    """Problems found: a listed file missing or with another sha256, an .onnx file not listed."""
    models_dir = Path(models_dir)
    d = read_manifest(models_dir)
    probs = []
    for name, e in d["models"].items():
        p = models_dir / name
        if not p.is_file():
            probs.append(f"{p}: listed in manifest.json but missing")
        elif sha256_file(p) != e.get("sha256"):
            probs.append(f"{p}: sha256 differs from manifest.json (re-run: {e.get('command', 'reloc-export')})")
    for p in sorted(models_dir.glob("*.onnx")):
        if p.name not in d["models"]:
            probs.append(f"{p}: not listed in manifest.json")
    return probs


def _cmd(args) -> int:
    probs = check_manifest(args.models)
    for p in probs:
        print(p)
    if not probs:
        print(f"{Path(args.models) / 'manifest.json'}: all {len(read_manifest(args.models)['models'])} entries match")
    return 1 if probs else 0


def add_command(sub) -> None:
    from .paths import default_models_dir
    p = sub.add_parser("manifest", help="check models/manifest.json against the model files")
    p.add_argument("--models", default=str(default_models_dir()), help="models folder (default: the shipped one)")
    p.set_defaults(func=_cmd)
