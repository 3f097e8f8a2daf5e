"""onnxruntime sessions for the shipped models, and the manifest that describes them.

The exported models live in ``runtime/assets/`` (package data, written by
``python -m export.to_onnx``) next to ``manifest.json``:

    {"format": 1, "created": "...", "checkpoint": {...},
     "models": {"<name>": {"file": "<name>.onnx", "sha256": "...",
                           "inputs": [...], "outputs": [...], "meta": {...}}}}

`meta` holds what a caller needs to feed the model (input size, normalisation, window
length and stride, output kind). `OnnxTracker` is the tracker on these sessions, a
`runtime.windows.TrackerBackend` for `runtime.windows.track_video`. Never imports torch.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ModelsMissingError", "assets_dir", "load_manifest", "model_entry", "create_session",
           "manifest_problems", "sample_query_features", "OnnxTracker"]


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


def _sha256(path: Path) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest_problems(model_dir: str | Path | None = None) -> list[str]:
    """What is wrong with model_dir's models (missing files, sha256 mismatches); [] if none."""
    folder = Path(model_dir or assets_dir())
    problems = []
    for name, entry in load_manifest(folder).get("models", {}).items():
        path = folder / entry["file"]
        if not path.is_file():
            problems.append(f"{name}: {path} is missing")
        elif _sha256(path) != entry.get("sha256"):
            problems.append(f"{name}: {path} does not match its manifest sha256")
    return problems


def sample_query_features(fmaps: np.ndarray, query_t: np.ndarray, query_xy: np.ndarray,
                          stride: int) -> np.ndarray:
    """Bilinear features [N, C] of fmaps [T, C, h, w] (stride-`stride` maps) at frames
    query_t [N] (int) and image positions query_xy [N, 2] (px, x then y).

    Convention (as `models.utils`): feature pixel j is centred at image x = s*j + (s-1)/2,
    so x_feat = (x - (s-1)/2) / s; values are interpolated between pixel centres and are
    zero outside the map (``grid_sample(align_corners=True, padding_mode="zeros")``).
    """
    T, C, h, w = fmaps.shape
    t = np.asarray(query_t, np.int64).reshape(-1)  # [N]
    xy = (np.asarray(query_xy, np.float32).reshape(-1, 2) - np.float32((stride - 1) / 2.0)
          ) / np.float32(stride)  # [N, 2] feature px
    if t.size and (t.min() < 0 or t.max() >= T):
        raise ValueError(f"query_t must lie in [0, {T})")
    base = np.floor(xy)  # [N, 2]
    fx, fy = (xy - base)[:, 0:1], (xy - base)[:, 1:2]  # [N, 1] each
    x0, y0 = base[:, 0].astype(np.int64), base[:, 1].astype(np.int64)  # [N]

    def corner(dx: int, dy: int) -> np.ndarray:
        """Values [N, C] at (x0 + dx, y0 + dy), zero outside the map."""
        x, y = x0 + dx, y0 + dy
        inside = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).astype(np.float32)
        v = fmaps[t, :, np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)]  # [N, C]
        return v * inside[:, None]

    top = corner(0, 0) * (1 - fx) + corner(1, 0) * fx
    bottom = corner(0, 1) * (1 - fx) + corner(1, 1) * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)  # [N, C]


class OnnxTracker:
    """The DATAP tracker on onnxruntime: a `runtime.windows.TrackerBackend` reading its
    window length, stride, initialisation and input size from the manifest.

    model_dir: folder with manifest.json, encoder.onnx and window_step.onnx (default: the
    shipped assets); threads: onnxruntime intra-op threads (None: its default);
    encode_batch: frames per encoder call (bounds memory); verify: check the files'
    sha256 against the manifest first.
    """

    def __init__(self, model_dir: str | Path | None = None, threads: int | None = None, *,
                 encode_batch: int = 8, verify: bool = True) -> None:
        enc_path, enc = model_entry("encoder", model_dir)
        step_path, step = model_entry("window_step", model_dir)
        if verify:
            for path, entry in ((enc_path, enc), (step_path, step)):
                if _sha256(path) != entry.get("sha256"):
                    raise ModelsMissingError(f"{path} does not match its manifest sha256; "
                                             "re-run `python -m export.to_onnx CHECKPOINT`")
        meta = step["meta"]
        self.window = int(meta["window"])
        self.window_stride = int(meta["window_stride"])
        self.window_init = str(meta["window_init"])
        self.iterations = int(meta["iterations"])
        self.input_size = tuple(int(v) for v in enc["meta"]["input_size"])  # (W, H)
        self.stride = int(enc["meta"]["stride"])
        self.feature_dim = int(enc["meta"]["feature_dim"])
        self.encode_batch = int(encode_batch)
        self.encoder = create_session(enc_path, threads)
        self.window_step = create_session(step_path, threads)
        self._step_inputs = {i.name for i in self.window_step.get_inputs()}

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames [T, 3, H, W] float32 RGB in [0, 1] at input_size -> [T, C, H/4, W/4]."""
        W, H = self.input_size
        if frames.ndim != 4 or frames.shape[1:] != (3, H, W):
            raise ValueError(f"frames: expected [T, 3, {H}, {W}], got {frames.shape}")
        n = self.encode_batch
        out = [self.encoder.run(["fmaps"], {"frames": np.ascontiguousarray(
            frames[i:i + n], dtype=np.float32)})[0] for i in range(0, frames.shape[0], n)]
        return np.concatenate(out)

    def query_features(self, fmaps: np.ndarray, query_t: np.ndarray,
                       query_xy: np.ndarray) -> np.ndarray:
        """fmaps [T, C, h, w], query_t [N] int, query_xy [N, 2] model px -> [N, C]."""
        return sample_query_features(fmaps, query_t, query_xy, self.stride)

    def step(self, fmaps: np.ndarray, query_feat: np.ndarray, query_xy: np.ndarray,
             query_t: np.ndarray, coords: np.ndarray, vis: np.ndarray,
             dyn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One window (see `runtime.windows.TrackerBackend.step`): coords [S, N, 2] of the
        last pass, visibility logits [S, N], dynamic logits [N]."""
        feed = dict(fmaps=fmaps, query_feat=query_feat, query_xy=query_xy, coords=coords,
                    vis=vis, dyn=dyn)
        feed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in feed.items()}
        feed["query_t"] = np.ascontiguousarray(query_t, dtype=np.int64)
        feed = {k: v for k, v in feed.items() if k in self._step_inputs}
        c, v, d = self.window_step.run(["coords_out", "vis_logit", "dyn_logit"], feed)
        return c, v, d
