"""Atomic writes: a reader never sees a half-written file or output folder.

Files are written to a temporary name in the same folder and moved into place with
``os.replace`` (atomic on one file system). Output folders are built in a hidden staging folder
inside the destination's parent and moved into place only when everything succeeded; on any
error the staging folder is removed, so an interrupted run leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Iterator

from gom_graph.errors import InputError

STAGING_PREFIX = ".gom-staging-"
"""Name prefix of the staging folders (hidden; removed on failure)."""


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    return path


def atomic_write_text(path: Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_output_dir(final_dir: Path, overwrite: bool) -> Path:
    """Fail early, with a clear message, when ``final_dir`` cannot be (re)written.

    Creates the parent folder if needed. Returns the absolute destination path.
    """
    final_dir = Path(final_dir).expanduser().absolute()
    if final_dir.exists() and not final_dir.is_dir():
        raise InputError(f"output path {final_dir} exists and is not a folder")
    if final_dir.exists() and not overwrite:
        raise InputError(f"output folder {final_dir} already exists; pass --overwrite to replace it")
    parent = final_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the output folder's parent {parent}: {err.strerror}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"output folder {final_dir} is not writable (no write access to {parent})")
    return final_dir


def _commit(staging: Path, final_dir: Path, overwrite: bool) -> None:
    """Move ``staging`` to ``final_dir``; an existing folder is swapped out, then deleted."""
    trash: Path | None = None
    if final_dir.exists():
        if not overwrite:
            raise InputError(f"output folder {final_dir} appeared while the run was going; "
                             "pass --overwrite to replace it")
        trash = final_dir.parent / f"{STAGING_PREFIX}old-{uuid.uuid4().hex[:8]}"
        os.replace(final_dir, trash)
    try:
        os.replace(staging, final_dir)
    except BaseException:
        if trash is not None:
            os.replace(trash, final_dir)
        raise
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


@contextlib.contextmanager
def atomic_output_dir(final_dir: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a staging folder; on success it becomes ``final_dir``, on error it is removed.

    An existing ``final_dir`` is an error unless ``overwrite``; it is only replaced once the new
    output is complete.
    """
    final_dir = check_output_dir(final_dir, overwrite)
    try:
        staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{final_dir.name}-",
                                        dir=final_dir.parent))
    except OSError as err:
        raise InputError(f"cannot write into {final_dir.parent}: {err.strerror}") from None
    try:
        yield staging
        _commit(staging, final_dir, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
