"""One writer per output: an advisory lock file held while `saivla generate`, `saivla cache build` or `saivla eval`
writes a folder, so a second writer is refused instead of interleaving its files with the first's.

The lock is an ``flock`` on a small file that records its holder (pid, host, start time, command). The kernel
releases it when the holder exits in any way, ``kill -9`` included, so a lock left by a dead writer is never
stale: the next writer takes it over and says whose it was. The file is emptied, not deleted, on release (deleting
an flock'ed file lets two later writers lock two different files).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sys
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

logger = logging.getLogger(__name__)

LOCK_SUFFIX = ".saivla-writer.lock"


class OutputLockedError(RuntimeError):
    """Another live process is writing the same output."""


def lock_path_for(output: str | Path) -> Path:
    """The lock file of an output folder (or file), beside it: ``<parent>/.<name>.saivla-writer.lock``, so it can be
    taken before the output exists (LeRobot creates a dataset folder itself and refuses an existing one)."""
    output = Path(output).absolute()
    return output.parent / f".{output.name}{LOCK_SUFFIX}"


def _holder(fd: int) -> dict | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 65536).decode(errors="replace").strip()
    if not text:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return {"unreadable": text[:200]}


def _describe(holder: dict | None) -> str:
    if not holder:
        return "a process that did not say who it is"
    if "unreadable" in holder:
        return f"unknown ({holder['unreadable']!r})"
    return (f"pid {holder.get('pid')} on {holder.get('host')}, since {holder.get('started')}: "
            f"{holder.get('command')}")  # fmt: skip


@contextlib.contextmanager
def exclusive_writer(output: str | Path, what: str, lock_file: str | Path | None = None) -> Iterator[Path]:
    """Hold the writer lock of ``output`` (``lock_file``: another lock file than `lock_path_for`) for the ``with``
    block; raise `OutputLockedError` naming the holder when another live process holds it. ``what`` names the
    writer in messages (e.g. "saivla eval")."""
    import fcntl

    path = Path(lock_file) if lock_file is not None else lock_path_for(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputLockedError(
                f"{output} is being written by another {what} ({_describe(_holder(fd))}); two writers would mix "
                f"their files. Wait for it to finish or stop it, or write to another folder. (Lock: {path}.)"
            ) from None
        if previous := _holder(fd):
            logger.warning("Taking over %s: its last writer (%s) ended without releasing it (killed?).",
                           output, _describe(previous))  # fmt: skip
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": " ".join(sys.argv)[:500],
        }
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(record).encode())
        os.fsync(fd)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)  # released cleanly: the next writer has nothing to take over
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def held_by_another(output: str | Path, lock_file: str | Path | None = None) -> dict | None:
    """The holder record of ``output``'s writer lock when a live process holds it, else None (free or stale)."""
    import fcntl

    path = Path(lock_file) if lock_file is not None else lock_path_for(output)
    if not path.is_file():
        return None
    fd = os.open(path, os.O_RDWR)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(fd) or {}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
