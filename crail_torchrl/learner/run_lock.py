"""One process at a time in a run folder.

Two processes that train in the same folder (the same command started twice,
or a sweep rerun while one of its runs still trains) would write the same
CSV logs, replay buffer and checkpoint, and each would overwrite what the
other wrote. :func:`hold_run_folder` takes an exclusive ``flock`` on
``<run_dir>/.lock`` for as long as the run trains; a second process gets a
:class:`RunFolderInUse` error that names the folder and the holder's PID,
before it writes anything. The operating system drops the lock when its
holder ends, killed or not, so a crash never leaves a folder locked.

>>> import tempfile
>>> with tempfile.TemporaryDirectory() as folder, hold_run_folder(folder):
...     check_run_folder_free(folder)  # the holder itself may check
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

LOCK_NAME = ".lock"
_HELD: dict[Path, int] = {}  # the folders this process holds -> the lock file's descriptor


class RunFolderInUse(ValueError):
    """Another process trains in this run folder."""

    def __init__(self, run_dir: Path, holder: str) -> None:
        super().__init__(
            f"{run_dir} is in use by another process ({holder}): a second run there would write over its logs and "
            "checkpoint. Wait for it to end or stop it, or choose another run_dir= (hydra.sweep.dir= for a sweep).")


def _holder(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    pid = os.read(fd, 32).decode(errors="replace").strip()
    return f"pid {pid}" if pid.isdigit() else "pid unknown"


def check_run_folder_free(run_dir: str | Path) -> None:
    """Raises :class:`RunFolderInUse` if another process holds ``run_dir``; writes nothing."""
    path = Path(run_dir).resolve() / LOCK_NAME
    if path.parent in _HELD or not path.is_file():  # no file: no process has ever held the folder
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RunFolderInUse(Path(run_dir), _holder(fd)) from None
    finally:
        os.close(fd)  # closing drops the shared lock taken to test


@contextlib.contextmanager
def hold_run_folder(run_dir: str | Path) -> Iterator[None]:
    """Holds ``run_dir`` (created if missing) for this process until the block ends; re-entrant."""
    folder = Path(run_dir).resolve()
    if folder in _HELD:
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise RunFolderInUse(Path(run_dir), holder) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _HELD[folder] = fd
    try:
        yield
    finally:
        del _HELD[folder]
        os.close(fd)  # drops the lock
