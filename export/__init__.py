"""Torch to ONNX export with parity checks."""
