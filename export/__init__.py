"""rgbd_reloc.export: the training/export half of rgbd-reloc (PyTorch modules, training, ONNX export)."""
__version__ = "0.1.0"
