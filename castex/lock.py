"""One castex run per output folder: an exclusive lock file in the run folder.

``<run>/.castex.lock`` holds the owner's pid. The lock is an OS file lock
(``fcntl.flock``), so it dies with its process — a run killed with SIGKILL leaves
the file behind but not the lock, and the next run takes it over. Where flock
is unavailable (Windows) the pid in the file is checked instead (a pid that no
longer exists is a stale lock).
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import RunLocked, InputError
from .io import RUN_LOCK_NAME

LOCK_NAME = RUN_LOCK_NAME  # one name: castex.io refuses symlinks up to the folder holding it

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _owner(path: Path) -> int | None:
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as f:
            return int(f.read(64).split()[0])
    except (OSError, ValueError, IndexError):
        return None


class RunLock:
    """``with RunLock(out_dir):`` — raises :class:`RunLocked` at once if another live castex run holds ``out_dir``."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "RunLock":
        self.run_dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = self._open()
            try:
                if fcntl is not None:
                    try:
                        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        raise self._busy(_owner(self.path)) from None
                    # the holder may have unlinked the file between our open and flock: retry on the new file
                    try:
                        same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                    except FileNotFoundError:
                        same = False
                    if not same:
                        os.close(fd)
                        continue
                else:  # pragma: no cover - Windows: trust the pid in the file
                    pid = _owner(self.path)
                    if pid not in (None, os.getpid()) and _pid_alive(pid):
                        raise self._busy(pid)
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                self._fd = fd
                return self
            except BaseException:
                if self._fd is None:
                    os.close(fd)
                raise

    def _open(self) -> int:
        """Open (or create) the lock file itself, never what a planted symlink or FIFO there points at.

        ``O_NOFOLLOW`` refuses a symlink as the last component, ``O_NONBLOCK`` keeps a
        planted FIFO from blocking, and ``fstat`` refuses anything but a regular file —
        before ``ftruncate`` could empty someone else's file.
        """
        import stat

        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
        try:
            fd = os.open(self.path, flags, 0o644)
        except OSError as exc:
            if self.path.is_symlink():
                raise InputError("is a symlink castex did not create; refusing to write through it", path=self.path,
                                 hint="remove it (castex writes only plain files in its run folders)") from None
            raise InputError(f"cannot be opened ({exc.strerror})", path=self.path,
                             hint="remove it, or choose another -o") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise InputError("is not a regular file; refusing to write to it", path=self.path,
                             hint="remove it, or choose another -o")
        os.set_blocking(fd, True)
        return fd

    def _busy(self, pid: int | None) -> RunLocked:
        who = f"pid {pid}" if pid else "pid unknown"
        return RunLocked(f"another castex run ({who}) is using {self.run_dir}", path=self.run_dir,
                         hint="wait for it to finish, or choose another -o")

    def release(self) -> None:
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)  # while still holding the lock (see acquire's inode check)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
