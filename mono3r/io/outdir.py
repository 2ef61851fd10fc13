"""Output folders that are all or nothing.

A run writes into a temporary sibling (``.NAME.tmp-PID``) and renames it into place when every
file is complete, so a run killed at any moment leaves either the previous complete output or
nothing at ``NAME``. A lock file (``.NAME.lock``, holding the PID) refuses a second run into the
same folder. What killed runs leave behind (temporary folders, locks, a previous output moved
aside mid-swap) is cleaned up, or restored, by the next run.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


class OutputFolderError(ValueError):
    """The output folder cannot be used as asked; the message says why and what to do."""


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _owner(path: Path) -> int:
    """The PID in a lock file, or in a ``.NAME.tmp-PID`` / ``.NAME.old-PID`` name; 0 if unreadable."""
    text = path.read_text(errors="replace").strip() if path.is_file() else path.name.rpartition("-")[2]
    return int(text) if text.isdigit() else 0


def _siblings(out: Path, kind: str) -> list[Path]:
    return sorted(out.parent.glob(f".{out.name}.{kind}-*"))


def check_out(out, overwrite: bool = False) -> Path:
    """Refuse an ``out`` that is a file, or a non-empty folder without ``overwrite``. Cheap: run
    it before minutes of work, and again (by :func:`output_folder`) under the lock."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputFolderError(
            f"--out {out}: folder exists and is not empty; pass --overwrite to replace it whole, or choose another"
        )
    return out


@contextlib.contextmanager
def folder_lock(out, part: str | None = None) -> Iterator[Path]:
    """Hold ``.NAME.lock`` beside ``out`` for the duration; refuse if a live process holds it
    (a lock whose process is gone is taken over). ``part`` names a share of the work that may
    run beside the others (``.NAME.PART.lock``), e.g. one shard of an evaluation."""
    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = out.parent / (f".{out.name}.lock" if part is None else f".{out.name}.{part}.lock")
    for attempt in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            pid = _owner(lock)
            if attempt == 0 and not (_pid_alive(pid) and pid != os.getpid()):
                lock.unlink(missing_ok=True)  # left by a killed run
                continue
            raise OutputFolderError(
                f"--out {out}: another mono3r run (pid {pid}) is writing there; wait for it to finish "
                f"(or delete {lock} if no such run exists)"
            ) from None
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    try:
        yield lock
    finally:
        lock.unlink(missing_ok=True)


def recover(out) -> None:
    """Clean up after killed runs into ``out``: delete their temporary folders, and put back a
    previous output that a kill left moved aside mid-swap (else delete it)."""
    out = Path(out).absolute()
    for tmp in _siblings(out, "tmp"):
        if not _pid_alive(_owner(tmp)) or _owner(tmp) == os.getpid():
            shutil.rmtree(tmp, ignore_errors=True)
    for old in _siblings(out, "old"):
        if _pid_alive(_owner(old)) and _owner(old) != os.getpid():
            continue
        if not out.exists():
            os.rename(old, out)
        else:
            shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def output_folder(out, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary folder to write into; on success it replaces ``out`` whole.

    On an exception nothing changes at ``out`` and the temporary folder is removed.
    ``overwrite``: an existing non-empty ``out`` is replaced (never merged file by file).
    """
    out = Path(out).absolute()
    with folder_lock(out):
        recover(out)
        check_out(out, overwrite)
        tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
        tmp.mkdir()
        try:
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
