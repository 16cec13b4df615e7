"""Incompressible free-surface fluid on a MAC grid, with PIC / FLIP / APIC / RPIC transfers.

The particle <-> grid transfers are the same ``transfers.Transfer`` the MLS-MPM
solver uses, on a ``GridLayout("mac")``: one scalar channel per velocity
component a, sampled at the centres of the faces normal to axis a.  Row a of
C_p is the APIC affine vector c_ap of component a.  One substep::

    mark_cells   cell types: SOLID = wall band or collider (SDF < 0 at the cell centre),
                 FLUID = holds a particle, AIR = the rest
    clear_grid   m_f = 0, (m u)_f = 0 on every face (and FLIP's u_old)
    p2g          (m u)_af += w_afp m_p (u_ap + c_ap . (x_af - x_p)),  m_af += w_afp m_p
                 (CPU: binned, atomic-free -- live particles kept sorted by cell, the grid
                 cut into slabs along axis 0, even slabs scattered in parallel with plain
                 adds, then odd ones; re-sorted when advection moved a particle more than
                 the binning's margin or an emitter or sink changed the live set.  GPU:
                 float atomics)
    grid_update  u_f = (m u)_f / m_f;  FLIP: u_old = u_f;  u_f += dt g_a;
                 faces touching a SOLID cell: u_f = 0 (static solids, normal part; 'separate'
                 solids only remove the part into the solid, so the fluid may leave them);
                 no-slip ('sticky') solids also zero the tangential faces beside them
    viscosity    (viscous scenes only) explicit u_f += dt nu lap(u)_f over faces with mass
    project      A q = -dx div u* = -sum_a (u_a,i+1/2 - u_a,i-1/2)  on FLUID cells (plus s_i,
                 the volume-drift term below; A: the PressureSolver's unscaled Laplacian,
                 q = 0 in AIR, Neumann at SOLID),
                 u_f -= q_R - q_L on faces between two non-solid cells with a FLUID side;
                 the pressure is p = (rho dx / dt) q  (Pa)
    extrapolate  faces with a FLUID side are known; ``layers`` rounds give every other face
                 the mean of its known face neighbours (same component); air-solid faces
                 are reset to the solid's normal velocity 0
    g2p          u_p, C_p from the transfer (PIC, FLIP blend, APIC, RPIC)
    advect       RK2 midpoint through the grid velocity: x <- x + dt u(x + dt/2 u(x));
                 particles are pushed out of colliders (to SDF >= margin) and clamped
                 into the interior of the wall band

Emitters and sinks (only when the scene declares them: otherwise neither the stages nor
their fields exist, and the particle loops run over the whole, fixed particle field)::

    emit         (first, at the substep's start time t) every emitter on at t: particles
                 inside a ``set_velocity`` region take its velocity (C = 0); then one
                 serial pass over the region's fixed sub-lattice (``ppc = k^dim`` points
                 per cell, jittered once at set-up, lattice points in solids left out)
                 appends a particle (emitter velocity, C = 0, mass rho dx^dim / ppc) at
                 each point whose sub-cell (edge dx / k) holds no particle: 'fill' mode
                 keeps the region full, 'rate' mode stops after floor(acc + rate dt)
                 (the fraction carries over; what finds no room is dropped, not owed)
    sink         (last) particles inside a sink are deleted by a stable in-place
                 compaction: one parallel pass finds the first one, one serial pass moves
                 every survivor after it down, so the order is kept and CPU runs stay
                 bit-reproducible

Fields are allocated to a capacity (``effects.particle_capacity``: ``max_particles``
or the tank's interior at the densest ppc, 1.25 x) and ``n_active`` (a Taichi scalar)
counts the live particles at the front; every particle loop runs over those.  Emission
past the capacity is refused, counted (``not_emitted``) and warned about once.  The
energy emitters add (new particles' m (|v|^2 / 2 - g.x), the kinetic energy
``set_velocity`` gives, and a nozzle's pump work rho dx^dim q u_n on each inflow face) is
summed in ``emitted_energy``, which the guard subtracts.
FLIP stays consistent without extra state: u_old is formed from the same P2G the new
particles take part in.

Why q and not p.  The pressure update ``u_f -= dt/(rho dx) (p_R - p_L)`` changes the
undivided divergence of a fluid cell by ``-dt/(rho dx) (A p)_i``; with
``q = dt p / (rho dx)`` the system is ``A q = -sum_a du_a`` (m/s), which does not
depend on dt or rho (a dt = 0 round trip still projects) and keeps the numbers
of order one.  The PressureSolver stops at ``||r||_inf <= tol ||b||_inf``; since
``dx div u_new = -r`` on every fluid cell, ``max|div u_new| <= tol max|div u*|``:
the tolerance is the relative divergence left after projection.

Walls.  The solid band is ``domain.wall_cells`` cells thick, raised to the
stencil's minimum (1 cell for linear and quadratic, 2 for cubic): a particle
anywhere in the interior then has its whole stencil on the grid.  (MPM's
default band of 3 cells is harmless here, just wasted cells; fluid scenes
set ``wall_cells = 1``.)  'slip' walls hold the fluid: u.n = 0 on their faces,
so a film under a ceiling is held there by suction (the free-surface solve
has no u.n >= 0 inequality).  'separate' walls are the cheap fix: a solid face
keeps the fluid's velocity where it points away from the solid (u.n >= 0, the
inequality applied to the tentative velocity), so the fluid can leave walls
and ceilings; that face then sets a flux the projection does not change.
Coulomb friction of colliders is not modelled by the fluid.

Pressure solver.  ``scene.pressure`` (optional; kind "mgpcg", tol 1e-5,
max_iters 500, jacobi_iters None, volume_correction 20 1/s) picks the
``PressureSolver``.

Volume drift.  Cell marking keeps the fluid *cells* incompressible, not the
particles: FLIP/APIC particles bunch up and leave holes (an empty cell inside
the fluid is an air bubble at p = 0 that nothing closes).  Cells whose face
masses say they hold more than ``1 + PACKING_SLACK`` times the rest mass are
asked to expand: the projection targets ``sum_a du_a = s_i = kappa (c_i - slack) dx``
instead of 0 (Ten Minute Physics' drift compensation, as a rate kappa in 1/s
that does not scale with 1/dt, so it cannot feed on a shrinking step).
``max_divergence`` reports ``max |div u - s / dx|``, what the projection left.
The slack keeps jittered sampling noise out: a tank at rest stays at rest to
1e-7 m/s.  ``scene.pressure.volume_correction`` sets kappa (0 = off).

Every stage body is a ``ti.func`` called by one small kernel, one kernel per
stage (profiling, per-stage timing); the binned P2G launches one per slab colour.

Reproducibility.  With the binned P2G a CPU run sums every face in the same order
whatever the thread count's scheduling (the sort is stable, each slab is one serial
task), and the pressure solver's dot products are summed in fixed blocks, so two runs
with the same thread count give the same particles bit for bit.
"""

import math

import taichi as ti

from types import SimpleNamespace

from taichi_apic.boundary import Collider
from taichi_apic.effects import emitter_rate, particle_capacity
from taichi_apic.grid import GridLayout
from taichi_apic.runtime import real as real_of
from taichi_apic.solvers.pressure import AIR, FLUID, SOLID, PressureSolver
from taichi_apic.stencil import BSpline
from taichi_apic.transfers import Transfer

NOSLIP = 3            # static cell type: a solid with the 'sticky' (no-slip) condition
SEPARATE = 4          # static cell type: a solid the fluid may leave ('separate')
UNKNOWN = 1 << 20     # extrapolation layer of a face that holds no velocity yet
NO_BOX = 1 << 28      # bounds of an empty particle box (lo = NO_BOX, hi = -NO_BOX)
_PBLOCK = 4096        # particles per block of mark_cells' box reduction
MIN_WALL = {1: 1, 2: 1, 3: 2}   # wall cells the stencil needs, per B-spline order
VOLUME_CORRECTION = 20.0  # default rate (1/s) of the particle-volume drift correction
PACKING_SLACK = 0.25      # over-packing below this fraction is left alone (sampling noise)


class PressureSettings:
    """Pressure-solver settings: ``scene.pressure`` if the scene has one, else defaults."""

    def __init__(self, scene):
        p = getattr(scene, "pressure", None)
        self.kind = getattr(p, "kind", None) or "mgpcg"
        tol = getattr(p, "tol", None)
        self.tol = 1e-5 if tol is None else float(tol)
        it = getattr(p, "max_iters", None)
        self.max_iters = 500 if it is None else int(it)
        self.jacobi_iters = getattr(p, "jacobi_iters", None)
        g = getattr(p, "volume_correction", None)
        self.volume_correction = VOLUME_CORRECTION if g is None else float(g)


class FaceChannel:
    """Velocity component a on its faces: the layout's fields plus the fluid's own."""

    def __init__(self, group, real, viscous):
        self.a = group.components[0]
        self.shape = group.shape
        self.v = group.v
        self.m = group.m
        self.v_old = group.v_old
        self.layer = ti.field(ti.i32, group.shape)     # extrapolation layer (0 = known)
        self.tmp = ti.field(real, group.shape) if viscous else None


def taylor_green_velocity(x, size, k=1):
    """Inviscid Taylor-Green vortex in a box [0, L]^2 (numpy, 2D; unit peak speed):
    u = sin(k pi x/L) cos(k pi y/L), v = -cos(k pi x/L) sin(k pi y/L).  Normal
    velocity vanishes on the walls, so it is an exact steady state of the closed box."""
    import numpy as np
    x = np.asarray(x, float)
    L = np.asarray(size, float)[:2]
    a = k * math.pi * x[:, 0] / L[0]
    b = k * math.pi * x[:, 1] / L[1]
    u = np.zeros_like(x)
    u[:, 0] = np.sin(a) * np.cos(b)
    u[:, 1] = -np.cos(a) * np.sin(b)
    return u


@ti.func
def hash_u32(x):
    """A 32-bit integer mix (Wang / Jenkins style): well spread bits from consecutive keys."""
    x ^= x >> ti.u32(16)
    x *= ti.u32(0x7FEB352D)
    x ^= x >> ti.u32(15)
    x *= ti.u32(0x846CA68B)
    x ^= x >> ti.u32(16)
    return x


@ti.data_oriented
class FluidSolver:
    def __init__(self, scene, plan, seeded, precision="f32", p2g_mode="atomic"):
        self.scene = scene
        self.plan = plan
        self.dim = dim = scene.dim
        self.real = real = real_of(precision)
        self.precision = precision
        self.cells = tuple(scene.domain.cells)
        self.dx = scene.domain.dx
        self.inv_dx = 1.0 / self.dx
        self.size = tuple(scene.domain.size)
        self.n_init = n0 = len(seeded.x)
        self.emitters = tuple(getattr(scene, "emitters", ()) or ())
        # sink regions in the form in_region reads (lo / hi for boxes)
        self.sinks = tuple(SimpleNamespace(shape=k.shape, lo=tuple(k.min or ()), hi=tuple(k.max or ()),
                                           center=tuple(k.center or ()), radius=float(k.radius or 0.0))
                           for k in (getattr(scene, "sinks", ()) or ()))
        # a variable particle count only where the scene declares emitters or sinks
        self.dynamic = bool(self.emitters or self.sinks)
        self.n = n = particle_capacity(scene, n0)       # allocated particles (the capacity)
        if n0 > n:
            from taichi_apic.scene.loader import SceneError
            raise SceneError(scene.source, "max_particles", f"{n} is below the {n0} particles the bodies start with",
                             f"max_particles >= {n0} (or leave it out for the default capacity)")
        self.p2g_mode = p2g_mode

        # -- material: one density (water only, checked by the loader) ------------
        used = sorted(set(int(k) for k in seeded.material)
                      | {scene.material_index(e.material) for e in self.emitters})
        self.mat_ids = used
        mats = [scene.materials[k] for k in used]
        self.rho = float(mats[0].density)
        mu = max(float(getattr(m, "viscosity", 0.0)) for m in mats)
        self.viscous = bool(plan.viscous) and mu > 0.0
        self.nu = mu / self.rho if self.viscous else 0.0      # kinematic viscosity (m^2/s)

        # -- particle state ---------------------------------------------------------
        self.x = ti.Vector.field(dim, real, n)
        self.v = ti.Vector.field(dim, real, n)
        self.C = ti.Matrix.field(dim, dim, real, n)
        self.m = ti.field(real, n)
        self.mat = ti.field(ti.i32, n)
        self.vmax2 = ti.field(real, ())
        self.n_active = ti.field(ti.i32, ()) if self.dynamic else None
        # emitted, removed by sinks, refused for lack of capacity (cumulative since frame 0)
        self.tally = ti.field(ti.i32, 3) if self.dynamic else None
        self.emitted_energy = ti.field(ti.f64, ()) if self.dynamic else None   # J, cumulative
        self.first_out = ti.field(ti.i32, ()) if self.sinks else None
        self.clock = lambda: 0.0        # the simulation's time (Simulation binds it)
        self.nozzles_on = True          # host mirror of em_on (any), so emit runs once after the last stop
        self.capacity_warned = False

        # -- grid, stencil, transfer --------------------------------------------------
        self.scheme = scene.transfer.scheme
        self.order = order = int(scene.transfer.order)
        self.stencil = BSpline(order, dim, real)
        self.layout = GridLayout("mac", dim, self.cells, self.dx, real,
                                 need_old=self.scheme == "flip")
        self.transfer = Transfer(self.scheme, self.layout, self.stencil,
                                 scene.transfer.flip_alpha, atomic=p2g_mode != "binned")
        # the same transfer code as a plain interpolator (RK2 advection): PIC's G2P velocity
        self.sampler = Transfer("pic", self.layout, self.stencil, atomic=True)
        self.flip = self.transfer.flip
        self.chan = [FaceChannel(g, real, self.viscous) for g in self.layout.groups]

        # -- forces and boundaries ------------------------------------------------------
        self.gravity = tuple(float(g) for g in scene.gravity)
        self.has_gravity = plan.has_gravity
        self.g_norm = math.sqrt(sum(g * g for g in self.gravity))
        self.boundary = scene.domain.boundary
        self.wall = max(int(scene.domain.wall_cells), MIN_WALL[order])
        self.colliders = [Collider(c, dim, real) for c in scene.colliders]
        kinds = [self.boundary] + [c.kind for c in self.colliders]
        self.has_noslip = "sticky" in kinds
        self.has_separate = "separate" in kinds
        # particles stay in [lo, hi] on every axis: inside the band, stencil on the grid
        margin = 0.01 * self.dx
        self.margin = margin
        self.x_lo = self.wall * self.dx + margin
        self.x_hi = tuple((c - self.wall) * self.dx - margin for c in self.cells)
        # extrapolation rounds: the stencil's reach from a fluid cell (order layers
        # along the diagonal of the stencil) plus one for the RK2 midpoint
        self.layers = order + 2
        # the cells holding particles (and nozzle cells): lo, hi per axis (inclusive), from
        # mark_cells; extrapolation only visits faces within layers + 1 faces of this box
        self.box = ti.field(ti.i32, (2, dim))
        self.box_part = ti.field(ti.i32, (2, dim, (n + _PBLOCK - 1) // _PBLOCK))
        self.src_box = None     # nozzles' cells: (lo, hi) per axis, fixed at set-up

        # -- cells and pressure ---------------------------------------------------------
        ps = PressureSettings(scene)
        self.pressure_settings = ps
        self.pressure = PressureSolver(dim, self.cells, kind=ps.kind, tol=ps.tol,
                                       max_iters=ps.max_iters, precision=precision,
                                       jacobi_iters=ps.jacobi_iters)
        self.cell_type = self.pressure.cell_type      # written by mark_cells, read by the solve
        self.static_type = ti.field(ti.i32, self.cells)   # AIR / SOLID / NOSLIP, fixed at set-up
        self.div_before = ti.field(real, ())       # max |div u*| over fluid cells (1/s)
        self.div_after = ti.field(real, ())        # max |div u - s| after projection (1/s)
        self.kappa = ps.volume_correction
        self.target = ti.field(real, self.cells) if self.kappa > 0 else None   # s_i (m/s)
        self.last_solve = None
        self.last_dt = 0.0

        # binned (atomic-free) P2G on CPU: particles sorted by cell, slabs of one colour
        # scattered in parallel with plain adds (solvers/binning.py); float atomics otherwise
        self.binning = None
        self.binned = False
        if p2g_mode == "binned":
            from taichi_apic.solvers.binning import SlabBinning
            if SlabBinning.fits(self):
                self.binning = SlabBinning(self, count=self.n_active)
                self.binned = True
            else:
                self.p2g_mode = "atomic"
                self.transfer.atomic = True

        self.init_solids()
        self.em = self.build_emitters() if self.emitters else []
        self.has_sources = any(e.set_velocity for e in self.em)
        if self.em:
            self.count_slots()
        self.load(seeded)

    # ------------------------------------------------------------------ set-up
    def load(self, s):
        import numpy as np
        f = np.float64 if self.precision == "f64" else np.float32
        lo, hi = self.x_lo, np.asarray(self.x_hi)
        n0, n = len(s.x), self.n

        def pad(a, dtype):
            a = np.asarray(a).astype(dtype)
            if n == n0:
                return a
            out = np.zeros((n,) + a.shape[1:], dtype)
            out[:n0] = a
            return out
        self.x.from_numpy(pad(np.clip(np.asarray(s.x, float), lo, hi), f))
        self.v.from_numpy(pad(s.v, f))
        self.m.from_numpy(pad(s.mass, f))
        self.mat.from_numpy(pad(s.material, np.int32))
        self.C.fill(0)
        if self.dynamic:
            self.n_active[None] = n0
            self.tally.fill(0)
            self.emitted_energy[None] = 0
            if self.em:
                self.emit_acc.fill(0)
        if self.binning is not None:
            self.binning.sort()
        self.measure_speed()

    def build_emitters(self):
        """Each emitter's fixed sub-lattice (NumPy, like a body's seeding): ppc = k^dim points
        per cell jittered inside their sub-cells, kept where the cell is not solid and inside
        the particles' interior; 'rate' emitters take them in a shuffled (seeded) order so a
        partial fill spreads over the region.  Returns one record per emitter for the kernels."""
        import numpy as np
        from taichi_apic.scene.loader import SceneError
        from taichi_apic.scene.schema import Body
        from taichi_apic.seeding import seed_body
        dim, dx = self.dim, self.dx
        static = self.static_type.to_numpy()
        hi = np.asarray(self.x_hi)
        pts_all, em = [], []
        k0 = 0
        for i, e in enumerate(self.emitters):
            rng = np.random.default_rng(e.seed + 7919 * i + 104729)
            body = Body(shape=e.shape, material=e.material, min=e.min, max=e.max, center=e.center,
                        radius=e.radius, ppc=e.ppc, sampling="jitter")
            pts, _vol = seed_body(body, dim, dx, rng)
            cell = np.clip(np.floor(pts / dx).astype(int), 0, np.asarray(self.cells) - 1)
            ok = (static[tuple(cell.T)] == AIR) & np.all(pts >= self.x_lo, axis=1) & np.all(pts <= hi, axis=1)
            pts = pts[ok]
            if len(pts) == 0:
                raise SceneError(self.scene.source, f"emitters[{i}]",
                                 "the region lies in the walls or colliders: no lattice point is free",
                                 f"a region reaching inside the {self.wall}-cell wall band and off the colliders")
            if e.mode == "rate":
                pts = pts[rng.permutation(len(pts))]      # a partial fill spreads over the region
            else:                                         # upstream points first (stable)
                pts = pts[np.argsort(pts @ np.asarray(e.velocity, float), kind="stable")]
            k = int(round(e.ppc ** (1.0 / dim)))
            sub = np.floor(pts * (k / dx)).astype(int)
            origin = sub.min(axis=0) - 1
            shape = sub.max(axis=0) - origin + 2
            cl = np.floor(pts / dx).astype(int)
            corigin = cl.min(axis=0) - 1
            cshape = cl.max(axis=0) - corigin + 2
            pts_all.append(pts)
            rate = emitter_rate(e, dx, dim)
            em.append(SimpleNamespace(
                index=i, k0=k0, k1=k0 + len(pts), inv_h=k / dx, origin=tuple(int(c) for c in origin),
                occ=ti.field(ti.i32, tuple(int(c) for c in shape)),
                corigin=tuple(int(c) for c in corigin),
                tgt=ti.field(ti.i32, tuple(int(c) for c in cshape)), velocity=tuple(float(c) for c in e.velocity),
                rate=rate, fill=rate is None, start=float(e.start), has_stop=e.stop is not None,
                stop=float(e.stop) if e.stop is not None else 0.0, set_velocity=bool(e.set_velocity),
                shape=e.shape, lo=tuple(e.min or ()), hi=tuple(e.max or ()), center=tuple(e.center or ()),
                radius=float(e.radius or 0.0), mass=self.rho * dx ** dim / e.ppc,
                mat=self.scene.material_index(e.material), slots=len(pts)))
            k0 += len(pts)
        f = np.float64 if self.precision == "f64" else np.float32
        self.slot_x = ti.Vector.field(dim, self.real, k0)
        self.slot_x.from_numpy(np.concatenate(pts_all).astype(f))
        self.emit_acc = ti.field(ti.f64, len(em))     # 'rate' mode: the fraction of a particle owed
        # nozzles ('set_velocity'): the non-solid cells whose centre lies in the region are an
        # inflow boundary while the emitter is on (src_cell: emitter index or -1; em_on per emitter)
        src = np.full(self.cells, -1, np.int32)
        centres = np.stack(np.meshgrid(*[(np.arange(c) + 0.5) * dx for c in self.cells], indexing="ij"), -1)
        for e in em:
            if e.set_velocity:
                if e.shape == "box":
                    inside = np.all((centres >= np.asarray(e.lo)) & (centres < np.asarray(e.hi)), axis=-1)
                else:
                    inside = np.sum((centres - np.asarray(e.center)) ** 2, axis=-1) < e.radius ** 2
                src[inside & (static == AIR) & (src < 0)] = e.index
        self.src_cell = ti.field(ti.i32, self.cells)
        self.src_cell.from_numpy(src)
        if (src >= 0).any():
            idx = np.argwhere(src >= 0)
            self.src_box = (tuple(int(c) for c in idx.min(axis=0)), tuple(int(c) for c in idx.max(axis=0)))
        self.em_on = ti.field(ti.i32, len(em))
        self.em_count = ti.field(ti.i32, len(em))      # particles in the emitter's lattice cells
        self.em_v = ti.Vector.field(dim, self.real, len(em))
        self.em_v.from_numpy(np.array([e.velocity for e in em], dtype=f).reshape(len(em), dim))
        return em

    def emitter_on(self, t: float) -> bool:
        return any(e.start <= t and (not e.has_stop or t < e.stop) for e in self.em)

    @ti.kernel
    def measure_speed(self):
        """vmax2 = max_p |v_p|^2 (for the first adaptive dt)."""
        self.vmax2[None] = 0
        for p in range(self.live()):
            ti.atomic_max(self.vmax2[None], self.v[p].norm_sqr())

    @ti.kernel
    def init_solids(self):
        """Static cell types: the wall band and every collider (SDF < 0 at the cell centre)."""
        for I in ti.grouped(self.static_type):
            t = AIR
            wall = False
            for d in ti.static(range(self.dim)):
                if I[d] < self.wall or I[d] >= self.cells[d] - self.wall:
                    wall = True
            if wall:
                t = self.solid_code(self.boundary)
            if ti.static(len(self.colliders) > 0):
                xc = (I.cast(self.real) + self.real(0.5)) * self.real(self.dx)
                for c in ti.static(self.colliders):
                    d, _n = c.sdf_normal(xc)
                    if d < 0.0:
                        t = self.solid_code(c.kind)
            self.static_type[I] = t

    # ------------------------------------------------------------------ helpers
    @ti.func
    def live(self):
        """The number of live particles: the whole field, or n_active with emitters / sinks."""
        n = self.n
        if ti.static(self.dynamic):
            n = self.n_active[None]
        return n

    @ti.func
    def in_region(self, x, r: ti.template()):
        """Is x inside region r (a box [lo, hi) or a sphere |x - c| < radius)?"""
        inside = True
        if ti.static(r.shape == "box"):
            for d in ti.static(range(self.dim)):
                if x[d] < self.real(r.lo[d]) or x[d] >= self.real(r.hi[d]):
                    inside = False
        else:
            c = ti.Vector([self.real(a) for a in ti.static(r.center)])
            inside = (x - c).norm_sqr() < self.real(r.radius * r.radius)
        return inside

    @ti.func
    def source_at(self, J):
        """Index of the active nozzle whose inflow boundary cell J is, else -1."""
        k = -1
        if self.inside(J, self.cells):
            e = self.src_cell[J]
            if e >= 0:
                if self.em_on[e] != 0:
                    k = e
        return k

    @ti.func
    def in_sinks(self, x):
        hit = False
        for r in ti.static(self.sinks):
            if self.in_region(x, r):
                hit = True
        return hit

    @ti.func
    def emitter_active(self, t, e: ti.template()):
        on = t >= e.start
        if ti.static(e.has_stop):
            on = on and t < e.stop
        return on

    @ti.func
    def sub_cell(self, x, e: ti.template()):
        """x's sub-cell (edge dx / k) relative to emitter e's occupancy grid."""
        return ti.floor(x * self.real(e.inv_h)).cast(ti.i32) - ti.Vector([o for o in ti.static(e.origin)], ti.i32)

    @ti.func
    def jitter(self, s, k, e: ti.template()):
        """A fresh point in sub-cell s of emitter e: (s + origin + u) h with u uniform in [0, 1)^dim
        from an integer hash of (lattice point k, particles emitted so far), so every refill
        lands elsewhere in its sub-cell (no streaks) and a run repeats exactly (the tally is
        checkpointed).  Boxes keep the point inside the region."""
        key = ti.cast(k, ti.u32) * ti.u32(0x9E3779B1) ^ hash_u32(ti.cast(self.tally[0], ti.u32) + ti.u32(e.index))
        x = ti.Vector.zero(self.real, self.dim)
        for d in ti.static(range(self.dim)):
            r = hash_u32(key + ti.u32(0x632BE5AB * (d + 1) % 4294967296))
            u = ti.cast(r >> ti.u32(8), self.real) * self.real(1.0 / 16777216.0)
            x[d] = (ti.cast(s[d] + e.origin[d], self.real) + u) * self.real(1.0 / e.inv_h)
            if ti.static(e.shape == "box"):
                x[d] = ti.min(ti.max(x[d], self.real(e.lo[d])), self.real(e.hi[d]) * self.real(1.0 - 1e-7))
        return x

    @ti.func
    def emitter_cell(self, x, e: ti.template()):
        """x's grid cell relative to emitter e's cell-count grid."""
        return ti.floor(x * self.real(self.inv_dx)).cast(ti.i32) - ti.Vector([o for o in ti.static(e.corigin)], ti.i32)

    @ti.func
    def move_particle(self, p, j):
        self.x[j] = self.x[p]
        self.v[j] = self.v[p]
        self.C[j] = self.C[p]
        self.m[j] = self.m[p]
        self.mat[j] = self.mat[p]

    @ti.func
    def solid_code(self, kind: ti.template()):
        t = SOLID
        if ti.static(kind == "sticky"):
            t = NOSLIP
        elif ti.static(kind == "separate"):
            t = SEPARATE
        return t

    @ti.func
    def solid_face(self, I, a: ti.template(), u):
        """Velocity of face I (component a) after the static solids beside it: 0 when
        both sides are solid or one side is a slip / no-slip solid; beside a 'separate'
        solid only the part into the solid is removed (the fluid may leave it)."""
        tL = self.static_at(I - self.unit(a))
        tR = self.static_at(I)
        out = u
        if tL != AIR and tR != AIR:
            out = 0.0
        elif tL != AIR:
            out = 0.0
            if ti.static(self.has_separate):
                if tL == SEPARATE:
                    out = ti.max(u, 0.0)
        elif tR != AIR:
            out = 0.0
            if ti.static(self.has_separate):
                if tR == SEPARATE:
                    out = ti.min(u, 0.0)
        return out

    @ti.func
    def unit(self, a: ti.template()):
        return ti.Vector.unit(self.dim, a, ti.i32)

    @ti.func
    def inside(self, J, shape: ti.template()):
        ok = True
        for d in ti.static(range(self.dim)):
            if J[d] < 0 or J[d] >= shape[d]:
                ok = False
        return ok

    @ti.func
    def type_at(self, J):
        """Cell type this step (out of the grid counts as SOLID)."""
        t = SOLID
        if self.inside(J, self.cells):
            t = self.cell_type[J]
        return t

    @ti.func
    def static_at(self, J):
        t = SOLID
        if self.inside(J, self.cells):
            t = self.static_type[J]
        return t

    @ti.func
    def noslip_near(self, c, a: ti.template()):
        """Is cell c, or a neighbour of it across an axis other than a, a no-slip solid?"""
        hit = self.static_at(c) == NOSLIP
        for b in ti.static(range(self.dim)):
            if ti.static(b != a):
                if self.static_at(c + self.unit(b)) == NOSLIP or self.static_at(c - self.unit(b)) == NOSLIP:
                    hit = True
        return hit

    @ti.func
    def beside_noslip(self, I, a: ti.template()):
        """Does face I of component a touch a no-slip solid cell, across or alongside it?"""
        return self.noslip_near(I, a) or self.noslip_near(I - self.unit(a), a)

    @ti.func
    def flux_sum(self, I):
        """sum_a (u_a at the upper face - u_a at the lower face) of cell I: dx div u (m/s)."""
        s = ti.cast(0.0, self.real)
        for f in ti.static(self.chan):
            s += f.v[I + self.unit(f.a)] - f.v[I]
        return s

    @ti.func
    def sample(self, x):
        """Grid velocity at x: the transfer's PIC gather (the stencil, per component)."""
        v, _C, _G = self.sampler.g2p(x, ti.Vector.zero(self.real, self.dim))
        return v

    @ti.func
    def clamp_interior(self, x):
        lo = self.real(self.x_lo)
        hi = ti.Vector([self.real(c) for c in ti.static(self.x_hi)])
        return ti.min(ti.max(x, lo), hi)

    # ------------------------------------------------------------------ stage bodies
    @ti.func
    def mark_cells_body(self):
        """Static solids stay SOLID; a non-solid cell holding a particle is FLUID, else AIR."""
        for I in ti.grouped(self.cell_type):
            t = self.static_type[I]
            if t != AIR:
                t = SOLID
            if ti.static(self.has_sources):
                if self.source_at(I) >= 0:
                    t = SOLID               # an inflow boundary: Neumann, u_f = the nozzle velocity
            self.cell_type[I] = t
        hi = ti.Vector([c - 1 for c in ti.static(self.cells)])
        # blocks of particles, each with its own bounding box of cells (no atomics: the
        # box is exact whatever the schedule), then the blocks' boxes combined serially
        n = self.live()
        nb = (n + _PBLOCK - 1) // _PBLOCK
        ti.loop_config(block_dim=1)
        for b in range(nb):
            blo = ti.Vector([NO_BOX] * self.dim)
            bhi = ti.Vector([-NO_BOX] * self.dim)
            for p in range(b * _PBLOCK, ti.min((b + 1) * _PBLOCK, n)):
                I = ti.min(ti.max(ti.floor(self.x[p] * self.real(self.inv_dx)).cast(ti.i32), 0), hi)
                if self.cell_type[I] == AIR:
                    self.cell_type[I] = FLUID
                blo = ti.min(blo, I)
                bhi = ti.max(bhi, I)
            for d in ti.static(range(self.dim)):
                self.box_part[0, d, b] = blo[d]
                self.box_part[1, d, b] = bhi[d]
        for _ in range(1):
            lo = ti.Vector([NO_BOX] * self.dim)
            up = ti.Vector([-NO_BOX] * self.dim)
            if ti.static(bool(self.src_box)):
                lo = ti.Vector([c for c in ti.static(self.src_box[0])])
                up = ti.Vector([c for c in ti.static(self.src_box[1])])
            for b in range(nb):
                for d in ti.static(range(self.dim)):
                    lo[d] = ti.min(lo[d], self.box_part[0, d, b])
                    up[d] = ti.max(up[d], self.box_part[1, d, b])
            for d in ti.static(range(self.dim)):
                self.box[0, d] = lo[d]
                self.box[1, d] = up[d]

    @ti.func
    def clear_grid_body(self):
        """m_f = 0, (m u)_f = 0 (and FLIP's u_old) on every face."""
        for f in ti.static(self.chan):
            for I in ti.grouped(f.m):
                f.m[I] = 0
                f.v[I] = 0
                if ti.static(self.flip):
                    f.v_old[I] = 0

    @ti.func
    def p2g_particle(self, p, dt):
        """(m u)_af += w_afp m_p (u_ap + c_ap . (x_af - x_p)), m_af += w_afp m_p for particle p
        (float atomics, or plain adds in the binned scatter; dt is unused: no force term)."""
        G = ti.Matrix.zero(self.real, self.dim, self.dim)
        self.transfer.p2g(self.x[p], self.m[p], self.v[p], self.C[p], G, False)

    @ti.func
    def p2g_body(self):
        """Every live particle's P2G in one parallel loop (float atomics)."""
        for p in range(self.live()):
            self.p2g_particle(p, 0)

    @ti.func
    def grid_update_body(self, dt):
        """u_f = (m u)_f / m_f; FLIP u_old = u_f; u_f += dt g_a; solid faces u_f = 0."""
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            ga = ti.static(self.gravity[a])
            for I in ti.grouped(f.m):
                mi = f.m[I]
                u = ti.cast(0.0, self.real)
                if mi > 0:
                    u = f.v[I] / mi
                if ti.static(self.flip):
                    f.v_old[I] = u
                if ti.static(ga != 0.0):
                    if mi > 0:
                        u += dt * self.real(ga)
                u = self.solid_face(I, a, u)
                if ti.static(self.has_noslip):
                    if self.beside_noslip(I, a):
                        u = 0.0
                if ti.static(self.has_sources):
                    u = self.source_face(I, a, u)
                f.v[I] = u

    @ti.func
    def source_face(self, I, a: ti.template(), u):
        """A face beside an active nozzle cell (and no static solid) carries the nozzle's
        velocity component a: the inflow boundary condition the projection sees."""
        out = u
        L = I - self.unit(a)
        k = self.source_at(L)
        kR = self.source_at(I)
        if kR >= 0:
            k = kR
        if k >= 0 and self.static_at(L) == AIR and self.static_at(I) == AIR:
            out = self.em_v[k][a]
        return out

    @ti.func
    def viscosity_body(self, dt):
        """Explicit diffusion u_f += dt nu sum_j (u_j - u_f) / dx^2 on faces with mass and no
        solid side.  Neighbours j: faces with mass (none across the free surface: zero normal
        gradient); a face at a wall (u = 0) enters as the wall's value; a face inside a solid
        (both sides solid) only for no-slip solids (as 0), else it is left out (free slip)."""
        k = dt * self.real(self.nu * self.inv_dx * self.inv_dx)
        for f in ti.static(self.chan):
            for I in ti.grouped(f.m):
                f.tmp[I] = f.v[I]
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            for I in ti.grouped(f.m):
                if f.m[I] > 0 and self.static_at(I - self.unit(a)) == AIR and self.static_at(I) == AIR:
                    s = ti.cast(0.0, self.real)
                    ui = f.tmp[I]
                    for d in ti.static(range(self.dim)):
                        for sg in ti.static((-1, 1)):
                            J = I + sg * self.unit(d)
                            if self.inside(J, f.shape):
                                if f.m[J] > 0:
                                    tL = self.static_at(J - self.unit(a))
                                    tR = self.static_at(J)
                                    use = not (tL != AIR and tR != AIR)
                                    if ti.static(self.has_noslip):
                                        if tL == NOSLIP or tR == NOSLIP:
                                            use = True
                                    if use:
                                        s += f.tmp[J] - ui
                    f.v[I] = ui + k * s

    @ti.func
    def fill_excess(self, I):
        """c_i = (mean mass of the 2 dim faces of cell I) / (rho dx^dim) - 1: how much more
        particle mass the cell holds than fluid at rest would (0 when evenly filled)."""
        s = ti.cast(0.0, self.real)
        for f in ti.static(self.chan):
            s += f.m[I] + f.m[I + self.unit(f.a)]
        return s * self.real(1.0 / (2 * self.dim * self.rho * self.dx ** self.dim)) - self.real(1.0)

    @ti.func
    def build_rhs_body(self, dt):
        """rhs_i = -(sum_a du_a - s_i) on FLUID cells, 0 elsewhere; div_before = max|div u*|.
        s_i = kappa max(c_i - slack, 0) dx is the volume-drift correction (0 when off or
        dt = 0): over-packed cells are asked to expand at the rate kappa c (1/s).  It does
        not scale with 1/dt, so a faster flow (smaller dt) does not feed it."""
        self.div_before[None] = 0
        for I in ti.grouped(self.cell_type):
            r = ti.cast(0.0, self.real)
            if self.cell_type[I] == FLUID:
                D = self.flux_sum(I)
                ti.atomic_max(self.div_before[None], ti.abs(D) * self.real(self.inv_dx))
                if ti.static(self.kappa > 0.0):
                    sI = ti.cast(0.0, self.real)
                    if dt > 0:
                        sI = self.real(self.kappa * self.dx) * ti.max(self.fill_excess(I) - self.real(PACKING_SLACK), 0.0)
                    self.target[I] = sI
                    D -= sI
                r = -D
            self.pressure.rhs[I] = r

    @ti.func
    def apply_pressure_body(self):
        """u_f -= q_R - q_L on faces between non-solid cells with a FLUID side (q = 0 in AIR)."""
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            for I in ti.grouped(f.v):
                L = I - self.unit(a)
                tL = self.type_at(L)
                tR = self.type_at(I)
                if tL != SOLID and tR != SOLID and (tL == FLUID or tR == FLUID):
                    qL = ti.cast(0.0, self.real)
                    qR = ti.cast(0.0, self.real)
                    if tL == FLUID:
                        qL = self.pressure.p[L]
                    if tR == FLUID:
                        qR = self.pressure.p[I]
                    f.v[I] -= qR - qL

    @ti.func
    def measure_divergence_body(self):
        """div_after = max over FLUID cells of |div u - s_i / dx| (1/s): what the projection
        left of the divergence it was asked to remove (s = 0 without volume correction)."""
        self.div_after[None] = 0
        for I in ti.grouped(self.cell_type):
            if self.cell_type[I] == FLUID:
                D = self.flux_sum(I)
                if ti.static(self.kappa > 0.0):
                    D -= self.target[I]
                ti.atomic_max(self.div_after[None], ti.abs(D) * self.real(self.inv_dx))
                if ti.static(self.has_sources):
                    self.add_pump_work(I)

    @ti.func
    def add_pump_work(self, I):
        """The work a nozzle's inflow faces do on fluid cell I this step, p u_n dx^(dim-1) dt =
        rho dx^dim q_I u_n (p = rho dx q / dt), into emitted_energy (the guard discounts it)."""
        w = ti.cast(0.0, ti.f64)
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            if self.source_at(I - self.unit(a)) >= 0:           # inflow through the lower face
                w += ti.cast(f.v[I], ti.f64)
            if self.source_at(I + self.unit(a)) >= 0:           # inflow through the upper face
                w -= ti.cast(f.v[I + self.unit(a)], ti.f64)
        if w != 0.0:
            ti.atomic_add(self.emitted_energy[None],
                          ti.f64(self.rho * self.dx ** self.dim) * ti.cast(self.pressure.p[I], ti.f64) * w)

    @ti.func
    def band(self, f: ti.template(), m):
        """Faces of channel f within m faces of the particle box (a face's index runs from its
        lower cell to one past its upper one): (lo, extents, count).  No face outside the box
        widened by ``layers`` is known or becomes known, and every face with mass lies within
        the stencil's reach (at most 2 faces) of a particle's cell, so the extrapolation's
        passes visit only ``band(f, layers + 1)`` and leave the zero velocity elsewhere."""
        lo = ti.Vector.zero(ti.i32, self.dim)
        ext = ti.Vector.zero(ti.i32, self.dim)
        count = 1
        for d in ti.static(range(self.dim)):
            lo[d] = ti.max(self.box[0, d] - m, 0)
            ext[d] = ti.max(ti.min(self.box[1, d] + 1 + m, f.shape[d] - 1) + 1 - lo[d], 0)
            count *= ext[d]
        return lo, ext, count

    @ti.func
    def band_face(self, lo, ext, t):
        """Face number t of a band (row-major, the last axis fastest)."""
        I = ti.Vector.zero(ti.i32, self.dim)
        r = t
        for dd in ti.static(range(self.dim)):
            d = ti.static(self.dim - 1 - dd)
            I[d] = lo[d] + r % ext[d]
            r = r // ext[d]
        return I

    @ti.func
    def extrapolate_start_body(self):
        """Faces with a FLUID side are known (layer 0), all others unknown (in the band)."""
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            lo, ext, count = self.band(f, self.layers + 1)
            for t in range(count):
                I = self.band_face(lo, ext, t)
                lay = UNKNOWN
                if self.type_at(I - self.unit(a)) == FLUID or self.type_at(I) == FLUID:
                    lay = 0
                if ti.static(self.has_sources):
                    if self.source_at(I - self.unit(a)) >= 0 or self.source_at(I) >= 0:
                        lay = 0             # the nozzle's boundary velocity (set in grid_update)
                f.layer[I] = lay

    @ti.func
    def extrapolate_layer_body(self, k):
        """Round k: an unknown face with neighbours known before this round (same
        component, 2 dim face neighbours) takes their mean and becomes layer k.  Reads
        only faces of layer < k and writes only unknown ones, so one pass is race-free.
        Layer-k faces lie within k faces of the particle box; their neighbours within k + 1,
        where extrapolate_start set the layers."""
        for f in ti.static(self.chan):
            lo, ext, count = self.band(f, k)
            for t in range(count):
                I = self.band_face(lo, ext, t)
                if f.layer[I] == UNKNOWN:
                    s = ti.cast(0.0, self.real)
                    c = 0
                    for d in ti.static(range(self.dim)):
                        for sg in ti.static((-1, 1)):
                            J = I + sg * self.unit(d)
                            if self.inside(J, f.shape):
                                if f.layer[J] < k:
                                    s += f.v[J]
                                    c += 1
                    if c > 0:
                        f.v[I] = s / c
                        f.layer[I] = k

    @ti.func
    def extrapolate_finish_body(self):
        """Faces still unknown get 0; extrapolated air | solid faces lose the part into the
        solid (0 for slip walls); no-slip solids zero every extrapolated face beside them.
        (Faces outside the band hold no mass, so grid_update left them at 0 already.)"""
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            lo, ext, count = self.band(f, self.layers + 1)
            for t in range(count):
                I = self.band_face(lo, ext, t)
                lay = f.layer[I]
                if lay == UNKNOWN:
                    f.v[I] = 0.0
                elif lay > 0:
                    sL = self.static_at(I - self.unit(a)) != AIR
                    sR = self.static_at(I) != AIR
                    if sL != sR:
                        f.v[I] = self.solid_face(I, a, f.v[I])
                    if ti.static(self.has_noslip):
                        if self.beside_noslip(I, a):
                            f.v[I] = 0.0

    @ti.func
    def g2p_body(self):
        """u_p, C_p from the transfer (PIC / FLIP blend / APIC / RPIC); vmax2 = max |u_p|^2."""
        self.vmax2[None] = 0
        for p in range(self.live()):
            v_new, C_new, _grad = self.transfer.g2p(self.x[p], self.v[p])
            self.v[p] = v_new
            self.C[p] = C_new
            ti.atomic_max(self.vmax2[None], v_new.norm_sqr())

    @ti.func
    def advect_body(self, dt):
        """x <- x + dt u(x + dt/2 u(x)) (u: grid velocity); out of colliders, into the interior."""
        for p in range(self.live()):
            x0 = self.x[p]
            u0 = self.v[p]                  # PIC / APIC / RPIC: the gathered grid velocity
            if ti.static(self.flip):
                u0 = self.sample(x0)
            xm = self.clamp_interior(x0 + self.real(0.5) * dt * u0)
            x1 = x0 + dt * self.sample(xm)
            v = self.v[p]
            for c in ti.static(self.colliders):
                d, n = c.sdf_normal(x1)
                if d < self.real(self.margin):
                    x1 += (self.real(self.margin) - d) * n
                    vn = v.dot(n)
                    if vn < 0.0:
                        v -= vn * n
            lo = self.real(self.x_lo)
            for k in ti.static(range(self.dim)):
                hi = self.real(self.x_hi[k])
                if x1[k] < lo:
                    x1[k] = lo
                    v[k] = ti.max(v[k], 0.0)
                elif x1[k] > hi:
                    x1[k] = hi
                    v[k] = ti.min(v[k], 0.0)
            self.x[p] = x1
            self.v[p] = v
            if ti.static(self.binned):
                self.binning.check_drift(p, x1)

    @ti.func
    def emit_body(self, t, dt):
        """Nozzles hold their velocity; every emitter on at t appends particles (v_e, C = 0) at
        its lattice points whose sub-cell is empty, while the point's cell holds fewer particles
        than the lattice gives it ('rate': at most floor(acc + rate dt)).  The appends run on one
        thread in a fixed order, so runs are deterministic."""
        g = ti.Vector([ti.f64(c) for c in ti.static(self.gravity)])
        for e in ti.static(self.em):
            for I in ti.grouped(e.occ):
                e.occ[I] = 0
        for _ in range(1):
            for e in ti.static(self.em):
                on = 0
                if self.emitter_active(t, e):
                    on = 1
                self.em_on[e.index] = on
                self.em_count[e.index] = 0
        for p in range(self.n_active[None]):
            x = self.x[p]
            for e in ti.static(self.em):
                s = self.sub_cell(x, e)
                if self.inside(s, e.occ.shape):
                    e.occ[s] = 1
                c = self.emitter_cell(x, e)
                if self.inside(c, e.tgt.shape):
                    if e.tgt[c] > 0:
                        ti.atomic_add(self.em_count[e.index], 1)
                if ti.static(e.set_velocity):
                    if self.emitter_active(t, e) and self.in_region(x, e):
                        ve = ti.Vector([self.real(q) for q in ti.static(e.velocity)])
                        dE = 0.5 * ti.cast(self.m[p], ti.f64) * (ve.cast(ti.f64).norm_sqr()
                                                                 - self.v[p].cast(ti.f64).norm_sqr())
                        ti.atomic_add(self.emitted_energy[None], dE)
                        self.v[p] = ve
                        self.C[p] = ti.Matrix.zero(self.real, self.dim, self.dim)
        for _ in range(1):              # one thread: the appends keep a fixed order
            for e in ti.static(self.em):
                if self.emitter_active(t, e):
                    # 'fill': what left the region's cells since the last step (their lattice points
                    # minus the particles in them); 'rate': floor(acc + rate dt), capped the same way
                    budget = e.slots - self.em_count[e.index]
                    frac = ti.cast(0.0, ti.f64)
                    if ti.static(not e.fill):
                        acc = self.emit_acc[e.index] + ti.f64(e.rate) * dt
                        budget = ti.min(budget, ti.cast(ti.floor(acc), ti.i32))
                        frac = acc - ti.floor(acc)
                    ve = ti.Vector([self.real(q) for q in ti.static(e.velocity)])
                    mass = self.real(e.mass)
                    for k in range(e.k0, e.k1):
                        if budget > 0:
                            s = self.sub_cell(self.slot_x[k], e)
                            if e.occ[s] == 0:
                                xs = self.jitter(s, k, e)
                                n = self.n_active[None]
                                if n < self.n:
                                    self.x[n] = xs
                                    self.v[n] = ve
                                    self.C[n] = ti.Matrix.zero(self.real, self.dim, self.dim)
                                    self.m[n] = mass
                                    self.mat[n] = e.mat
                                    self.n_active[None] = n + 1
                                    if ti.static(self.binned):
                                        self.binning.request_sort()
                                    e.occ[s] = 1
                                    budget -= 1
                                    self.tally[0] += 1
                                    self.emitted_energy[None] += ti.f64(e.mass) * (
                                        0.5 * ve.cast(ti.f64).norm_sqr() - g.dot(xs.cast(ti.f64)))
                                else:
                                    self.tally[2] += 1
                    if ti.static(not e.fill):
                        self.emit_acc[e.index] = frac

    @ti.kernel
    def count_slots(self):
        """Each emitter cell's target: the lattice points in it (set-up, same formula as emit)."""
        for e in ti.static(self.em):
            for k in range(e.k0, e.k1):
                c = self.emitter_cell(self.slot_x[k], e)
                ti.atomic_add(e.tgt[c], 1)

    @ti.func
    def sink_body(self):
        """Delete particles inside sinks: find the first (parallel), then move every survivor
        after it down in one serial pass (stable: the order is kept)."""
        self.first_out[None] = self.n_active[None]
        for p in range(self.n_active[None]):
            if self.in_sinks(self.x[p]):
                ti.atomic_min(self.first_out[None], p)
        for _ in range(1):
            n = self.n_active[None]
            j = self.first_out[None]
            for p in range(self.first_out[None], n):
                if not self.in_sinks(self.x[p]):
                    self.move_particle(p, j)
                    j += 1
            self.tally[1] += n - j
            self.n_active[None] = j
            if ti.static(self.binned):
                if j < n:
                    self.binning.request_sort()

    # ------------------------------------------------------------------ stage kernels
    @ti.kernel
    def emit(self, t: ti.f64, dt: ti.f64):
        self.emit_body(t, dt)

    @ti.kernel
    def sink(self):
        self.sink_body()

    @ti.kernel
    def mark_cells(self):
        self.mark_cells_body()

    @ti.kernel
    def clear_grid(self):
        self.clear_grid_body()

    @ti.kernel
    def p2g(self, colour: ti.i32):
        """Atomic: every live particle.  Binned: the slabs of one colour (0 even, 1 odd)."""
        if ti.static(self.binned):
            self.binning.scatter_colour(colour, 0)
        else:
            self.p2g_body()

    def p2g_stage(self):
        """P2G: float atomics in one launch, or (binned) a re-sort if particles drifted or the
        live set changed, then the even slabs, then the odd ones (one launch each, so the
        scatter is compiled once, not once per colour)."""
        if self.binning is None:
            self.p2g(0)
            return
        self.binning.maybe_sort()
        self.p2g(0)
        self.p2g(1)

    @ti.kernel
    def grid_update(self, dt_: ti.f64):
        self.grid_update_body(ti.cast(dt_, self.real))

    @ti.kernel
    def viscosity(self, dt_: ti.f64):
        self.viscosity_body(ti.cast(dt_, self.real))

    @ti.kernel
    def build_rhs(self, dt_: ti.f64):
        self.build_rhs_body(ti.cast(dt_, self.real))

    @ti.kernel
    def apply_pressure(self):
        self.apply_pressure_body()

    @ti.kernel
    def measure_divergence(self):
        self.measure_divergence_body()

    @ti.kernel
    def extrapolate_start(self):
        self.extrapolate_start_body()

    @ti.kernel
    def extrapolate_layer(self, k: ti.i32):
        self.extrapolate_layer_body(k)

    @ti.kernel
    def extrapolate_finish(self):
        self.extrapolate_finish_body()

    def extrapolate(self):
        """Extend the known face velocities ``layers`` faces into air and solids (one
        launch per round: a kernel with the rounds unrolled takes seconds to compile)."""
        self.extrapolate_start()
        for k in range(1, self.layers + 1):
            self.extrapolate_layer(k)
        self.extrapolate_finish()

    @ti.kernel
    def g2p(self):
        self.g2p_body()

    @ti.kernel
    def advect(self, dt_: ti.f64):
        self.advect_body(ti.cast(dt_, self.real))

    def solve_pressure(self, dt):
        self.last_solve = self.pressure.solve()
        self.last_dt = float(dt)

    def project(self, dt):
        """A q = -dx div u*, u -= grad q (see the module docstring); records the solve."""
        self.build_rhs(dt)
        self.solve_pressure(dt)
        self.apply_pressure()
        self.measure_divergence()

    # ------------------------------------------------------------------ step
    def stage_calls(self, fused=True):
        """(name, callable(dt)) in pipeline order; names match ``effects.plan``.

        ``fused`` is accepted for the Simulation's sake and ignored: a fluid step
        launches some 30 pressure-solver kernels anyway, so fusing the 8 stage kernels
        into two launches saved about 1 % of a 256 x 128 step, while the two big
        kernels took three times as long to compile (21 s against 6 s cold)."""
        calls = []
        if self.em:
            calls.append(("emit", self.emit_stage))
        calls += [("mark_cells", lambda dt: self.mark_cells()),
                 ("clear_grid", lambda dt: self.clear_grid()),
                 ("p2g", lambda dt: self.p2g_stage()),
                 ("grid_update", self.grid_update)]
        if self.viscous:
            calls.append(("viscosity", self.viscosity))
        calls += [("project", self.project),
                  ("extrapolate", lambda dt: self.extrapolate()),
                  ("g2p", lambda dt: self.g2p()),
                  ("advect", self.advect)]
        if self.sinks:
            calls.append(("sink", lambda dt: self.sink()))
        return calls

    def emit_stage(self, dt):
        """Launch ``emit`` while some emitter is on, and once more after the last one stopped
        (to switch the nozzles' inflow boundary off); the substep starts at the sim's t."""
        t = float(self.clock())
        on = self.emitter_on(t)
        if on or self.nozzles_on:
            self.emit(t, dt)
        self.nozzles_on = on

    def max_speed(self) -> float:
        return float(self.vmax2[None]) ** 0.5

    def stable_dt(self, cfl, wave_cfl, max_dt):
        """min(cfl dx / (max|u| + sqrt(5 dx |g|)), viscous bound, max_dt).

        The sqrt(5 dx |g|) term (Bridson, "Fluid Simulation for Computer Graphics")
        bounds the speed gravity adds within one step, so a fluid at rest does not
        take a step that lets it fall several cells.  Explicit viscosity needs
        dt <= dx^2 / (2 dim nu).  There is no wave speed (incompressible)."""
        dt = max_dt
        u = self.max_speed() + math.sqrt(5.0 * self.dx * self.g_norm)
        if u > 0:
            dt = min(dt, cfl * self.dx / u)
        if self.viscous:
            dt = min(dt, self.dx * self.dx / (2.0 * self.dim * self.nu))
        return dt

    # ------------------------------------------------------------------ reads
    @property
    def max_divergence(self) -> float:
        """max |div u| over fluid cells after the last projection (1/s)."""
        return float(self.div_after[None])

    @property
    def divergence_before(self) -> float:
        """max |div u*| over fluid cells before the last projection (1/s)."""
        return float(self.div_before[None])

    def pressure_pa(self):
        """The last pressure in Pa, p = (rho dx / dt) q (numpy, cells; 0 outside fluid)."""
        q = self.pressure.p.to_numpy().astype(float)
        if self.last_dt <= 0:
            return q * float("nan")
        return q * (self.rho * self.dx / self.last_dt)

    def extra_diagnostics(self) -> dict:
        s = self.last_solve
        out = {"pressure_iters": int(s.iterations) if s else 0,
               "pressure_residual": float(s.residual) if s else 0.0,
               "pressure_seconds": float(s.seconds) if s else 0.0,
               "max_divergence": self.max_divergence}
        return out

    def active_count(self) -> int:
        """Live particles (all of them without emitters and sinks)."""
        return int(self.n_active[None]) if self.dynamic else self.n

    def emission_counts(self) -> dict:
        """n_particles, and since frame 0: emitted, removed (by sinks), not_emitted (no room),
        emitted_energy (J, what emitters added: the guard discounts it)."""
        if not self.dynamic:
            return {"n_particles": self.n, "emitted": 0, "removed": 0, "not_emitted": 0, "emitted_energy": 0.0}
        t = self.tally.to_numpy()
        return {"n_particles": int(self.n_active[None]), "emitted": int(t[0]), "removed": int(t[1]),
                "not_emitted": int(t[2]), "emitted_energy": float(self.emitted_energy[None])}

    def capacity_warning(self):
        """One line, the first time emission found no room (None otherwise, and after that)."""
        if not self.em or self.capacity_warned:
            return None
        refused = int(self.tally[2])
        if refused == 0:
            return None
        self.capacity_warned = True
        return (f"{self.scene.source}: max_particles: the capacity of {self.n} particles is full at "
                f"t = {float(self.clock()):.4g} s, so emitters stop emitting ({refused} not emitted so far, "
                f"counted in the not_emitted column); allowed: a larger max_particles, or a sink")

    def particle_fields(self):
        """Every per-particle field (what the binned P2G's sort permutes)."""
        return [self.x, self.v, self.C, self.m, self.mat]

    def checkpoint_fields(self):
        """name -> field: all state a substep carries over (what checkpoints store and restore).

        Particles in their current (sorted) order, the max speed the next dt comes from, the
        face velocities (for inspection: clear_grid zeroes them before P2G), emitter and sink
        state, and for the binned P2G the binning state (rows particles were sorted into,
        slab bounds, the re-sort flag), so a restored run scatters in the same order."""
        out = {k: getattr(self, k) for k in ("x", "v", "C", "m", "mat")}
        out["vmax2"] = self.vmax2
        for i, g in enumerate(self.layout.groups):
            out[f"grid{i}_v"] = g.v
        out.update(self.extra_state_fields())
        if self.binning is not None:
            out.update(self.binning.state_fields())
        return out

    def extra_state_fields(self) -> dict:
        """Device state of emitters and sinks for checkpoints (empty without them)."""
        if not self.dynamic:
            return {}
        out = {"n_active": self.n_active, "tally": self.tally, "emitted_energy": self.emitted_energy}
        if self.em:
            out["emit_acc"] = self.emit_acc
        return out

    def copy_state_from(self, other):
        """Take particle state from another solver of the same scene (e.g. after a scheme change)."""
        for name in ("x", "v", "C", "m", "mat"):
            getattr(self, name).copy_from(getattr(other, name))
        for name, f in self.extra_state_fields().items():
            f.copy_from(other.extra_state_fields()[name])
        if self.binning is not None:
            self.binning.sort()
        self.measure_speed()

    def particle_arrays(self):
        n = self.active_count()
        return {"x": self.x.to_numpy()[:n], "v": self.v.to_numpy()[:n], "material": self.mat.to_numpy()[:n]}
