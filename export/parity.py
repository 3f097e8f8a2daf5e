"""Parity of an exported ONNX file with its PyTorch module: onnxruntime outputs against torch
on the part's example inputs and on each of its parity inputs.

Each output is compared by its largest absolute difference against the part's tolerance
(`OnnxPart.tolerance`, default 1e-3). Outputs that are logits of probabilities are compared
as probabilities (after a sigmoid): those the part's ``meta["output_kinds"]`` marks
``"logit"``, or, without that entry, whose name ends in ``logit`` / ``logits``. A NaN where
torch has none, or a shape mismatch, counts as an infinite difference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from runtime.sessions import create_session

from .parts import OnnxPart

__all__ = ["DEFAULT_TOLERANCE", "ParityResult", "ParityError", "output_kind", "torch_reference",
           "max_abs_diff", "compare_outputs", "check_part", "format_results"]

DEFAULT_TOLERANCE = 1e-3


@dataclass(frozen=True)
class ParityResult:
    """One output of one input case: the largest |onnxruntime - torch| and its tolerance."""

    part: str
    case: str  # "example", "parity[0]", ...
    output: str
    max_diff: float
    tolerance: float
    compared: str  # "raw" or "sigmoid"

    @property
    def ok(self) -> bool:
        """Within tolerance."""
        return self.max_diff <= self.tolerance


class ParityError(RuntimeError):
    """An exported model disagrees with PyTorch beyond the tolerance."""

    def __init__(self, failures: Sequence[ParityResult]) -> None:
        self.failures = list(failures)
        super().__init__("ONNX parity check failed:\n" + format_results(self.failures))


def output_kind(part: OnnxPart, name: str) -> str:
    """"logit" when output `name` of part is compared after a sigmoid, else "raw"."""
    kinds = part.meta.get("output_kinds")
    if isinstance(kinds, dict) and name in kinds:
        return "logit" if kinds[name] == "logit" else "raw"
    return "logit" if name.lower().endswith(("logit", "logits")) else "raw"


def torch_reference(part: OnnxPart, inputs: tuple) -> list[np.ndarray]:
    """The module's outputs on inputs, as float32/int numpy arrays (no grad)."""
    with torch.inference_mode():
        out = part.module(*inputs)
    out = out if isinstance(out, tuple | list) else (out,)
    return [o.detach().cpu().numpy() for o in out]


def max_abs_diff(got: np.ndarray, ref: np.ndarray) -> float:
    """max |got - ref| over all elements; NaN in one only, or different shapes: inf."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    if got.shape != ref.shape:
        return math.inf
    if got.size == 0:
        return 0.0
    diff = np.abs(got - ref)
    both_nan = np.isnan(got) & np.isnan(ref)
    diff = np.where(both_nan, 0.0, diff)
    diff = np.where(np.isnan(diff), np.inf, diff)
    return float(diff.max())


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically safe logistic function in float64."""
    x = np.asarray(x, np.float64)
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def compare_outputs(part: OnnxPart, case: str, got: Sequence[np.ndarray],
                    ref: Sequence[np.ndarray]) -> list[ParityResult]:
    """One `ParityResult` per output name of part (got: onnxruntime, ref: torch)."""
    if len(got) != len(part.output_names) or len(ref) != len(part.output_names):
        return [ParityResult(part.name, case, "<outputs>", math.inf, 0.0, "raw")]
    results = []
    for name, g, r in zip(part.output_names, got, ref, strict=True):
        kind = output_kind(part, name)
        if kind == "logit":
            g, r = _sigmoid(g), _sigmoid(r)
        tol = float(part.tolerance.get(name, DEFAULT_TOLERANCE))
        results.append(ParityResult(part.name, case, name, max_abs_diff(g, r), tol,
                                    "sigmoid" if kind == "logit" else "raw"))
    return results


def check_part(part: OnnxPart, onnx_path: str | Path, threads: int | None = 1
               ) -> list[ParityResult]:
    """Run the ONNX file at onnx_path (onnxruntime CPU, as the runtime does) and the torch
    module on part.example_inputs and every part.parity_inputs; all comparisons."""
    session = create_session(onnx_path, threads=threads)
    names = [i.name for i in session.get_inputs()]
    cases = [("example", part.example_inputs)]
    cases += [(f"parity[{i}]", inputs) for i, inputs in enumerate(part.parity_inputs)]
    results = []
    for case, inputs in cases:
        feed = {n: np.ascontiguousarray(a.detach().cpu().numpy())
                for n, a in zip(part.input_names, inputs, strict=True) if n in names}
        got = session.run(part.output_names, feed)
        results += compare_outputs(part, case, got, torch_reference(part, inputs))
    return results


def format_results(results: Sequence[ParityResult]) -> str:
    """One line per result: part / case / output: max diff vs tolerance."""
    return "\n".join(f"  {r.part} / {r.case} / {r.output}: max |diff| {r.max_diff:.3g} "
                     f"({r.compared}, tolerance {r.tolerance:g})"
                     f"{'' if r.ok else '  FAIL'}" for r in results)
