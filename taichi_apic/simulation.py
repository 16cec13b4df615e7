"""Scene -> running simulation: state + pipeline + the frame loop.

``Simulation`` owns no I/O: per-frame sinks (CSV, renderer, exporters) read
its state between frames.  Substeps fill each frame exactly: with an adaptive
dt the step is ``remaining / ceil(remaining / dt_stable)``; a fixed dt that does
not divide the frame is shortened to ``frame_dt / ceil(frame_dt / dt)``.
"""
from __future__ import annotations

import math
import sys
import time as _time

import taichi as ti

from taichi_apic import effects
from taichi_apic.diagnostics import Diagnostics
from taichi_apic.seeding import seed_scene

MAX_SUBSTEPS = 10 ** 6      # per frame; more means the adaptive dt collapsed (a blow-up)


class Simulation:
    def __init__(self, scene, precision=None, p2g_mode=None, seeded=None, fused=True):
        self.scene = scene
        self.precision = precision or scene.output.precision
        self.plan = effects.plan(scene)
        self.seeded = seeded if seeded is not None else seed_scene(scene)
        if p2g_mode is None:
            p2g_mode = default_p2g_mode()
        if scene.solver == "mpm":
            from taichi_apic.solvers.mpm import MPMSolver
            self.solver = MPMSolver(scene, self.plan, self.seeded, self.precision, p2g_mode)
        else:
            from taichi_apic.solvers.fluid import FluidSolver
            self.solver = FluidSolver(scene, self.plan, self.seeded, self.precision, p2g_mode)
        if hasattr(self.solver, "clock"):
            self.solver.clock = lambda: self.t       # emitters switch on and off with the sim's time
        self.diag = Diagnostics(self.solver, affine=self.solver.transfer.affine, D=self.solver.transfer.D)
        self.calls = self.solver.stage_calls(fused=fused)
        self.frame = 0
        self.t = 0.0
        self.frame_dt = 1.0 / scene.time.fps
        self.last_dt = 0.0
        self.last_substeps = 0
        self.steps = 0                 # substeps since frame 0 (kept in checkpoints)
        self.min_dt = math.inf         # smallest substep so far
        self.frame_min_dt = 0.0        # smallest substep of the last frame
        self.stopped_early = False     # a frame ended early: no finite dt was left (a blow-up)
        self.stage_seconds = {name: 0.0 for name, _ in self.calls}
        self.stage_timing = False

    @property
    def n_particles(self) -> int:
        """Live particles now (emitters add, sinks remove)."""
        s = self.solver
        return s.active_count() if hasattr(s, "active_count") else s.n

    @property
    def capacity(self) -> int:
        """Particles allocated (what a renderer must be able to draw)."""
        return self.solver.n

    def substep(self, dt: float):
        if self.stage_timing:
            for name, call in self.calls:
                t0 = _time.perf_counter()
                call(dt)
                ti.sync()
                self.stage_seconds[name] += _time.perf_counter() - t0
        else:
            for _, call in self.calls:
                call(dt)

    def next_dt(self, remaining: float) -> float:
        tm = self.scene.time
        if tm.dt is not None:
            n = math.ceil(self.frame_dt / tm.dt - 1e-9)
            return self.frame_dt / n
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
        warn = getattr(self.solver, "capacity_warning", None)
        msg = warn() if warn is not None else None
        if msg:
            print(msg, file=sys.stderr)
        return steps, dt

    # -- checkpoint support: the host-side part of the state (the device part is
    #    ``checkpoint.state_fields(sim)``) ------------------------------------------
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


def default_p2g_mode() -> str:
    """Binned, atomic-free P2G on CPU; float atomics where they are native (GPU)."""
    from taichi_apic.runtime import is_cpu
    return "binned" if is_cpu() else "atomic"
