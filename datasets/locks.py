"""One writer per output folder: an OS file lock, released by the kernel when its process dies.

Two runs of a stage into one folder, started together, would interleave their scenes and their
settings. The lock makes the second refuse at once, naming the holder; a killed run leaves no
stale lock behind, since the kernel drops a ``flock`` with the last descriptor of its process (the
descriptor is not inherited by the stage's worker processes).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator

from .errors import DatasetError


@contextlib.contextmanager
def exclusive_writer(lock_path: str, what: str) -> Iterator[None]:
    """Hold ``lock_path`` for the block, or raise :class:`DatasetError` if another process holds it.

    :param what: what the lock guards, for the message (e.g. ``"this frames store"``).
    """
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise DatasetError(
            f"another process (pid {holder}) is writing {what}; wait for it to end, or use another output",
            path=lock_path,
        ) from None
    except OSError as exc:  # a file system without locks (some network mounts)
        os.close(fd)
        raise DatasetError(
            f"cannot lock {what} ({exc.strerror or exc}): put the output on a local disk", path=lock_path
        ) from exc
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
