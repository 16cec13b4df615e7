"""Run guard: cheap checks after every frame, and one line that says what went wrong.

After each frame one kernel scans the particles on the device (nothing is copied
to the host but a dozen scalars), and the diagnostics row the CSV gets anyway is
read.  Three checks:

* ``nonfinite``  a particle float (x, v, C, F, J, Jp: every float field of the
                 solver's ``ParticleState``) or a diagnostics value is NaN or
                 inf.  The test reads the float's exponent bits, so fast-math
                 compilation cannot fold it away.
* ``outside``    a particle lies outside the domain box [0, size] on some axis.
                 (MPM clamps particles into [dx, size - dx] in G2P, so this holds
                 by construction there; the check costs nothing extra.)
* ``dt``         the adaptive dt collapsed (a speed so large that a frame would need
                 more than ``simulation.MAX_SUBSTEPS`` substeps): the frame is cut short.
* ``snow``       a snow element was inverted (det F_E <= 0) in a return mapping, or its
                 hardening exp(xi (1 - J_p)) reached the cap that keeps the stress finite
                 (``materials.snow``), or J_p <= 0: the run has left the snow model.  The
                 return mapping counts both on the device every substep, so an inversion
                 that recovers within the frame is still reported; when another check
                 fails in the same frame its message says so too.
* ``plastic``    another plastic model's return mapping met a state the model cannot hold
                 (``sand``, ``viscoplastic``: det F_E <= 0, where the Hencky strain log sigma is
                 not finite; ``viscoplastic``: a Herschel-Bulkley solve that did not converge).
                 The models count these in their ``events`` on the device, as snow does, and
                 the message says what each count means (the model's ``EVENTS``).
* ``water``      an MPM water particle's volume ratio J reached 0 or below: the particle
                 was compressed through itself and its pressure K J (J - 1) has the wrong
                 sign, so the water model no longer holds (finite values, but garbage from
                 here on).  The message names each water material with its count and the
                 lowest J; the likely cause is a substep too long for the flow, or FLIP's
                 particle noise (a FLIP fraction at or near 1 on a long MPM run), and the
                 advice says which applies.
* ``energy``     the total energy E = kinetic + elastic + potential rose, within
                 one frame, by more than ``energy_jump`` (default 0.25) times the
                 energy the scene has to spend, ``A = E - E_floor`` (E_floor: the
                 potential energy with all the mass on the floor), or the
                 floor scale ``M (|g| dx + (dx fps)^2 / 2)`` if that is larger.
                 Gravity's work is already in E (as potential energy) and static
                 walls and colliders only take energy away, so a passive scene
                 cannot gain energy; a rise of a quarter of all it has in one
                 frame is a blow-up under way, long before it turns into NaN.
                 Emitters add energy on purpose: the energy they put in during the
                 frame (the row's ``emitted_energy``, cumulative) is subtracted
                 from the rise first, and counts as energy the scene has to spend.
                 A moving collider's work on the material (``collider_work``) is
                 counted in ``emitted_energy`` too: a paddle may stir a tank.
* ``energy_budget``  a slow blow-up, which never jumps a quarter in one frame: E rose
                 above all the energy the scene was ever given, the initial E0 plus what
                 emitters brought in (``emitted_energy``) plus what gravity could still
                 supply by deleting particles below the potential's zero (the floor energy
                 of the largest mass seen; 0 when g points at a wall through the origin),
                 by more than ``energy_budget`` (default 0.25) times what the scene has to
                 spend, ``scale(E0 + emitted)``.  Gravity's work on the particles is in E
                 already (potential energy), so a passive scene never gets near it.

The same scan gives the worst particle (the first non-finite one, the one
farthest outside, or the fastest one for an energy jump), its material, and
the range of det F over solids (det F_E J_p for snow, i.e. the total volume
ratio) and of J over water, which the stability study reports.

On failure :meth:`Guard.check` returns a :class:`GuardFailure` whose
``message(source)`` is one line (wrapped here)::

    scenes/stress/fixed_dt_clamped_2d.toml: frame 1 (t = 0.04167 s): guard check 'energy'
    failed: total energy rose by 956 J in one frame, 2.41 times the 396 J the scene has to
    spend (limit 0.25); worst particle #52 (material 'jelly', elastic) at x = (0.3628,
    0.5505), |v| = 8.28 m/s, det F = 0.791; dt = 0.00104 s, CFL = 0.276 (40 substeps this
    frame); try a smaller time.dt (now 0.00106 s) for more substeps, or a softer material
    ('jelly': E = 1e+06 Pa, nu = 0.3)

The CLI appends where the frames, the CSV and the last good state are.  For water the
advice names the bulk modulus instead (its sound speed against the last good frame's
fastest flow).
"""

import math
from dataclasses import dataclass, field
from typing import Optional

import taichi as ti

from taichi_apic.hostio import FieldPack

CHECKS = ("nonfinite", "outside", "dt", "snow", "plastic", "water", "energy", "energy_budget")
DEFAULT_ENERGY_JUMP = 0.25
DEFAULT_ENERGY_BUDGET = 0.25


def _is_matrix(f) -> bool:
    return isinstance(f, ti.MatrixField)


def float_fields(solver):
    """The solver's per-particle float fields (what the non-finite test reads)."""
    return [f for f in solver.state.fields().values() if f.dtype in (ti.f32, ti.f64)]


@ti.data_oriented
class ParticleScan:
    """One pass over the particles: counts, extremes and the worst particle (all on the device)."""

    def __init__(self, solver):
        self.s = solver
        self.state = st = solver.state
        self.dim = solver.dim
        self.n = st.n                   # allocated particles: also the "none found" index
        self.size = tuple(float(c) for c in solver.size)
        self.fields = float_fields(solver)
        # per field: the element shape, () scalar, (n,) vector, (n, m) matrix, and dtype
        self.shapes = [(() if not _is_matrix(f) else (f.n,) if f.ndim == 1 else (f.n, f.m))
                       for f in self.fields]
        self.dtypes = [f.dtype for f in self.fields]
        self.has_F, self.has_J, self.has_Jp = st.has("F"), st.has("J"), st.has("Jp")
        self.has_solid_test = bool(solver.has_solid_test)
        self.n_bad = ti.field(ti.i32, ())
        self.first_bad = ti.field(ti.i32, ())
        self.n_out = ti.field(ti.i32, ())
        self.out_max = ti.field(ti.f64, ())
        self.worst_out = ti.field(ti.i32, ())
        self.v2max = ti.field(ti.f64, ())
        self.fastest = ti.field(ti.i32, ())
        self.detF = ti.Vector.field(2, ti.f64, ())     # min, max over solids
        self.Jw = ti.Vector.field(2, ti.f64, ())       # min, max of J over water
        self.n_solid = ti.field(ti.i32, ())
        self.n_water = ti.field(ti.i32, ())
        self.n_inverted = ti.field(ti.i32, ())          # solids with det F_E <= 0 now
        self.first_inverted = ti.field(ti.i32, ())
        self.n_Jp_bad = ti.field(ti.i32, ())            # J_p <= 0 (the snow model cannot hold it)
        self.Jp_min = ti.field(ti.f64, ())
        self.lowest_Jp = ti.field(ti.i32, ())
        self.n_materials = max(1, len(solver.plan.materials))
        self.n_J_bad = ti.field(ti.i32, self.n_materials)   # water with J <= 0, per material index
        self.lowest_J = ti.field(ti.i32, ())
        names = ("n_bad", "first_bad", "n_out", "out_max", "worst_out", "v2max", "fastest", "detF", "Jw",
                 "n_solid", "n_water", "n_inverted", "first_inverted", "n_Jp_bad", "Jp_min", "lowest_Jp",
                 "n_J_bad", "lowest_J")
        self.results = FieldPack({k: getattr(self, k) for k in names})   # written back by scan itself

    @ti.func
    def particle_nonfinite(self, p):
        bad = False
        for k in ti.static(range(len(self.fields))):
            q = self.fields[k][p]
            if ti.static(self.shapes[k] == ()):
                bad = bad or self.nonfinite(q, self.dtypes[k])
            elif ti.static(len(self.shapes[k]) == 1):
                for i in ti.static(range(self.shapes[k][0])):
                    bad = bad or self.nonfinite(q[i], self.dtypes[k])
            else:
                for i in ti.static(range(self.shapes[k][0])):
                    for j in ti.static(range(self.shapes[k][1])):
                        bad = bad or self.nonfinite(q[i, j], self.dtypes[k])
        return bad

    @ti.func
    def nonfinite(self, e, dtype: ti.template()):
        """Exponent bits all ones: inf or NaN (immune to fast-math folding)."""
        r = False
        if ti.static(dtype == ti.f64):
            r = (ti.bit_cast(e, ti.u64) >> ti.u64(52)) & ti.u64(0x7FF) == ti.u64(0x7FF)
        else:
            r = (ti.bit_cast(e, ti.u32) >> ti.u32(23)) & ti.u32(0xFF) == ti.u32(0xFF)
        return r

    @ti.func
    def outside_by(self, p):
        """How far (m) particle p lies outside [0, size] (0 inside)."""
        x = self.s.x[p].cast(ti.f64)
        d = ti.cast(0.0, ti.f64)
        for a in ti.static(range(self.dim)):
            d = ti.max(d, ti.max(-x[a], x[a] - ti.f64(self.size[a])))
        return d

    @ti.func
    def solid(self, p):
        r = True
        if ti.static(self.has_solid_test):
            r = self.s.is_solid(p)
        return r

    @ti.func
    def live(self):
        return self.state.live()

    @ti.kernel
    def scan(self, out: ti.types.ndarray(dtype=ti.u32, ndim=1)):
        self.n_bad[None] = 0
        self.first_bad[None] = self.n
        self.n_out[None] = 0
        self.out_max[None] = 0
        self.worst_out[None] = self.n
        self.v2max[None] = 0
        self.fastest[None] = self.n
        self.detF[None] = ti.Vector([ti.math.inf, -ti.math.inf], ti.f64)
        self.Jw[None] = ti.Vector([ti.math.inf, -ti.math.inf], ti.f64)
        self.n_solid[None] = 0
        self.n_water[None] = 0
        self.n_inverted[None] = 0
        self.first_inverted[None] = self.n
        self.n_Jp_bad[None] = 0
        self.Jp_min[None] = ti.math.inf
        self.lowest_Jp[None] = self.n
        self.lowest_J[None] = self.n
        for k in range(self.n_materials):
            self.n_J_bad[k] = 0
        for p in range(self.live()):
            if self.particle_nonfinite(p):
                self.n_bad[None] += 1
                ti.atomic_min(self.first_bad[None], p)
            else:
                d = self.outside_by(p)
                if d > 0:
                    self.n_out[None] += 1
                    ti.atomic_max(self.out_max[None], d)
                ti.atomic_max(self.v2max[None], self.s.v[p].cast(ti.f64).norm_sqr())
                if ti.static(self.has_F):
                    if self.solid(p):
                        J = self.s.F[p].cast(ti.f64).determinant()
                        if J <= 0:
                            self.n_inverted[None] += 1
                            ti.atomic_min(self.first_inverted[None], p)
                        if ti.static(self.has_Jp):
                            Jp = ti.cast(self.s.Jp[p], ti.f64)
                            ti.atomic_min(self.Jp_min[None], Jp)
                            if Jp <= 0:
                                self.n_Jp_bad[None] += 1
                            J *= Jp
                        ti.atomic_min(self.detF[None][0], J)
                        ti.atomic_max(self.detF[None][1], J)
                        self.n_solid[None] += 1
                if ti.static(self.has_J):
                    water = True
                    if ti.static(self.has_F):
                        water = not self.solid(p)
                    if water:
                        J = ti.cast(self.s.J[p], ti.f64)
                        ti.atomic_min(self.Jw[None][0], J)
                        ti.atomic_max(self.Jw[None][1], J)
                        self.n_water[None] += 1
                        if J <= 0:
                            self.n_J_bad[self.s.material[p]] += 1
        # second pass: the lowest index that attains each extreme (deterministic).  Within a
        # relative 1e-12, not ==: the two passes need not round the same products alike (FMA
        # contraction), and an exact compare once matched no particle (the message then lost
        # its worst particle)
        for p in range(self.live()):
            if not self.particle_nonfinite(p):
                if self.out_max[None] > 0:
                    if self.out_max[None] - self.outside_by(p) <= 1e-12 * self.out_max[None]:
                        ti.atomic_min(self.worst_out[None], p)
                if self.v2max[None] - self.s.v[p].cast(ti.f64).norm_sqr() <= 1e-12 * self.v2max[None]:
                    ti.atomic_min(self.fastest[None], p)
                if ti.static(self.has_F and self.has_Jp):
                    if self.solid(p) and ti.cast(self.s.Jp[p], ti.f64) == self.Jp_min[None]:
                        ti.atomic_min(self.lowest_Jp[None], p)
                if ti.static(self.has_J):
                    water = True
                    if ti.static(self.has_F):
                        water = not self.solid(p)
                    if water and ti.cast(self.s.J[p], ti.f64) == self.Jw[None][0]:
                        ti.atomic_min(self.lowest_J[None], p)
        self.results.write(out)

    def run(self) -> dict:
        buf = self.results.buffer()
        self.scan(buf)
        r = self.results.read(buf)
        dF, Jw = r["detF"], r["Jw"]
        return {"nonfinite": int(r["n_bad"]), "first_nonfinite": int(r["first_bad"]),
                "outside": int(r["n_out"]), "outside_by": float(r["out_max"]),
                "worst_outside": int(r["worst_out"]),
                "max_speed": math.sqrt(float(r["v2max"])), "fastest": int(r["fastest"]),
                "detF_min": float(dF[0]) if r["n_solid"] else None,
                "detF_max": float(dF[1]) if r["n_solid"] else None,
                "J_min": float(Jw[0]) if r["n_water"] else None,
                "J_max": float(Jw[1]) if r["n_water"] else None,
                "inverted": int(r["n_inverted"]), "first_inverted": int(r["first_inverted"]),
                "Jp_nonpositive": int(r["n_Jp_bad"]),
                "Jp_min": float(r["Jp_min"]) if r["lowest_Jp"] < self.n else None,
                "lowest_Jp": int(r["lowest_Jp"]),
                "J_nonpositive": {k: int(c) for k, c in enumerate(r["n_J_bad"]) if c},
                "lowest_J": int(r["lowest_J"])}


@dataclass
class GuardFailure:
    check: str                 # nonfinite | outside | energy
    frame: int
    time: float
    dt: float
    cfl: float
    substeps: int
    detail: str                # what the check saw
    worst: dict                # index, material, model, x, speed (and det F) of the worst particle
    advice: str
    row: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)

    def message(self, source: str) -> str:
        w = self.worst
        where = ""
        if w:
            xs = ", ".join(f"{c:.4g}" for c in w["x"])
            where = (f"; worst particle #{w['index']} (material {w['material']!r}, {w['model']}) "
                     f"at x = ({xs}), |v| = {w['speed']:.3g} m/s")
            if w.get("detF") is not None:
                where += f", det F = {w['detF']:.3g}"
        return (f"{source}: frame {self.frame} (t = {self.time:.4g} s): guard check {self.check!r} failed: "
                f"{self.detail}{where}; dt = {self.dt:.3g} s, CFL = {self.cfl:.3g} "
                f"({self.substeps} substeps this frame); try {self.advice}")

    def as_dict(self) -> dict:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return repr(v)
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return v
        return clean({"check": self.check, "frame": self.frame, "time": self.time, "dt": self.dt,
                      "cfl": self.cfl, "substeps": self.substeps, "detail": self.detail,
                      "worst": self.worst, "advice": self.advice, "row": self.row, "stats": self.stats})


class Guard:
    """Per-frame checks for one simulation.  ``check(row)`` after each frame: None, or a failure.

    ``energy_jump``: the largest allowed rise of total energy in one frame, as a fraction
    of the energy the scene has to spend (0 turns the energy checks off: the playground's
    pull adds energy on purpose).  ``energy_budget``: how far E may rise above all the
    energy the scene was given, as a fraction of what it has to spend (default
    DEFAULT_ENERGY_BUDGET, or 0, off, when ``energy_jump`` is 0).  The guard's running
    state (``state()``) goes into checkpoints, so a resumed run checks exactly as an
    uninterrupted one.
    """

    def __init__(self, sim, energy_jump: float = DEFAULT_ENERGY_JUMP, energy_budget: Optional[float] = None,
                 scan: Optional["ParticleScan"] = None):
        self.sim = sim
        # another guard's scan of the same solver (a sweep's variants on one Simulation): its
        # kernels are compiled already
        self.scan = scan if scan is not None and scan.s is sim.solver else ParticleScan(sim.solver)
        self.energy_jump = float(energy_jump)
        if energy_budget is None:
            energy_budget = DEFAULT_ENERGY_BUDGET if self.energy_jump > 0 else 0.0
        self.energy_budget = float(energy_budget)
        # snow models count inversions and capped hardening in their return mapping, the
        # other plastic models what their return mapping could not hold
        self.snow, self.plastic = self.split_events(sim)
        sc = sim.scene
        self.size = tuple(float(c) for c in sc.domain.size)
        self.dx = float(sc.domain.dx)
        self.fps = float(sc.time.fps)
        self.E0 = None
        self.E_prev = None
        self.injected_prev = 0.0        # emitters' cumulative energy at the last checked frame
        self.max_growth = 0.0           # max (E - E0) / A0 so far
        self.max_jump = 0.0             # max one-frame rise / scale so far
        self.max_budget = 0.0           # max (E - E0 - emitted) / scale(E0 + emitted) so far
        self.mass_peak = 0.0            # largest live mass seen (what sinks could ever remove)
        self.detF = [math.inf, -math.inf]
        self.Jw = [math.inf, -math.inf]
        self.last = {}
        self.good_speed = 0.0           # max |v| of the last frame that passed

    @property
    def g(self):
        """The live scene's gravity (the playground's sliders change it on the built solver)."""
        return tuple(float(c) for c in self.sim.scene.gravity)

    # -- energy bookkeeping -------------------------------------------------
    @staticmethod
    def total_energy(row) -> float:
        return row["kinetic_energy"] + row["elastic_energy"] + row["potential_energy"]

    def floor_energy(self, mass: float) -> float:
        """Potential energy -M g.x with all mass on the floor (the box's lowest point along g)."""
        return mass * sum(min(0.0, -g * s) for g, s in zip(self.g, self.size))

    def scale(self, row, E: float) -> float:
        """Energy the scene has to spend, A = E - E_floor, never below a one-cell floor."""
        M = row["mass"]
        gnorm = math.sqrt(sum(g * g for g in self.g))
        floor = M * (gnorm * self.dx + 0.5 * (self.dx * self.fps) ** 2)
        return max(E - self.floor_energy(M), floor)

    def state(self) -> dict:
        return {"E0": self.E0, "E_prev": self.E_prev, "max_growth": self.max_growth,
                "max_jump": self.max_jump, "detF": list(self.detF), "Jw": list(self.Jw),
                "injected_prev": self.injected_prev, "max_budget": self.max_budget,
                "mass_peak": self.mass_peak}

    def load_state(self, st: dict):
        self.E0, self.E_prev = st["E0"], st["E_prev"]
        self.max_growth, self.max_jump = st["max_growth"], st["max_jump"]
        self.detF, self.Jw = list(st["detF"]), list(st["Jw"])
        self.injected_prev = float(st.get("injected_prev", 0.0))
        self.max_budget = float(st.get("max_budget", 0.0))
        self.mass_peak = float(st.get("mass_peak", 0.0))

    # -- snow and the other plastic models ---------------------------------------------
    @staticmethod
    def split_events(sim):
        """(snow's counters, the other plastic models' counters): lists of (material index, model)."""
        ev = list(sim.solver.material_events())
        mats = sim.scene.materials
        return ([(k, m) for k, m in ev if mats[k].model == "snow"],
                [(k, m) for k, m in ev if mats[k].model != "snow"])

    def plastic_detail(self) -> str:
        """What the non-snow return mappings met this frame ('' when nothing), counters cleared."""
        parts = []
        mats = self.sim.scene.materials
        for k, m in self.plastic:
            ev = m.events.to_numpy()
            if not ev.any():
                continue
            for what, n in zip(m.EVENTS, ev):
                if n:
                    parts.append(f"material {mats[k].name!r} ({mats[k].model}): {int(n)} time"
                                 f"{'s' if n != 1 else ''} this frame {what}")
            m.events.fill(0)
        return "; ".join(parts)

    def snow_events(self) -> dict:
        """Inverted return mappings and capped hardenings since the last check (and clear them)."""
        out = {"inverted": 0, "capped": 0, "material": None}
        for k, m in self.snow:
            ev = m.events.to_numpy()
            if ev.any():
                out["inverted"] += int(ev[0])
                out["capped"] += int(ev[1])
                if out["material"] is None:
                    out["material"] = k
                m.events.fill(0)
        return out

    def snow_detail(self, ev: dict, st: dict) -> str:
        """What went wrong with snow this frame ('' when nothing did)."""
        from taichi_apic.materials.snow import HARDENING_EXP_CAP
        parts = []
        mats = self.sim.scene.materials
        if ev["inverted"]:
            parts.append(f"snow inverted (det F_E <= 0) in {ev['inverted']} return mapping"
                         f"{'s' if ev['inverted'] != 1 else ''} this frame: the clamp keeps J_p positive, "
                         f"but the element was crushed through itself")
        if ev["capped"]:
            xi = mats[ev["material"]].hardening if ev["material"] is not None else float("nan")
            lo = st.get("Jp_min")
            lo_txt = f", lowest J_p = {lo:.3g}" if lo is not None else ""
            parts.append(f"snow hardening exp(xi (1 - J_p)) reached its cap e^{HARDENING_EXP_CAP:g} = "
                         f"{math.exp(HARDENING_EXP_CAP):.3g} in {ev['capped']} return mapping"
                         f"{'s' if ev['capped'] != 1 else ''} this frame (xi = {xi:g}{lo_txt}: J_p < "
                         f"1 - {HARDENING_EXP_CAP:g}/xi), so the stress is clipped, no longer the model's")
        if st.get("Jp_nonpositive"):
            n = st["Jp_nonpositive"]
            parts.append(f"{n} particle{'s' if n != 1 else ''} hold{'s' if n == 1 else ''} J_p <= 0 "
                         f"(lowest {st['Jp_min']:.3g})")
        return "; ".join(parts)
    def water_detail(self, st: dict) -> str:
        """MPM water with J <= 0: per material, how many particles, and the lowest J."""
        mats = self.sim.scene.materials
        counts = ", ".join(f"{n} particle{'s' if n != 1 else ''} of {mats[k].name!r}"
                           for k, n in sorted(st["J_nonpositive"].items()))
        total = sum(st["J_nonpositive"].values())
        return (f"MPM water compressed through itself: {counts} hold{'s' if total == 1 else ''} a volume "
                f"ratio J <= 0 (lowest J = {st['J_min']:.3g}), where the pressure K J (J - 1) has the wrong "
                f"sign; the likely cause is {self.water_cause()}")

    def water_cause(self) -> str:
        """Why water reaches J <= 0: FLIP's noise under a FLIP fraction near 1, else the substep."""
        if self._flip_noise():
            tr = self.sim.scene.transfer
            return (f"FLIP's particle noise ({tr.scheme}, flip_alpha = {tr.flip_alpha:g}: the velocity "
                    f"noise FLIP keeps squeezes single particles) or a substep too long for the flow")
        return "a substep too long for the flow (or for the water's sound speed)"

    def _flip_noise(self) -> bool:
        """A FLIP increment is in the transfer (the noise grows with alpha: the 10 s MPM slosh
        put a particle at J < 0 under APIC/FLIP 1 and held at 0.99)."""
        tr = self.sim.scene.transfer
        return tr.scheme in ("flip", "apic_flip") and tr.flip_alpha > 0

    # -- as an observer of Simulation.run ---------------------------------------
    def frame(self, sim, row):
        """Check the frame just computed; a failure stops the run (``Stop("guard", failure)``)."""
        from taichi_apic.simulation import Stop
        failure = self.check(row)
        return Stop("guard", failure) if failure is not None else None

    # -- the check ------------------------------------------------------------
    def check(self, row) -> Optional[GuardFailure]:
        if self.scan.s is not self.sim.solver:      # the playground rebuilt the solver
            self.scan = ParticleScan(self.sim.solver)
            self.snow, self.plastic = self.split_events(self.sim)
        st = self.scan.run()
        self.last = st
        ev = self.snow_events()
        snow = self.snow_detail(ev, st)
        plastic = self.plastic_detail()
        st["snow_inverted"], st["snow_capped"] = ev["inverted"], ev["capped"]
        failure = self._check(row, st, ev, snow, plastic)
        if failure is not None:
            also = [d for c, d in (("snow", snow), ("plastic", plastic)) if d and failure.check != c]
            if also:
                failure.detail += f" (also: {'; '.join(also)})"
        return failure

    def _check(self, row, st, ev, snow, plastic="") -> Optional[GuardFailure]:
        finite_row = all(math.isfinite(v) for v in row.values() if isinstance(v, float))
        if st["nonfinite"] or row.get("nonfinite", 0) or not finite_row:
            n = max(st["nonfinite"], int(row.get("nonfinite", 0)))
            if n:
                detail = f"{n} particle{'s' if n != 1 else ''} hold{'s' if n == 1 else ''} non-finite values"
            else:
                bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
                detail = "non-finite diagnostics (" + ", ".join(bad) + ")"
            idx = st["first_nonfinite"] if st["nonfinite"] else st["fastest"]
            return self._fail("nonfinite", row, st, detail, idx)
        if st["outside"]:
            detail = (f"{st['outside']} particle{'s' if st['outside'] != 1 else ''} left the domain "
                      f"(up to {st['outside_by']:.3g} m outside [0, size])")
            return self._fail("outside", row, st, detail, st["worst_outside"])
        if self.sim.stopped_early:
            tm = self.sim.scene.time
            if tm.dt is not None:
                from taichi_apic.simulation import MAX_SUBSTEPS
                detail = (f"the fixed time.dt = {tm.dt:.3g} s needs {math.ceil(1.0 / (tm.fps * tm.dt)):.3g} "
                          f"substeps per frame, more than the {MAX_SUBSTEPS:.0e} a frame may take")
            else:
                detail = (f"the adaptive dt collapsed to {self.sim.solver.stable_dt(*self._dt_args()):.3g} s "
                          f"(max|v| = {st['max_speed']:.3g} m/s), so the frame could not be finished")
            return self._fail("dt", row, st, detail, st["fastest"])
        if snow:
            idx = st["first_inverted"] if (ev["inverted"] and st["inverted"]) else st["lowest_Jp"]
            return self._fail("snow", row, st, snow, idx)
        if plastic:
            idx = st["first_inverted"] if st["inverted"] else st["fastest"]
            return self._fail("plastic", row, st, plastic, idx)
        if st["J_nonpositive"]:
            return self._fail("water", row, st, self.water_detail(st), st["lowest_J"])
        E = self.total_energy(row)
        injected = float(row.get("emitted_energy", 0.0) or 0.0)
        if self.E0 is None:
            self.E0 = E
        A0 = self.scale(row, self.E0)
        if self.E_prev is not None:
            added = injected - self.injected_prev        # what emitters put in this frame
            # emitters' power is energy the scene has to spend too
            ref = max(A0, self.scale(row, self.E_prev), added)
            jump = (E - self.E_prev - added) / ref
            if self.energy_jump > 0 and jump > self.energy_jump:
                by = f" beyond the {added:.3g} J the emitters added" if added else ""
                detail = (f"total energy rose by {E - self.E_prev - added:.3g} J in one frame{by}, {jump:.2f} "
                          f"times the {ref:.3g} J the scene has to spend (limit {self.energy_jump:g})")
                return self._fail("energy", row, st, detail, st["fastest"])
            self.max_jump = max(self.max_jump, jump)
        # cumulative: E against everything the scene was given (see the module docstring)
        self.mass_peak = max(self.mass_peak, row["mass"])
        supply = max(0.0, -self.floor_energy(self.mass_peak))
        given = self.E0 + injected + supply
        ref = self.scale(row, self.E0 + injected)
        over = (E - given) / ref
        if self.energy_budget > 0 and over > self.energy_budget:
            by = f" plus the {injected:.3g} J emitters brought in" if injected else ""
            sup = f" plus the {supply:.3g} J gravity could supply" if supply else ""
            detail = (f"total energy {E:.4g} J is {E - given:.3g} J above the initial {self.E0:.4g} J{by}{sup}, "
                      f"{over:.2f} times the {ref:.3g} J the scene has to spend (limit {self.energy_budget:g}): "
                      f"a slow blow-up, energy creeping up over many frames (at most {self.max_jump:.2f} in one)")
            return self._fail("energy_budget", row, st, detail, st["fastest"])
        self.max_budget = max(self.max_budget, over)
        self.max_growth = max(self.max_growth, (E - self.E0 - injected) / A0)
        self.E_prev = E
        self.injected_prev = injected
        self.good_speed = st["max_speed"]
        if st["detF_min"] is not None:
            self.detF = [min(self.detF[0], st["detF_min"]), max(self.detF[1], st["detF_max"])]
        if st["J_min"] is not None:
            self.Jw = [min(self.Jw[0], st["J_min"]), max(self.Jw[1], st["J_max"])]
        return None

    def _dt_args(self):
        tm = self.sim.scene.time
        return tm.cfl, tm.wave_cfl, tm.max_dt

    # -- the message ------------------------------------------------------------
    def worst_particle(self, idx: int) -> dict:
        s = self.sim.solver
        live = s.count()
        if not 0 <= idx < live:
            return {}
        import numpy as np
        x = [float(c) for c in np.asarray(s.x[idx].to_numpy(), float)]
        v = [float(c) for c in np.asarray(s.v[idx].to_numpy(), float)]
        k = int(s.material[idx])
        mat = self.sim.scene.materials[k]
        out = {"index": idx, "material": mat.name, "model": mat.model, "x": x,
               "speed": math.sqrt(sum(c * c for c in v))}
        if s.state.has("F") and mat.model != "water":
            F = np.asarray(s.F[idx].to_numpy(), float)
            with np.errstate(all="ignore"):
                out["detF"] = float(np.linalg.det(F)) if np.isfinite(F).all() else math.nan
        return out

    def advice(self, check: str, worst: dict) -> str:
        scene = self.sim.scene
        tm = scene.time
        if tm.dt is not None:
            steps = f"a smaller time.dt (now {tm.dt:.3g} s) for more substeps"
        elif scene.solver == "fluid":
            steps = f"a smaller time.cfl (now {tm.cfl:g}) for more substeps"
        else:
            steps = (f"a smaller time.cfl (now {tm.cfl:g}) or time.wave_cfl (now {tm.wave_cfl:g}) "
                     f"for more substeps")
        # the flow speed that matters is the last good frame's (a blow-up's own speeds are garbage)
        speed = self.good_speed or (self.last.get("max_speed", 0.0) if self.last else 0.0)
        mat = self.sim.scene.material(worst["material"]) if worst.get("material") else None
        solids = [m for m in self.sim.scene.materials if m.model != "water"]
        waters = [m for m in self.sim.scene.materials if m.model == "water"]
        if scene.solver == "fluid":
            # incompressible: no sound speed to raise; what adds energy is the packing correction
            # pushing over-packed cells apart (bodies or emitters seeded into the wall band, say)
            plan = self.sim.plan
            soft = (f", or a smaller pressure.volume_correction (now {plan.pressure.volume_correction:g} 1/s), "
                    f"and check that no body or emitter reaches into the {plan.wall}-cell wall band "
                    f"({plan.wall * plan.dx:.3g} m from each wall)")
        elif (mat is not None and mat.model == "water") or (mat is None and waters and not solids):
            m = mat or waters[0]
            # weakly compressible water needs its sound speed well above the flow speed
            soft = (f", or a stiffer water ({m.name!r}: bulk_modulus = {m.bulk_modulus:.3g} Pa gives "
                    f"c = {m.wave_speed:.3g} m/s against max|v| = {speed:.3g} m/s in the last good frame; keep c "
                    f"about 10 times the fastest flow)")
        elif solids:
            m = mat if (mat is not None and mat.model != "water") else max(solids, key=lambda q: q.E)
            soft = f", or a softer material ({m.name!r}: E = {m.E:.3g} Pa, nu = {m.nu:g})"
        else:
            soft = ""
        if check == "outside":
            return steps + soft + " (particles should never leave the box: please report this scene)"
        if check == "dt" and tm.dt is not None:
            from taichi_apic.simulation import MAX_SUBSTEPS
            return (f"a larger time.dt: at least 1 / (fps MAX_SUBSTEPS) = {1.0 / (tm.fps * MAX_SUBSTEPS):.3g} s "
                    f"(now {tm.dt:.3g} s), or leave time.dt out for the adaptive step")
        if check == "water":
            if self._flip_noise():
                return (f"a lower transfer.flip_alpha (now {scene.transfer.flip_alpha:g}) or "
                        f"transfer.scheme = \"apic\", or {steps}")
            return steps + soft
        if check == "snow":
            # an inversion is a step too long for the deformation (more substeps); a capped
            # hardening is a material the model cannot represent (a smaller xi)
            snow = [m for m in scene.materials if m.model == "snow"]
            if not (self.last.get("snow_capped") or self.last.get("Jp_nonpositive")) or not snow:
                return steps
            from taichi_apic.materials.snow import HARDENING_EXP_CAP
            m = mat if (mat is not None and mat.model == "snow") else snow[0]
            return (f"a smaller hardening ({m.name!r}: xi = {m.hardening:g}; with xi <= {HARDENING_EXP_CAP:g} "
                    f"the cap is out of reach) or a larger theta_c (now {m.theta_c:g}: snow compacts less "
                    f"before it yields), or {steps}")
        return steps + soft

    def _fail(self, check, row, st, detail, idx) -> GuardFailure:
        worst = self.worst_particle(idx)
        return GuardFailure(check=check, frame=int(row["frame"]), time=float(row["time"]),
                            dt=float(row["dt"]), cfl=float(row["cfl"]), substeps=int(row["substeps"]),
                            detail=detail, worst=worst, advice=self.advice(check, worst),
                            row=dict(row), stats=dict(st))
