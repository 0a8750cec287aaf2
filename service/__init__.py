"""mine-motion-prediction serving package: maps, geometry, rasterizer, ONNX runtime and the FastAPI app.

Nothing in this package imports torch.
"""

__version__ = "0.1.0"
