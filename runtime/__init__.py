"""rgbd_reloc.runtime: the edge half of rgbd-reloc (NumPy + onnxruntime + OpenCV, never torch)."""
__version__ = "0.1.0"
