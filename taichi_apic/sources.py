"""Particle sources: emitters add particles, sinks delete them, for any solver.

Built only when the plan has emitters or sinks; otherwise neither the stages nor their
fields exist, and the particle loops run over the whole, fixed particle field.  They
act on the solver's ``ParticleState`` (allocated to a capacity, ``effects.particle_capacity``,
with ``n_active`` live particles at the front)::

    emit   (first, at the substep's start time t) every emitter on at t: particles
           inside a ``set_velocity`` region take its velocity (C = 0); then one serial
           pass over the region's fixed sub-lattice (``ppc = k^dim`` points per cell,
           jittered once at set-up, points in solids left out) appends a particle
           (emitter velocity, C = 0, F = I, J = J_p = 1, mass rho dx^dim / ppc of the
           emitter's material) at each point whose sub-cell (edge dx / k) holds no
           particle: 'fill' mode keeps the region full, 'rate' mode stops after
           floor(acc + rate dt) (the fraction carries over; what finds no room is
           dropped, not owed)
    sink   (last) particles inside a sink are deleted by a stable in-place compaction:
           one parallel pass finds the first one, one serial pass moves every survivor
           after it down, so the order is kept and CPU runs stay bit-reproducible

Emission past the capacity is refused, counted (``not_emitted``) and reported once
(``capacity_notice``).  The energy emitters add (new particles' m (|v|^2 / 2 - g.x), the
kinetic energy ``set_velocity`` gives, and whatever the solver adds through
``emitted_energy``, the fluid's nozzle pump work) is summed in ``emitted_energy``, which
the guard subtracts.  The fluid also reads ``inflow`` (the nozzles' cells) to make them
an inflow boundary of its projection.
"""

from types import SimpleNamespace

import numpy as np
import taichi as ti

from taichi_apic.effects import emitter_rate
from taichi_apic.grid import inside
from taichi_apic.hostio import FieldPack


@ti.func
def hash_u32(x):
    """A 32-bit integer mix (Wang / Jenkins style): well spread bits from consecutive keys."""
    x ^= x >> ti.u32(16)
    x *= ti.u32(0x7FEB352D)
    x ^= x >> ti.u32(15)
    x *= ti.u32(0x846CA68B)
    x ^= x >> ti.u32(16)
    return x


def _region(r):
    """A region in the form ``in_region`` reads (lo / hi for boxes)."""
    return SimpleNamespace(shape=r.shape, lo=tuple(r.min or ()), hi=tuple(r.max or ()),
                           center=tuple(r.center or ()), radius=float(r.radius or 0.0))


@ti.data_oriented
class ParticleSources:
    """Emitters and sinks of one plan on one ``ParticleState``.

    ``solid``: bool per cell, True where no particle may be emitted (walls, colliders);
    ``lo``, ``hi``: the box particles are kept in; ``binning``: the solver's binned P2G
    (a change of the live set asks it to re-sort) or None; ``solver``: the solver they serve,
    whose ``gravity_vector`` and constants table (``constants.py``) the emit kernel reads."""

    def __init__(self, plan, state, solid, lo, hi, binning, solver):
        self.plan = plan
        self.state = state
        self.dim = plan.dim
        self.real = state.real
        self.dx = float(plan.dx)
        self.inv_dx = 1.0 / self.dx
        self.cells = tuple(plan.cells)
        self.solver = solver         # its gravity read at run time (``gravity_vector``)
        self.x_lo = float(lo)
        self.x_hi = tuple(float(h) for h in hi)
        self.binning = binning
        self.binned = binning is not None
        self.sinks = tuple(_region(k) for k in plan.sinks)
        self.tally = ti.field(ti.i32, 3)           # emitted, removed by sinks, refused (since frame 0)
        self.emitted_energy = ti.field(ti.f64, ())  # J, cumulative
        self.first_out = ti.field(ti.i32, ()) if self.sinks else None
        self.nozzles_on = True          # host mirror of em_on (any), so emit runs once after the last stop
        self.capacity_warned = False
        self.last_t = 0.0
        self.em = self._build_emitters(np.asarray(solid, bool)) if plan.emitters else []
        self.has_nozzles = any(e.set_velocity for e in self.em)
        if self.em:
            self.count_slots()
        # host reads and writes in one kernel each (not one per field)
        self._state_host = FieldPack(self.state_fields())
        counters = {"tally": self.tally, "emitted_energy": self.emitted_energy}
        if state.dynamic:
            counters["n_active"] = state.n_active
        self._counters = FieldPack(counters)
        self._clear_counters()          # the nozzles' flags and counts start at 0 in new fields

    # ------------------------------------------------------------------ set-up
    def _build_emitters(self, solid):
        """Each emitter's fixed sub-lattice (NumPy, like a body's seeding): ppc = k^dim points
        per cell jittered inside their sub-cells, kept where the cell is not solid and inside
        the particles' box; 'rate' emitters take them in a shuffled (seeded) order so a
        partial fill spreads over the region.  Returns one record per emitter for the kernels."""
        from taichi_apic.scene.loader import SceneError
        from taichi_apic.scene.schema import Body
        from taichi_apic.seeding import seed_body
        dim, dx, plan = self.dim, self.dx, self.plan
        hi = np.asarray(self.x_hi)
        pts_all, em = [], []
        k0 = 0
        for i, e in enumerate(plan.emitters):
            rng = np.random.default_rng(e.seed + 7919 * i + 104729)
            body = Body(shape=e.shape, material=e.material, min=e.min, max=e.max, center=e.center,
                        radius=e.radius, ppc=e.ppc, sampling="jitter")
            pts, _vol = seed_body(body, dim, dx, rng)
            cell = np.clip(np.floor(pts / dx).astype(int), 0, np.asarray(self.cells) - 1)
            ok = ~solid[tuple(cell.T)] & np.all(pts >= self.x_lo, axis=1) & np.all(pts <= hi, axis=1)
            pts = pts[ok]
            if len(pts) == 0:
                raise SceneError(plan.source, f"emitters[{i}]",
                                 "the region lies in the walls or colliders: no lattice point is free",
                                 f"a region reaching inside the {plan.wall}-cell wall band and off the colliders")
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
            mat = plan.material_index(e.material)
            em.append(SimpleNamespace(
                index=i, k0=k0, k1=k0 + len(pts), inv_h=k / dx, origin=tuple(int(c) for c in origin),
                occ=ti.field(ti.i32, tuple(int(c) for c in shape)),
                corigin=tuple(int(c) for c in corigin),
                tgt=ti.field(ti.i32, tuple(int(c) for c in cshape)), velocity=tuple(float(c) for c in e.velocity),
                rate=rate, fill=rate is None, start=float(e.start), has_stop=e.stop is not None,
                stop=float(e.stop) if e.stop is not None else 0.0, set_velocity=bool(e.set_velocity),
                shape=e.shape, lo=tuple(e.min or ()), hi=tuple(e.max or ()), center=tuple(e.center or ()),
                radius=float(e.radius or 0.0), mass=float(plan.materials[mat].density) * dx ** dim / e.ppc,
                mat=mat, slots=len(pts)))
            # the emitted particles' mass (a material's density) read at run time from the
            # solver's table (``constants.py``): another density compiles no emit kernel
            em[-1].mass_c = self.solver.consts.add(em[-1].mass)
            k0 += len(pts)
        f = np.float64 if self.real == ti.f64 else np.float32
        self.slot_x = ti.Vector.field(dim, self.real, k0)
        self.emit_acc = ti.field(ti.f64, len(em))     # 'rate' mode: the fraction of a particle owed
        self.em_on = ti.field(ti.i32, len(em))
        self.em_count = ti.field(ti.i32, len(em))      # particles in the emitter's lattice cells
        self.em_v = ti.Vector.field(dim, self.real, len(em))
        FieldPack({"slot_x": self.slot_x, "em_v": self.em_v}).from_numpy(
            {"slot_x": np.concatenate(pts_all).astype(f),
             "em_v": np.array([e.velocity for e in em], dtype=f).reshape(len(em), dim)})
        return em

    def inflow(self, solid):
        """The nozzles' inflow cells (for the fluid's projection): an i32 field per cell
        holding the index of the ``set_velocity`` emitter whose region holds the cell's centre
        (-1 elsewhere, and in solids), and the cells' bounding box ((lo, hi) per axis) or None."""
        src = np.full(self.cells, -1, np.int32)
        centres = np.stack(np.meshgrid(*[(np.arange(c) + 0.5) * self.dx for c in self.cells], indexing="ij"), -1)
        for e in self.em:
            if e.set_velocity:
                if e.shape == "box":
                    inside_ = np.all((centres >= np.asarray(e.lo)) & (centres < np.asarray(e.hi)), axis=-1)
                else:
                    inside_ = np.sum((centres - np.asarray(e.center)) ** 2, axis=-1) < e.radius ** 2
                src[inside_ & ~np.asarray(solid, bool) & (src < 0)] = e.index
        field = ti.field(ti.i32, self.cells)
        field.from_numpy(src)
        box = None
        if (src >= 0).any():
            idx = np.argwhere(src >= 0)
            box = (tuple(int(c) for c in idx.min(axis=0)), tuple(int(c) for c in idx.max(axis=0)))
        return field, box

    def _clear_counters(self):
        self._state_host.from_numpy({k: np.zeros(self._state_host.shape(k)) for k in self._state_host.by_name})
        self.nozzles_on = True
        self.capacity_warned = False

    def reset(self):
        """Back to a new object's state (with the particles' reload): counters at zero, every
        emitter off with no particle counted in its cells, as before the first substep (a
        fluid's load marks its cells with them: a nozzle left on would make its cells solid)."""
        self._clear_counters()
        if self.em:
            self.em_on.fill(0)
            self.em_count.fill(0)

    def emitter_on(self, t: float) -> bool:
        return any(e.start <= t and (not e.has_stop or t < e.stop) for e in self.em)

    # ------------------------------------------------------------------ helpers
    @ti.func
    def in_region(self, x, r: ti.template()):
        """Is x inside region r (a box [lo, hi) or a sphere |x - c| < radius)?"""
        inside_ = True
        if ti.static(r.shape == "box"):
            for d in ti.static(range(self.dim)):
                if x[d] < self.real(r.lo[d]) or x[d] >= self.real(r.hi[d]):
                    inside_ = False
        else:
            c = ti.Vector([self.real(a) for a in ti.static(r.center)])
            inside_ = (x - c).norm_sqr() < self.real(r.radius * r.radius)
        return inside_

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

    # ------------------------------------------------------------------ stages
    @ti.func
    def emit_body(self, t, dt):
        """Nozzles hold their velocity; every emitter on at t appends particles (v_e, C = 0) at
        its lattice points whose sub-cell is empty, while the point's cell holds fewer particles
        than the lattice gives it ('rate': at most floor(acc + rate dt)).  The appends run on one
        thread in a fixed order, so runs are deterministic."""
        s = self.state
        g = self.solver.gravity_vector(ti.f64)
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
        for p in range(s.n_active[None]):
            x = s.x[p]
            for e in ti.static(self.em):
                sc = self.sub_cell(x, e)
                if inside(sc, e.occ.shape):
                    e.occ[sc] = 1
                c = self.emitter_cell(x, e)
                if inside(c, e.tgt.shape):
                    if e.tgt[c] > 0:
                        ti.atomic_add(self.em_count[e.index], 1)
                if ti.static(e.set_velocity):
                    if self.emitter_active(t, e) and self.in_region(x, e):
                        ve = ti.Vector([self.real(q) for q in ti.static(e.velocity)])
                        dE = 0.5 * ti.cast(s.m[p], ti.f64) * (ve.cast(ti.f64).norm_sqr()
                                                              - s.v[p].cast(ti.f64).norm_sqr())
                        ti.atomic_add(self.emitted_energy[None], dE)
                        s.v[p] = ve
                        s.C[p] = ti.Matrix.zero(self.real, self.dim, self.dim)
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
                    mass = e.mass_c.get()
                    for k in range(e.k0, e.k1):
                        if budget > 0:
                            sc = self.sub_cell(self.slot_x[k], e)
                            if e.occ[sc] == 0:
                                xs = self.jitter(sc, k, e)
                                n = s.n_active[None]
                                if n < s.n:
                                    s.fresh(n, xs, ve, mass, e.mat)
                                    s.n_active[None] = n + 1
                                    if ti.static(self.binned):
                                        self.binning.request_sort()
                                    e.occ[sc] = 1
                                    budget -= 1
                                    self.tally[0] += 1
                                    self.emitted_energy[None] += e.mass_c.get_as(ti.f64) * (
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
        s = self.state
        self.first_out[None] = s.n_active[None]
        for p in range(s.n_active[None]):
            if self.in_sinks(s.x[p]):
                ti.atomic_min(self.first_out[None], p)
        for _ in range(1):
            n = s.n_active[None]
            j = self.first_out[None]
            for p in range(self.first_out[None], n):
                if not self.in_sinks(s.x[p]):
                    s.move(p, j)
                    j += 1
            self.tally[1] += n - j
            s.n_active[None] = j
            if ti.static(self.binned):
                if j < n:
                    self.binning.request_sort()

    @ti.kernel
    def emit(self, t: ti.f64, dt: ti.f64):
        self.emit_body(t, dt)

    @ti.kernel
    def sink(self):
        self.sink_body()

    def emit_stage(self, t, dt):
        """Launch ``emit`` while some emitter is on, and once more after the last one stopped
        (to switch the nozzles' inflow boundary off)."""
        self.last_t = float(t)
        on = self.emitter_on(t)
        if on or self.nozzles_on:
            self.emit(t, dt)
        self.nozzles_on = on

    # ------------------------------------------------------------------ reads
    def counts(self) -> dict:
        """n_particles, and since frame 0: emitted, removed (by sinks), not_emitted (no room),
        emitted_energy (J, what emitters added: the guard discounts it)."""
        r = self._counters.read()
        t = r["tally"]
        n = int(r["n_active"]) if "n_active" in r else self.state.count()
        return {"n_particles": n, "emitted": int(t[0]), "removed": int(t[1]),
                "not_emitted": int(t[2]), "emitted_energy": float(r["emitted_energy"])}

    def capacity_notice(self):
        """One line, the first time emission found no room (None otherwise, and after that)."""
        if not self.em or self.capacity_warned:
            return None
        refused = int(self._counters.read()["tally"][2])
        if refused == 0:
            return None
        self.capacity_warned = True
        return (f"{self.plan.source}: max_particles: the capacity of {self.state.n} particles is full at "
                f"t = {self.last_t:.4g} s, so emitters stop emitting ({refused} not emitted so far, "
                f"counted in the not_emitted column); allowed: a larger max_particles, or a sink")

    def state_fields(self) -> dict:
        """Device state for checkpoints: the tallies, the emitted energy, rate emitters' carried fraction."""
        out = {"tally": self.tally, "emitted_energy": self.emitted_energy}
        if self.em:
            out["emit_acc"] = self.emit_acc
        return out

    def copy_from(self, other: "ParticleSources"):
        for k, f in self.state_fields().items():
            f.copy_from(other.state_fields()[k])
        self.nozzles_on, self.capacity_warned, self.last_t = other.nozzles_on, other.capacity_warned, other.last_t
