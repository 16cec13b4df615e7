"""Atomic file output: a file appears under its final name only when it is complete.

Every writer (PNG frames, the video, particle files, the diagnostics CSV, checkpoints,
failure.json) writes into a hidden temporary file next to the target and renames it
into place, so a killed run leaves no half-written file behind (at most a stray
``.*.tmp*`` file from the very moment of the kill).

A write that fails (a full disk, a folder that became read-only or vanished) raises
:class:`OutputError`: an ``OSError`` naming the final file (not the temporary) and the
cause, which the command line prints as one line (exit code 4)."""
import errno as _errno
import os
import tempfile
from contextlib import contextmanager


class OutputError(OSError):
    """An output file that could not be written: ``path`` (the final name), ``errno``,
    ``strerror``.  ``str()`` is one line: ``PATH: CAUSE (errno N)``."""

    def __init__(self, path, cause: BaseException):
        path = os.fspath(path)
        code = getattr(cause, "errno", None)
        text = getattr(cause, "strerror", None) or str(cause) or type(cause).__name__
        super().__init__(code, " ".join(str(text).split()), path)
        self.path = path

    @property
    def disk_full(self) -> bool:
        return self.errno in (_errno.ENOSPC, getattr(_errno, "EDQUOT", _errno.ENOSPC))

    def __str__(self) -> str:
        code = f" (errno {self.errno})" if self.errno is not None else ""
        return f"{self.path}: {self.strerror}{code}"


@contextmanager
def reporting(path):
    """Turn an OSError raised inside the block into an :class:`OutputError` naming ``path``."""
    try:
        yield
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(path, e) from None


def file_mode() -> int:
    """The mode open() would give a new file (mkstemp makes them 0600)."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


def _fsync_dir(path: str):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_target(path, suffix: str = ".tmp"):
    """A temporary path next to ``path`` for the caller to write; on leaving the block it
    gets the umask's mode and replaces ``path``, or is removed if the block raised.
    An OSError (in the block or here) becomes an :class:`OutputError` naming ``path``."""
    path = os.fspath(path)
    d = os.path.dirname(path) or "."
    with reporting(path):
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=suffix, dir=d)
        os.close(fd)
        try:
            yield tmp
            os.chmod(tmp, file_mode())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise


def write_atomic(path: str, write) -> str:
    """Call ``write(fileobj)`` on a temporary binary file next to ``path``, fsync it, rename
    it onto ``path`` and fsync the folder.  OutputError (naming ``path``) if that fails."""
    with atomic_target(path) as tmp:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    _fsync_dir(os.path.dirname(path) or ".")
    return path
