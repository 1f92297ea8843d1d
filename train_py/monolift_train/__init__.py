"""MonoLift training package: configs, data, depth heatmaps, models, TriKD losses,
training and the joint ONNX export. Entry point: ``python -m monolift_train``."""

__version__ = "0.1.0"
