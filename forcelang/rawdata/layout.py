"""The raw layout's names: the two files of a participant folder, and which folders of a raw root are participants.

Where it sits: under every reader of a raw root. It imports nothing heavier than :mod:`pathlib`, so that what only
needs to list or digest the files (the tracking store's data fingerprint, the manifest check) does not pay for the
validation machinery's imports.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

TRIALS, FORCES = "trials.csv", "forces.csv"


def special_kind(path: str | os.PathLike) -> str | None:
    """What ``path`` is when it is neither a regular file nor missing (``"is a symbolic link"``, ``"is a FIFO
    (named pipe)"``, ``"is a device file"``, ...), else None. Looked at with :func:`os.lstat`, so nothing is
    followed or opened: a link could point at any file of the system, and opening a FIFO blocks."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISLNK(mode):
        return "is a symbolic link"
    if stat.S_ISFIFO(mode):
        return "is a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "is a device file"
    if stat.S_ISSOCK(mode):
        return "is a socket"
    return "is a folder" if stat.S_ISDIR(mode) else "is not a regular file"


class NotRegularFile(OSError):
    """A file that was to be read is not a regular file; ``kind`` says what it is (see :func:`special_kind`)."""

    def __init__(self, path: str | os.PathLike, kind: str) -> None:
        super().__init__(f"{path}: {kind}")
        self.kind = kind


def open_regular(path: str | os.PathLike) -> int:
    """A read-only descriptor of ``path``, opened only if it is a regular file: not following a symbolic link and
    not waiting on a FIFO, then checked again on the open file (it may have been swapped since it was looked at).
    Raises :class:`NotRegularFile` otherwise."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as err:
        if err.errno == errno.ELOOP:  # what O_NOFOLLOW answers for a symbolic link
            raise NotRegularFile(path, "is a symbolic link") from None
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise NotRegularFile(path, special_kind(path) or "is not a regular file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def participant_folders(path: str | Path) -> list[Path]:
    """The participant folders under ``path``: ``path`` itself if it holds raw CSVs (of any kind: a link or a
    FIFO named ``forces.csv`` is a participant's file that its validation refuses) or no subfolders, else its
    (non-hidden) subfolders, sorted by name."""
    path = Path(path)
    if not path.is_dir() or os.path.lexists(path / TRIALS) or os.path.lexists(path / FORCES):
        return [path]
    subfolders = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    return subfolders or [path]
