"""The manifest of an export (``manifest.json``, format 1; see `runtime.sessions`): where the
weights came from and, per ONNX file, its checksum, inputs, outputs and meta."""

from __future__ import annotations

import hashlib
import json
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .parts import OnnxPart

__all__ = ["MANIFEST_FORMAT", "sha256_file", "display_path", "checkpoint_info", "graph_io",
           "model_entry", "build_manifest", "write_manifest"]

MANIFEST_FORMAT = 1


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of the file at path."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def display_path(path: str | Path) -> str:
    """path relative to the working directory when inside it, else absolute (POSIX)."""
    path = Path(path).resolve()
    try:
        return path.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return path.as_posix()


def checkpoint_info(path: str | Path) -> dict[str, Any]:
    """path, sha256, training step and config of a torch checkpoint (step / config None where
    the file does not hold them)."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=False)
    step = state.get("step") if isinstance(state, dict) else None
    config = state.get("config") if isinstance(state, dict) else None
    return dict(path=display_path(path), sha256=sha256_file(path),
                step=None if step is None else int(step),
                config=_jsonable(config) if isinstance(config, dict) else None)


def _jsonable(value: Any) -> Any:
    """Tuples as lists, nested; other leaves unchanged."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def graph_io(onnx_path: str | Path) -> tuple[list[dict], list[dict]]:
    """(inputs, outputs) of an ONNX graph: name, element type and shape (int or axis name)."""
    import onnx

    model = onnx.load(str(onnx_path), load_external_data=False)
    init = {i.name for i in model.graph.initializer}

    def describe(values) -> list[dict]:
        out = []
        for v in values:
            if v.name in init:
                continue
            t = v.type.tensor_type
            shape = [d.dim_param if d.dim_param else int(d.dim_value) for d in t.shape.dim]
            out.append(dict(name=v.name, dtype=onnx.helper.tensor_dtype_to_np_dtype(
                t.elem_type).name, shape=shape))
        return out

    return describe(model.graph.input), describe(model.graph.output)


def model_entry(part: OnnxPart, onnx_path: str | Path, source: dict[str, Any],
                opset: int) -> dict[str, Any]:
    """The manifest entry of one exported part (file name relative to the manifest)."""
    onnx_path = Path(onnx_path)
    inputs, outputs = graph_io(onnx_path)
    sha = sha256_file(onnx_path)
    step = source.get("step")
    version = f"{part.name}-step{step if step is not None else 'na'}-{source['sha256'][:12]}"
    return dict(file=onnx_path.name, sha256=sha, bytes=os.path.getsize(onnx_path),
                version=version, source=dict(path=source["path"], sha256=source["sha256"],
                                             step=step),
                inputs=inputs, outputs=outputs,
                dynamic_axes={k: {str(a): n for a, n in v.items()}
                              for k, v in part.dynamic_axes.items()},
                tolerance=dict(part.tolerance), meta=_jsonable(dict(part.meta, opset=opset)))


def build_manifest(checkpoint: dict[str, Any], models: dict[str, dict[str, Any]],
                   extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Format-1 manifest: creation time (UTC), the main checkpoint, the model entries."""
    import onnx
    import torch

    exporter = dict(torch=torch.__version__, onnx=onnx.__version__)
    return dict(format=MANIFEST_FORMAT,
                created=datetime.now(UTC).isoformat(timespec="seconds"),
                checkpoint=checkpoint, exporter=exporter, models=models, **(extra or {}))


def write_manifest(folder: str | Path, manifest: dict[str, Any]) -> Path:
    """Write folder/manifest.json (indented, sorted model order kept); returns its path."""
    path = Path(folder) / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path
