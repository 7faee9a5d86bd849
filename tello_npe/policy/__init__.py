"""The flight-side policy: an exported ONNX model and its card, run with onnxruntime (no torch)."""
