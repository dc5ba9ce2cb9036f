"""Atomic file writes: a kill or a power cut mid-write leaves the old file or the new one, never a torn one.

The content goes to a temporary ``PATH.<unique>.tmp`` of its own (two writers of one path never share
one), is flushed and fsynced, renamed onto ``PATH``, and the directory is fsynced so that the rename
itself survives a crash; of two concurrent writers the last rename wins, whole. Readers that scan a
directory skip or delete the ``.tmp`` leftovers of a writer that died.

`directory_lock` keeps a second process out of a directory that a run writes (a trainer, a
collection): the kernel drops the lock when its holder exits, however it dies, so a killed run
never leaves a stale lock for its resume to trip over.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import secrets
from pathlib import Path
from typing import BinaryIO, Callable, Iterator


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(file)`` on a temporary next to ``path`` (binary), then move it onto ``path`` durably."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as f:  # the umask's usual permissions, unlike mkstemp's 0600
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def atomic_write_json(path, obj, indent: int | None = 1) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent))


class DirectoryBusy(RuntimeError):
    """Another process holds the directory's lock."""


@contextlib.contextmanager
def directory_lock(directory, what: str = "run") -> Iterator[Path]:
    """Hold an exclusive lock on ``directory`` (created if missing) for the ``with`` body; raise
    `DirectoryBusy` at once, naming the holder's pid, if another process holds it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / ".lock"
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise DirectoryBusy(f"{directory} is in use by another {what} (pid {holder}); wait for it to "
                                "finish or stop it before starting or resuming one there") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield directory
        finally:
            f.truncate(0)
            fcntl.flock(f, fcntl.LOCK_UN)
