"""Per-frame diagnostics, reduced on the device in float64.

Angular momentum includes the APIC affine spin term (Jiang et al. 2015): with
B_p = C_p D_p the particle carries, besides x_p x m_p v_p,

    2D:  L_p += m_p (B_yx - B_xy)
    3D:  L_p += m_p (B_zy - B_yz, B_xz - B_zx, B_yx - B_xy)

which only exists for schemes whose particles carry C (APIC, RPIC); with it,
P2G/G2P round trips conserve total angular momentum to round-off.

D_p is per channel: row a of B_p is (D_ap c_ap)^T with the inertia tensor
D_ap = sum_i w_aip (x_ai - x_p)(x_ai - x_p)^T of component a's samples.  For
quadratic and cubic B-splines every D_ap is dx^2/4 I or dx^2/3 I, so B_p = C_p D;
linear weights (the MAC fluid's order 1) have D_ap = diag(f_d (1 - f_d)) dx^2,
f the particle's fractional offset from channel a's samples, computed here.

``affine_kinetic_energy`` is the energy of the affine part of the particles'
velocity field, 1/2 sum_p m_p sum_a c_ap . D_ap c_ap = 1/2 sum_p m_p tr(C_p D_p C_p^T)
(what P2G puts on the grid beyond 1/2 m_p |v_p|^2: the cross term vanishes because
sum_i w_ip (x_i - x_p) = 0); 0 for PIC and FLIP, whose particles carry no C.  PolyPIC's
higher modes add 1/2 m_p sum_a sum_r |s_r|_a^2 (P_ap^r)^2, their weighted norms on each
channel's stencil (``Transfer.poly_energy``): the modes are orthogonal, so the particle's
whole polynomial velocity field carries kinetic_energy + affine_kinetic_energy.
"""

import math

import taichi as ti

from taichi_apic.hostio import FieldPack
from taichi_apic.stencil import BSpline

COLUMNS = ["frame", "time", "dt", "substeps", "mass", "momentum_x", "momentum_y", "momentum_z",
           "angular_momentum", "kinetic_energy", "affine_kinetic_energy", "elastic_energy", "potential_energy",
           "max_speed", "cfl", "nonfinite", "wall_s",
           # fluid solver only (empty for MPM): the last pressure solve of the frame
           "pressure_iters", "pressure_residual", "pressure_seconds", "max_divergence",
           # live particles; emitted, removed (sinks) and not emitted (capacity full) since frame 0
           "n_particles", "emitted", "removed", "not_emitted"]
FLUID_COLUMNS = ("pressure_iters", "pressure_residual", "pressure_seconds", "max_divergence")
COUNT_COLUMNS = ("n_particles", "emitted", "removed", "not_emitted")


@ti.data_oriented
class Diagnostics:
    """Reductions over a solver's particles (``state``), its transfer's affine flag and D,
    and its elastic-energy hook where it has one (``has_elastic_energy``).  A solver without
    a grid transfer (``transfer = None``) carries no affine terms."""

    def __init__(self, solver):
        self.s = solver
        self.state = solver.state
        self.dim = solver.dim
        tr = solver.transfer
        self.affine = tr is not None and tr.affine
        self.tr = tr
        self.poly = tr is not None and tr.poly
        self.D = float(tr.D) if tr is not None else 0.0
        nL = 1 if self.dim == 2 else 3
        self.mass = ti.field(ti.f64, ())
        self.P = ti.Vector.field(self.dim, ti.f64, ())
        self.L = ti.Vector.field(nL, ti.f64, ())
        self.KE = ti.field(ti.f64, ())
        self.KEa = ti.field(ti.f64, ())
        self.EE = ti.field(ti.f64, ())
        self.PE = ti.field(ti.f64, ())
        self.vmax = ti.field(ti.f64, ())
        self.bad = ti.field(ti.i32, ())
        self.has_energy = bool(solver.has_elastic_energy)
        # the channels' sample offsets and an f64 copy of the solver's stencil, for D_ap where
        # it is not a constant (linear weights)
        self.constant_D = tr is None or tr.stencil.has_constant_D
        self.stencil = BSpline(tr.stencil.order, self.dim, ti.f64) if tr is not None else None
        self.channels = [(tuple(g.offset), tuple(g.components)) for g in tr.layout.groups] if tr is not None else []
        self.dx = float(solver.dx)
        # the sums come back in the reduction's own launch (its last task packs them), with no
        # reader kernel per scalar nor a pack kernel of the scalars
        self.results = FieldPack({"mass": self.mass, "P": self.P, "L": self.L, "KE": self.KE, "KEa": self.KEa,
                                  "EE": self.EE, "PE": self.PE, "vmax": self.vmax, "bad": self.bad})

    def sums(self) -> dict:
        """The reductions over the live particles now: {name: number, or a list for P and L}."""
        buf = self.results.buffer()
        self.reduce(buf)
        return self.results.read(buf)

    @ti.kernel
    def reduce(self, out: ti.types.ndarray(dtype=ti.u32, ndim=1)):
        self.mass[None] = 0
        self.P[None] = ti.zero(self.P[None])
        self.L[None] = ti.zero(self.L[None])
        self.KE[None] = 0
        self.KEa[None] = 0
        self.EE[None] = 0
        self.PE[None] = 0
        self.vmax[None] = 0
        self.bad[None] = 0
        for p in range(self.state.live()):
            self.add_particle(p)
        self.results.write(out)

    @ti.func
    def add_particle(self, p):
        s = self.s
        g = s.gravity_vector(ti.f64)
        m = ti.cast(s.m[p], ti.f64)
        x = s.x[p].cast(ti.f64)
        v = s.v[p].cast(ti.f64)
        self.mass[None] += m
        self.P[None] += m * v
        self.KE[None] += 0.5 * m * v.norm_sqr()
        self.PE[None] += -m * g.dot(x)
        ti.atomic_max(self.vmax[None], v.norm())
        C = s.C[p].cast(ti.f64)
        B = self.inertia_product(x, C)
        if ti.static(self.affine):
            self.KEa[None] += 0.5 * m * (C * B).sum()
        if ti.static(self.poly):
            self.KEa[None] += ti.cast(self.tr.poly_energy(s.x[p], s.m[p], self.state.P[p]), ti.f64)
        if ti.static(self.dim == 2):
            Lp = m * (x[0] * v[1] - x[1] * v[0])
            if ti.static(self.affine):
                Lp += m * (B[1, 0] - B[0, 1])
            self.L[None][0] += Lp
        else:
            Lp = m * x.cross(v)
            if ti.static(self.affine):
                Lp += m * ti.Vector([B[2, 1] - B[1, 2], B[0, 2] - B[2, 0], B[1, 0] - B[0, 1]])
            self.L[None] += Lp
        if ti.static(self.has_energy):
            self.EE[None] += ti.cast(s.elastic_energy_density(p), ti.f64)
        # non-finite particle state: x, v or C holds a NaN or inf
        q = x.norm_sqr() + v.norm_sqr() + C.norm_sqr()
        if not (q < ti.math.inf):
            self.bad[None] += 1

    @ti.func
    def inertia_product(self, x, C):
        """B_p: row a is (D_ap c_ap)^T, c_ap = row a of C_p (see the module docstring)."""
        B = C * ti.f64(self.D)
        if ti.static(not self.constant_D):
            for k in ti.static(range(len(self.channels))):
                X = x * ti.f64(1.0 / self.dx) - ti.Vector([ti.f64(o) for o in ti.static(self.channels[k][0])])
                base, fx = self.stencil.base_fx(X)
                w = self.stencil.weights(fx)
                Da = ti.Matrix.zero(ti.f64, self.dim, self.dim)
                for off in ti.static(self.stencil.offsets()):
                    r = (off.cast(ti.f64) - fx) * ti.f64(self.dx)
                    Da += self.stencil.weight(w, off) * r.outer_product(r)
                for a in ti.static(self.channels[k][1]):
                    for d in ti.static(range(self.dim)):
                        acc = ti.f64(0.0)
                        for e in ti.static(range(self.dim)):
                            acc += Da[d, e] * C[a, e]
                        B[a, d] = acc
        return B

    def row(self, frame, time, dt, substeps, wall_s):
        r = self.sums()
        P = [float(c) for c in r["P"]] + [0.0] * (3 - self.dim)
        L = float(r["L"][0]) if self.dim == 2 else float(math.sqrt(sum(float(c) ** 2 for c in r["L"])))
        vmax = float(r["vmax"])
        return {"frame": frame, "time": time, "dt": dt, "substeps": substeps,
                "mass": float(r["mass"]), "momentum_x": P[0], "momentum_y": P[1],
                "momentum_z": P[2], "angular_momentum": L,
                "kinetic_energy": float(r["KE"]), "affine_kinetic_energy": float(r["KEa"]),
                "elastic_energy": float(r["EE"]),
                "potential_energy": float(r["PE"]), "max_speed": vmax,
                "cfl": vmax * dt / self.s.dx, "nonfinite": int(r["bad"]), "wall_s": wall_s,
                **self.fluid_columns()}

    def fluid_columns(self):
        """The solver's own columns (the fluid's pressure solve; empty for the others), the
        particle counts, and (not a CSV column) the energy emitters and moving colliders
        added since frame 0, which the guard discounts."""
        own = self.s.diagnostics()
        out = {k: own.get(k, "") for k in FLUID_COLUMNS}
        out.update({k: own[k] for k in COUNT_COLUMNS})
        out["emitted_energy"] = float(own["emitted_energy"])
        return out

    def angular_momentum_vector(self):
        return [float(c) for c in self.sums()["L"]]
