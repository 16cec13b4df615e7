"""Geometry from users' files and vertex lists (NumPy and meshio/imageio, no Taichi).

What ``[[bodies]]`` and ``[[colliders]]`` of ``shape``/``type`` mesh, polygon and image
are made of, and the exact inside tests and signed distances the seeding and the grid
colliders use:

* **mesh** (3D): a triangle mesh read with meshio (OBJ, STL, PLY, ...; quads and polygons
  are split into fans), placed by ``x' = R (s * x) + t``: per-axis ``scale`` s first, then
  ``rotate`` (degrees about the fixed x, then y, then z axis: ``R = Rz Ry Rx``), then
  ``translate`` t.  Inside is where the **generalized winding number** (Jacobson, Kavan and
  Sorkine-Hornung 2013) has ``|w| > 1/2``: ``w(p) = sum_f Omega_f(p) / 4 pi``, the solid
  angle of each triangle from the Van Oosterom and Strackee (1983) formula
  ``tan(Omega / 2) = a . (b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|)``
  (a, b, c: the corners relative to p).  For a closed mesh w is exactly 1 inside and 0
  outside (either orientation, hence ``|w|``); a small hole only blurs w near the hole.
* **polygon** (2D): a closed vertex loop (last vertex joined to the first), placed the same
  way (``rotate`` one angle, counter-clockwise).  Inside where the 2D winding number
  ``w(p) = sum_e angle_e(p) / 2 pi`` is non-zero (``|w| > 1/2``): exact, either orientation;
  for a simple polygon the same as even-odd.
* **image** (2D): a PNG (any format imageio reads) mask.  Pixel value = luminance
  (Rec. 709 weights of the RGB channels, scaled to [0, 1]); inside where value > ``threshold``
  (``invert``: where value <= threshold); pixels with alpha < 1/2 are outside either way.  The
  image covers ``[min, min + size]`` in metres (row 0 of the file at the top); a point is
  inside when the pixel it falls in is.

Evaluation cost is bounded: winding numbers are summed over chunks of point x element pairs
(``PAIR_CHUNK`` pairs at a time), and points in blocks that no element's bounding box touches
take the value of their block's centre (w is constant in a region the surface does not enter,
exactly so for a closed surface), so a body costs about (its surface cells x ppc + its cells)
x triangles pair evaluations.  A watertight mesh (closed, consistently oriented: w is an
integer off the surface) takes the fast winding number instead (``WindingTree``, Barill et al.
2018: distant clusters of triangles as dipoles), rounded to its integer, any point it leaves
ambiguous summed exactly: the same inside test, in a fifth of the time or less for the shipped
meshes.  Signed distances for colliders are exact point-triangle
(point-segment) distances within a band of ``band`` cells of the surface (each element only
visits the nodes of its own dilated bounding box) and clamped to +-band beyond it; the sign
comes from the winding number.
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Optional, Tuple

import numpy as np

from taichi_apic import geometry_cache

PAIR_CHUNK = 1 << 15            # point x element pairs evaluated at once (cache-sized: ~30 ns a pair)
SDF_BAND = 4                    # cells: the collider SDF is exact within this distance of the surface
FAST_WINDING_BETA = 2.0         # a cluster farther than this x its radius counts as its dipole
FAST_WINDING_LEAF = 24          # triangles a leaf of the fast winding number's tree holds
FAST_WINDING_TRUST = 0.25       # a rounded fast value farther than this from its integer is summed exactly
FAST_WINDING_PAIRS = 1 << 21    # point x triangle pairs below which the exact sum is as quick
MESH_SUFFIXES = ".obj, .stl, .ply, .off, .vtk, .vtu (anything meshio reads)"


class GeometryError(ValueError):
    """A geometry file or vertex list that cannot be used: ``problem`` and ``allowed`` texts,
    which the loader puts into its one-line message (with the scene file and key)."""

    def __init__(self, problem: str, allowed: str = ""):
        self.problem = " ".join(str(problem).split())
        self.allowed = allowed
        super().__init__(self.problem)


# ---------------------------------------------------------------------------
# Reading files
# ---------------------------------------------------------------------------
def _stamp(path: str):
    st = os.stat(path)
    return (st.st_mtime_ns, st.st_size)


def read_mesh(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """(V (n, 3) float64, F (m, 3) int64) of a triangle mesh file; quads and polygons are
    split into triangle fans.  GeometryError for a file that does not parse or holds no
    triangles."""
    path = str(path)
    try:
        stamp = _stamp(path)
    except OSError as e:
        raise GeometryError(f"cannot read {path} ({e.strerror or e})")
    V, F = _read_mesh_cached(path, stamp)
    return V, F


@lru_cache(maxsize=16)
def _read_mesh_cached(path, stamp):
    import logging
    import warnings

    import meshio
    log = logging.getLogger("meshio")
    level = log.level
    log.setLevel(logging.ERROR)          # meshio logs what it skips (normals, ...) as warnings
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = meshio.read(path)
    except Exception as e:               # noqa: BLE001 - meshio raises many kinds; all mean "unreadable"
        text = " ".join(str(e).split()) or type(e).__name__
        raise GeometryError(f"cannot be read as a mesh ({type(e).__name__}: {text[:160]})",
                            f"a triangle mesh file: {MESH_SUFFIXES}")
    finally:
        log.setLevel(level)
    pts = np.asarray(m.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0 or pts.shape[1] not in (2, 3):
        raise GeometryError("cannot be read as a mesh (it holds no 2D or 3D points)",
                            f"a triangle mesh file: {MESH_SUFFIXES}")
    if pts.shape[1] == 2:
        pts = np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)
    tris = []
    for block in m.cells:
        data = np.asarray(block.data, dtype=np.int64)
        if data.ndim != 2 or data.shape[1] < 3 or block.type in ("line", "vertex", "tetra", "hexahedron",
                                                                 "wedge", "pyramid"):
            continue
        k = data.shape[1]
        for j in range(1, k - 1):                        # fan: (0, j, j + 1)
            tris.append(data[:, [0, j, j + 1]])
    if not tris:
        kinds = ", ".join(sorted({b.type for b in m.cells})) or "none"
        raise GeometryError(f"holds no triangles or polygons (cell types: {kinds})",
                            "a surface mesh of triangles, quads or polygons")
    F = np.concatenate(tris)
    if F.min() < 0 or F.max() >= len(pts):
        raise GeometryError("has faces that refer to missing vertices", "a valid mesh file")
    if not np.all(np.isfinite(pts)):
        raise GeometryError("has non-finite vertex coordinates", "a valid mesh file")
    pts.setflags(write=False)
    F.setflags(write=False)
    return pts, F


def read_mask(path: str, threshold: float = 0.5, invert: bool = False) -> np.ndarray:
    """(H, W) bool mask of an image, row 0 at the top (see the module docstring)."""
    path = str(path)
    try:
        stamp = _stamp(path)
    except OSError as e:
        raise GeometryError(f"cannot read {path} ({e.strerror or e})")
    return _read_mask_cached(path, stamp, float(threshold), bool(invert))


@lru_cache(maxsize=16)
def _read_mask_cached(path, stamp, threshold, invert):
    import warnings

    import imageio.v3 as iio
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # plugins tried on an unreadable file warn
            img = np.asarray(iio.imread(path))
    except Exception as e:               # noqa: BLE001 - imageio's plugins raise many kinds
        text = " ".join(str(e).split()) or type(e).__name__
        raise GeometryError(f"cannot be read as an image ({type(e).__name__}: {text[:160]})",
                            "a PNG (or any image imageio reads): white (or opaque) pixels inside")
    if img.ndim == 3 and img.shape[0] in (1,) and img.shape[-1] not in (1, 2, 3, 4):
        img = img[0]
    if img.ndim not in (2, 3) or img.size == 0:
        raise GeometryError(f"is not a 2D image (array shape {img.shape})", "a single-frame PNG")
    if img.dtype == bool:
        a = img.astype(np.float64)
    elif np.issubdtype(img.dtype, np.integer):
        a = img.astype(np.float64) / float(np.iinfo(img.dtype).max)
    else:
        a = img.astype(np.float64)
    alpha = None
    if a.ndim == 3:
        ch = a.shape[2]
        if ch in (2, 4):
            alpha = a[..., -1]
            a = a[..., :-1]
        if a.shape[2] >= 3:
            a = 0.2126 * a[..., 0] + 0.7152 * a[..., 1] + 0.0722 * a[..., 2]
        else:
            a = a[..., 0]
    mask = (a > threshold) != invert
    if alpha is not None:
        mask &= alpha >= 0.5
    mask.setflags(write=False)
    return mask


# ---------------------------------------------------------------------------
# Placement
# ---------------------------------------------------------------------------
def rotation_matrix(rotate, dim: int) -> np.ndarray:
    """2D: one angle (degrees, counter-clockwise).  3D: degrees about the fixed x, y and z
    axes, applied in that order: ``R = Rz @ Ry @ Rx``."""
    r = [math.radians(float(a)) for a in (rotate or (0.0,) * (1 if dim == 2 else 3))]
    if dim == 2:
        c, s = math.cos(r[0]), math.sin(r[0])
        return np.array([[c, -s], [s, c]])
    cx, sx = math.cos(r[0]), math.sin(r[0])
    cy, sy = math.cos(r[1]), math.sin(r[1])
    cz, sz = math.cos(r[2]), math.sin(r[2])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def place(V: np.ndarray, scale, rotate, translate) -> np.ndarray:
    """``R (s * V) + t`` (see ``rotation_matrix``)."""
    dim = V.shape[1]
    s = np.broadcast_to(np.asarray(scale if scale is not None else 1.0, float), (dim,))
    t = np.broadcast_to(np.asarray(translate if translate is not None else 0.0, float), (dim,))
    return (V * s) @ rotation_matrix(rotate, dim).T + t


# ---------------------------------------------------------------------------
# Shapes: one record per body or collider
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Shape:
    """A placed shape.  mesh: ``V`` (n, 3), ``E`` (m, 3) triangles; polygon: ``V`` (n, 2),
    ``E`` (n, 2) segments of the closed loop; image: ``mask`` (H, W) over ``[lo_img, hi_img]``."""
    kind: str
    dim: int
    V: Optional[np.ndarray] = None
    E: Optional[np.ndarray] = None
    mask: Optional[np.ndarray] = None
    lo_img: Optional[np.ndarray] = None
    hi_img: Optional[np.ndarray] = None

    # -- measures -------------------------------------------------------------------------
    @property
    def bounds(self) -> Tuple[np.ndarray, np.ndarray]:
        """Lower and upper corner of the shape (for an image: of its inside pixels)."""
        if self.kind == "image":
            rows, cols = np.nonzero(self.mask)
            if len(rows) == 0:
                return self.lo_img.copy(), self.lo_img.copy()
            H, W = self.mask.shape
            px = (self.hi_img - self.lo_img) / np.array([W, H])
            lo = self.lo_img + np.array([cols.min(), H - 1 - rows.max()]) * px
            hi = self.lo_img + np.array([cols.max() + 1, H - rows.min()]) * px
            return lo, hi
        used = self.V[np.unique(self.E)]
        return used.min(axis=0), used.max(axis=0)

    @property
    def volume(self) -> float:
        """Enclosed volume (area in 2D), by the divergence theorem: mesh ``|sum a.(b x c)| / 6``,
        polygon ``|sum a x b| / 2`` (shoelace); image: inside pixels x pixel area."""
        if self.kind == "image":
            H, W = self.mask.shape
            return float(np.count_nonzero(self.mask)) * float(np.prod((self.hi_img - self.lo_img) / [W, H]))
        if self.kind == "mesh":
            a, b, c = (self.V[self.E[:, k]] for k in range(3))
            return abs(float(np.einsum("ij,ij->", a, np.cross(b, c)))) / 6.0
        a, b = self.V[self.E[:, 0]], self.V[self.E[:, 1]]
        return abs(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))) / 2.0

    @property
    def centroid(self) -> np.ndarray:
        """Centre of the enclosed volume (the same divergence-theorem sums)."""
        if self.kind == "image":
            rows, cols = np.nonzero(self.mask)
            H, W = self.mask.shape
            px = (self.hi_img - self.lo_img) / np.array([W, H])
            if len(rows) == 0:
                return self.lo_img.copy()
            return self.lo_img + np.array([cols.mean() + 0.5, H - rows.mean() - 0.5]) * px
        if self.kind == "mesh":
            a, b, c = (self.V[self.E[:, k]] for k in range(3))
            v6 = np.einsum("ij,ij->i", a, np.cross(b, c))          # 6 x signed tetra volumes (with 0)
            tot = v6.sum()
            if tot == 0:
                return 0.5 * sum(self.bounds)
            return ((a + b + c) * v6[:, None]).sum(axis=0) / (4.0 * tot)
        a, b = self.V[self.E[:, 0]], self.V[self.E[:, 1]]
        cr = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        tot = cr.sum()
        if tot == 0:
            return 0.5 * sum(self.bounds)
        return ((a + b) * cr[:, None]).sum(axis=0) / (3.0 * tot)

    @property
    def boundary_edges(self) -> int:
        """Edges of a mesh used by exactly one triangle (0 for a closed mesh; 0 for polygons
        and images, which are closed by construction)."""
        if self.kind != "mesh":
            return 0
        e = np.sort(np.concatenate([self.E[:, [0, 1]], self.E[:, [1, 2]], self.E[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        return int(np.count_nonzero(counts == 1))

    @cached_property
    def watertight(self) -> bool:
        """A mesh whose every directed edge (a, b) is met once, and (b, a) once: closed and
        consistently oriented, so its winding number is an integer off the surface."""
        if self.kind != "mesh" or len(self.E) == 0:
            return False
        d = np.concatenate([self.E[:, [0, 1]], self.E[:, [1, 2]], self.E[:, [2, 0]]])
        if np.any(d[:, 0] == d[:, 1]):
            return False
        n = int(self.V.shape[0])
        fwd = np.sort(d[:, 0].astype(np.int64) * n + d[:, 1])
        rev = np.sort(d[:, 1].astype(np.int64) * n + d[:, 0])
        return bool(np.all(fwd[1:] != fwd[:-1]) and np.array_equal(fwd, rev))

    def winding_at(self, P: np.ndarray) -> np.ndarray:
        """The winding number at points ``P`` (mesh or polygon): exact sums, or for a watertight
        mesh the fast winding number (``WindingTree``) rounded to the integer it approximates,
        each point it leaves ambiguous summed exactly."""
        P = np.asarray(P, np.float64)
        if self.kind != "mesh":
            return winding_number_2d(self.V, self.E, P)
        if len(P) * len(self.E) < FAST_WINDING_PAIRS or not self.watertight:
            return winding_number_3d(self.V, self.E, P)
        w = self._winding_tree.winding(P)
        r = np.round(w)
        unsure = np.abs(w - r) > FAST_WINDING_TRUST
        if unsure.any():
            r[unsure] = winding_number_3d(self.V, self.E, P[unsure])
        return r

    # -- inside test and distance --------------------------------------------------------
    def inside(self, P: np.ndarray, block: Optional[float] = None) -> np.ndarray:
        """Bool per point of ``P`` (n, dim): inside the shape (module docstring).  ``block``:
        the edge of the blocks whose points share one evaluation when no element comes near
        (None: every point is evaluated)."""
        P = np.asarray(P, np.float64)
        if self.kind == "image":
            H, W = self.mask.shape
            u = (P - self.lo_img) / (self.hi_img - self.lo_img)
            col = np.floor(u[:, 0] * W).astype(np.int64)
            row = H - 1 - np.floor(u[:, 1] * H).astype(np.int64)
            ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
            out = np.zeros(len(P), bool)
            out[ok] = self.mask[row[ok], col[ok]]
            return out

        (bits,) = geometry_cache.memo("inside", (self.kind, self.V, self.E, P, block), len(P) * len(self.E),
                                      lambda: (np.packbits(np.abs(self.winding(P, block)) > 0.5),))
        return np.unpackbits(bits, count=len(P)).astype(bool)

    def winding(self, P: np.ndarray, block: Optional[float] = None) -> np.ndarray:
        """The (generalized) winding number at each point; with ``block``, points in blocks that
        no element's bounding box touches take their block centre's value."""
        P = np.asarray(P, np.float64)
        fn = self.winding_at
        if block is None or len(P) == 0:
            return fn(P)
        lo = P.min(axis=0)
        key = np.floor((P - lo) / block).astype(np.int64)
        nb = key.max(axis=0) + 1
        touched = np.zeros(tuple(nb), bool)
        elo, ehi = self._element_boxes()
        eps = 1e-9 * block
        i0 = np.clip(np.floor((elo - eps - lo) / block).astype(np.int64), 0, nb - 1)
        i1 = np.floor((ehi + eps - lo) / block).astype(np.int64)
        keep = np.all(i1 >= 0, axis=1) & np.all(i0 <= nb - 1, axis=1)
        i1 = np.clip(i1, 0, nb - 1)
        for a, b in zip(i0[keep], i1[keep]):
            touched[tuple(slice(x, y + 1) for x, y in zip(a, b))] = True
        flat = np.ravel_multi_index(key.T, tuple(nb))
        near = touched.reshape(-1)[flat]
        w = np.empty(len(P))
        if near.any():
            w[near] = fn(P[near])
        far = ~near
        if far.any():
            blocks, inv = np.unique(flat[far], return_inverse=True)
            centres = lo + (np.stack(np.unravel_index(blocks, tuple(nb)), axis=1) + 0.5) * block
            w[far] = fn(centres)[inv]
        return w

    def _element_boxes(self):
        X = self.V[self.E]                                  # (m, k, dim)
        return X.min(axis=1), X.max(axis=1)

    def distance_pairs(self, P: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Unsigned distance from each point P[i] to element e[i]."""
        if self.kind == "mesh":
            a, b, c = (self.V[self.E[e, k]] for k in range(3))
            return point_triangle_distance(P, a, b, c)
        return point_segment_distance(P, self.V[self.E[e, 0]], self.V[self.E[e, 1]])

    # what is built once per shape and kept on it (``cached_property`` writes the instance's
    # dict, which a frozen dataclass allows; equality reads only the fields)
    @cached_property
    def _winding_tree(self) -> "WindingTree":
        return WindingTree(self.V, self.E)

    @cached_property
    def _element_bounds(self):
        """Per element: its vertices' mean c, the radius R of the ball about c holding it, its
        unit normal n (zero for a degenerate element) and each vertex's offset n . X_k."""
        X = self.V[self.E]                              # (m, k, dim)
        c = X.mean(axis=1)
        R = np.sqrt(((X - c[:, None, :]) ** 2).sum(axis=2).max(axis=1))
        if self.kind == "mesh":
            n = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
        else:
            t = X[:, 1] - X[:, 0]
            n = np.stack([-t[:, 1], t[:, 0]], axis=1)
        ln = np.sqrt((n * n).sum(axis=1))
        n = n / np.where(ln > 0, ln, 1.0)[:, None]      # (a zero normal bounds nothing)
        return c, R, n, np.einsum("mkd,md->mk", X, n)

    def surely_beyond(self, P: np.ndarray, e: np.ndarray, h: float) -> np.ndarray:
        """Pairs (P[i], element e[i]) whose distance is at least ``h`` by two lower bounds, each
        with a margin of ``1e-9`` of itself over the rounding of the exact distance: the distance
        to the element's bounding ball (about its vertices' mean), and along the element's unit
        normal (a triangle's; a segment's in 2D) the nearest vertex's offset when every vertex is
        on one side of the point (the element lies in their convex hull; a degenerate element's
        normal may point anywhere, and the bound still holds)."""
        c, R, n, dk = self._element_bounds
        slack = 1.0 + 1e-9
        q = P - c[e]
        beyond = np.einsum("ij,ij->i", q, q) >= ((R[e] + h) * slack) ** 2
        sk = np.einsum("ij,ij->i", P, n[e])[:, None] - dk[e]      # each vertex's offset along n
        side = np.abs(sk).min(axis=1)
        one_side = np.all(sk > 0, axis=1) | np.all(sk < 0, axis=1)
        beyond |= one_side & (side >= h * slack)
        return beyond


def polygon_shape(vertices, scale=None, rotate=None, translate=None) -> Shape:
    V = place(np.asarray(vertices, np.float64), scale, rotate, translate)
    n = len(V)
    E = np.stack([np.arange(n), (np.arange(n) + 1) % n], axis=1)
    return Shape("polygon", 2, V=V, E=E)


def mesh_shape(path, scale=None, rotate=None, translate=None) -> Shape:
    V, F = read_mesh(path)
    return Shape("mesh", 3, V=place(V, scale, rotate, translate), E=np.asarray(F))


def image_shape(path, lo, size, threshold=0.5, invert=False) -> Shape:
    mask = read_mask(path, threshold, invert)
    lo = np.asarray(lo, np.float64)
    return Shape("image", 2, mask=mask, lo_img=lo, hi_img=lo + np.asarray(size, np.float64))


def shape_of(spec) -> Shape:
    """The placed shape of a body or collider record (``scene.schema.Body`` / ``Collider``)
    of shape (type) mesh, polygon or image; cached while the file is unchanged."""
    kind = getattr(spec, "shape", None) or spec.type
    stamp = _stamp(spec.file) if kind in ("mesh", "image") else None
    return _shape_cached(kind, spec.file if kind in ("mesh", "image") else None, stamp,
                         _freeze(getattr(spec, "vertices", None)), _freeze(getattr(spec, "scale", None)),
                         _freeze(getattr(spec, "rotate", None)), _freeze(getattr(spec, "translate", None)),
                         _freeze(getattr(spec, "min", None)), _freeze(getattr(spec, "size", None)),
                         getattr(spec, "threshold", 0.5), getattr(spec, "invert", False))


def _freeze(v):
    if v is None:
        return None
    if isinstance(v, (list, tuple, np.ndarray)):
        return tuple(_freeze(x) for x in v)
    return float(v)


@lru_cache(maxsize=32)
def _shape_cached(kind, file, stamp, vertices, scale, rotate, translate, lo, size, threshold, invert):
    if kind == "mesh":
        return mesh_shape(file, scale, rotate, translate)
    if kind == "polygon":
        return polygon_shape(vertices, scale, rotate, translate)
    return image_shape(file, lo, size, threshold, invert)


# ---------------------------------------------------------------------------
# Warnings (once per file and problem in a process)
# ---------------------------------------------------------------------------
_warned = set()


def warn_once(key, message: str, stream=None) -> bool:
    """Print ``message`` (one line) on stderr the first time ``key`` is seen; True if printed."""
    if key in _warned:
        return False
    _warned.add(key)
    print(message, file=stream or sys.stderr)
    return True


# ---------------------------------------------------------------------------
# Winding numbers and distances (vectorised, chunked)
# ---------------------------------------------------------------------------
def _angle_sum(P, o, W, m, angles) -> np.ndarray:
    """The winding numbers' shared loop: for points ``P`` in chunks of about ``PAIR_CHUNK``
    point x element pairs, ``angles(G, pp)`` over the ``m`` elements, with ``G = (p - o) @ W``
    (the per-element vectors' products) and ``pp = |p - o|^2`` (a column), summed per point,
    over 2 pi."""
    out = np.zeros(len(P))
    step = max(1, PAIR_CHUNK // max(m, 1))
    for s in range(0, len(P), step):
        p = P[s:s + step] - o
        pp = np.einsum("ij,ij->i", p, p)[:, None]
        out[s:s + step] = angles(p @ W, pp).sum(axis=1)
    return out / (2.0 * np.pi)


def winding_number_3d(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Generalized winding number of the triangles ``F`` over vertices ``V`` at points ``P``:
    ``sum_f Omega_f / 4 pi`` with Van Oosterom and Strackee's solid angle (module docstring).

    With a = A - p etc., every term is a matrix product of the points with per-triangle
    vectors: ``a . (b x c) = A . (B x C) - p . n`` (n = (B - A) x (C - A)), ``a . b = A . B -
    p . (A + B) + |p|^2`` and ``|a|^2 = |A|^2 - 2 p . A + |p|^2`` (coordinates taken about the
    mesh's centre, to keep the cancellation small)."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    o = 0.5 * (V.min(axis=0) + V.max(axis=0))
    A, B, C = (np.ascontiguousarray(V[F[:, k]] - o, dtype=np.float64) for k in range(3))
    n = np.cross(B - A, C - A)
    D = np.einsum("ij,ij->i", A, np.cross(B, C))
    AA, BB, CC = (np.einsum("ij,ij->i", X, X) for X in (A, B, C))
    AB, BC, CA = np.einsum("ij,ij->i", A, B), np.einsum("ij,ij->i", B, C), np.einsum("ij,ij->i", C, A)
    W = np.concatenate([A, B, C, n], axis=0).T            # (3, 4m): one product per chunk
    m = len(F)

    def half_angles(G, pp):
        pA, pB, pC, pn = G[:, :m], G[:, m:2 * m], G[:, 2 * m:3 * m], G[:, 3 * m:]
        la = np.sqrt(np.maximum(AA - 2 * pA + pp, 0.0))
        lb = np.sqrt(np.maximum(BB - 2 * pB + pp, 0.0))
        lc = np.sqrt(np.maximum(CC - 2 * pC + pp, 0.0))
        det = D - pn
        div = la * lb * lc + (AB - pA - pB + pp) * lc + (BC - pB - pC + pp) * la + (CA - pC - pA + pp) * lb
        return np.arctan2(det, div)
    return _angle_sum(P, o, W, m, half_angles)          # Omega = 2 atan2(det, div); w = sum Omega / (4 pi)


class WindingTree:
    """The fast winding number of Barill, Dickson, Schmidt, Levin and Jacobson (2018): the
    triangles in a tree of clusters (median splits of their centroids on the longest axis,
    ``FAST_WINDING_LEAF`` triangles a leaf), each cluster with its area vector N = sum of its
    triangles' n A and their area-weighted centre c.  Seen from a point farther than
    ``FAST_WINDING_BETA`` times the cluster's radius, the cluster counts as its dipole,
    N . (c - p) / (4 pi |c - p|^3); nearer, its children, and a leaf's triangles exactly.  The
    first-order far field errs by up to about a tenth (measured on the shipped meshes at
    beta 2, near their surfaces), so ``Shape.winding_at`` uses it only where the exact value is
    an integer (a watertight mesh) and rounds it, summing exactly any point it leaves within
    ``FAST_WINDING_TRUST`` of a half."""

    def __init__(self, V: np.ndarray, F: np.ndarray, leaf: int = 0):
        self.V, self.F = np.asarray(V, np.float64), np.asarray(F)
        leaf = leaf or FAST_WINDING_LEAF
        A, B, C = (self.V[self.F[:, k]] for k in range(3))
        an = 0.5 * np.cross(B - A, C - A)               # n A per triangle
        area = np.linalg.norm(an, axis=1)
        cen = (A + B + C) / 3.0
        self.N, self.c, self.r, self.tris, self.kids = [], [], [], [], []

        def build(t):
            k = len(self.N)
            w = area[t].sum()
            c = (cen[t] * area[t, None]).sum(axis=0) / w if w > 0 else cen[t].mean(axis=0)
            self.N.append(an[t].sum(axis=0))
            self.c.append(c)
            self.r.append(float(np.sqrt(((self.V[self.F[t]].reshape(-1, 3) - c) ** 2).sum(axis=1).max())))
            self.tris.append(t if len(t) <= leaf else None)
            self.kids.append(())
            if len(t) > leaf:
                axis = int(np.argmax(cen[t].max(axis=0) - cen[t].min(axis=0)))
                o = t[np.argsort(cen[t, axis], kind="stable")]
                self.kids[k] = (build(o[:len(o) // 2]), build(o[len(o) // 2:]))
            return k
        build(np.arange(len(self.F)))

    def winding(self, P: np.ndarray, beta: float = 0.0) -> np.ndarray:
        """The approximate winding number at each point of ``P`` (n, 3)."""
        beta = beta or FAST_WINDING_BETA
        P = np.asarray(P, np.float64).reshape(-1, 3)
        out = np.zeros(len(P))
        todo = [(0, np.arange(len(P)))]
        while todo:
            k, idx = todo.pop()
            d = self.c[k] - P[idx]
            dist = np.sqrt(np.einsum("ij,ij->i", d, d))
            far = dist > beta * self.r[k]
            if far.any():
                out[idx[far]] += (d[far] @ self.N[k]) / (4.0 * np.pi * dist[far] ** 3)
            near = idx[~far]
            if len(near) == 0:
                continue
            if self.tris[k] is not None:
                out[near] += winding_number_3d(self.V, self.F[self.tris[k]], P[near])
            else:
                todo.extend((c, near) for c in self.kids[k])
        return out


def winding_number_2d(V: np.ndarray, E: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Winding number of the segments ``E`` (closed loops) at points ``P``: the angles each
    segment subtends, ``atan2(a x b, a . b)`` with a = A - p, b = B - p, summed, over 2 pi
    (``a x b = A x B + p x (A - B)``, ``a . b = A . B - p . (A + B) + |p|^2``)."""
    P = np.asarray(P, np.float64).reshape(-1, 2)
    o = 0.5 * (V.min(axis=0) + V.max(axis=0))
    A, B = V[E[:, 0]] - o, V[E[:, 1]] - o
    AxB = A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]
    AdB = np.einsum("ij,ij->i", A, B)
    d = A - B
    W = np.concatenate([np.stack([d[:, 1], -d[:, 0]], 1), A + B], axis=0).T      # (2, 2m)
    m = len(E)
    return _angle_sum(P, o, W, m, lambda G, pp: np.arctan2(AxB + G[:, :m], AdB - G[:, m:] + pp))


def point_segment_distance(P, A, B) -> np.ndarray:
    """|P - closest point of segment AB| for matching rows."""
    ab = B - A
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", P - A, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    q = A + t[:, None] * ab
    return np.sqrt(np.einsum("ij,ij->i", P - q, P - q))


def point_triangle_distance(P, A, B, C) -> np.ndarray:
    """|P - closest point of triangle ABC| for matching rows: the distance to the plane where
    P projects inside the triangle, else to the nearest of its three edges."""
    ab, bc, ca = B - A, C - B, A - C
    n = np.cross(ab, C - A)
    nn = np.einsum("ij,ij->i", n, n)
    s1 = np.einsum("ij,ij->i", np.cross(ab, P - A), n)
    s2 = np.einsum("ij,ij->i", np.cross(bc, P - B), n)
    s3 = np.einsum("ij,ij->i", np.cross(ca, P - C), n)
    inside = (s1 >= 0) & (s2 >= 0) & (s3 >= 0) & (nn > 0)
    d = np.minimum(np.minimum(point_segment_distance(P, A, B), point_segment_distance(P, B, C)),
                   point_segment_distance(P, C, A))
    if inside.any():
        dp = np.abs(np.einsum("ij,ij->i", P[inside] - A[inside], n[inside])) / np.sqrt(nn[inside])
        d[inside] = np.minimum(d[inside], dp)
    return d


# ---------------------------------------------------------------------------
# Seeding and signed distance on the grid
# ---------------------------------------------------------------------------
def _box_pairs(i0: np.ndarray, i1: np.ndarray):
    """For index boxes [i0[e], i1[e]] (inclusive, (m, dim)): the (element, index) pairs of every
    box, as (e (n,), idx (n, dim))."""
    ext = np.maximum(i1 - i0 + 1, 0)
    count = np.prod(ext, axis=1)
    e = np.repeat(np.arange(len(i0)), count)
    if len(e) == 0:
        return e, np.zeros((0, i0.shape[1]), np.int64)
    start = np.cumsum(count) - count
    k = np.arange(len(e)) - np.repeat(start, count)
    idx = np.empty((len(e), i0.shape[1]), np.int64)
    ex = ext[e]
    for a in range(i0.shape[1] - 1, -1, -1):
        idx[:, a] = i0[e, a] + k % ex[:, a]
        k = k // ex[:, a]
    return e, idx


def signed_distance_nodes(shape: Shape, cells, dx: float, band: int = SDF_BAND):
    """(phi, grad): the signed distance (negative inside) of ``shape`` at the grid nodes
    ``i dx``, i = 0..cells on each axis (shape ``cells + 1``), exact within ``band`` cells of
    the surface and +-band dx beyond, and its gradient by central differences (one-sided on
    the domain's faces): what a grid collider samples (``boundary.GridSDFCollider``).
    ``band`` must exceed sqrt(dim) (the sign of the nodes beyond it is shared by blocks)."""
    dim = shape.dim
    nodes = tuple(int(c) + 1 for c in cells)
    if shape.kind == "image":
        raise GeometryError("an image is not a collider shape", "type = \"polygon\" in 2D")
    # kept on disk (geometry_cache): the same shape on the same grid reads its phi back
    (phi,) = geometry_cache.memo("sdf", (shape.kind, shape.V, shape.E, nodes, float(dx), int(band)),
                                 int(np.prod(nodes)) * len(shape.E),
                                 lambda: (_signed_distance(shape, nodes, dx, band),))
    grad = np.stack(np.gradient(phi, dx), axis=-1) if dim > 1 else None
    return phi, grad


def _signed_distance(shape: Shape, nodes, dx: float, band: int) -> np.ndarray:
    """``signed_distance_nodes``'s phi on the ``nodes`` (cells + 1 per axis)."""
    dim = shape.dim
    h = band * dx
    dist = np.full(int(np.prod(nodes)), h)
    elo, ehi = shape._element_boxes()
    i0 = np.clip(np.ceil((elo - h) / dx).astype(np.int64), 0, np.array(nodes) - 1)
    i1 = np.clip(np.floor((ehi + h) / dx).astype(np.int64), 0, np.array(nodes) - 1)
    keep = np.all(np.floor((ehi + h) / dx) >= 0, axis=1) & np.all(np.ceil((elo - h) / dx) <= np.array(nodes) - 1,
                                                                  axis=1)
    elems = np.nonzero(keep)[0]
    # elements in batches, so the pair list stays bounded
    ext = np.prod(np.maximum(i1[elems] - i0[elems] + 1, 0), axis=1)
    s = 0
    while s < len(elems):
        csum = np.cumsum(ext[s:])
        t = s + max(1, int(np.searchsorted(csum, 4 * PAIR_CHUNK, side="right")))
        batch = elems[s:t]
        e, idx = _box_pairs(i0[batch], i1[batch])
        if len(e):
            # a pair surely h or more apart leaves its node's h as it is: only the rest is measured
            near = ~shape.surely_beyond(idx * dx, batch[e], h)
            e, idx = e[near], idx[near]
            d = shape.distance_pairs(idx * dx, batch[e])
            np.minimum.at(dist, np.ravel_multi_index(idx.T, nodes), d)
        s = t
    # the sign: the winding number at every node within the band; a node beyond it has no
    # surface within band dx, so it shares the value at the middle node of its 3^dim block
    # (at most sqrt(dim) dx < band dx away, on a straight line inside that free ball)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in nodes], indexing="ij"), -1).reshape(-1, dim)
    w = np.empty(len(idx))
    near = dist < h
    w[near] = shape.winding_at(idx[near] * dx)
    if (~near).any():
        blocks, inv = np.unique(idx[~near] // 3, axis=0, return_inverse=True)
        w[~near] = shape.winding_at((blocks * 3 + 1) * dx)[inv.reshape(-1)]
    return np.where(np.abs(w) > 0.5, -dist, dist).reshape(nodes)
