"""Writing a run's outputs atomically: everything goes to a staging folder beside the
destination, which replaces the destination only when the whole run succeeded."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["OutputDirError", "check_output_dir", "atomic_output_dir"]


class OutputDirError(ValueError):
    """The output folder cannot be written (a file in the way, no permission, read-only)."""


def check_output_dir(destination: str | Path) -> Path:
    """Raise `OutputDirError` unless destination can become an output folder: not a file,
    and its nearest existing ancestor is a folder this process can create entries in
    (probed, since permission bits say nothing for root or read-only mounts). Creates
    nothing that stays; returns destination as a Path."""
    final = Path(destination)
    if final.exists() and not final.is_dir():
        raise OutputDirError(f"{final}: exists and is not a folder")
    ancestor = final.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputDirError(f"{final}: {ancestor} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".datap-probe.", dir=ancestor))
    except OSError as err:
        raise OutputDirError(f"{final}: cannot write in {ancestor} ({err.strerror or err})") \
            from err
    return final


@contextlib.contextmanager
def atomic_output_dir(destination: str | Path) -> Iterator[Path]:
    """Yield a fresh staging folder; on success it becomes `destination` (replacing an
    earlier run's folder), on any error it is deleted and `destination` is untouched.
    Raises `OutputDirError` before yielding when destination cannot be written."""
    final = check_output_dir(destination)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    except OSError as err:
        raise OutputDirError(f"{final}: cannot create it ({err.strerror or err})") from err
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    backup = None
    if final.exists():
        backup = final.with_name(f".{final.name}.old")
        shutil.rmtree(backup, ignore_errors=True)
        final.rename(backup)
    staging.rename(final)
    if backup is not None:
        shutil.rmtree(backup, ignore_errors=True)
