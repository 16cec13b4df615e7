"""The solver contract (``solvers/base.py``) is all that Simulation, the guard, diagnostics
and checkpoints need: a third solver written here, in a few dozen lines, runs through them
unchanged.  It has no grid: particles fall under gravity (semi-implicit Euler), so its
results are known in closed form."""
import math
import os

import numpy as np
import pytest
import taichi as ti

from taichi_apic import checkpoint as ckpt_mod
from taichi_apic.effects import Stage
from taichi_apic.guard import Guard
from taichi_apic.particles import ParticleState
from taichi_apic.scene import schema as S
from taichi_apic.simulation import Simulation
from taichi_apic.solvers.base import Solver

G = 9.81


@ti.data_oriented
class Ballistic(Solver):
    """Free particles: kick (v += dt g), then drift (x += dt v)."""
    kind = "ballistic"

    @classmethod
    def plan_stages(cls, plan):
        return [Stage("kick", "v <- v + dt g"), Stage("drift", "x <- x + dt v")]

    def __init__(self, plan, seeded, precision="f32", p2g_mode="atomic"):
        self.setup_common(plan, precision)
        self.own_state(ParticleState(self.dim, self.real, len(seeded.x)))
        self.transfer = None                      # no grid: diagnostics carry no affine terms
        self.vmax2 = ti.field(self.real, ())
        self.load(seeded)

    def load(self, seeded):
        self.state.load(seeded, 0.0, self.size)
        self.after_load()

    @ti.kernel
    def measure_speed(self):
        self.vmax2[None] = 0
        for p in range(self.state.live()):
            ti.atomic_max(self.vmax2[None], self.v[p].norm_sqr())

    @ti.kernel
    def kick(self, dt: ti.f64):
        g = ti.Vector([self.real(c) for c in ti.static(self.gravity)])
        for p in range(self.state.live()):
            self.v[p] += ti.cast(dt, self.real) * g

    @ti.kernel
    def drift(self, dt: ti.f64):
        self.vmax2[None] = 0
        for p in range(self.state.live()):
            self.x[p] += ti.cast(dt, self.real) * self.v[p]
            ti.atomic_max(self.vmax2[None], self.v[p].norm_sqr())

    def stage_kick(self, t, dt):
        self.kick(dt)

    def stage_drift(self, t, dt):
        self.drift(dt)

    def max_speed(self):
        return float(self.vmax2[None]) ** 0.5

    def stable_dt(self, cfl, wave_cfl, max_dt):
        v = self.max_speed()
        return min(max_dt, cfl * self.dx / v) if v > 0 else max_dt

    def own_fields(self):
        return {"vmax2": self.vmax2}


def ballistic_scene(frames=6):
    mat = S.Material(name="dust", model="water", density=1000.0)
    body = S.Body(shape="box", material="dust", min=(0.3, 0.5), max=(0.5, 0.7), ppc=4, sampling="regular")
    return S.Scene(name="ballistic", solver="ballistic", dim=2,
                   domain=S.Domain(size=(1.0, 1.0), resolution=32), gravity=(0.0, -G),
                   materials=(mat,), bodies=(body,), time=S.Time(fps=30, frames=frames, cfl=0.5, max_dt=1e-2),
                   output=S.Output(precision="f64"))


def test_a_third_solver_runs_through_simulation_guard_and_diagnostics():
    """The plan is the solver's own (kick, drift); the run loop, the guard and diagnostics take
    it as they are.  Semi-implicit Euler gives v_y = -g t exactly in every substep, so the
    momentum is -M g t to f64 round-off over the 25 substeps (measured 2e-16 relative; asserted
    1e-14), nothing moves sideways, the mass is unchanged, and the guard passes every frame."""
    sim = Simulation(ballistic_scene(), solver_cls=Ballistic)
    assert sim.plan.stage_names() == ["kick", "drift"] and [n for n, _ in sim.calls] == ["kick", "drift"]
    assert "kick" in sim.plan.describe()
    rows = []

    class Rows:
        def frame(self, sim, row):
            rows.append(row)

    end = sim.run([Guard(sim), Rows()])
    assert end.status == "done" and end.frames == 6 and len(rows) == 7
    M = rows[0]["mass"]
    assert M == pytest.approx(sim.n_particles * 1000.0 / 32 ** 2 / 4, rel=1e-14)
    for r in rows:
        assert r["momentum_y"] == pytest.approx(-M * G * r["time"], rel=1e-14, abs=1e-14)
        assert r["momentum_x"] == 0.0 and r["mass"] == M and r["nonfinite"] == 0
        assert r["affine_kinetic_energy"] == 0.0 and r["n_particles"] == sim.n_particles
    assert sim.t == pytest.approx(0.2, abs=1e-15)
    v = sim.particles()["v"]
    assert np.allclose(v[:, 1], -G * sim.t, rtol=1e-14, atol=0.0) and np.all(v[:, 0] == 0.0)


def test_the_guard_names_a_broken_particle_of_the_third_solver():
    sim = Simulation(ballistic_scene(), solver_cls=Ballistic)
    guard = Guard(sim)
    sim.advance_frame()
    v = sim.solver.v.to_numpy()
    v[7] = (math.nan, 0.0)
    sim.solver.v.from_numpy(v)
    f = guard.check(sim.diagnostics())
    assert f is not None and f.check == "nonfinite" and f.worst["index"] == 7


def test_a_checkpoint_of_the_third_solver_resumes_bit_for_bit(tmp_path):
    """Checkpoints copy the contract's state_fields by reflection: a run stopped at frame 3 and
    restored into a fresh simulation ends bit for bit where the uninterrupted run ends."""
    scene = ballistic_scene()
    ref = Simulation(scene, solver_cls=Ballistic)
    ref.run()
    a = Simulation(scene, solver_cls=Ballistic)
    snap = ckpt_mod.Snapshot(a)
    assert set(snap.names) == {"x", "v", "C", "m", "material", "vmax2"}
    keeper = ckpt_mod.Checkpointer(str(tmp_path), scene, every=3)
    a.run(frames=3)
    snap.take(guard={})
    path = keeper.save(a, snap)
    b = Simulation(scene, solver_cls=Ballistic)
    assert ckpt_mod.restore(b, ckpt_mod.load(path)) == [] and b.frame == 3
    b.run(first_row=False)
    for k in ("x", "v"):
        assert np.array_equal(getattr(b.solver, k).to_numpy(), getattr(ref.solver, k).to_numpy())
    assert b.t == ref.t and b.steps == ref.steps
    assert os.path.basename(path) == "frame_00003.npz"
