"""What one exportable network hands to the exporter: `OnnxPart`.

Each model module that ships an ONNX file offers ``onnx_parts(checkpoint) -> list[OnnxPart]``
(the tracker: encoder and window step; the depth network; the segmentation head), so
`export.to_onnx` exports, checks and lists them all the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["OnnxPart"]


@dataclass
class OnnxPart:
    """One network to write as ``<name>.onnx``.

    module: a torch.nn.Module in eval mode whose forward takes `example_inputs` positionally.
    example_inputs: tensors for tracing and for the random-input parity check.
    input_names / output_names: ONNX graph names, in forward's order.
    dynamic_axes: per input/output name, {axis: symbolic name} (e.g. {1: "N"}).
    tolerance: per output name, the largest absolute difference onnxruntime may show against
        PyTorch (e.g. 1e-2 for pixel positions, 1e-3 for probabilities); outputs not listed
        use 1e-3.
    parity_inputs: further input tuples to check (e.g. from a generated clip), besides
        example_inputs.
    meta: what the runtime needs to feed the model (input size, normalisation, window length
        and stride, output kind ...), copied into the manifest entry.
    """

    name: str
    module: Any
    example_inputs: tuple
    input_names: list[str]
    output_names: list[str]
    dynamic_axes: dict[str, dict[int, str]] = field(default_factory=dict)
    tolerance: dict[str, float] = field(default_factory=dict)
    parity_inputs: list[tuple] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
