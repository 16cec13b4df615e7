"""Set-up geometry kept on disk: a mesh body's inside test and a mesh collider's signed distance.

A scene's mesh and polygon shapes cost seconds to set up at every start: the winding number of
every candidate particle (``Shape.inside``) and of every grid node near a collider
(``signed_distance_nodes``) is a sum over all the shape's triangles.  ``jelly_torus_3d`` spent
5.8 of its 8.4 s warm start there.  The results depend only on their inputs, so they are kept
like Taichi keeps compiled kernels: ``runtime.init`` points this module at a folder next to
Taichi's offline cache (``taichi_apic_geometry/`` in ``TI_OFFLINE_CACHE_FILE_PATH`` or
``~/.cache/taichi/ticache``; nothing is kept when Taichi's offline cache is off, or before
``runtime.init``), and a later run with the same inputs reads them back.

* **The key** is a hash of everything the result is computed from: the placed vertices and
  elements (so the file's content and every ``scale`` / ``rotate`` / ``translate``), the points
  or the grid (cells, dx, band), and the source of ``geometry.py`` and of this module, so a
  changed algorithm never reads an old result.  A hit returns the arrays that were computed,
  bit for bit.
* **Only what is slow is kept**: a result whose winding-number sums cover fewer than
  ``MIN_PAIRS`` point x element pairs (a tenth of a second) is computed every time.
* **Files** are written whole (a temporary file renamed into place) and read back only when
  complete and well-formed; an unreadable or corrupt file is computed again and replaced, and a
  folder that cannot be written (read-only, a full disk) only costs the time.  The folder is
  kept under ``LIMIT_BYTES``: past it, the entries used longest ago are deleted.
"""
from __future__ import annotations

import functools
import hashlib
import os
import tempfile
import zipfile

import numpy as np

FORMAT = 1                    # bump when what an entry holds changes
MIN_PAIRS = 1 << 22           # point x element pairs below which computing is as quick as reading
LIMIT_BYTES = 512 * 1024 ** 2  # the folder's size past which the least recently used entries go
SUBFOLDER = "taichi_apic_geometry"

_folder = None


def configure(folder):
    """Keep results in ``folder`` from now on (None: keep nothing)."""
    global _folder
    _folder = os.fspath(folder) if folder is not None else None


def folder():
    return _folder


@functools.lru_cache(maxsize=None)
def _code_digest() -> bytes:
    """What the kept results were computed by: this module's and geometry.py's source."""
    h = hashlib.blake2b(digest_size=16)
    here = os.path.dirname(os.path.abspath(__file__))
    for name in ("geometry.py", "geometry_cache.py"):
        with open(os.path.join(here, name), "rb") as f:
            h.update(f.read())
    return h.digest()


def key(kind: str, *parts) -> str:
    """The entry name for result ``kind`` of ``parts`` (arrays by dtype, shape and bytes;
    anything else by its repr)."""
    h = hashlib.blake2b(digest_size=20)
    h.update(f"{FORMAT}:{kind}:".encode())
    h.update(_code_digest())
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"|{a.dtype.str}{a.shape}|".encode())
            h.update(a.tobytes())
        else:
            h.update(f"|{p!r}|".encode())
    return f"{kind}-{h.hexdigest()}"


def memo(kind: str, parts, pairs: int, compute):
    """``compute()`` (a tuple of arrays), or the tuple an earlier call with the same ``kind`` and
    ``parts`` kept; ``pairs``: the winding-number pairs the computation sums (its cost)."""
    where = _folder
    if where is None or pairs < MIN_PAIRS:
        return compute()
    path = os.path.join(where, key(kind, *parts) + ".npz")
    got = _load(path)
    if got is not None:
        return got
    out = compute()
    _store(path, out)
    return out


def _load(path):
    try:
        with np.load(path, allow_pickle=False) as z:
            n = int(z["count"])
            out = tuple(z[f"a{i}"] for i in range(n))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    try:
        os.utime(path)          # recently used: the last to go when the folder is trimmed
    except OSError:
        pass
    return out


def _store(path, arrays):
    folder_ = os.path.dirname(path)
    tmp = None
    try:
        os.makedirs(folder_, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".", suffix=".tmp", dir=folder_)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, count=np.int64(len(arrays)), **{f"a{i}": a for i, a in enumerate(arrays)})
        os.replace(tmp, path)
        tmp = None
        _trim(folder_)
    except OSError:
        pass                    # a read-only folder or a full disk: the result is still returned
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _trim(folder_, limit=None):
    """Delete the least recently used entries until the folder holds at most 3/4 of ``limit``
    (``LIMIT_BYTES``), once it holds more than ``limit``."""
    limit = LIMIT_BYTES if limit is None else limit
    entries = []
    with os.scandir(folder_) as it:
        for e in it:
            if e.name.endswith(".npz"):
                try:
                    st = e.stat()
                except OSError:
                    continue
                entries.append((st.st_mtime, st.st_size, e.path))
    total = sum(s for _, s, _ in entries)
    if total <= limit:
        return
    for _, size, p in sorted(entries):
        if total <= 0.75 * limit:
            break
        try:
            os.unlink(p)
            total -= size
        except OSError:
            pass
