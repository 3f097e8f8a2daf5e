"""Export the runtime's ONNX models from their checkpoints, check them, write the manifest.

    python -m export.to_onnx models/checkpoints/datap_tracker.pt [-o runtime/assets]
        [--depth CKPT] [--segmentation CKPT] [--skip-parity]

writes ``encoder.onnx`` and ``window_step.onnx`` (the tracker, `models.tracker_export`), the
depth and segmentation models where their checkpoints and modules exist
(``models.depth.onnx_parts`` / ``models.segmentation.onnx_parts``; by default
``models/checkpoints/depth.pt`` and ``segmentation.pt`` when present) and ``manifest.json``.
Every file is checked against PyTorch in onnxruntime (`export.parity`) before the output
folder is replaced: everything is written to a staging folder that becomes the output only
when all parts pass, so a failure leaves the previous output as it was (exit code 1, a list
of the outputs that differ).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.outputs import OutputDirError

from .parts import OnnxPart

__all__ = ["OPSET", "DEFAULT_OUT", "SourcedParts", "ExportError", "export_part",
           "optional_parts", "collect_parts", "export_models", "main"]

log = logging.getLogger(__name__)

OPSET = 17
ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "runtime" / "assets"
OPTIONAL_MODELS = {"depth": ROOT / "models" / "checkpoints" / "depth.pt",
                   "segmentation": ROOT / "models" / "checkpoints" / "segmentation.pt"}


class ExportError(Exception):
    """A user-facing export problem (missing checkpoint, clashing names): one line, exit 2."""


@dataclass
class SourcedParts:
    """The parts one checkpoint contributes, with the checkpoint's manifest info."""

    role: str  # "tracker", "depth", "segmentation"
    checkpoint: Path
    parts: list[OnnxPart]
    info: dict[str, Any]


def export_part(part: OnnxPart, path: str | Path, opset: int = OPSET) -> Path:
    """Write part as ONNX at path (legacy TorchScript exporter, which keeps dynamic axes),
    warnings silenced."""
    import torch

    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(part.module, tuple(part.example_inputs), str(path),
                          input_names=list(part.input_names),
                          output_names=list(part.output_names),
                          dynamic_axes={k: dict(v) for k, v in part.dynamic_axes.items()},
                          opset_version=opset, dynamo=False, do_constant_folding=True)
    return path


def optional_parts(role: str, checkpoint: Path) -> list[OnnxPart] | None:
    """`models.<role>.onnx_parts(checkpoint)`, or None (logged) when that module or function
    does not exist yet."""
    module_name = f"models.{role}"
    if importlib.util.find_spec(module_name) is None:
        log.warning("skipping %s: %s does not exist yet", role, module_name)
        return None
    module = importlib.import_module(module_name)
    if not hasattr(module, "onnx_parts"):
        log.warning("skipping %s: %s has no onnx_parts(checkpoint) yet", role, module_name)
        return None
    return list(module.onnx_parts(checkpoint))


def collect_parts(tracker: str | Path, depth: str | Path | None = None,
                  segmentation: str | Path | None = None) -> list[SourcedParts]:
    """Parts of the tracker checkpoint and of the depth / segmentation ones (given, or the
    default files where they exist; skipped while their modules are not written)."""
    from models.tracker_export import onnx_parts

    from .manifest import checkpoint_info

    tracker = Path(tracker)
    if not tracker.is_file():
        raise ExportError(f"tracker checkpoint {tracker} does not exist")
    optional = {}
    for role, given in (("depth", depth), ("segmentation", segmentation)):
        path = Path(given) if given else OPTIONAL_MODELS[role]
        if path.is_file():
            optional[role] = path
        elif given:
            raise ExportError(f"{role} checkpoint {path} does not exist")
        else:
            log.info("no %s checkpoint at %s; not exported", role, path)
    out = [SourcedParts("tracker", tracker, onnx_parts(tracker), checkpoint_info(tracker))]
    for role, path in optional.items():
        parts = optional_parts(role, path)
        if parts is not None:
            out.append(SourcedParts(role, path, parts, checkpoint_info(path)))
    return out


def export_models(sources: list[SourcedParts], out_dir: str | Path, *,
                  skip_parity: bool = False, threads: int | None = 1) -> dict[str, Any]:
    """Export, check and list all parts into out_dir (replaced atomically, only when every
    part passes); returns the manifest. Raises `export.parity.ParityError` on a mismatch."""
    from runtime.outputs import atomic_output_dir

    from .manifest import build_manifest, model_entry, write_manifest
    from .parity import ParityError, check_part

    names = [p.name for s in sources for p in s.parts]
    if len(set(names)) != len(names):
        raise ExportError(f"part names clash: {names}")
    entries, failures, report = {}, [], {}
    with atomic_output_dir(out_dir) as staging:
        for source in sources:
            for part in source.parts:
                start = time.perf_counter()
                path = export_part(part, staging / f"{part.name}.onnx")
                log.info("exported %s (%.1f s, %.2f MB)", path.name,
                         time.perf_counter() - start, path.stat().st_size / 1e6)
                if not skip_parity:
                    results = check_part(part, path, threads=threads)
                    failures += [r for r in results if not r.ok]
                    report[part.name] = results
                entries[part.name] = model_entry(part, path, source.info, OPSET)
                entries[part.name]["role"] = source.role
        if failures:
            raise ParityError(failures)
        tracker = next((s.info for s in sources if s.role == "tracker"), sources[0].info)
        checkpoints = {s.role: s.info for s in sources}
        parity = {name: [dict(case=r.case, output=r.output, max_diff=r.max_diff,
                              tolerance=r.tolerance, compared=r.compared) for r in results]
                  for name, results in report.items()}
        manifest = build_manifest(tracker, entries,
                                  extra=dict(checkpoints=checkpoints,
                                             parity=parity if not skip_parity else None))
        write_manifest(staging, manifest)
    Path(out_dir).chmod(0o755)  # the staging folder was private (mkdtemp)
    return manifest


def _summary(manifest: dict[str, Any], out_dir: Path) -> str:
    """A few lines: file, size, worst parity difference per model."""
    lines = [f"wrote {out_dir}/manifest.json"]
    for name, entry in manifest["models"].items():
        checks = (manifest.get("parity") or {}).get(name, [])
        worst = ", ".join(f"{o} {max(c['max_diff'] for c in checks if c['output'] == o):.2g}"
                          for o in dict.fromkeys(c["output"] for c in checks))
        lines.append(f"  {entry['file']}: {entry['bytes'] / 1e6:.2f} MB"
                     + (f"; max |onnx - torch|: {worst}" if worst else "; parity not checked"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module docstring); returns the exit code."""
    from .parity import ParityError

    parser = argparse.ArgumentParser(prog="python -m export.to_onnx",
                                     description="Export the runtime's ONNX models.")
    parser.add_argument("checkpoint", help="tracker checkpoint (.pt)")
    parser.add_argument("-o", "--out", default=str(DEFAULT_OUT),
                        help="output folder (replaced; default: runtime/assets)")
    parser.add_argument("--depth", default=None, help="depth checkpoint (default: "
                        "models/checkpoints/depth.pt if it exists)")
    parser.add_argument("--segmentation", default=None, help="segmentation checkpoint "
                        "(default: models/checkpoints/segmentation.pt if it exists)")
    parser.add_argument("--skip-parity", action="store_true",
                        help="do not compare onnxruntime with PyTorch")
    parser.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    import torch

    torch.set_num_threads(args.threads)
    out_dir = Path(args.out)
    try:
        sources = collect_parts(args.checkpoint, args.depth, args.segmentation)
        manifest = export_models(sources, out_dir, skip_parity=args.skip_parity,
                                 threads=args.threads)
    except ParityError as err:
        print(f"error: {err}\n{out_dir} left unchanged", file=sys.stderr)
        return 1
    except (ExportError, OutputDirError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(_summary(manifest, out_dir))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
