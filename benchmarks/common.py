"""Shared helpers of the benchmark scripts: clip folders, result tables and JSON records."""

from __future__ import annotations

import json
import math
import os
import platform
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import fields, is_dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "IMAGE_SUFFIXES",
    "FRAMES_SUBDIRS",
    "BenchmarkError",
    "Column",
    "clip_fps",
    "find_frames_dir",
    "foreground_mask",
    "format_table",
    "jsonable",
    "list_frames",
    "run_info",
    "still_camera_regions",
    "write_json",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
FRAMES_SUBDIRS = ("frames", "image_l")  # searched in this order; image_l is KITTI's left camera

# A table column: (key in the row dict, header, format spec such as ".3f", or "" for str()).
Column = tuple[str, str, str]


class BenchmarkError(Exception):
    """A user-facing error (bad clip folder, missing argument): printed without a traceback."""


def list_frames(frames_dir: str | Path) -> list[str]:
    """Sorted file names of the images (png / jpg) in frames_dir; the sort order is frame order."""
    frames_dir = Path(frames_dir)
    if not frames_dir.is_dir():
        raise BenchmarkError(f"{frames_dir}: not a directory")
    names = sorted(p.name for p in frames_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise BenchmarkError(f"{frames_dir}: no {'/'.join(IMAGE_SUFFIXES)} frames")
    return names


def find_frames_dir(clip_dir: str | Path, frames_subdir: str | None = None) -> Path:
    """The frames folder of a clip: clip_dir/frames_subdir, else the first of FRAMES_SUBDIRS."""
    clip_dir = Path(clip_dir)
    if not clip_dir.is_dir():
        raise BenchmarkError(f"{clip_dir}: clip directory does not exist")
    candidates = (frames_subdir,) if frames_subdir else FRAMES_SUBDIRS
    for name in candidates:
        if (clip_dir / name).is_dir():
            return clip_dir / name
    raise BenchmarkError(f"{clip_dir}: no frames folder (looked for {', '.join(candidates)})")


def clip_fps(clip_dir: str | Path, fps: float | None = None) -> float:
    """Frame rate of a clip: `fps` of clip_dir/intrinsics.json, else the given fallback."""
    path = Path(clip_dir) / "intrinsics.json"
    if path.is_file():
        value = json.loads(path.read_text()).get("fps")
        if value is not None:
            return float(value)
    if fps is None:
        raise BenchmarkError(f"{clip_dir}: no 'fps' in intrinsics.json; pass --fps")
    return float(fps)


def _cell(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec) if spec else str(value)


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column]) -> str:
    """A GitHub-markdown table of rows (dicts) with the given columns; None / NaN shown as '-'."""
    header = [title for _, title, _ in columns]
    body = [[_cell(row.get(key), spec) for key, _, spec in columns] for row in rows]
    widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(columns))]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(header), rule, *(line(cells) for cells in body)])


def jsonable(value: Any) -> Any:
    """value with NaN / inf as None, tuples as lists and Paths as str, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


#: numerical packages whose versions a result depends on (another VM gave other
#: reconstructions of the same generated clips: OpenBLAS's CPU-specific kernels,
#: twenty-first session)
NUMERIC_PACKAGES = ("numpy", "scipy", "opencv-python-headless", "onnxruntime", "open3d")


def package_versions(names: Sequence[str] = NUMERIC_PACKAGES) -> dict[str, str]:
    """Installed version of each named distribution ("missing" where not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "missing"
    return out


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else the machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def blas_kernels() -> str:
    """OpenBLAS's kernel family in use (e.g. "Haswell"; OPENBLAS_CORETYPE overrides it),
    "unknown" without threadpoolctl. Reconstructions depend on it: the same tracks give
    other SfM results with other kernels (twenty-first session)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return "unknown"
    names = [f"{i.get('internal_api')} {i.get('architecture')}" for i in threadpool_info()
             if i.get("user_api") == "blas"]
    return ", ".join(names) or "unknown"


def run_info(extra_versions: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Where and when a benchmark ran: command line, time (UTC), host, CPU model and
    count, the BLAS kernels, Python and the numerical packages' versions (plus
    extra_versions)."""
    return {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpu": cpu_model(),
        "blas": blas_kernels(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "versions": {**package_versions(), **dict(extra_versions or {})},
    }


def write_json(path: str | Path, payload: Any, default: Callable[[Any], Any] | None = None) -> None:
    """Write payload as strict, indented JSON (NaN -> null), creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(jsonable(payload), indent=2, allow_nan=False, default=default) + "\n"
    )


def foreground_mask(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """[H, W] bool: the pixels of frame [H, W, 3] that differ from a still camera's
    background [H, W, 3] by more than 30 in some channel, opened (3x3) and closed (9x9)."""
    import cv2

    diff = (np.abs(frame.astype(np.float32) - background).max(-1) > 30).astype(np.uint8)
    diff = cv2.morphologyEx(diff, cv2.MORPH_OPEN, np.ones((3, 3)))
    return cv2.morphologyEx(diff, cv2.MORPH_CLOSE, np.ones((9, 9))) > 0


def still_camera_regions(foreground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(moving, near) [H, W] bool from a foreground mask: moving = the foreground eroded by
    5x5 (sure movers), near = dilated by 21x21 (background is what lies outside it)."""
    import cv2

    fg = foreground.astype(np.uint8)
    return (cv2.erode(fg, np.ones((5, 5), np.uint8)) > 0,
            cv2.dilate(fg, np.ones((21, 21), np.uint8)) > 0)


def apply_overrides(options: Any, settings: Sequence[str]) -> Any:
    """A dataclass of options with `section.field=value` settings applied (nested with dots;
    value parsed as JSON, else str).

    Raises:
        BenchmarkError: a malformed setting or a field the options do not have.
    """
    for setting in settings:
        key, sep, text = setting.partition("=")
        if not sep or not key:
            raise BenchmarkError(f"--set {setting!r}: expected section.field=value")
        try:
            value: Any = json.loads(text)
        except json.JSONDecodeError:
            value = text
        options = _replace_path(options, key.split("."), value, setting)
    return options


def _replace_path(obj: Any, path: list[str], value: Any, setting: str) -> Any:
    names = {f.name for f in fields(obj)} if is_dataclass(obj) else set()
    if path[0] not in names:
        raise BenchmarkError(f"--set {setting!r}: {type(obj).__name__} has no field "
                             f"{path[0]!r}")
    if len(path) == 1:
        current = getattr(obj, path[0])
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        try:  # the options' own checks (__post_init__) say what is wrong with the value
            return replace(obj, **{path[0]: value})
        except (TypeError, ValueError) as err:
            raise BenchmarkError(f"--set {setting!r}: {err}") from None
    return replace(obj, **{path[0]: _replace_path(getattr(obj, path[0]), path[1:], value,
                                                   setting)})
