"""ONNX models run by onnxruntime or OpenVINO, configured from their own metadata."""
