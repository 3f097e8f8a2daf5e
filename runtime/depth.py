"""Per-frame relative depth for the pipeline: the `DepthProvider` interface and its providers.

Never imports torch. Providers:

- `BuiltinDepth`: the project's own network (``runtime/assets/depth.onnx``, written by
  ``python -m export.to_onnx``; trained on generator depth, see docs/model_card.md). Output
  log-depth, so its depth has one unknown scale per frame (``space = "depth"``).
- `OnnxDepth`: any user-supplied single-input ONNX monocular depth model following the common
  MiDaS / DPT / Depth-Anything conventions (NCHW RGB input, resized and normalised; output
  inverse depth ("disparity"), depth or log-depth). Presets (`PRESETS`):

  =================  =============  ==========================  ===============  ========
  preset             input (W, H)   mean / std                  output           multiple
  =================  =============  ==========================  ===============  ========
  ``midas_small``    256 x 256      ImageNet                    inverse_depth    32
  ``dpt``            384 x 384      0.5 / 0.5                   inverse_depth    32
  ``depth_anything`` 518 x 518      ImageNet                    inverse_depth    14
  =================  =============  ==========================  ===============  ========

  (ImageNet: mean (0.485, 0.456, 0.406), std (0.229, 0.224, 0.225); inputs are RGB / 255
  before normalisation.) Any argument given explicitly overrides the preset. With
  ``keep_aspect=True`` the frame is resized keeping its aspect ratio so that both sides are
  at least ``input_size`` and multiples of ``multiple_of`` (MiDaS's "lower_bound"; needs a
  model with dynamic height/width); otherwise it is resized to ``input_size`` exactly. A model
  with a static input shape gives ``input_size`` when it is not set.
- `NoDepth`: no depth (the "w/o depth" variant); ``predict`` returns None.

Every ``predict(frame [H, W, 3] uint8 RGB)`` returns depth [H, W] float32 at the frame's
resolution, larger = farther, with an arbitrary scale per frame; for inverse-depth models
(``space = "inverse_depth"``) also an unknown shift of the inverse depth (the depth is
1 / max(inverse, floor), floor = ``min_inverse_ratio`` x the frame's 99th percentile), so
`runtime.depth_consistency.consistent_video_depth` should get ``1 / depth`` with
``space="inverse_depth"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

__all__ = ["DepthProvider", "DepthModelError", "PRESETS", "OUTPUT_KINDS", "OnnxDepth",
           "BuiltinDepth", "NoDepth", "make_depth_provider"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OUTPUT_KINDS = ("inverse_depth", "depth", "log_depth")
PRESETS: dict[str, dict] = {
    "midas_small": dict(input_size=(256, 256), mean=IMAGENET_MEAN, std=IMAGENET_STD,
                        output="inverse_depth", multiple_of=32),
    "dpt": dict(input_size=(384, 384), mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5),
                output="inverse_depth", multiple_of=32),
    "depth_anything": dict(input_size=(518, 518), mean=IMAGENET_MEAN, std=IMAGENET_STD,
                           output="inverse_depth", multiple_of=14),
}


class DepthModelError(ValueError):
    """A depth model file or its configuration cannot be used (one clear message)."""


@runtime_checkable
class DepthProvider(Protocol):
    """Relative depth per frame: ``name`` and ``predict(frame [H, W, 3] uint8 RGB) -> [H, W]
    float32 depth`` (larger = farther, arbitrary scale; None for `NoDepth`)."""

    name: str
    space: str

    def predict(self, frame: np.ndarray) -> np.ndarray | None:
        """frame [H, W, 3] uint8 RGB -> depth [H, W] float32 (see the module docstring)."""
        ...


def _check_frame(frame: np.ndarray) -> None:
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        shape = getattr(frame, "shape", type(frame).__name__)
        raise DepthModelError(f"frame must be an [H, W, 3] RGB array, got {shape}")


def _round_up(v: float, multiple: int) -> int:
    return int(max(multiple, np.ceil(v / multiple) * multiple))


class OnnxDepth:
    """A single-input NCHW RGB ONNX monocular depth model (see the module docstring)."""

    def __init__(self, path: str | Path, input_size: tuple[int, int] | None = None,
                 mean: tuple[float, float, float] | None = None,
                 std: tuple[float, float, float] | None = None, output: str | None = None,
                 keep_aspect: bool = False, multiple_of: int | None = None,
                 preset: str | None = None, input_scale: float = 1.0 / 255.0,
                 min_inverse_ratio: float = 1e-3, threads: int | None = None,
                 name: str | None = None) -> None:
        from .sessions import create_session

        if preset is not None and preset not in PRESETS:
            raise DepthModelError(f"unknown depth preset {preset!r}; valid: {sorted(PRESETS)}")
        base = dict(PRESETS[preset]) if preset else {}
        output = output or base.get("output", "inverse_depth")
        if output not in OUTPUT_KINDS:
            raise DepthModelError(f"output must be one of {OUTPUT_KINDS}, got {output!r}")
        path = Path(path)
        if not path.is_file():
            raise DepthModelError(f"depth model {path} does not exist")
        try:
            self.session = create_session(path, threads)
        except Exception as exc:  # onnxruntime raises several types for unreadable files
            raise DepthModelError(f"{path} is not a usable ONNX model ({type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise DepthModelError(f"{path.name}: a depth model must take one input (an NCHW RGB "
                                  f"image), this one takes {len(inputs)}: "
                                  f"{[i.name for i in inputs]}")
        shape = list(inputs[0].shape)
        bad_channels = len(shape) == 4 and isinstance(shape[1], int) and shape[1] != 3
        if len(shape) != 4 or bad_channels:
            raise DepthModelError(f"{path.name}: input {inputs[0].name!r} has shape {shape}; "
                                  "expected [batch, 3, height, width]")
        static_hw = [d if isinstance(d, int) else None for d in shape[2:]]
        if input_size is None:
            input_size = base.get("input_size")
            if all(static_hw):
                input_size = (static_hw[1], static_hw[0])
        if input_size is None:
            raise DepthModelError(f"{path.name}: the input height/width are dynamic; give "
                                  "input_size=(W, H) or a preset")
        input_size = (int(input_size[0]), int(input_size[1]))
        if all(static_hw) and (static_hw[1], static_hw[0]) != input_size:
            raise DepthModelError(f"{path.name}: the model's input is fixed at "
                                  f"{static_hw[1]}x{static_hw[0]} (WxH), not "
                                  f"{input_size[0]}x{input_size[1]}")
        if keep_aspect and all(static_hw):
            raise DepthModelError(f"{path.name}: keep_aspect needs dynamic input height/width")
        self.path = path
        self.name = name or f"onnx:{path.name}"
        self.input_name = inputs[0].name
        self.input_size = input_size
        self.mean = np.asarray(mean or base.get("mean", (0.0, 0.0, 0.0)), np.float32)
        self.std = np.asarray(std or base.get("std", (1.0, 1.0, 1.0)), np.float32)
        self.output = output
        self.space = "inverse_depth" if output == "inverse_depth" else "depth"
        self.keep_aspect = bool(keep_aspect)
        self.multiple_of = int(multiple_of or base.get("multiple_of", 1))
        self.input_scale = float(input_scale)
        self.min_inverse_ratio = float(min_inverse_ratio)

    def _network_size(self, W: int, H: int) -> tuple[int, int]:
        """(w, h) the frame is resized to."""
        if not self.keep_aspect:
            return self.input_size
        scale = max(self.input_size[0] / W, self.input_size[1] / H)
        return _round_up(W * scale, self.multiple_of), _round_up(H * scale, self.multiple_of)

    def predict_raw(self, frame: np.ndarray) -> np.ndarray:
        """frame [H, W, 3] uint8 RGB -> the model's raw output [H, W] float32 (its own kind:
        inverse depth, depth or log-depth), resized to the frame's resolution."""
        _check_frame(frame)
        H, W = frame.shape[:2]
        w, h = self._network_size(W, H)
        img = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA if w < W else
                         cv2.INTER_LINEAR).astype(np.float32) * self.input_scale
        img = (img - self.mean) / self.std
        x = np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32)  # [1, 3, h, w]
        out = np.asarray(self.session.run(None, {self.input_name: x})[0], np.float32)
        out = np.squeeze(out)
        if out.ndim != 2:
            raise DepthModelError(f"{self.path.name}: output shape {out.shape} is not one "
                                  "[height, width] map (expected [1, H, W] or [1, 1, H, W])")
        return cv2.resize(out, (W, H), interpolation=cv2.INTER_LINEAR)

    def predict(self, frame: np.ndarray) -> np.ndarray:
        """frame [H, W, 3] uint8 RGB -> depth [H, W] float32, larger = farther (see module)."""
        raw = self.predict_raw(frame)
        if self.output == "log_depth":
            return np.exp(raw - np.median(raw)).astype(np.float32)
        if self.output == "depth":
            return np.maximum(raw, 1e-6 * max(float(np.percentile(raw, 99)), 1e-12)).astype(
                np.float32)
        floor = max(self.min_inverse_ratio * float(np.percentile(raw, 99)), 1e-12)
        return (1.0 / np.maximum(raw, floor)).astype(np.float32)


class BuiltinDepth(OnnxDepth):
    """The built-in depth network (``depth`` in the model manifest of model_dir, default the
    shipped ``runtime/assets``), fed as its manifest entry's meta says."""

    def __init__(self, model_dir: str | Path | None = None, threads: int | None = None) -> None:
        from .sessions import model_entry

        path, entry = model_entry("depth", model_dir)
        meta = entry.get("meta", {})
        super().__init__(path, input_size=tuple(meta.get("input_size", (256, 192))),
                         mean=tuple(meta.get("mean", (0.0, 0.0, 0.0))),
                         std=tuple(meta.get("std", (1.0, 1.0, 1.0))),
                         output=meta.get("output", "log_depth"),
                         input_scale=float(meta.get("input_scale", 1.0 / 255.0)),
                         threads=threads, name="builtin")


class NoDepth:
    """No depth (the "w/o depth" variant): ``predict`` returns None."""

    name = "none"
    space = "none"

    def predict(self, frame: np.ndarray) -> None:
        """Returns None (no depth)."""
        _check_frame(frame)
        return None


def make_depth_provider(spec: str | None = None, threads: int | None = None) -> DepthProvider:
    """The provider named by spec: None or "builtin", "none", "PATH.onnx" (inverse-depth
    output, size from the model), or "PRESET:PATH.onnx" with PRESET one of `PRESETS`."""
    if spec is None or spec == "builtin":
        return BuiltinDepth(threads=threads)
    if spec == "none":
        return NoDepth()
    preset, sep, rest = spec.partition(":")
    if sep and preset in PRESETS:
        return OnnxDepth(rest, preset=preset, threads=threads)
    if spec.lower().endswith(".onnx") or Path(spec).is_file():
        return OnnxDepth(spec, threads=threads)
    raise DepthModelError(f"unknown depth spec {spec!r}; valid: 'builtin', 'none', a path to an "
                          f".onnx model, or PRESET:PATH with PRESET one of {sorted(PRESETS)}")
