"""``python -m export CHECKPOINT ...``: the same as ``python -m export.to_onnx``."""

from .to_onnx import main

raise SystemExit(main())
