"""Torch-free runtime: video I/O, window scheduling, ONNX sessions, pipeline and CLI."""
