"""Atomic file output: a file appears under its final name only when it is complete.

Every writer (PNG frames, the video, particle files, the diagnostics CSV, checkpoints,
failure.json) writes into a hidden temporary file next to the target and renames it
into place, so a killed run leaves no half-written file behind (at most a stray
``.*.tmp*`` file from the very moment of the kill)."""
import os
import tempfile
from contextlib import contextmanager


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
    gets the umask's mode and replaces ``path``, or is removed if the block raised."""
    path = os.fspath(path)
    d = os.path.dirname(path) or "."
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
    it onto ``path`` and fsync the folder."""
    with atomic_target(path) as tmp:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    _fsync_dir(os.path.dirname(path) or ".")
    return path
