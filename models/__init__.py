"""The default ONNX models of the runtime, with their manifest (manifest.json)."""
from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
