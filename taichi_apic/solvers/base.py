"""The contract every solver implements, and what ``Simulation``, the guard, diagnostics
and checkpoints rely on (nothing outside ``solvers/`` probes a solver for more).

A solver is built from a ``Plan`` (``effects.plan``, whose stage list the solver's class
gives: ``plan_stages``) and the seeded particles::

    solver = SomeSolver(plan, seeded, precision, p2g_mode)      # + loops=... if has_loop_choice

and owns

``state``     a ``ParticleState`` (x, v, C, m, material; F, J, J_p, grad v as the plan asks;
              capacity and live count)
``sources``   a ``ParticleSources`` when the plan has emitters or sinks, else None
``transfer``  the shared ``transfers.Transfer`` it uses (diagnostics read its affine flag,
              D and stencil), or None for a solver without a grid transfer

and provides

``stages(fused)``       the plan's stages as ``(name, call(t, dt))`` in order: a stage named N
                        runs the solver's ``stage_N(t, dt)`` (or, for an extra stage registered
                        with a ``call``, ``call(solver, t, dt)``).  ``fused=True`` may merge runs
                        of the solver's own stages into fewer launches (``fuse``).
``stable_dt(cfl, wave_cfl, max_dt)``  the largest stable substep now
``max_speed()``         max |v_p| after the last step (host)
``diagnostics()``       the solver's own diagnostics columns (dict; counts of sources added)
``state_fields()``      name -> field: all device state a substep carries over (checkpoints
                        copy it by reflection: the particles, the sources and ``own_fields``)
``load(seeded)``        back to a seeded state; ``copy_state_from(other)`` takes another
                        solver's particles (the playground's scheme switch)
``notices()``           one-line messages for the user after a frame (e.g. capacity full)
``renumber(plan)``      take another plan's run-time numbers (gravity here; a solver adds its
                        own through ``renumbered_materials``) into the built kernels' table, or
                        ``ValueError`` with nothing changed (``Simulation.update``)
``pull(dt, c, strength, radius)``  the playground's pull: grid velocities near c accelerate
                        toward it (a damped spring), between the grid update and G2P

Optional abilities are flags with defaults here, not attributes to probe:
``has_elastic_energy`` (then ``elastic_energy_density(p)`` is a ``ti.func``),
``has_solid_test`` (then ``is_solid(p)`` is a ``ti.func``), ``material_events()``,
``has_loop_choice`` (the constructor takes ``loops`` and calls ``choose_loops``; ``serial``
tells its step's kernels, and the binned P2G, to serialise their loops).
"""

from typing import Callable, Dict, List, Tuple

import taichi as ti

StageCall = Callable[[float, float], None]


class Solver:
    kind = "solver"                 # the scene's ``solver`` value
    has_elastic_energy = False
    has_solid_test = False
    has_loop_choice = False         # the constructor takes ``loops`` (``choose_loops``)
    serial = False                  # the step's loops on the launching thread (``choose_loops``)
    fusable: Tuple[str, ...] = ()   # own stages ``fuse`` can merge (a contiguous run of them)

    # set by every solver's __init__ (``setup_common``)
    plan = None
    state = None
    sources = None
    binning = None                  # the binned CPU P2G (``solvers/binning.py``) or None
    p2g_mode = "atomic"

    def setup_common(self, plan, precision):
        """The geometry every solver shares, read from the plan."""
        from taichi_apic.runtime import real as real_of
        self.plan = plan
        self.dim = plan.dim
        self.precision = precision
        self.real = real_of(precision)
        self.cells = tuple(plan.cells)
        self.dx = float(plan.dx)
        self.inv_dx = 1.0 / self.dx
        self.size = tuple(plan.size)
        self.wall = int(plan.wall)
        self.boundary = plan.boundary
        self.gravity = tuple(float(g) for g in plan.gravity)
        self.has_gravity = plan.has_gravity
        # the scene's numbers the kernels read at run time (``constants.py``): another value
        # of E, the FLIP fraction or gravity compiles nothing.  A zero gravity component
        # stays compiled in (it adds nothing).  A solver adds its own slots while it is built
        # and calls ``self.consts.place()`` after the last, before its first launch
        from taichi_apic.constants import Constants
        self.consts = Constants(self.real)
        self.g_consts = tuple(self.consts.add(g) if g != 0.0 else None for g in self.gravity)

    def renumber(self, plan):
        """Take ``plan``'s run-time numbers (gravity; the MPM solver's materials) into the table
        the built kernels read: nothing is compiled and the particles stay as they are.  Raises
        ``ValueError``, having changed nothing, where a number would change the compiled code (a
        gravity component to or from zero, a material's compiled choices) or was spent on the
        state (a density, which seeded the particles' masses): build a new solver for those."""
        values = self.renumbered(plan)
        self.consts.update(values)
        self.plan = plan
        self.gravity = tuple(float(g) for g in plan.gravity)

    def renumbered(self, plan) -> dict:
        """The table's slots ``renumber`` writes ({index: value}); ValueError if it may not."""
        g = tuple(float(v) for v in plan.gravity)
        if any((a == 0.0) != (b == 0.0) for a, b in zip(g, self.gravity)):
            raise ValueError(f"gravity: {list(self.gravity)} -> {list(g)} sets a component to or from zero, "
                             f"which the step compiles in; build a new solver")
        out = {c.index: v for c, v in zip(self.g_consts, g) if c is not None}
        out.update(self.renumbered_materials(plan))
        return out

    def renumbered_materials(self, plan) -> dict:
        """The materials' slots for ``renumber`` (a solver whose materials' numbers it cannot
        take in place refuses any change: this one)."""
        for k in plan.used:
            if plan.materials[k] != self.plan.materials[k]:
                raise ValueError(f"materials.{plan.materials[k].name}: the {self.kind} solver takes its "
                                 f"materials' numbers only when built; build a new solver")
        return {}

    @ti.func
    def gravity_vector(self, dtype: ti.template()):
        """The scene's gravity as a ``dtype`` vector (zero components compiled in)."""
        g = ti.Vector.zero(dtype, self.dim)
        for a in ti.static(range(self.dim)):
            if ti.static(self.gravity[a] != 0.0):
                g[a] = self.g_consts[a].get_as(dtype)
        return g

    def own_state(self, state):
        """Take ``state`` as this solver's particles; x, v, C, m, material, F, J, Jp, grad_v
        become attributes too (the kernels' shorthand for ``self.state.<name>``)."""
        self.state = state
        self.n = state.n
        for k in ("x", "v", "C", "m", "material", "F", "J", "Jp", "grad_v", "P"):
            setattr(self, k, getattr(state, k))

    def choose_loops(self, loops=None):
        """Whether the step runs its loops on the launching thread or on Taichi's thread pool
        (``runtime.serial_loops``, by the work of a substep: particles x (stencil nodes x
        dimension + ``material_work()``); ``loops`` forces it).  Call after ``own_state``, with
        ``self.stencil`` set."""
        from taichi_apic.runtime import serial_loops
        per_particle = self.stencil.support ** self.dim * self.dim + self.material_work()
        self.serial = serial_loops(self.n * per_particle, loops)

    def material_work(self) -> int:
        """A particle's material update in a substep, in the units of ``choose_loops`` (one
        velocity component of one stencil node gathered or scattered): 0 unless a solver's
        materials cost more than the transfer."""
        return 0

    @property
    def loops(self) -> str:
        """'serial' or 'parallel': how the step runs its loops."""
        return "serial" if self.serial else "parallel"

    # ---------------------------------------------------------------- the step
    @classmethod
    def plan_stages(cls, plan):
        """The solver's own stages for ``plan`` (``effects.Stage`` list; the plan adds the
        sources' emit and sink around them).  The built-in solvers' lists live in
        ``effects.py``, so ``check`` prints them without importing Taichi; a new solver
        overrides this."""
        from taichi_apic.effects import SOLVER_STAGES
        return SOLVER_STAGES[cls.kind](plan)

    def stages(self, fused: bool = True) -> List[Tuple[str, StageCall]]:
        """The plan's stages as calls (see the module docstring)."""
        calls = [(s.name, self.stage_call(s)) for s in self.plan.stages]
        if fused and self.fusable:
            names = [n for n, _ in calls]
            own = [i for i, n in enumerate(names) if n in self.fusable]
            if own and own == list(range(own[0], own[-1] + 1)) and len(own) > 1:
                calls[own[0]:own[-1] + 1] = [("substep", self.fuse([names[i] for i in own]))]
        return calls

    def stage_call(self, stage) -> StageCall:
        if stage.call is not None:
            return lambda t, dt, f=stage.call: f(self, t, dt)
        method = getattr(self, f"stage_{stage.name}", None)
        if method is None:
            raise NotImplementedError(f"the {self.kind} solver has no stage {stage.name!r} "
                                      f"(a plan stage without a call must be one of the solver's own)")
        return method

    def fuse(self, names: List[str]) -> StageCall:
        """One call running the solver's own stages ``names`` (in order) in fewer launches."""
        raise NotImplementedError

    # moving colliders: the same stage for every solver (``boundary.ColliderPoses``)
    poses = None                    # the moving colliders' pose field, or None
    collider_work = None            # f64 field: the work they did on the material (J), or None

    clock = (0.0, 0.0)              # (t, frame_dt) of the next substep: Simulation.next_dt sets it

    def stage_move_colliders(self, t, dt):
        self.poses.update(t, dt)

    def solid_speed(self) -> float:
        """The fastest moving collider's speed over the coming frame (m/s; 0 without one):
        ``stable_dt`` adds it to the material's, so a solid moves at most cfl cells a substep."""
        if self.poses is None:
            return 0.0
        return self.poses.max_speed(*self.clock)

    # sources: the same two stages for every solver (``sources.py``)
    def stage_emit(self, t, dt):
        self.sources.emit_stage(t, dt)

    def stage_sink(self, t, dt):
        self.sources.sink()

    # ---------------------------------------------------------------- the contract
    def stable_dt(self, cfl: float, wave_cfl: float, max_dt: float) -> float:
        raise NotImplementedError

    def max_speed(self) -> float:
        raise NotImplementedError

    def load(self, seeded):
        raise NotImplementedError

    def pull(self, dt, c, strength, radius):
        raise NotImplementedError(f"the {self.kind} solver has no pull")

    def own_diagnostics(self) -> Dict[str, object]:
        """The solver's own diagnostics columns (none by default)."""
        return {}

    def own_fields(self) -> Dict[str, object]:
        """Device state of the solver besides particles and sources (max speed, grid, ...)."""
        return {}

    def material_events(self):
        """(material index, model) of the models that count events in their return mapping."""
        return []

    # ---------------------------------------------------------------- shared
    def count(self) -> int:
        """Live particles now."""
        return self.state.count()

    def diagnostics(self) -> Dict[str, object]:
        out = dict(self.own_diagnostics())
        if self.sources is not None:
            out.update(self.sources.counts())
        else:
            out.update({"n_particles": self.state.n, "emitted": 0, "removed": 0, "not_emitted": 0,
                        "emitted_energy": 0.0})
        if self.collider_work is not None:   # moving colliders' work: energy put in on purpose, as emitters'
            out["emitted_energy"] = float(out["emitted_energy"]) + float(self.collider_work[None])
        return out

    def state_fields(self) -> Dict[str, object]:
        out = dict(self.state.state_fields())
        if self.sources is not None:
            out.update(self.sources.state_fields())
        out.update(self.own_fields())
        if self.binning is not None:
            out.update(self.binning.state_fields())
        return out

    def after_load(self):
        """After the particles changed wholesale: re-sort the bins, measure the speed."""
        if self.binning is not None:
            self.binning.sort()
        if self.collider_work is not None:
            self.collider_work[None] = 0.0
        self.measure_speed()

    def copy_state_from(self, other):
        self.state.copy_from(other.state)
        if self.sources is not None and other.sources is not None:
            self.sources.copy_from(other.sources)
        self.after_load()

    def notices(self) -> List[str]:
        if self.sources is None:
            return []
        msg = self.sources.capacity_notice()
        return [msg] if msg else []

    def particle_arrays(self):
        return self.state.arrays()
