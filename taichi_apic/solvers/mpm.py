"""MLS-MPM (Hu et al. 2018) on a collocated grid, any dimension, any mix of materials.

One substep, each stage one kernel with explicit inputs::

    p2g          (m v)_i += w_ip (m_p v_p + (m_p A(C_p) - dt V0_p D^-1 tau_p)(x_i - x_p)),  m_i += w_ip m_p
    grid_update  v_i = (m v)_i / m_i + dt g;  walls;  colliders (moving ones: relative to the
                 solid's velocity, v_i <- v_s + bc(v_i - v_s));  accumulators back to zero
    g2p          v_p, C_p from the transfer;  F_p <- (I + dt grad v) F_p  (J_p for water);  x_p += dt v_move
                 (v_p; APIC/FLIP: the grid velocity, + ASFLIP's correction)
    plasticity   plastic materials only (snow, sand, viscoplastic): the return mapping of F_p

The solver is built from the plan (``effects.plan``) and implements the contract of
``solvers/base.py``; emitters and sinks (``sources.py``) run before and after the step.
Each stage body is a ``ti.func``; the stage kernels call one body each (for
profiling and per-stage timing) and ``substep`` calls them all in one launch
(the default: on a 2-core VM a launch costs more than a short stage).  The
grid keeps P2G's accumulators apart from the velocities G2P reads, so the
grid update also clears the accumulators and no clearing pass is needed.  With
the binned P2G the grid update visits only the box of nodes that P2G wrote (its
slab tasks record it), joined with the box the last update left nonzero: the
rest of the grid is zero throughout.

``A(C)`` comes from the transfer scheme (C for APIC, skew C for RPIC, 0 for
PIC/FLIP); ``tau`` is the Kirchhoff stress of the particle's material.  What a
scene does not use (a material model, plasticity, gravity, colliders, FLIP's
old-velocity copy) is left out at compile time through ``ti.static``.

P2G has two loop shells: ``atomic`` (one parallel loop, float atomics; what a
GPU wants) and ``binned`` (particles kept sorted by cell; the grid is cut into
slabs along axis 0 and slabs of one colour are scattered in parallel with plain
adds, since same-colour slabs never share a node).  On CPU ``binned`` avoids
Taichi's compare-and-swap float atomics.

On CPU a small scene's step runs every loop serialised on the launching thread
(``runtime.serial_loops``, chosen at set-up from the particle capacity and what its
materials cost: ``material_work``): each parallel loop costs a thread-pool hand-off
that a short loop does not earn back.  A larger binned step on the pool runs as one
team loop (fused steps on CPU; not with mirror walls, whose folds run as loops of their own,
nor on a GPU, which has no pool to keep awake) (``solvers/team.py``, ``team_substep``): one task per CPU thread walks the
stages, claiming chunks of each (slabs, grid lines, runs of particles) and waiting
at a barrier between stages, so a substep wakes the pool once instead of once per
loop, and a thread that wakes late joins the stage the others are in.  The binned
scatter keeps its slab order in every mode: results agree to round-off (LLVM
compiles a serial loop, a team's task and the pool's per-iteration body apart),
bit for bit in the binned 2D runs tested.
"""

import taichi as ti

from taichi_apic import materials as materials_mod
from taichi_apic.boundary import build_colliders, collider_poses
from taichi_apic.effects import particle_capacity
from taichi_apic.grid import GridLayout
from taichi_apic.particles import ParticleState
from taichi_apic.runtime import is_cpu
from taichi_apic.solvers.base import Solver
from taichi_apic.stencil import BSpline
from taichi_apic.solvers.binning import TASK
from taichi_apic.transfers import Transfer

TEAM_PARTICLES = 1024   # particles a chunk of the team step's G2P
TEAM_CHUNKS = 8         # chunks of the team step's grid update per CPU thread
# slab tasks per colour and CPU thread: the team step's threads claim slabs as they come, so a
# thread that wakes late still finds some (2D water at 131072 particles, five runs alternating:
# 38.8-57.7 M/s with one, 46.6-56.1 with four).  Serial steps keep the same slabs, so the sums,
# and their order, are the team's
SLABS_PER_THREAD = 4
POLAR_WORK_3D = 400     # a 3D polar decomposition, in stencil visits (``material_work``)
RETURN_MAP_WORK_3D = 500


@ti.data_oriented
class MPMSolver(Solver):
    kind = "mpm"
    has_elastic_energy = True
    has_solid_test = True
    has_loop_choice = True
    fusable = ("p2g", "grid_update", "g2p", "plasticity")

    def __init__(self, plan, seeded, precision="f32", p2g_mode="atomic", loops=None):
        self.setup_common(plan, precision)
        dim, real = self.dim, self.real
        self.p2g_mode = p2g_mode
        self.n_init = len(seeded.x)

        # -- materials present (by particle index into the plan's materials) -------
        used = list(plan.used)
        mats = plan.materials
        self.mat_ids = used
        # each material's model; the kernels branch over groups of materials whose code is
        # alike (``materials.group``): one branch, each number read from the material's row
        self.models, self.groups = materials_mod.build_groups(mats, used, dim, real, self.consts)
        self.rho = {k: float(mats[k].density) for k in used}
        self.rho_c = [g.slot(self.consts, [self.rho[k] for k in g.ids]) for g in self.groups]
        self.single = len(self.groups) == 1
        self.uses_F = any(m.uses_F for m in self.models.values())
        self.uses_J = any(m.uses_J for m in self.models.values())
        self.plastic = any(m.plastic for m in self.models.values())
        # viscous water reads the velocity gradient; RPIC stores only C's skew part, so the
        # full grad v is kept apart for the stress (nothing extra for any other scene)
        self.keep_grad_v = (plan.scheme == "rpic"
                            and any(m.uses_velocity_gradient for m in self.models.values()))
        self.time_step_bounds(mats)

        # -- particle state ---------------------------------------------------
        self.own_state(ParticleState(dim, real, particle_capacity(plan, len(seeded.x)), F=self.uses_F,
                                     J=self.uses_J, Jp=self.plastic, grad_v=self.keep_grad_v,
                                     poly=plan.poly_extra, dynamic=plan.dynamic))

        # -- grid, stencil, transfer -----------------------------------------
        order = plan.order
        if order < 2:
            raise ValueError("MLS-MPM needs a quadratic or cubic B-spline (transfer.order = 2 or 3)")
        self.stencil = BSpline(order, dim, real)
        # a small scene's step: its loops on the launching thread (Solver.choose_loops)
        self.choose_loops(loops)
        self.layout = GridLayout("collocated", dim, self.cells, self.dx, real,
                                 need_old=plan.scheme in ("flip", "apic_flip"), split=True)
        self.grid = self.layout.groups[0]
        self.transfer = Transfer(plan.scheme, self.layout, self.stencil, plan.flip_alpha,
                                 atomic=(p2g_mode == "atomic"), modes=plan.poly_count, beta=plan.position_beta,
                                 consts=self.consts)
        self.D_inv = self.transfer.D_inv
        self.D_inv_rho = [g.slot(self.consts, [self.D_inv / self.rho[k] for k in g.ids])    # MLS stress
                          for g in self.groups]

        self.colliders = build_colliders(plan, real)      # mesh/polygon ones: SDF node fields
        self.poses = collider_poses(self.colliders)       # moving ones' frames (None: all static)
        self.collider_work = ti.field(ti.f64, ()) if self.poses is not None else None   # J, cumulative
        self.vmax2 = ti.field(real, ())           # max |v_p|^2 after the last G2P
        self.hmax = ti.field(real, ())            # largest snow hardening factor (plastic scenes)
        self.hmax[None] = 1.0
        self.hardens = any(hasattr(m, "hardening") for m in self.models.values())
        # keep particles where the stencil stays on the grid: nodes floor(X - shift) ..
        # floor(X - shift) + order must lie in [0, cells].  Quadratic: X in [0.5, cells - 0.5)
        # is enough, [1, cells - 1] leaves half a cell; cubic needs X in [1, cells - 1), so it
        # keeps 0.01 cell more (float rounding of x / dx must not reach node -1 or cells + 1)
        edge = 1.0 if order == 2 else 1.01
        self.x_lo = edge * self.dx
        self.x_hi = tuple(s - edge * self.dx for s in self.size)

        self.mirror = plan.mirror_walls            # slip walls fold in their mirror images
        self.binned = False
        self.team = None                          # the fused step as one team loop (pool, binned)
        self.G = None                             # binned P2G: per-particle stress affine momentum
        self.stress_pass = False                  # ... computed in a pass of its own (3D solids)
        if p2g_mode == "binned":
            from taichi_apic.solvers.binning import SlabBinning
            if SlabBinning.fits(self):
                self.binning = SlabBinning(self, count=self.state.n_active, box=True,
                                           per_thread=SLABS_PER_THREAD)
                self.binned = True
                if not self.serial and not self.mirror and is_cpu():    # a GPU has no thread pool
                    from taichi_apic.solvers.team import Team
                    self.team = Team(stages=6)
                if dim == 3 and self.uses_F and not self.serial:    # serial: one scatter, stress inline
                    self.stress_pass = True
                    self.G = ti.Matrix.field(dim, dim, real, self.n)
            else:
                self.p2g_mode = "atomic"
                self.transfer.atomic = True

        # binned: the grid update visits only the box of nodes this P2G wrote, joined with the
        # box the last update left nonzero (``node_box``: lo, hi); everything outside it is
        # zero (v, the accumulators, FLIP's dv), so the grid reads as after a whole-grid pass
        self.node_box = ti.Vector.field(dim, ti.i32, 2)
        self.node_box_u = ti.Vector.field(dim, ti.i32, 2)    # this update's nodes (the join)

        if plan.dynamic:       # emitters and sinks (sources.py)
            from taichi_apic.sources import ParticleSources
            self.sources = ParticleSources(plan, self.state, self.solid_cells(), self.x_lo, self.x_hi,
                                           self.binning, self)
        self.consts.place()
        self.load(seeded)

    # ------------------------------------------------------------------ set-up
    def time_step_bounds(self, mats):
        """What ``stable_dt`` reads of the materials: the P-wave speed of each (snow's grows with
        sqrt(h) as it hardens; sand and viscoplastic paste do not harden, their return mappings
        only lower the stress) and the explicit viscosity's kinematic nu = eta / rho of the
        most diffusive viscous material."""
        used = self.mat_ids
        self.max_wave_speed = max(mats[k].wave_speed for k in used)
        self.wave_speeds = [(mats[k].wave_speed, hasattr(self.models[k], "hardening")) for k in used]
        self.nu_max = max((float(mats[k].viscosity) / self.rho[k] for k in used
                           if self.models[k].uses_velocity_gradient), default=0.0)

    def renumbered_materials(self, plan) -> dict:
        """Each material's numbers in place: the model built anew into a table that only collects
        its numbers, the same compiled code required (``materials.group.code_signature``)."""
        from taichi_apic.constants import Constants
        from taichi_apic.materials.group import code_signature, constants_of
        out = {}
        for k in self.mat_ids:
            new = plan.materials[k]
            if float(new.density) != self.rho[k]:
                raise ValueError(f"materials.{new.name}.density: {self.rho[k]:g} -> {float(new.density):g}; the "
                                 f"particles' masses were seeded from it; build a new solver")
            model = materials_mod.build(new, self.dim, self.real, Constants(self.real, numbers_only=True))
            if code_signature(model) != code_signature(self.models[k]):
                raise ValueError(f"materials.{new.name}: the new numbers change the compiled code "
                                 f"(a model, a zero viscosity, n = 1, ...); build a new solver")
            out.update({c.index: float(n) for c, n in zip(constants_of(self.models[k]), constants_of(model))})
        return out

    def renumber(self, plan):
        super().renumber(plan)
        self.time_step_bounds(plan.materials)

    def load(self, s):
        """Seeded particles in (x clamped where G2P keeps particles, so the first P2G's stencil
        stays on the grid: a particle at x = 0 would write node -1), undeformed."""
        self.state.load(s, self.x_lo, self.x_hi)
        if self.sources is not None:
            self.sources.reset()
        self.hmax[None] = 1.0                 # undeformed: no snow hardened yet (the first dt reads it)
        self.after_load()

    def copy_state_from(self, other):
        """Another solver's particles, and the hardening its next dt would have read (a new
        solver's 1 would let hardened snow take an elastic-wave step too long for it)."""
        super().copy_state_from(other)
        if isinstance(other, MPMSolver):
            self.hmax[None] = other.hmax[None]

    @ti.func
    def whole_box(self):
        """The next grid update visits every node (after anything but P2G wrote the grid)."""
        self.node_box[0] = ti.Vector([0] * self.dim)
        self.node_box[1] = ti.Vector([k for k in ti.static(self.cells)])

    @ti.kernel
    def whole_grid(self):
        self.whole_box()

    def after_load(self):
        super().after_load()
        self.whole_grid()

    @property
    def teamed(self) -> bool:
        """Whether the fused step runs as one team loop (``team_substep``)."""
        return self.team is not None

    def material_work(self):
        """3D deformation-gradient materials: a polar decomposition for the stress, and for the
        plastic ones an SVD for the return mapping, each particle-substep.  Measured serially
        on 2 vCPUs: 3D water 0.10 us a particle-substep (81 visits: 1.2 ns each), the jelly
        block 0.62 us, snow 1.3 us, so the polar decomposition counts as 400 visits and the
        return mapping as 500 more (2D's closed-form polar decomposition is cheap)."""
        if self.dim != 3 or not self.uses_F:
            return 0
        return POLAR_WORK_3D + (RETURN_MAP_WORK_3D if self.plastic else 0)

    def solid_cells(self):
        """Cells no particle may be emitted into (numpy bool): the wall band and every
        collider (SDF < 0 at the cell centre), as the fluid marks its static solids."""
        f = ti.field(ti.i32, self.cells)
        self._mark_solid_cells(f)
        return f.to_numpy() != 0

    @ti.kernel
    def _mark_solid_cells(self, out: ti.template()):
        for I in ti.grouped(out):
            t = 0
            for d in ti.static(range(self.dim)):
                if I[d] < self.wall or I[d] >= self.cells[d] - self.wall:
                    t = 1
            if ti.static(len(self.colliders) > 0):
                xc = (I.cast(self.real) + self.real(0.5)) * self.real(self.dx)
                for c in ti.static(self.colliders):
                    if ti.static(not c.moving):         # a moving solid leaves its cells again
                        d, _n = c.sdf_normal(xc)
                        if d < 0.0:
                            t = 1
            out[I] = t

    @ti.kernel
    def measure_speed(self):
        """vmax2 = max_p |v_p|^2 (for the first adaptive dt)."""
        self.vmax2[None] = 0
        for p in range(self.state.live()):
            ti.atomic_max(self.vmax2[None], self.v[p].norm_sqr())

    # ------------------------------------------------------------------ stages
    @ti.func
    def stress_affine(self, p, dt):
        """G_p = -dt V0_p D^-1 tau_p, the MLS-MPM stress as an affine momentum.

        The material gets the full velocity gradient of the last G2P: C_p, or under RPIC
        (whose C_p is skew only) the ``grad_v`` kept for viscous materials."""
        F, J, Jp, grad_v = self.state.deformation(p)
        G = ti.Matrix.zero(self.real, self.dim, self.dim)
        for i, g in ti.static(enumerate(self.groups)):
            if ti.static(self.single) or g.holds(self.material[p]):
                row = g.row(self.material[p])
                tau = g.model.kirchhoff(F, J, Jp, grad_v, row)
                G = (-dt * self.D_inv_rho[i].get(row) * self.m[p]) * tau
        return G

    @ti.func
    def p2g_particle(self, p, dt):
        G = ti.Matrix.zero(self.real, self.dim, self.dim)
        if ti.static(self.stress_pass):
            G = self.G[p]
        else:
            G = self.stress_affine(p, dt)
        self.transfer.p2g(self.x[p], self.m[p], self.v[p], self.C[p], self.state.modes(p), G, True)

    @ti.func
    def p2g_body(self, dt):
        """Scatter momentum, mass and MLS stress of every particle.

        Binned 3D solids on the thread pool: the stress is one pass of its own into ``G``, so
        that the scatter, which the two slab colours each inline, carries no copy of the
        material's stress (a 3D polar decomposition: compiling it twice was most of a cold 3D
        start), and so that the decompositions are shared evenly between the threads whatever
        the slabs hold (the team step's stage 0 too).  In 2D, for water's cheap stress, and with
        serial loops (where the scatter is inlined once: ``SlabBinning.scatter``), the scatter
        computes it inline and saves the pass."""
        if ti.static(self.binned):
            if ti.static(self.stress_pass):
                ti.loop_config(serialize=self.serial)
                for p in range(self.state.live()):
                    self.G[p] = self.stress_affine(p, dt)
            self.binning.scatter(dt)
        else:
            ti.loop_config(serialize=self.serial)
            for p in range(self.state.live()):
                self.p2g_particle(p, dt)

    @ti.kernel
    def p2g(self, dt_: ti.f64):
        self.p2g_body(ti.cast(dt_, self.real))

    @ti.func
    def domain_bc(self, I, v):
        """Wall band of ``wall_cells`` nodes on each side: sticky, slip or separate."""
        out = v
        for d in ti.static(range(self.dim)):
            lo = I[d] < self.wall
            hi = I[d] > self.cells[d] - self.wall
            if ti.static(self.boundary == "sticky"):
                if lo or hi:
                    out = ti.zero(out)
            elif ti.static(self.boundary == "slip"):
                if lo or hi:
                    out[d] = 0.0
            else:
                if (lo and out[d] < 0) or (hi and out[d] > 0):
                    out[d] = 0.0
        return out

    @ti.func
    def grid_update_body(self, dt):
        """v_i = (m v)_i / m_i + dt g, then walls and colliders; FLIP: dv_i = v_i - v_i^old.
        Reads and zeroes P2G's accumulators.  Mirror walls: ``mirror_update_body``."""
        if ti.static(self.mirror):
            self.mirror_update_body(dt)
        else:
            self.plain_update_body(dt)

    @ti.func
    def plain_update_body(self, dt):
        if ti.static(self.binned):
            self.join_box()
            # one task per CPU thread (Taichi's blocks are >= 512 iterations: one task a block), each
            # an equal share of the box's lines (all axes but the last), serially: no division
            # per node
            lines = self.box_lines()
            T = ti.static(self.binning.cpu_threads)
            ti.loop_config(serialize=self.serial)
            for it in range(T * TASK):
                if it % TASK == 0:
                    t = it // TASK
                    self.update_lines(lines * t // T, lines * (t + 1) // T, dt)
        else:
            g = self.gravity_vector(self.real)      # read once, not at every node
            ti.loop_config(serialize=self.serial)        # (a range-for: a struct-for ignores serialize)
            for I in ti.grouped(ti.ndrange(*self.grid.m.shape)):
                self.update_node(I, dt, g)

    @ti.func
    def join_box(self):
        """Binned: the nodes this update visits (``node_box_u``), P2G's box joined with the
        last one, and P2G's box kept for the next update.  Straight-line code."""
        lo, hi = self.binning.scatter_box()
        hi += self.stencil.support - 1
        top = ti.Vector([c for c in ti.static(self.cells)])
        lo, hi = ti.max(lo, 0), ti.min(hi, top)
        self.node_box_u[0] = ti.min(lo, self.node_box[0])
        self.node_box_u[1] = ti.max(hi, self.node_box[1])
        self.node_box[0], self.node_box[1] = lo, hi

    @ti.func
    def box_lines(self):
        """Lines of the update's box (``node_box_u``): node rows along the last axis."""
        ext = ti.max(self.node_box_u[1] - self.node_box_u[0] + 1, 0)
        lines = 1
        for d in ti.static(range(self.dim - 1)):
            lines *= ext[d]
        return lines

    @ti.func
    def update_lines(self, l0, l1, dt):
        """The plain update of lines l0 .. l1-1 of the box ``node_box_u``, serially (gravity read
        from the constants table once, not at every node: a node's stores may alias it)."""
        g = self.gravity_vector(self.real)
        u_lo = self.node_box_u[0]
        ext = ti.max(self.node_box_u[1] - u_lo + 1, 0)
        for line in range(l0, l1):
            I = u_lo
            r = line
            for q in ti.static(range(self.dim - 1)):
                d = ti.static(self.dim - 2 - q)
                I[d] = u_lo[d] + r % ext[d]
                r = r // ext[d]
            for j in range(ext[self.dim - 1]):
                I[self.dim - 1] = u_lo[self.dim - 1] + j
                self.update_node(I, dt, g)

    @ti.func
    def update_node(self, I, dt, g):
        """One node of the plain update (``plain_update_body``); ``g`` the gravity vector."""
        mi = self.grid.m[I]
        vi = ti.Vector.zero(self.real, self.dim)
        dvi = ti.Vector.zero(self.real, self.dim)
        if mi > 0:
            inv = 1.0 / mi
            vi = self.grid.mv[I] * inv
            if ti.static(self.has_gravity):
                vi += dt * g
            vi = self.domain_bc(I, vi)
            vi = self.collider_bc(I, mi, vi)
            if ti.static(self.grid.has_dv):
                dvi = vi - self.grid.mv_old[I] * inv
        self.store_node(I, vi, dvi)

    @ti.func
    def collider_bc(self, I, mi, v):
        """Node I's velocity after every collider's condition (compiled only with colliders).  A
        moving solid may do work: the kinetic energy its condition gives the node goes into
        collider_work (the guard discounts it)."""
        out = v
        if ti.static(len(self.colliders) > 0):
            xi = I.cast(self.real) * self.real(self.dx)
            for c in ti.static(self.colliders):
                if ti.static(c.moving):
                    v_in = out
                    out = c.project(xi, out)
                    dE = self.real(0.5) * mi * (out.norm_sqr() - v_in.norm_sqr())
                    if dE != 0.0:
                        ti.atomic_add(self.collider_work[None], ti.cast(dE, ti.f64))
                else:
                    out = c.project(xi, out)
        return out

    @ti.func
    def store_node(self, I, vi, dvi):
        """Write node I's new velocity (and FLIP's increment) and zero P2G's accumulators."""
        self.grid.v[I] = vi
        self.grid.mv[I] = ti.zero(vi)
        self.grid.m[I] = 0
        if ti.static(self.grid.has_dv):
            self.grid.dv[I] = dvi
            self.grid.mv_old[I] = ti.zero(vi)

    @ti.func
    def mirror_update_body(self, dt):
        """The grid update with the slip walls as mirrors (``plan.mirror_walls``).

        A free-slip wall is a plane of mirror symmetry for the flow: beyond it lies the
        mirror image of the material, with the normal velocity reversed.  The image's
        particles (position reflected, v -> R v, C -> R C R, tau -> R tau R, R the reflection)
        would scatter to node i exactly what the real particles scatter to the mirror node
        i' (the B-spline weights are symmetric), reflected: m_i += m_i', (m v)_i += R (m v)_i'.
        So each wall's images are folded in pairwise, node i with i', over the nodes within a
        stencil's reach of the plane (node ``wall``: nodes 0 .. 2 wall; likewise at the high
        side), one axis after the other (a corner's double images come from the second fold
        reading the first).  Folding masses and velocities (gravity included, so the image's
        gravity is mirrored too) leaves v_i' = R v_i: the wall node's normal velocity is 0
        (exactly: (v_n - v_n) / 2), the band's nodes hold the mirrored (ghost) velocities, and
        the node beside the wall is no longer a one-sided average.  The velocity gradient a
        particle gathers next to the wall, and with it the viscous stress, then sees the
        whole mirrored field, and the images' stresses put no shear traction on the wall (the
        free-slip condition).  The ordinary slip projection is not applied (it would zero
        the ghosts' normal velocities).  Nodes farther from the walls than the fold reach
        are unchanged: the interior conserves momentum as before."""
        g = self.gravity_vector(self.real)
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(*self.grid.m.shape)):
            mi = self.grid.m[I]
            vi = ti.Vector.zero(self.real, self.dim)
            if mi > 0:
                vi = self.grid.mv[I] * (1.0 / mi)          # as the plain update rounds it
                if ti.static(self.has_gravity):
                    vi += dt * g
            self.grid.v[I] = vi
        for d in ti.static(range(self.dim)):
            self.fold(d, 0, self.wall)
            self.fold(d, self.cells[d] - 2 * self.wall, self.cells[d] - self.wall)
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(*self.grid.m.shape)):
            mi = self.grid.m[I]
            vi = self.grid.v[I]
            dvi = ti.Vector.zero(self.real, self.dim)
            if mi > 0:
                vi = self.collider_bc(I, mi, vi)
                if ti.static(self.grid.has_dv):
                    dvi = vi - self.grid.mv_old[I] * (1.0 / mi)
            self.store_node(I, vi, dvi)

    @ti.func
    def fold(self, d: ti.template(), lo: ti.template(), plane: ti.template()):
        """Fold the mirror images across the plane through nodes ``plane`` on axis d into the
        nodes of the slab lo .. 2 plane - lo (``mirror_update_body``).  Each pair (i, i') is
        one iteration, the plane's own nodes pair with themselves; FLIP's force-free momentum
        is folded too, so dv stays the mirror-symmetric difference."""
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(*ti.static(self.fold_ranges(d, lo, plane)))):
            J = I
            J[d] = 2 * plane - I[d]
            mI, mJ = self.grid.m[I], self.grid.m[J]
            vI, vJ = self.grid.v[I], self.grid.v[J]
            RvI, RvJ = vI, vJ
            RvI[d], RvJ[d] = -vI[d], -vJ[d]
            mt = mI + mJ
            v = ti.Vector.zero(self.real, self.dim)      # the folded velocity at I
            if mt > 0:
                v = (mI * vI + mJ * RvJ) / mt
            Rv = v
            Rv[d] = -v[d]
            if I[d] == plane:
                v[d] = 0.0
                Rv[d] = 0.0
            self.grid.v[I], self.grid.v[J] = v, Rv
            self.grid.m[I], self.grid.m[J] = mt, mt
            if ti.static(self.grid.has_dv):
                oI, oJ = self.grid.mv_old[I], self.grid.mv_old[J]
                RoI, RoJ = oI, oJ
                RoI[d], RoJ[d] = -oI[d], -oJ[d]
                o = oI + RoJ
                if I[d] == plane:
                    o[d] = 0.0
                Ro = o
                Ro[d] = -o[d]
                self.grid.mv_old[I], self.grid.mv_old[J] = o, Ro

    def fold_ranges(self, d, lo, plane):
        """Node ranges of ``fold``'s loop: lo .. plane on axis d, every node on the others."""
        return tuple((lo, plane + 1) if k == d else (0, n + 1) for k, n in enumerate(self.cells))

    @ti.kernel
    def grid_update(self, dt_: ti.f64):
        self.grid_update_body(ti.cast(dt_, self.real))

    @ti.func
    def is_solid(self, p):
        s = False
        for k in ti.static(self.mat_ids):
            if ti.static(self.models[k].solid):
                s = s or self.material[p] == k
        return s

    @ti.func
    def g2p_body(self, dt):
        """Gather v_p and C_p, update F_p (or J_p) with grad v, advect x_p."""
        self.vmax2[None] = 0
        ti.loop_config(serialize=self.serial)
        for p in range(self.state.live()):
            ti.atomic_max(self.vmax2[None], self.g2p_particle(p, dt))

    @ti.func
    def g2p_particle(self, p, dt):
        """One particle's G2P; returns |v_p|^2 (for the running maximum ``vmax2``)."""
        v_new, C_new, grad_v, P_new, v_move = self.transfer.g2p(self.x[p], self.v[p])
        # mixed scenes: F only for solids, J only for water
        if ti.static(self.uses_F):
            if ti.static(not self.uses_J) or self.is_solid(p):
                self.F[p] = (ti.Matrix.identity(self.real, self.dim) + dt * grad_v) @ self.F[p]
        if ti.static(self.uses_J):
            if ti.static(not self.uses_F) or not self.is_solid(p):
                self.J[p] *= 1.0 + dt * grad_v.trace()
        self.v[p] = v_new
        self.C[p] = C_new
        if ti.static(self.keep_grad_v):
            self.grad_v[p] = grad_v
        if ti.static(self.transfer.poly):
            self.P[p] = P_new
        lo = self.real(self.x_lo)
        hi = ti.Vector([self.real(c) for c in ti.static(self.x_hi)])
        x_new = ti.min(ti.max(self.x[p] + dt * v_move, lo), hi)
        self.x[p] = x_new
        if ti.static(self.binned):
            self.binning.check_drift(p, x_new)
        return v_new.norm_sqr()

    @ti.kernel
    def g2p(self, dt_: ti.f64):
        self.g2p_body(ti.cast(dt_, self.real))

    @ti.func
    def plasticity_body(self, dt):
        """Each plastic material's return mapping on its particles (snow: Stomakhin 2013; sand:
        Drucker-Prager; viscoplastic: von Mises + Herschel-Bulkley, which reads dt); tracks the
        largest snow hardening factor h = exp(xi (1 - J_p)), which stiffens the material by h."""
        self.hmax[None] = 1.0
        ti.loop_config(serialize=self.serial)
        for p in range(self.state.live()):
            h = self.plastic_particle(p, dt)
            if ti.static(self.hardens):
                ti.atomic_max(self.hmax[None], h)

    @ti.func
    def plastic_particle(self, p, dt):
        """One particle's return mapping; returns its hardening factor (1 if it has none)."""
        h = self.real(1.0)
        for g in ti.static(self.groups):
            model = g.model
            if ti.static(model.plastic):
                if ti.static(self.single) or g.holds(self.material[p]):
                    row = g.row(self.material[p])
                    F, Jp = model.plasticity(self.F[p], self.Jp[p], dt, row)
                    self.F[p], self.Jp[p] = F, Jp
                    if ti.static(hasattr(model, "hardening")):
                        h = model.hardening(Jp, row)
        return h

    @ti.kernel
    def plasticity(self, dt_: ti.f64):
        self.plasticity_body(ti.cast(dt_, self.real))

    @ti.kernel
    def substep_fused(self, dt_: ti.f64) -> ti.i32:
        """All stages in one launch; returns 1 when particles drifted out of their bins."""
        dt = ti.cast(dt_, self.real)
        if ti.static(self.teamed):
            self.team_substep(dt)
        else:
            self.p2g_body(dt)
            self.grid_update_body(dt)
            self.g2p_body(dt)
            if ti.static(self.plastic):
                self.plasticity_body(dt)
        flag = 0
        if ti.static(self.binned):
            flag = self.binning.flag[None]
        return flag

    @ti.func
    def team_substep(self, dt):
        """The fused substep as one team loop (``solvers/team.py``), stage by stage:

        0. 3D solids: each particle's stress (``G``) by runs of particles (a polar
           decomposition each: balanced over the threads, whatever the slabs hold);
        1. 2. the binned P2G's even slabs, then its odd slabs (one stage per colour in a
           loop, so the scatter is compiled once);
        3. the box of nodes to update (one chunk);
        4. the grid update by lines;
        5. G2P and the return mapping by runs of particles.

        Each stage's chunks write disjoint data and each slab is scattered serially in
        storage order: the sums of the serial step, in its order.  Shared by stage 5's
        chunks: the maxima ``vmax2`` and ``hmax`` (an atomic max per chunk, exact in any
        order) and the binning's drift flag (only ever set to 1), read after the loop."""
        team = self.team
        team.reset()
        P = ti.static(self.binning.T)
        B = ti.static(TEAM_PARTICLES)
        for it in range(team.T * TASK):
            if it % TASK == 0:
                live = self.state.live()
                nb = (live + B - 1) // B                # runs of B particles
                if ti.static(self.stress_pass):
                    k = team.first(0)
                    while k < nb:
                        for p in range(k * B, ti.min(k * B + B, live)):
                            self.G[p] = self.stress_affine(p, dt)
                        k = team.next(0)
                    team.wait(0, nb)
                for colour in range(2):
                    k = team.first(1 + colour)
                    while k < P:
                        self.binning.scatter_slab(2 * k + colour, dt)
                        k = team.next(1 + colour)
                    team.wait(1 + colour, P)
                if team.first(3) == 0:
                    self.join_box()
                    self.vmax2[None] = 0
                    self.hmax[None] = 1.0
                    team.next(3)
                team.wait(3, 1)
                lines = self.box_lines()
                n4 = ti.min(lines, TEAM_CHUNKS * team.T)
                k = team.first(4)
                while k < n4:
                    self.update_lines(lines * k // n4, lines * (k + 1) // n4, dt)
                    k = team.next(4)
                team.wait(4, n4)
                k = team.first(5)
                while k < nb:
                    v2 = self.real(0.0)                 # the run's maxima, one atomic each
                    h = self.real(1.0)
                    for p in range(k * B, ti.min(k * B + B, live)):
                        v2 = ti.max(v2, self.g2p_particle(p, dt))
                        if ti.static(self.plastic):
                            h = ti.max(h, self.plastic_particle(p, dt))
                    ti.atomic_max(self.vmax2[None], v2)
                    if ti.static(self.hardens):
                        ti.atomic_max(self.hmax[None], h)
                    k = team.next(5)

    @ti.func
    def elastic_energy_density(self, p):
        """V0_p psi(F_p): stored energy of one particle (for diagnostics)."""
        F = ti.Matrix.identity(self.real, self.dim)
        J = ti.cast(1.0, self.real)
        Jp = ti.cast(1.0, self.real)
        if ti.static(self.uses_F):
            F = self.F[p]
        if ti.static(self.uses_J):
            J = self.J[p]
        if ti.static(self.plastic):
            Jp = self.Jp[p]
        e = ti.cast(0.0, self.real)
        for i, g in ti.static(enumerate(self.groups)):
            if ti.static(self.single) or g.holds(self.material[p]):
                row = g.row(self.material[p])
                e = self.m[p] / self.rho_c[i].get(row) * g.model.energy(F, J, Jp, row)
        return e

    @ti.kernel
    def pull(self, dt_: ti.f64, c: ti.types.vector(3, ti.f64), strength: ti.f64, radius: ti.f64):
        """Playground only: nodes within ``radius`` of c accelerate toward it (a damped spring)."""
        dt = ti.cast(dt_, self.real)
        target = ti.Vector([ti.cast(c[d], self.real) for d in ti.static(range(self.dim))])
        for I in ti.grouped(self.grid.v):
            r = target - I.cast(self.real) * self.real(self.dx)
            if r.norm() < radius:
                v = self.grid.v[I]
                self.grid.v[I] = v + dt * (ti.cast(strength, self.real) * r - 2.0 * ti.sqrt(ti.cast(strength, self.real)) * v)
        self.whole_box()        # nodes outside P2G's box may hold a velocity now

    def own_fields(self):
        """The max speed and hardening the next dt is computed from, and the grid velocity
        (for inspection; nothing needs it on resume: P2G's accumulators are zero between
        substeps, and grid_update writes v, and FLIP's dv, before G2P reads them)."""
        out = {"vmax2": self.vmax2, "hmax": self.hmax, "grid_v": self.grid.v}
        if self.collider_work is not None:
            out["collider_work"] = self.collider_work
        if self.grid.dv is not None:
            out["grid_dv"] = self.grid.dv
        return out

    def material_events(self):
        return [(k, m) for k, m in sorted(self.models.items()) if m.plastic and hasattr(m, "events")]

    # ------------------------------------------------------------------ step
    def stages(self, fused=True):
        """The plan's stages; unfused, with the binned P2G's host-side re-sort after the step
        (where the fused step re-sorts too), so both orders of launching leave the particles
        in the same order at every frame boundary."""
        calls = super().stages(fused)
        if not fused and self.binning is not None:
            names = [n for n, _ in calls]
            last = max(names.index(n) for n in self.fusable if n in names)
            calls.insert(last + 1, ("rebin", lambda t, dt: self.binning.maybe_sort()))
        return calls

    def stage_p2g(self, t, dt):
        if self.sources is not None and self.binning is not None:
            self.binning.maybe_sort()       # the emitter or sink changed the live set
        self.p2g(dt)

    def stage_grid_update(self, t, dt):
        self.grid_update(dt)

    def stage_g2p(self, t, dt):
        self.g2p(dt)

    def stage_plasticity(self, t, dt):
        self.plasticity(dt)

    def fuse(self, names):
        """The whole MLS-MPM step in one launch (on a 2-core VM a launch costs more than a
        short stage); particles are re-sorted after it when they drifted out of their bins."""
        if names != [n for n in self.fusable if n in self.plan.stage_names()]:
            raise ValueError(f"the MPM step fuses p2g, grid_update, g2p (and plasticity), not {names}")

        def substep(t, dt):
            if self.sources is not None and self.binning is not None:
                self.binning.maybe_sort()   # the emitter or sink changed the live set
            if self.substep_fused(dt) and self.binning is not None:
                self.binning.sort()
        return substep

    def max_speed(self) -> float:
        return float(self.vmax2[None]) ** 0.5

    def stable_dt(self, cfl, wave_cfl, max_dt):
        """min(cfl dx / (max|v| + max|v_solid|), wave_cfl dx / c_p, dx^2 / (2 dim nu), max_dt)
        (v_solid: the moving colliders' surface speed, ``Solver.solid_speed``).

        The viscous bound is explicit diffusion's (as in the fluid solver): viscous water's
        stress eta (C + C^T) is an explicit step of momentum diffusion with nu = eta / rho."""
        dt = max_dt
        if self.nu_max > 0:
            dt = min(dt, self.dx * self.dx / (2.0 * self.dim * self.nu_max))
        vm = self.max_speed()
        vm += self.solid_speed()        # a moving collider's surface: at most cfl cells a step
        if vm > 0:
            dt = min(dt, cfl * self.dx / vm)
        c = self.max_wave_speed
        if self.plastic:
            h = max(1.0, float(self.hmax[None]))
            c = max(cp * (h ** 0.5 if hardens else 1.0) for cp, hardens in self.wave_speeds)
        if c > 0:
            dt = min(dt, wave_cfl * self.dx / c)
        return dt

