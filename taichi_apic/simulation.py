"""Scene -> running simulation: plan, solver, clock, and the one frame loop.

``Simulation`` owns no I/O.  ``run(observers)`` is the only frame loop: everything that
reads a running simulation between frames (the guard, the diagnostics CSV, the renderer,
exporters, checkpoints, progress lines, the playground's window, a study's measurements)
is an *observer*, called in the order given::

    obs.start(sim)              once, before the first frame (may return a Stop)
    obs.before_frame(sim)       before each frame is computed (may return a Stop)
    obs.computed(sim)           right after, before its diagnostics (for timing it alone)
    obs.frame(sim, row)         after frame 0 (unless resumed) and each frame after,
                                with its diagnostics row (may return a Stop)
    obs.finish(sim, end)        once, with how the run ended (``RunEnd``)

(every method is optional).  An observer that returns a ``Stop`` ends the run there: the
observers after it do not see that frame.  Exceptions (Ctrl-C, a failed write) leave
``run`` unchanged, for the caller to handle.

Stages that act inside the step (the playground's pull, a study's probe) are not
observers: they are registered in the plan (``extra_stages``, see ``effects.plan``).

Substeps fill each frame exactly: with an adaptive dt the step is
``remaining / ceil(remaining / dt_stable)``; a fixed dt that does not divide the frame
is shortened to ``frame_dt / ceil(frame_dt / dt)``.
"""
from __future__ import annotations

import importlib
import math
import time as _time
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Optional

import taichi as ti

from taichi_apic import effects
from taichi_apic.diagnostics import Diagnostics
from taichi_apic.seeding import seed_scene

MAX_SUBSTEPS = 10 ** 6      # per frame; more means the adaptive dt collapsed (a blow-up)

# scene.solver -> the class that implements it (``solvers/base.py``'s contract)
SOLVERS = {"mpm": "taichi_apic.solvers.mpm:MPMSolver",
           "fluid": "taichi_apic.solvers.fluid:FluidSolver"}


def solver_class(name: str):
    module, cls = SOLVERS[name].split(":")
    return getattr(importlib.import_module(module), cls)


@dataclass
class Stop:
    """What an observer returns to end a run: why (``reason``) and, for a guard failure,
    the failure itself."""
    reason: str
    failure: object = None


@dataclass
class RunEnd:
    status: str                         # "done" | the Stop's reason
    stop: Optional[Stop] = None
    frames: int = 0                     # frames computed by this run() call


class Simulation:
    def __init__(self, scene, precision=None, p2g_mode=None, seeded=None, fused=True, extra_stages=(),
                 solver_cls=None, loops=None):
        """``solver_cls``: a class implementing ``solvers/base.py``'s contract (default: the one
        ``SOLVERS`` names for ``scene.solver``).  ``loops``: 'serial' or 'parallel' forces how the
        step runs its loops (default: ``runtime.serial_loops`` chooses by the scene's size)."""
        self.scene = scene
        self.precision = precision or scene.output.precision
        self.extra_stages = tuple(extra_stages)
        self.solver_cls = solver_cls or solver_class(scene.solver)
        self.plan = self._plan()
        self.seeded = seeded if seeded is not None else seed_scene(scene)
        self.p2g_mode = p2g_mode if p2g_mode is not None else default_p2g_mode()
        self.fused = fused
        self.loops = loops
        self.stage_timing = False
        self.notices = []              # one-line messages of the last frame (capacity full, ...)
        self._build_solver()
        self.reset_clock()

    def _plan(self, scene=None):
        return effects.plan(scene or self.scene, extra=self.extra_stages, solver_stages=self.solver_cls.plan_stages)

    def _build_solver(self):
        kw = {} if self.loops is None else {"loops": self.loops}
        if kw and not self.solver_cls.has_loop_choice:
            raise ValueError(f"loops = {self.loops!r}: the {self.scene.solver} solver does not take it")
        self.solver = self.solver_cls(self.plan, self.seeded, self.precision, self.p2g_mode, **kw)
        self.diag = Diagnostics(self.solver)
        self.use_fused(self.fused)

    def use_fused(self, fused: bool):
        """Run the solver's fused step (fewer launches) or one call per plan stage (per-stage
        timing).  Resets the per-stage timers."""
        self.fused = fused
        self.calls = self.solver.stages(fused=fused)
        self.stage_seconds = {name: 0.0 for name, _ in self.calls}

    def reset_clock(self):
        self.frame = 0
        self.t = 0.0
        self.frame_dt = 1.0 / self.scene.time.fps
        self.last_dt = 0.0
        self.last_substeps = 0
        self.steps = 0                 # substeps since frame 0 (kept in checkpoints)
        self.min_dt = math.inf         # smallest substep so far
        self.frame_min_dt = 0.0        # smallest substep of the last frame
        self.stopped_early = False     # a frame ended early: no finite dt was left (a blow-up)
        self.stage_seconds = {name: 0.0 for name, _ in self.calls}

    def reset(self):
        """Back to the seeded state at t = 0 (particles, sources, clock, stage timers)."""
        self.solver.load(self.seeded)
        self.reset_clock()
        self.notices = []

    def retime(self, scene):
        """Take ``scene``'s time settings (fps, frames, dt, CFL numbers), pressure tolerance
        and solver kind, and its FLIP fraction and ASFLIP's beta (read at run time,
        ``constants.py``; with flip and apic_flip a change of the fraction to or from 0 or 1, or
        of beta to or from 0, which are compiled in, raises ``ValueError``; the other schemes
        never read them): what may change without rebuilding the solver.  Other
        differences of ``scene`` (gravity, materials) do not reach the solver: ``update`` takes
        those too."""
        alpha = float(scene.transfer.flip_alpha)
        beta = float(scene.transfer.position_beta)
        if (alpha, beta) != (self.plan.flip_alpha, self.plan.position_beta):
            if self.plan.scheme in ("flip", "apic_flip"):       # the others never read them
                self.solver.transfer.set_blend(alpha, beta)
            self.plan.flip_alpha, self.plan.position_beta = alpha, beta
        self.scene = scene
        self.frame_dt = 1.0 / scene.time.fps
        if scene.solver == "fluid":
            ps = effects.pressure_settings(scene)
            self.plan.pressure = ps
            self.solver.pressure.kind = ps.kind
            self.solver.pressure.tol = ps.tol

    def update(self, scene):
        """Take every run-time number of ``scene`` on the built solver, keeping the particles and
        the clock, and compiling nothing: the time settings, the projection's kind and
        tolerance, the FLIP fraction and ASFLIP's beta (``retime``), gravity and the materials'
        numbers (``Solver.renumber``, ``constants.py``).  Raises ``ValueError`` naming the key,
        having changed nothing, where ``scene`` differs in anything else (the projection's
        iteration caps and volume correction are built into the solver), in what a number
        compiles (a zero gravity component or viscosity, the FLIP blend's ends, beta = 0), or in
        a material's density (the particles' masses were seeded from it): ``rebuild`` for those."""
        what = _first_difference(self.built_part(scene), self.built_part(self.scene), "")
        if what is not None:
            raise ValueError(f"{what}: the change reaches what the kernels compile (a model, a zero, "
                             f"the FLIP blend's ends, a size, a body, ...) or what the solver fixed when "
                             f"it was built; build a new solver")
        plan = self._plan(scene)
        self.solver.renumber(plan)
        self.retime(scene)
        self.plan = plan

    @staticmethod
    def built_part(scene):
        """What a built Simulation of ``scene`` keeps fixed: the scene with the numbers ``update``
        takes set to one value each (``constants.compiled_scene``, less the time section and the
        projection's kind and tolerance, which ``retime`` takes).  Two scenes whose built parts are
        equal can run on one Simulation, unless their densities differ (``update`` refuses those)."""
        from taichi_apic.constants import compiled_scene
        return replace(compiled_scene(scene), time=None, pressure=replace(scene.pressure, kind=None, tol=None))

    def with_stages(self, stages) -> "Simulation":
        """A new simulation of the same scene, seeding, precision and P2G mode whose plan also
        runs ``stages`` (registered like ``extra_stages``)."""
        return Simulation(self.scene, precision=self.precision, p2g_mode=self.p2g_mode, seeded=self.seeded,
                          fused=self.fused, extra_stages=self.extra_stages + tuple(stages),
                          solver_cls=self.solver_cls, loops=self.loops)

    def switch_transfer(self, scheme: str):
        """Rebuild the solver with another transfer scheme, keeping the particles and the clock."""
        self.rebuild(replace(self.scene, transfer=replace(self.scene.transfer, scheme=scheme)))

    def rebuild(self, scene):
        """Take ``scene`` (the same domain, bodies and seeding; other physics constants: gravity,
        materials, transfer) by building a new solver from its plan, keeping the particles and the
        clock (the playground's sliders).  The new solver's kernels are compiled for its fields
        (a fresh program's are read from the cache); the materials' numbers, gravity and the FLIP
        fraction are read at run time from its constants table (``constants.py``), while whether
        a gravity component or a viscosity is zero stays a compile-time choice."""
        old = self.solver
        self.scene = scene
        self.frame_dt = 1.0 / scene.time.fps
        self.plan = self._plan()
        self._build_solver()
        self.solver.copy_state_from(old)

    @property
    def n_particles(self) -> int:
        """Live particles now (emitters add, sinks remove)."""
        return self.solver.count()

    @property
    def capacity(self) -> int:
        """Particles allocated (what a renderer must be able to draw)."""
        return self.solver.n

    # ---------------------------------------------------------------- stepping
    def substep(self, dt: float):
        t = self.t
        if self.stage_timing:
            for name, call in self.calls:
                t0 = _time.perf_counter()
                call(t, dt)
                ti.sync()
                self.stage_seconds[name] += _time.perf_counter() - t0
        else:
            for _, call in self.calls:
                call(t, dt)

    def next_dt(self, remaining: float) -> float:
        tm = self.scene.time
        if tm.dt is not None:
            n = math.ceil(self.frame_dt / tm.dt - 1e-9)
            return self.frame_dt / n
        if self.solver.poses is not None:
            self.solver.clock = (self.t, self.frame_dt)     # the moving colliders' speed from now
        dt = self.solver.stable_dt(tm.cfl, tm.wave_cfl, tm.max_dt)
        if not (dt > 0.0 and math.isfinite(dt)):
            return dt                   # a blow-up under way: advance_frame stops the frame
        n = math.ceil(remaining / dt - 1e-9)
        return remaining / max(n, 1)

    def advance_frame(self):
        """Run substeps until the next frame time; returns (substeps, last dt)."""
        t_end = (self.frame + 1) * self.frame_dt
        self.stopped_early = False
        steps = 0
        dt = 0.0
        dt_min = math.inf
        while True:
            remaining = t_end - self.t
            if remaining <= 1e-12 * self.frame_dt:
                break
            dt_next = self.next_dt(remaining)
            if not (dt_next > 0.0 and math.isfinite(dt_next)) or remaining > MAX_SUBSTEPS * dt_next:
                # an infinite (or NaN) speed leaves no usable step, a huge one a frame that never
                # ends: stop the frame here, so the guard reports it (what was written stays)
                self.stopped_early = True
                break
            dt = min(dt_next, remaining)
            self.substep(dt)
            self.t += dt
            steps += 1
            dt_min = min(dt_min, dt)
        if not self.stopped_early:
            self.t = t_end
        self.frame += 1
        self.last_dt, self.last_substeps = dt, steps
        self.steps += steps
        self.frame_min_dt = dt_min if steps else 0.0
        self.min_dt = min(self.min_dt, dt_min)
        self.notices = self.solver.notices()
        return steps, dt

    # ---------------------------------------------------------------- the loop
    def run(self, observers=(), frames: Optional[int] = None, wall0: float = 0.0,
            first_row: bool = True, rows: bool = True) -> RunEnd:
        """Advance to frame ``frames`` (default: the scene's), calling ``observers`` (see the
        module docstring).  ``first_row``: observers see the current state's row before the
        first frame (False on a resumed run, whose row is written already).  ``wall0``: wall
        seconds already spent (a resumed run), added to the rows' ``wall_s``.  ``rows=False``:
        no diagnostics are reduced, observers get ``row = None`` (timing runs)."""
        end = self.scene.time.frames if frames is None else int(frames)
        t0 = _time.perf_counter()
        done = 0

        def each(method, *args):
            for ob in observers:
                f = getattr(ob, method, None)
                if f is not None:
                    stop = f(self, *args)
                    if stop is not None:
                        return stop
            return None

        def row():
            return self.diagnostics(wall0 + _time.perf_counter() - t0) if rows else None

        stop = each("start")
        if stop is None and first_row:
            stop = each("frame", self.diagnostics(wall0) if rows else None)
        while stop is None and self.frame < end:
            stop = each("before_frame")
            if stop is not None:
                break
            self.advance_frame()
            done += 1
            each("computed")
            stop = each("frame", row())
        result = RunEnd("done" if stop is None else stop.reason, stop, done)
        each("finish", result)
        return result

    # ---------------------------------------------------------------- checkpoint support
    # the host-side part of the state (the device part is ``solver.state_fields()``)
    def clock_state(self) -> dict:
        return {"frame": self.frame, "t": self.t, "last_dt": self.last_dt,
                "last_substeps": self.last_substeps, "steps": self.steps,
                "min_dt": self.min_dt if math.isfinite(self.min_dt) else None,
                "frame_min_dt": self.frame_min_dt}

    def load_clock_state(self, st: dict):
        self.frame, self.t = int(st["frame"]), float(st["t"])
        self.last_dt, self.last_substeps = float(st["last_dt"]), int(st["last_substeps"])
        self.steps = int(st["steps"])
        self.min_dt = math.inf if st["min_dt"] is None else float(st["min_dt"])
        self.frame_min_dt = float(st["frame_min_dt"])

    def diagnostics(self, wall_s=0.0):
        return self.diag.row(self.frame, self.t, self.last_dt, self.last_substeps, wall_s)

    def particles(self):
        return self.solver.particle_arrays()


def _first_difference(a, b, path):
    """The key path of the first field where dataclasses ``a`` and ``b`` differ (materials by
    name), or None."""
    if a == b:
        return None
    if is_dataclass(a) and type(a) is type(b):
        for f in fields(a):
            sub = _first_difference(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}" if path else f.name)
            if sub is not None:
                return sub
    if isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            name = getattr(x, "name", None) if getattr(x, "name", None) == getattr(y, "name", None) else None
            sub = _first_difference(x, y, f"{path}.{name}" if name else f"{path}[{i}]")
            if sub is not None:
                return sub
    return path


def default_p2g_mode() -> str:
    """Binned, atomic-free P2G on CPU; float atomics where they are native (GPU)."""
    from taichi_apic.runtime import is_cpu
    return "binned" if is_cpu() else "atomic"
