"""onnxruntime sessions for the shipped models, and the manifest that describes them.

The exported models live in ``runtime/assets/`` (package data, written by
``python -m export.to_onnx``) next to ``manifest.json``:

    {"format": 1, "created": "...", "checkpoint": {...},
     "models": {"<name>": {"file": "<name>.onnx", "sha256": "...",
                           "inputs": [...], "outputs": [...], "meta": {...}}}}

`meta` holds what a caller needs to feed the model (input size, normalisation, window
length and stride, output kind). Never imports torch.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["ModelsMissingError", "assets_dir", "load_manifest", "model_entry", "create_session"]


class ModelsMissingError(RuntimeError):
    """The exported ONNX models (or the one asked for) are not where they should be."""


def assets_dir() -> Path:
    """The folder of the ONNX models shipped with the package."""
    return Path(__file__).resolve().parent / "assets"


def load_manifest(model_dir: str | Path | None = None) -> dict[str, Any]:
    """The manifest of model_dir (default: the shipped assets)."""
    path = Path(model_dir or assets_dir()) / "manifest.json"
    if not path.is_file():
        raise ModelsMissingError(f"no exported models in {path.parent} (manifest.json missing); "
                                 "run `python -m export.to_onnx CHECKPOINT`")
    return json.loads(path.read_text())


def model_entry(name: str, model_dir: str | Path | None = None) -> tuple[Path, dict[str, Any]]:
    """(path of <name>.onnx, its manifest entry) in model_dir (default: the shipped assets)."""
    folder = Path(model_dir or assets_dir())
    models = load_manifest(folder).get("models", {})
    if name not in models:
        raise ModelsMissingError(f"model {name!r} is not in {folder / 'manifest.json'} "
                                 f"(it has: {', '.join(sorted(models)) or 'none'})")
    entry = models[name]
    path = folder / entry["file"]
    if not path.is_file():
        raise ModelsMissingError(f"{path} is listed in the manifest but missing")
    return path, entry


def create_session(path: str | Path, threads: int | None = None):
    """An onnxruntime CPU session for the model at path; threads: intra-op threads (None:
    onnxruntime's default, all cores)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.inter_op_num_threads = 1
    if threads is not None:
        options.intra_op_num_threads = int(threads)
    options.log_severity_level = 3  # warnings about unused initialisers are noise to users
    return ort.InferenceSession(str(path), sess_options=options,
                                providers=["CPUExecutionProvider"])
