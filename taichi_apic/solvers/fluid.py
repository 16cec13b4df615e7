"""Incompressible free-surface fluid on a MAC grid, with PIC / FLIP / APIC / RPIC transfers.

The particle <-> grid transfers are the same ``transfers.Transfer`` the MLS-MPM
solver uses, on a ``GridLayout("mac")``: one scalar channel per velocity
component a, sampled at the centres of the faces normal to axis a.  Row a of
C_p is the APIC affine vector c_ap of component a.  One substep::

    mark_cells   cell types: SOLID = wall band or collider (SDF < 0 at the cell centre; a
                 moving collider where it is at t and no static solid is), FLUID = holds a
                 particle, AIR = the rest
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
                 no-slip ('sticky') solids also zero the tangential faces beside them;
                 beside a moving collider the face takes the solid's velocity instead of 0
                 (v_s = v + omega x r at the face: the Neumann condition the projection's
                 right-hand side sees, as a nozzle's inflow): a sticky one's u_f = v_s . e_a, a
                 slip or separate one's normal part only, u_f = (1 - n_a^2) u_f + (v_s . n) n_a
                 with n its surface normal at the face centre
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
                 particles are pushed out of colliders (to SDF >= margin; a moving one where
                 it is at t + dt, and only the velocity relative to it loses its part into
                 the solid) and clamped into the interior of the wall band

Emitters and sinks (``sources.py``, only when the plan has them) add and delete particles
before and after the step; emitter nozzles (``set_velocity``) are an inflow boundary here:
their cells count as SOLID in the projection and the faces beside them carry the nozzle's
velocity, and the pump work of those faces (rho dx^dim q u_n) is added to the sources'
``emitted_energy``, which the guard subtracts.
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
stage (profiling, per-stage timing); the binned P2G launches one per slab colour, and
on CPU the extrapolation's rounds run in one serial launch (``extrapolate``).

Reproducibility.  With the binned P2G a CPU run sums every face in the same order
whatever the thread count's scheduling (the sort is stable, each slab is one serial
task), and the pressure solver's dot products are summed in a fixed order, so two runs
with the same thread count give the same particles bit for bit.
"""

import math

import taichi as ti

from taichi_apic import runtime
from taichi_apic.boundary import POSE_NEXT, POSE_NOW, build_colliders, collider_poses
from taichi_apic.effects import particle_capacity
from taichi_apic.grid import GridLayout, inside
from taichi_apic.particles import ParticleState
from taichi_apic.solvers.base import Solver
from taichi_apic.solvers.pressure import AIR, FLUID, SOLID, PressureSolver
from taichi_apic.stencil import BSpline
from taichi_apic.transfers import Transfer

NOSLIP = 3            # static cell type: a solid with the 'sticky' (no-slip) condition
SEPARATE = 4          # static cell type: a solid the fluid may leave ('separate')
UNKNOWN = 1 << 20     # extrapolation layer of a face that holds no velocity yet
NO_BOX = 1 << 28      # bounds of an empty particle box (lo = NO_BOX, hi = -NO_BOX)
_PBLOCK = 4096        # particles per block of mark_cells' box reduction
PACKING_SLACK = 0.25      # over-packing below this fraction is left alone (sampling noise)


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


@ti.data_oriented
class FluidSolver(Solver):
    kind = "fluid"
    has_loop_choice = True

    def __init__(self, plan, seeded, precision="f32", p2g_mode="atomic", loops=None):
        self.setup_common(plan, precision)
        dim, real = self.dim, self.real
        self.n_init = n0 = len(seeded.x)
        n = particle_capacity(plan, n0)       # allocated particles (the capacity)
        if n0 > n:
            from taichi_apic.scene.loader import SceneError
            raise SceneError(plan.source, "max_particles", f"{n} is below the {n0} particles the bodies start with",
                             f"max_particles >= {n0} (or leave it out for the default capacity)")
        self.p2g_mode = p2g_mode

        # -- material: one density (water only, checked by the loader) ------------
        self.mat_ids = list(plan.used)
        mats = [plan.materials[k] for k in self.mat_ids]
        self.rho = float(mats[0].density)
        mu = max(float(m.viscosity) for m in mats)
        self.viscous = bool(plan.viscous) and mu > 0.0
        self.nu = mu / self.rho if self.viscous else 0.0      # kinematic viscosity (m^2/s)
        # read at run time (``constants.py``): another viscosity or density compiles nothing
        self.nu_c = self.consts.add(self.nu * self.inv_dx * self.inv_dx)
        self.inv_fill_c = self.consts.add(1.0 / (2 * dim * self.rho * self.dx ** dim))
        self.cell_mass_c = self.consts.add(self.rho * self.dx ** dim)

        # -- particle state ---------------------------------------------------------
        self.own_state(ParticleState(dim, real, n, poly=plan.poly_extra, dynamic=plan.dynamic))
        self.vmax2 = ti.field(real, ())

        # -- grid, stencil, transfer --------------------------------------------------
        self.scheme = plan.scheme
        self.order = order = int(plan.order)
        self.stencil = BSpline(order, dim, real)
        self.choose_loops(loops)        # the pressure solve picks its own way, by the grid's size
        self.layout = GridLayout("mac", dim, self.cells, self.dx, real,
                                 need_old=self.scheme in ("flip", "apic_flip"))
        self.transfer = Transfer(self.scheme, self.layout, self.stencil, plan.flip_alpha,
                                 atomic=p2g_mode != "binned", modes=plan.poly_count, consts=self.consts)
        # the same transfer code as a plain interpolator (RK2 advection): PIC's G2P velocity
        self.sampler = Transfer("pic", self.layout, self.stencil, atomic=True)
        self.flip = self.transfer.flip
        self.chan = [FaceChannel(g, real, self.viscous) for g in self.layout.groups]

        # -- forces and boundaries ------------------------------------------------------
        self.colliders = build_colliders(plan, real)      # mesh/polygon ones: SDF node fields
        self.poses = collider_poses(self.colliders)       # moving ones' frames (None: all static)
        self.moving = self.poses is not None
        self.collider_work = ti.field(ti.f64, ()) if self.moving else None   # J, cumulative
        self.movers = [c for c in self.colliders if c.moving]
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

        # -- cells and pressure ---------------------------------------------------------
        ps = plan.pressure
        self.pressure = PressureSolver(dim, self.cells, kind=ps.kind, tol=ps.tol,
                                       max_iters=ps.max_iters, precision=precision,
                                       jacobi_iters=ps.jacobi_iters)
        self.cell_type = self.pressure.cell_type      # written by mark_cells, read by the solve
        self.static_type = ti.field(ti.i32, self.cells)   # AIR / SOLID / NOSLIP, fixed at set-up
        # moving colliders: this substep's solids (static ones plus the moving ones where they
        # are now) and which moving collider holds each cell (-1: none); mark_cells writes both
        self.solid_type = ti.field(ti.i32, self.cells) if self.moving else None
        self.solid_id = ti.field(ti.i32, self.cells) if self.moving else None
        self.div_before = ti.field(real, ())       # max |div u*| over fluid cells (1/s)
        self.div_after = ti.field(real, ())        # max |div u - s| after projection (1/s)
        self.kappa = ps.volume_correction
        self.target = ti.field(real, self.cells) if self.kappa > 0 else None   # s_i (m/s)
        self.last_solve = None
        self.last_dt = 0.0

        # binned (atomic-free) P2G on CPU: particles sorted by cell, slabs of one colour
        # scattered in parallel with plain adds (solvers/binning.py); float atomics otherwise
        self.binned = False
        if p2g_mode == "binned":
            from taichi_apic.solvers.binning import SlabBinning
            if SlabBinning.fits(self):
                self.binning = SlabBinning(self, count=self.state.n_active)
                self.binned = True
            else:
                self.p2g_mode = "atomic"
                self.transfer.atomic = True

        self.init_solids()
        # emitters and sinks (sources.py); nozzles are an inflow boundary of the projection
        self.has_sources = False
        self.src_box = None     # nozzles' cells: (lo, hi) per axis, fixed at set-up
        if plan.dynamic:
            from taichi_apic.sources import ParticleSources
            solid = self.static_type.to_numpy() != AIR
            self.sources = ParticleSources(plan, self.state, solid, self.x_lo, self.x_hi, self.binning, self)
            self.has_sources = self.sources.has_nozzles
            if self.has_sources:
                self.src_cell, self.src_box = self.sources.inflow(solid)
                self.em_on = self.sources.em_on
                self.em_v = self.sources.em_v
                self.emitted_energy = self.sources.emitted_energy
        self.consts.place()
        self.load(seeded)

    # ------------------------------------------------------------------ set-up
    def load(self, s):
        """Seeded particles in, at t = 0: the cells marked for them (so the volume the seeded
        state fills is measured at frame 0 as at any later frame) and no projection yet (a
        reset's first diagnostics row reports none, as a new solver's does)."""
        self.state.load(s, self.x_lo, self.x_hi)
        if self.sources is not None:
            self.sources.reset()
        self.last_solve = None
        self.last_dt = 0.0
        self.div_before[None] = 0
        self.div_after[None] = 0
        self.after_load()
        if self.poses is not None:
            self.poses.update(0.0, 0.0)     # the moving colliders where they start
        self.mark_cells()

    @ti.kernel
    def measure_speed(self):
        """vmax2 = max_p |v_p|^2 (for the first adaptive dt)."""
        self.vmax2[None] = 0
        for p in range(self.state.live()):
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
                    if ti.static(not c.moving):         # moving ones: mark_cells, every substep
                        d, _n = c.sdf_normal(xc)
                        if d < 0.0:
                            t = self.solid_code(c.kind)
            self.static_type[I] = t

    # ------------------------------------------------------------------ helpers
    @ti.func
    def source_at(self, J):
        """Index of the active nozzle whose inflow boundary cell J is, else -1."""
        k = -1
        if inside(J, self.cells):
            e = self.src_cell[J]
            if e >= 0:
                if self.em_on[e] != 0:
                    k = e
        return k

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
        if ti.static(self.moving):
            out = self.moving_solid_face(I, a, u, tL, tR)
        elif tL != AIR and tR != AIR:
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
    def face_x(self, I, a: ti.template()):
        """Centre of face I of component a (metres)."""
        off = ti.Vector([0.0 if d == a else 0.5 for d in ti.static(range(self.dim))])
        return (I.cast(self.real) + off) * self.real(self.dx)

    @ti.func
    def wall_velocity(self, J, I, a: ti.template()):
        """Component a of the velocity of the solid in cell J at face I: the moving collider's
        v_s = v + omega x r there, 0 for a static solid."""
        u = ti.cast(0.0, self.real)
        if inside(J, self.cells):
            k = self.solid_id[J]
            for m in ti.static(range(len(self.movers))):
                if k == m:
                    u = self.movers[m].velocity_at(self.face_x(I, a), POSE_NOW)[a]
        return u

    @ti.func
    def wall_face_velocity(self, J, I, a: ti.template(), u):
        """The velocity face I (component a, fluid value u) takes beside the solid in cell J:
        0 for a static solid; a sticky moving collider's v_s . e_a; a slip or separate one's
        normal part only, ``(1 - n_a^2) u + (v_s . n) n_a`` with n its surface normal at the
        face centre.  The staircase of cells approximates a rotated or curved surface, whose
        normal is not the grid axis: imposing all of v_s . e_a there would let the solid's
        tangential motion (a spinning disk's) drive the fluid.  Where n = +-e_a this is v_s . e_a."""
        out = ti.cast(0.0, self.real)
        if inside(J, self.cells):
            k = self.solid_id[J]
            for m in ti.static(range(len(self.movers))):
                if k == m:
                    xf = self.face_x(I, a)
                    vs = self.movers[m].velocity_at(xf, POSE_NOW)
                    if ti.static(self.movers[m].kind == "sticky"):
                        out = vs[a]
                    else:
                        _d, n = self.movers[m].sdf_normal_at(xf, POSE_NOW)
                        out = (1.0 - n[a] * n[a]) * u + vs.dot(n) * n[a]
        return out

    @ti.func
    def moving_solid_face(self, I, a: ti.template(), u, tL, tR):
        """``solid_face`` with moving solids: the face takes the solid's normal velocity
        (the Neumann condition u.n = u_s.n; a sticky solid's whole v_s . e_a, see
        ``wall_face_velocity``); beside a 'separate' solid only u - u_s into the
        solid is removed.  Between two solids: a moving one's velocity, else 0."""
        L = I - self.unit(a)
        out = u
        if tL != AIR and tR != AIR:
            out = self.wall_velocity(L, I, a)
            if self.solid_id[I] >= 0:
                out = self.wall_velocity(I, I, a)
        elif tL != AIR:
            us = self.wall_face_velocity(L, I, a, u)
            out = us
            if ti.static(self.has_separate):
                if tL == SEPARATE:
                    out = ti.max(u, us)
        elif tR != AIR:
            us = self.wall_face_velocity(I, I, a, u)
            out = us
            if ti.static(self.has_separate):
                if tR == SEPARATE:
                    out = ti.min(u, us)
        return out

    @ti.func
    def noslip_face(self, I, a: ti.template(), u):
        """A face touching a no-slip solid (``beside_noslip``) takes the solid's velocity: 0 for
        a static one, a moving collider's component a at the face."""
        out = u
        if self.beside_noslip(I, a):
            out = 0.0
            if ti.static(self.moving):
                for side in ti.static(range(2)):
                    J = I - side * self.unit(a)
                    if inside(J, self.cells):
                        if self.static_at(J) == NOSLIP and self.solid_id[J] >= 0:
                            out = self.wall_velocity(J, I, a)
                    for b in ti.static(range(self.dim)):
                        if ti.static(b != a):
                            for sg in ti.static((-1, 1)):
                                K = J + sg * self.unit(b)
                                if inside(K, self.cells):
                                    if self.static_at(K) == NOSLIP and self.solid_id[K] >= 0:
                                        out = self.wall_velocity(K, I, a)
        return out

    @ti.func
    def unit(self, a: ti.template()):
        return ti.Vector.unit(self.dim, a, ti.i32)

    @ti.func
    def type_at(self, J):
        """Cell type this step (out of the grid counts as SOLID)."""
        t = SOLID
        if inside(J, self.cells):
            t = self.cell_type[J]
        return t

    @ti.func
    def static_at(self, J):
        """Solid type of cell J (AIR, SOLID, NOSLIP, SEPARATE; out of the grid: SOLID): the
        static solids, or with moving colliders this substep's solids (``solid_type``)."""
        t = SOLID
        if inside(J, self.cells):
            if ti.static(self.moving):
                t = self.solid_type[J]
            else:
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
        return self.sampler.gather(x)

    @ti.func
    def clamp_interior(self, x):
        lo = self.real(self.x_lo)
        hi = ti.Vector([self.real(c) for c in ti.static(self.x_hi)])
        return ti.min(ti.max(x, lo), hi)

    # ------------------------------------------------------------------ stage bodies
    @ti.func
    def mark_cells_body(self):
        """Static solids stay SOLID; a non-solid cell holding a particle is FLUID, else AIR.
        Moving colliders: a non-solid cell whose centre is inside one (at its pose at t) is SOLID
        too, with the mover's condition; a static solid under a mover keeps its own (a sticky
        wall band stays sticky, its faces at rest)."""
        if ti.static(self.moving):
            ti.loop_config(serialize=self.serial)        # (a range-for: a struct-for ignores serialize)
            for I in ti.grouped(ti.ndrange(*self.solid_type.shape)):
                t = self.static_type[I]
                k = -1
                xc = (I.cast(self.real) + self.real(0.5)) * self.real(self.dx)
                if t == AIR:                # a static solid (wall band, collider) stays static
                    for m in ti.static(range(len(self.movers))):
                        d, _n = self.movers[m].sdf_normal_at(xc, POSE_NOW)
                        if d < 0.0:
                            t = self.solid_code(self.movers[m].kind)
                            k = m
                self.solid_type[I] = t
                self.solid_id[I] = k
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(*self.cell_type.shape)):
            t = self.static_type[I]
            if ti.static(self.moving):
                t = self.solid_type[I]
            if t != AIR:
                t = SOLID
            if ti.static(self.has_sources):
                if self.source_at(I) >= 0:
                    t = SOLID               # an inflow boundary: Neumann, u_f = the nozzle velocity
            self.cell_type[I] = t
        hi = ti.Vector([c - 1 for c in ti.static(self.cells)])
        # blocks of particles, each with its own bounding box of cells (no atomics: the
        # box is exact whatever the schedule), then the blocks' boxes combined serially
        n = self.state.live()
        nb = (n + _PBLOCK - 1) // _PBLOCK
        ti.loop_config(block_dim=1, serialize=self.serial)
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
            ti.loop_config(serialize=self.serial)
            for I in ti.grouped(ti.ndrange(*f.m.shape)):
                f.m[I] = 0
                f.v[I] = 0
                if ti.static(self.flip):
                    f.v_old[I] = 0

    @ti.func
    def p2g_particle(self, p, dt):
        """(m u)_af += w_afp m_p (u_ap + c_ap . (x_af - x_p)), m_af += w_afp m_p for particle p
        (float atomics, or plain adds in the binned scatter; dt is unused: no force term)."""
        G = ti.Matrix.zero(self.real, self.dim, self.dim)
        self.transfer.p2g(self.x[p], self.m[p], self.v[p], self.C[p], self.state.modes(p), G, False)

    @ti.func
    def p2g_body(self):
        """Every live particle's P2G in one parallel loop (float atomics)."""
        ti.loop_config(serialize=self.serial)
        for p in range(self.state.live()):
            self.p2g_particle(p, 0)

    @ti.func
    def grid_update_body(self, dt):
        """u_f = (m u)_f / m_f; FLIP u_old = u_f; u_f += dt g_a; solid faces u_f = 0.
        Without moving colliders and nozzles a face without mass stays at the 0 clear_grid
        left, so only ``band(f, layers + 1)`` (every face with mass) is visited."""
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            ga = ti.static(self.gravity[a])
            lo, ext, count = self.band(f, self.layers + 1)
            if ti.static(self.moving or self.has_sources):
                count = 1
                for d in ti.static(range(self.dim)):
                    lo[d] = 0
                    ext[d] = f.shape[d]
                    count *= ext[d]
            g_a = ti.cast(0.0, self.real)      # read from the constants table once, not at every face
            if ti.static(ga != 0.0):
                g_a = self.g_consts[a].get()
            ti.loop_config(serialize=self.serial)
            for t in range(count):
                I = self.band_face(lo, ext, t)
                mi = f.m[I]
                u = ti.cast(0.0, self.real)
                if mi > 0:
                    u = f.v[I] / mi
                if ti.static(self.flip):
                    f.v_old[I] = u
                if ti.static(ga != 0.0):
                    if mi > 0:
                        u += dt * g_a
                u = self.solid_face(I, a, u)
                if ti.static(self.has_noslip):
                    u = self.noslip_face(I, a, u)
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
        k = dt * self.nu_c.get()
        for f in ti.static(self.chan):
            ti.loop_config(serialize=self.serial)
            for I in ti.grouped(ti.ndrange(*f.m.shape)):
                f.tmp[I] = f.v[I]
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            ti.loop_config(serialize=self.serial)
            for I in ti.grouped(ti.ndrange(*f.m.shape)):
                if f.m[I] > 0 and self.static_at(I - self.unit(a)) == AIR and self.static_at(I) == AIR:
                    s = ti.cast(0.0, self.real)
                    ui = f.tmp[I]
                    for d in ti.static(range(self.dim)):
                        for sg in ti.static((-1, 1)):
                            J = I + sg * self.unit(d)
                            if inside(J, f.shape):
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
        return s * self.inv_fill_c.get() - self.real(1.0)

    @ti.func
    def build_rhs_body(self, dt):
        """rhs_i = -(sum_a du_a - s_i) on FLUID cells, 0 elsewhere in the particle box (the
        solver reads no rhs outside its unknowns); div_before = max|div u*|.
        s_i = kappa max(c_i - slack, 0) dx is the volume-drift correction (0 when off or
        dt = 0): over-packed cells are asked to expand at the rate kappa c (1/s).  It does
        not scale with 1/dt, so a faster flow (smaller dt) does not feed it."""
        self.div_before[None] = 0
        lo, ext, count = self.cell_band()
        ti.loop_config(serialize=self.serial)
        for t in range(count):
            I = self.band_face(lo, ext, t)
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
        """u_f -= q_R - q_L on faces between non-solid cells with a FLUID side (q = 0 in AIR);
        every such face lies in ``band(f, 0)``."""
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            lo, ext, count = self.band(f, 0)
            ti.loop_config(serialize=self.serial)
            for t in range(count):
                I = self.band_face(lo, ext, t)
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
        lo, ext, count = self.cell_band()
        ti.loop_config(serialize=self.serial)
        for t in range(count):
            I = self.band_face(lo, ext, t)
            if self.cell_type[I] == FLUID:
                D = self.flux_sum(I)
                if ti.static(self.kappa > 0.0):
                    D -= self.target[I]
                ti.atomic_max(self.div_after[None], ti.abs(D) * self.real(self.inv_dx))
                if ti.static(self.has_sources):
                    self.add_pump_work(I)
                if ti.static(self.moving):
                    self.add_solid_work(I)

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
                          self.cell_mass_c.get_as(ti.f64) * ti.cast(self.pressure.p[I], ti.f64) * w)

    @ti.func
    def add_solid_work(self, I):
        """The work moving solids' faces do on fluid cell I this step, rho dx^dim q_I u_n (as a
        nozzle's pump work), into collider_work (the guard discounts it)."""
        w = ti.cast(0.0, ti.f64)
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            L = I - self.unit(a)
            R = I + self.unit(a)
            if inside(L, self.cells):
                if self.solid_id[L] >= 0:
                    w += ti.cast(f.v[I], ti.f64)
            if inside(R, self.cells):
                if self.solid_id[R] >= 0:
                    w -= ti.cast(f.v[R], ti.f64)
        if w != 0.0:
            ti.atomic_add(self.collider_work[None],
                          self.cell_mass_c.get_as(ti.f64) * ti.cast(self.pressure.p[I], ti.f64) * w)

    @ti.func
    def band(self, f: ti.template(), m):
        """Faces of channel f within m faces of the particle box (a face's index runs from its
        lower cell to one past its upper one): (lo, extents, count).  No face outside the box
        widened by ``layers`` is known or becomes known, and every face with mass lies within
        the stencil's reach (at most 2 faces) of a particle's cell, so the extrapolation's
        passes visit only ``band(f, layers + 1)`` and leave the zero velocity elsewhere."""
        return self.box_range(m, 1 + m, f.shape)

    @ti.func
    def cell_band(self):
        """The cells of the particle box (every FLUID cell is in it): (lo, extents, count)."""
        return self.box_range(0, 0, self.cells)

    @ti.func
    def box_range(self, below, above, shape: ti.template()):
        """The particle box from ``below`` under its first cell to ``above`` past its last,
        clipped to an array of ``shape``: (lo, extents, count)."""
        lo = ti.Vector.zero(ti.i32, self.dim)
        ext = ti.Vector.zero(ti.i32, self.dim)
        count = 1
        for d in ti.static(range(self.dim)):
            lo[d] = ti.max(self.box[0, d] - below, 0)
            ext[d] = ti.max(ti.min(self.box[1, d] + above, shape[d] - 1) + 1 - lo[d], 0)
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
    def extrapolate_face(self, f: ti.template(), I, op: ti.template(), k):
        """One face of an extrapolation pass: ``op`` 0 start, 1 round k, 2 finish."""
        a = ti.static(f.a)
        if ti.static(op == 0):
            # faces with a FLUID side are known (layer 0), all others unknown
            lay = UNKNOWN
            if self.type_at(I - self.unit(a)) == FLUID or self.type_at(I) == FLUID:
                lay = 0
            if ti.static(self.has_sources):
                if self.source_at(I - self.unit(a)) >= 0 or self.source_at(I) >= 0:
                    lay = 0             # the nozzle's boundary velocity (set in grid_update)
            f.layer[I] = lay
        elif ti.static(op == 1):
            # an unknown face with neighbours known before this round takes their mean
            if f.layer[I] == UNKNOWN:
                s = ti.cast(0.0, self.real)
                c = 0
                for d in ti.static(range(self.dim)):
                    for sg in ti.static((-1, 1)):
                        J = I + sg * self.unit(d)
                        if inside(J, f.shape):
                            if f.layer[J] < k:
                                s += f.v[J]
                                c += 1
                if c > 0:
                    f.v[I] = s / c
                    f.layer[I] = k
        else:
            lay = f.layer[I]
            if lay == UNKNOWN:
                f.v[I] = 0.0
            elif lay > 0:
                sL = self.static_at(I - self.unit(a)) != AIR
                sR = self.static_at(I) != AIR
                if sL != sR:
                    f.v[I] = self.solid_face(I, a, f.v[I])
                if ti.static(self.has_noslip):
                    f.v[I] = self.noslip_face(I, a, f.v[I])

    @ti.func
    def extrapolate_pass(self, op: ti.template(), k, serial: ti.template()):
        """One extrapolation pass over every channel's band: a parallel loop over the band's
        faces numbered row-major, or (``serial``, inside a serialized loop) plain nested loops
        per axis, which spare the per-face index division."""
        for f in ti.static(self.chan):
            m = self.layers + 1
            if ti.static(op == 1):
                m = k
            lo, ext, count = self.band(f, m)
            if ti.static(serial):
                if ti.static(self.dim == 2):
                    for i in range(lo[0], lo[0] + ext[0]):
                        for j in range(lo[1], lo[1] + ext[1]):
                            self.extrapolate_face(f, ti.Vector([i, j]), op, k)
                else:
                    for i in range(lo[0], lo[0] + ext[0]):
                        for j in range(lo[1], lo[1] + ext[1]):
                            for n in range(lo[2], lo[2] + ext[2]):
                                self.extrapolate_face(f, ti.Vector([i, j, n]), op, k)
            else:
                ti.loop_config(serialize=self.serial)
                for t in range(count):
                    self.extrapolate_face(f, self.band_face(lo, ext, t), op, k)

    @ti.func
    def extrapolate_start_body(self):
        """Faces with a FLUID side are known (layer 0), all others unknown (in the band)."""
        self.extrapolate_pass(0, 0, False)

    @ti.func
    def extrapolate_layer_body(self, k):
        """Round k: an unknown face with neighbours known before this round (same
        component, 2 dim face neighbours) takes their mean and becomes layer k.  Reads
        only faces of layer < k and writes only unknown ones, so one pass is race-free.
        Layer-k faces lie within k faces of the particle box; their neighbours within k + 1,
        where extrapolate_start set the layers."""
        self.extrapolate_pass(1, k, False)

    @ti.func
    def extrapolate_finish_body(self):
        """Faces still unknown get 0; extrapolated air | solid faces lose the part into the
        solid (0 for slip walls); no-slip solids zero every extrapolated face beside them.
        (Faces outside the band hold no mass, so grid_update left them at 0 already.)"""
        self.extrapolate_pass(2, 0, False)

    @ti.func
    def g2p_body(self):
        """u_p, C_p from the transfer (PIC / FLIP blend / APIC / RPIC); vmax2 = max |u_p|^2."""
        self.vmax2[None] = 0
        ti.loop_config(serialize=self.serial)
        for p in range(self.state.live()):
            v_new, C_new, _grad, P_new, _move = self.transfer.g2p(self.x[p], self.v[p])
            self.v[p] = v_new
            self.C[p] = C_new
            if ti.static(self.transfer.poly):
                self.P[p] = P_new
            ti.atomic_max(self.vmax2[None], v_new.norm_sqr())

    @ti.func
    def advect_body(self, dt):
        """x <- x + dt u(x + dt/2 u(x)) (u: grid velocity); out of colliders, into the interior."""
        ti.loop_config(serialize=self.serial)
        for p in range(self.state.live()):
            x0 = self.x[p]
            u0 = self.v[p]                  # PIC / APIC / RPIC: the gathered grid velocity
            if ti.static(self.flip):
                u0 = self.sample(x0)
            xm = self.clamp_interior(x0 + self.real(0.5) * dt * u0)
            x1 = x0 + dt * self.sample(xm)
            v = self.v[p]
            for c in ti.static(self.colliders):
                if ti.static(c.moving):
                    # out of the solid where it is at t + dt; the velocity relative to it
                    # loses its part into the solid
                    d, n = c.sdf_normal_at(x1, POSE_NEXT)
                    if d < self.real(self.margin):
                        x1 += (self.real(self.margin) - d) * n
                        vs = c.velocity_at(x1, POSE_NEXT)
                        vn = (v - vs).dot(n)
                        if vn < 0.0:
                            v -= vn * n
                else:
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

    # ------------------------------------------------------------------ stage kernels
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

    @ti.kernel
    def extrapolate_serial(self):
        """The whole extrapolation in one serial launch (CPU): a round reads only faces of
        earlier layers and writes only unknown ones, so in place and in any order it gives
        the parallel rounds' result bit for bit."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            self.extrapolate_pass(0, 0, True)
            for k in range(1, self.layers + 1):
                self.extrapolate_pass(1, k, True)
            self.extrapolate_pass(2, 0, True)

    def extrapolate(self):
        """Extend the known face velocities ``layers`` faces into air and solids.  CPU: one
        serial launch (the passes over the particle box's band are short: thread hand-offs
        between them cost more than the second thread saves; 256^2 dam break 1.1 -> 0.5 ms,
        64^3 9.9 -> 3.5 ms on a loaded 2-vCPU machine).  GPU: one launch per round (a kernel
        with the rounds unrolled takes seconds to compile)."""
        if runtime.is_cpu():
            self.extrapolate_serial()
            return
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
    # One stage kernel (or a few) per plan stage: a fluid step launches some 30 pressure-
    # solver kernels anyway, so fusing the 8 stage kernels into two launches saved about
    # 1 % of a 256 x 128 step, while the two big kernels took three times as long to
    # compile (21 s against 6 s cold); ``fusable`` is empty.
    def stage_mark_cells(self, t, dt):
        self.mark_cells()

    def stage_clear_grid(self, t, dt):
        self.clear_grid()

    def stage_p2g(self, t, dt):
        self.p2g_stage()

    def stage_grid_update(self, t, dt):
        self.grid_update(dt)

    def stage_viscosity(self, t, dt):
        self.viscosity(dt)

    def stage_project(self, t, dt):
        self.project(dt)

    def stage_extrapolate(self, t, dt):
        self.extrapolate()

    def stage_g2p(self, t, dt):
        self.g2p()

    def stage_advect(self, t, dt):
        self.advect(dt)

    def max_speed(self) -> float:
        return float(self.vmax2[None]) ** 0.5

    def stable_dt(self, cfl, wave_cfl, max_dt):
        """min(cfl dx / (max|u| + sqrt(5 dx |g|) + max|v_solid|), viscous bound, max_dt)
        (v_solid: the moving colliders' surface speed, ``Solver.solid_speed``).

        The sqrt(5 dx |g|) term (Bridson, "Fluid Simulation for Computer Graphics")
        bounds the speed gravity adds within one step, so a fluid at rest does not
        take a step that lets it fall several cells.  Explicit viscosity needs
        dt <= dx^2 / (2 dim nu).  There is no wave speed (incompressible)."""
        dt = max_dt
        g_norm = math.sqrt(sum(g * g for g in self.gravity))        # the scene's, as renumber left it
        u = self.max_speed() + math.sqrt(5.0 * self.dx * g_norm)
        u += self.solid_speed()         # a moving collider's surface: at most cfl cells a step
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

    def own_diagnostics(self) -> dict:
        s = self.last_solve
        return {"pressure_iters": int(s.iterations) if s else 0,
                "pressure_residual": float(s.residual) if s else 0.0,
                "pressure_seconds": float(s.seconds) if s else 0.0,
                "max_divergence": self.max_divergence}

    def own_fields(self) -> dict:
        """The max speed the next dt comes from, and the face velocities (for inspection:
        clear_grid zeroes them before P2G)."""
        out = {"vmax2": self.vmax2}
        if self.collider_work is not None:
            out["collider_work"] = self.collider_work
        for i, g in enumerate(self.layout.groups):
            out[f"grid{i}_v"] = g.v
        return out

    @ti.kernel
    def pull(self, dt_: ti.f64, c: ti.types.vector(3, ti.f64), strength: ti.f64, radius: ti.f64):
        """The playground's pull on the faces: component a of a face within ``radius`` of c
        accelerates toward c (a damped spring, per component).  It runs before the projection,
        which keeps the pulled flow divergence-free."""
        dt = ti.cast(dt_, self.real)
        k = ti.cast(strength, self.real)
        target = ti.Vector([ti.cast(c[d], self.real) for d in ti.static(range(self.dim))])
        for f in ti.static(self.chan):
            a = ti.static(f.a)
            off = ti.Vector([0.0 if d == a else 0.5 for d in ti.static(range(self.dim))])
            for I in ti.grouped(f.v):
                if f.m[I] > 0:
                    r = target - (I.cast(self.real) + off) * self.real(self.dx)
                    if r.norm() < radius:
                        u = f.v[I]
                        f.v[I] = u + dt * (k * r[a] - 2.0 * ti.sqrt(k) * u)
