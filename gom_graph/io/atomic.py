"""Atomic writes: a reader never sees a half-written file or output folder.

Files are written to a temporary name in the same folder and moved into place with
``os.replace`` (atomic on one file system). Output folders are built in a hidden staging folder
inside the destination's parent and moved into place only when everything succeeded; on any
error the staging folder is removed, so an interrupted run leaves nothing behind.

Files get mode ``0666 & ~umask`` and folders ``0777 & ~umask`` (0644 / 0755 under umask 022),
like files made with ``open``. A staging folder's name carries the id of the process writing
it: a run killed with SIGKILL cannot remove its staging folder, so the next output folder made
in the same parent removes every staging folder whose process is gone, and logs it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Iterator

from gom_graph.errors import InputError

log = logging.getLogger(__name__)

STAGING_PREFIX = ".gom-staging-"
"""Name prefix of the staging folders (hidden; removed on failure)."""
_STAGING_PID = re.compile(re.escape(STAGING_PREFIX) + r"(\d+)-")
"""A staging folder's name: the prefix, the writing process's id, ``-``, the rest."""


def current_umask() -> int:
    """The process's file mode creation mask (read without changing it where Linux allows)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new output file under the current umask (0644 under umask 022)."""
    return 0o666 & ~current_umask()


def folder_mode() -> int:
    """Mode of a new output folder under the current umask (0755 under umask 022)."""
    return 0o777 & ~current_umask()


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())  # mkstemp makes the file private (0600)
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
        trash = final_dir.parent / f"{STAGING_PREFIX}{os.getpid()}-old-{uuid.uuid4().hex[:8]}"
        os.replace(final_dir, trash)
    try:
        os.replace(staging, final_dir)
    except BaseException:
        if trash is not None:
            os.replace(trash, final_dir)
        raise
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


def stale_staging_dirs(parent: Path) -> list[Path]:
    """Staging folders in ``parent`` whose writing process no longer runs (killed runs)."""
    stale = []
    with contextlib.suppress(OSError):
        for entry in Path(parent).iterdir():
            match = _STAGING_PID.match(entry.name)
            if match and entry.is_dir() and not entry.is_symlink() \
                    and not _process_alive(int(match.group(1))):
                stale.append(entry)
    return sorted(stale)


def remove_stale_staging(parent: Path) -> list[Path]:
    """Remove (and log) the staging folders left in ``parent`` by runs that were killed."""
    removed = []
    for path in stale_staging_dirs(parent):
        shutil.rmtree(path, ignore_errors=True)
        if not path.exists():
            log.warning("removed the unfinished output of an interrupted run (process %s): %s",
                        _STAGING_PID.match(path.name).group(1), path)
            removed.append(path)
    return removed


@contextlib.contextmanager
def atomic_output_dir(final_dir: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a staging folder; on success it becomes ``final_dir``, on error it is removed.

    An existing ``final_dir`` is an error unless ``overwrite``; it is only replaced once the new
    output is complete.
    """
    final_dir = check_output_dir(final_dir, overwrite)
    remove_stale_staging(final_dir.parent)
    try:
        staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-{final_dir.name}-",
                                        dir=final_dir.parent))
        staging.chmod(folder_mode())  # mkdtemp makes the folder private (0700)
    except OSError as err:
        raise InputError(f"cannot write into {final_dir.parent}: {err.strerror}") from None
    try:
        yield staging
        _commit(staging, final_dir, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
