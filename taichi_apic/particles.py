"""The particles a solver carries, in one place.

``ParticleState`` holds x, v, C, m and material for every solver, and F, J, J_p and
grad v only when the plan asks for them (solids, MPM water, snow, RPIC with viscous
water).  Fields are allocated to a ``capacity``; with emitters or sinks (``dynamic``)
the live particles are the first ``n_active`` (a Taichi scalar), otherwise all of them.

Everything that walks the particles reads this record instead of probing a solver:
``P`` (dim x modes) only for PolyPIC.
``fields()`` names every per-particle field that exists (what checkpoints store, the
binned P2G's sort permutes and the guard scans), ``live()`` bounds every particle loop,
``arrays()`` is what renderers and exporters get, and ``fresh(p)`` gives an emitted
particle an undeformed state.
"""

from typing import Dict

import numpy as np
import taichi as ti

from taichi_apic.hostio import FieldPack

CORE = ("x", "v", "C", "m", "material")
OPTIONAL = ("F", "J", "Jp", "grad_v", "P")   # deformation gradient, water's J, snow's J_p, full grad v,
                                             # PolyPIC's higher-mode coefficients


@ti.data_oriented
class ParticleState:
    def __init__(self, dim: int, real, capacity: int, *, F=False, J=False, Jp=False, grad_v=False,
                 poly=0, dynamic=False):
        self.dim = dim
        self.real = real
        self.n = n = int(capacity)
        self.x = ti.Vector.field(dim, real, n)
        self.v = ti.Vector.field(dim, real, n)
        self.C = ti.Matrix.field(dim, dim, real, n)
        self.m = ti.field(real, n)
        self.material = ti.field(ti.i32, n)
        self.F = ti.Matrix.field(dim, dim, real, n) if F else None
        self.J = ti.field(real, n) if J else None
        self.Jp = ti.field(real, n) if Jp else None
        self.grad_v = ti.Matrix.field(dim, dim, real, n) if grad_v else None
        self.n_poly = int(poly)
        self.P = ti.Matrix.field(dim, self.n_poly, real, n) if self.n_poly else None
        self.dynamic = bool(dynamic)
        self.n_active = ti.field(ti.i32, ()) if dynamic else None
        # plain bools for ti.static (Taichi's frontend takes no ``is not`` in a kernel)
        self.with_F, self.with_J, self.with_Jp, self.with_grad_v = bool(F), bool(J), bool(Jp), bool(grad_v)
        self._all = list(self.fields().values())
        # host transfers in one kernel each way (Taichi's per-field copies compile one kernel a field)
        self._state_host = FieldPack(self.state_fields())
        shown = {k: getattr(self, k) for k in ("x", "v", "material")}
        if dynamic:
            shown["n_active"] = self.n_active
        self._shown_host = FieldPack(shown)

    # ---------------------------------------------------------------- what exists
    def has(self, name: str) -> bool:
        return getattr(self, name, None) is not None

    def fields(self) -> Dict[str, object]:
        """name -> per-particle field, for every field this state has (fixed order)."""
        return {k: getattr(self, k) for k in CORE + OPTIONAL if getattr(self, k) is not None}

    def state_fields(self) -> Dict[str, object]:
        """What a checkpoint keeps of the particles: every field, and the live count."""
        out = self.fields()
        if self.dynamic:
            out["n_active"] = self.n_active
        return out

    # ---------------------------------------------------------------- counts
    @ti.func
    def live(self):
        """The number of live particles: the whole field, or n_active with emitters / sinks."""
        n = self.n
        if ti.static(self.dynamic):
            n = self.n_active[None]
        return n

    def count(self) -> int:
        """Live particles now (host)."""
        return int(self.n_active[None]) if self.dynamic else self.n

    # ---------------------------------------------------------------- in and out
    def load(self, seeded, lo, hi):
        """Seeded particles into the fields (x clamped into [lo, hi] per axis, the rest of the
        capacity zero), C = 0, F = I, J = J_p = 1."""
        f = self.x.dtype
        npf = np.float64 if f == ti.f64 else np.float32
        n0, n = len(seeded.x), self.n
        if n0 > n:
            raise ValueError(f"{n0} seeded particles do not fit a capacity of {n}")

        def pad(a, dtype):
            a = np.asarray(a).astype(dtype)
            if n == n0:
                return a
            out = np.zeros((n,) + a.shape[1:], dtype)
            out[:n0] = a
            return out
        x = np.clip(np.asarray(seeded.x, np.float64), lo, np.asarray(hi, np.float64))
        d = self.dim
        arrays = {"x": pad(x, npf), "v": pad(seeded.v, npf), "m": pad(seeded.mass, npf),
                  "material": pad(seeded.material, np.int32), "C": np.zeros((n, d, d), npf)}
        if self.grad_v is not None:
            arrays["grad_v"] = np.zeros((n, d, d), npf)
        if self.P is not None:
            arrays["P"] = np.zeros((n, d, self.n_poly), npf)
        if self.F is not None:
            arrays["F"] = np.broadcast_to(np.eye(d, dtype=npf), (n, d, d))
        if self.J is not None:
            arrays["J"] = np.ones(n, npf)
        if self.Jp is not None:
            arrays["Jp"] = np.ones(n, npf)
        if self.dynamic:
            arrays["n_active"] = np.array(n0, np.int32)
        self._state_host.from_numpy(arrays)

    def arrays(self) -> Dict[str, np.ndarray]:
        """The live particles' x, v and material (what renderers and exporters read)."""
        a = self._shown_host.to_numpy()
        n = int(a.pop("n_active")) if self.dynamic else self.n
        return {k: v[:n] for k, v in a.items()}

    def copy_from(self, other: "ParticleState"):
        """Take the state of another solver's particles (same scene): every field both have.
        RPIC keeps the full velocity gradient apart from its skew C; going to or from it,
        the full gradient is carried over (C of the other schemes is the full gradient)."""
        for k, f in self.state_fields().items():
            g = getattr(other, k, None)
            if g is not None and (k != "P" or other.n_poly == self.n_poly):
                f.copy_from(g)
        if self.grad_v is None and other.grad_v is not None:
            self.C.copy_from(other.grad_v)
        if self.grad_v is not None and other.grad_v is None:
            self.grad_v.copy_from(other.C)

    # ---------------------------------------------------------------- in kernels
    @ti.func
    def fresh(self, p, x, v, m, material):
        """Particle p becomes a new, undeformed particle (emitters)."""
        self.x[p] = x
        self.v[p] = v
        self.C[p] = ti.Matrix.zero(self.real, self.dim, self.dim)
        self.m[p] = m
        self.material[p] = material
        if ti.static(self.with_F):
            self.F[p] = ti.Matrix.identity(self.real, self.dim)
        if ti.static(self.with_J):
            self.J[p] = 1.0
        if ti.static(self.with_Jp):
            self.Jp[p] = 1.0
        if ti.static(self.with_grad_v):
            self.grad_v[p] = ti.Matrix.zero(self.real, self.dim, self.dim)
        if ti.static(self.n_poly > 0):
            self.P[p] = ti.Matrix.zero(self.real, self.dim, self.n_poly)

    @ti.func
    def deformation(self, p):
        """(F, J, J_p, grad v) of particle p, what a material's stress reads: identity and ones
        where this state has none, and the full velocity gradient (``grad_v`` where RPIC keeps
        it apart from its skew C, else C)."""
        F = ti.Matrix.identity(self.real, self.dim)
        J = ti.cast(1.0, self.real)
        Jp = ti.cast(1.0, self.real)
        if ti.static(self.with_F):
            F = self.F[p]
        if ti.static(self.with_J):
            J = self.J[p]
        if ti.static(self.with_Jp):
            Jp = self.Jp[p]
        grad_v = self.C[p]
        if ti.static(self.with_grad_v):
            grad_v = self.grad_v[p]
        return F, J, Jp, grad_v

    @ti.func
    def modes(self, p):
        """PolyPIC's higher-mode coefficients of particle p (a 1 x 1 zero without PolyPIC)."""
        if ti.static(self.n_poly > 0):
            return self.P[p]
        else:
            return ti.Matrix.zero(self.real, self.dim, 1)

    @ti.func
    def move(self, p, j):
        """Copy particle p to slot j (sinks' compaction), every field."""
        for k in ti.static(range(len(self._all))):
            self._all[k][j] = self._all[k][p]
