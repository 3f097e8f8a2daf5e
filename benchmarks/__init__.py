"""Benchmark scripts; each is also a library module (run them with python benchmarks/NAME.py)."""
