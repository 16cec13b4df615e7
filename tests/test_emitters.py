"""Emitters and sinks (``sources.py``, both solvers; most tests use the MAC fluid): the one-line scene errors, the emission rate
(particles per second and volume flow), the emitter velocity, exact deletion by sinks with the
order kept, a bounded count in steady state, nothing compiled or launched without them, and
resume after an interruption reproducing the run.

One small scene (32^2, no gravity) holds a 'fill' nozzle, a 'rate' emitter and a sink, so the
solver compiles once for all the Simulation tests here.
"""
import os
import subprocess
import sys
from taichi_apic.scene.loader import tomllib  # tomli on Python < 3.11

import numpy as np
import pytest

from taichi_apic import effects
from taichi_apic.scene import schema as S
from taichi_apic.scene.loader import SceneError, apply_overrides, load_scene, scene_from_dict, scene_to_toml
from taichi_apic.outputs import read_diagnostics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KERNEL_PROFILER = True      # the tests count launched kernels (conftest.py starts a profiled program)
FOUNTAIN = os.path.join(ROOT, "scenes", "fountain_2d.toml")
SRC = "scenes/x.toml"

BASE = '''\
solver = "fluid"
dim = 2
[domain]
size = [1.0, 1.0]
resolution = 32
wall_cells = 1
[materials.water]
model = "water"
[[bodies]]
shape = "box"
material = "water"
min = [0.45, 0.05]
max = [0.55, 0.1]
'''


def load_text(text):
    return scene_from_dict(tomllib.loads(text), source=SRC)


def error_of(text):
    with pytest.raises(SceneError) as e:
        load_text(text)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# ---------------------------------------------------------------------------------------
# Scene schema (no Taichi)
# ---------------------------------------------------------------------------------------
EMIT = '[[emitters]]\nshape = "box"\nmin = [0.1, 0.1]\nmax = [0.2, 0.2]\n'


def test_emitters_and_sinks_load_and_round_trip():
    s = load_text(BASE + EMIT + 'velocity = [0.0, 1.0]\n[[emitters]]\nshape = "sphere"\ncenter = [0.5, 0.5]\n'
                  'radius = 0.05\nmode = "rate"\nflow = 0.01\nstart = 0.5\nstop = 1.0\n'
                  '[[sinks]]\nshape = "box"\nmin = [0.0, 0.9]\nmax = [1.0, 1.0]\n'
                  '[[sinks]]\nshape = "sphere"\ncenter = [0.9, 0.1]\nradius = 0.05\n')
    a, b = s.emitters
    assert a.mode == "fill" and a.set_velocity and a.material == "water" and a.ppc == 4 and a.stop is None
    assert b.mode == "rate" and b.flow == 0.01 and b.rate is None and not b.set_velocity
    assert effects.emitter_rate(b, s.domain.dx, 2) == pytest.approx(0.01 * 4 * 32 ** 2)
    assert [k.shape for k in s.sinks] == ["box", "sphere"]
    assert scene_from_dict(tomllib.loads(scene_to_toml(s)), source=SRC) == s
    t = load_text("max_particles = 5000\n" + BASE + EMIT)
    assert t.max_particles == 5000 and effects.particle_capacity(t, 100) == 5000
    # the default capacity: 1.25 x ppc x interior cells (30 x 30 here)
    assert effects.particle_capacity(s, 100) == int(np.ceil(1.25 * 4 * 30 * 30))
    assert effects.particle_capacity(load_text(BASE), 123) == 123     # no emitters: exactly the bodies
    names = effects.plan(s).stage_names()
    assert names[0] == "emit" and names[-1] == "sink"


@pytest.mark.parametrize("extra, want", [
    (EMIT + "veloctiy = [0.0, 1.0]\n",
     "emitters[0].veloctiy: unknown key; allowed: shape, material, min, max, center, radius, velocity, mode, rate, "
     "flow, ppc, seed, start, stop, set_velocity (did you mean 'velocity'?)"),
    (EMIT + "radius = 0.1\n",
     "emitters[0].radius: not a key of a box emitter; allowed: shape, material, min, max, velocity, mode, rate, "
     "flow, ppc, seed, start, stop, set_velocity"),
    ('[[emitters]]\nshape = "box"\nmin = [0.1, 0.1]\nmax = [1.2, 0.2]\n',
     "emitters[0].max: [1.2, 0.2] lies outside the domain on axis 0; allowed: 0 <= max <= size on every axis "
     "(size = [1.0, 1.0])"),
    ('[[emitters]]\nshape = "box"\nmin = [0.1, 0.1, 0.1]\nmax = [0.2, 0.2]\n',
     "emitters[0].min: [0.1, 0.1, 0.1] has 3 components, expected 2; allowed: a list of 2 finite numbers"),
    (EMIT + 'mode = "rate"\n',
     'emitters[0].rate: missing required key (mode = "rate"); allowed: rate > 0 (particles/s) or flow > 0 (m^2/s)'),
    (EMIT + "rate = 100\n",
     "emitters[0].rate: not a key of a fill emitter (it keeps its region full); allowed: shape, material, min, "
     'max, velocity, mode, ppc, seed, start, stop, set_velocity; or mode = "rate"'),
    (EMIT + 'mode = "rate"\nrate = 100\nflow = 0.1\n',
     "emitters[0].flow: rate and flow both given; allowed: one of rate (particles/s) or flow (m^2/s)"),
    (EMIT + "ppc = 6\n",
     "emitters[0].ppc: an emitter needs ppc to be a whole number to the power 2 (one particle per sub-cell), "
     "got ppc = 6; allowed: ppc in 1, 4, 9, 16, 25, 36, 49, 64"),
    (EMIT + "start = 1.0\nstop = 0.5\n",
     "emitters[0].stop: 0.5 is not after start = 1.0; allowed: stop > start (s), or leave stop out (never stops)"),
    (EMIT + 'mode = "spray"\n',
     "emitters[0].mode: 'spray' is not an emitter mode; allowed: fill, rate"),
    ('[[emitters]]\nshape = "box"\nmin = [0.1, 0.1]\nmax = [0.11, 0.2]\n',
     "emitters[0]: is smaller than its particle spacing dx / ppc^(1/2) = 0.0156 m, so it would emit nothing; "
     "allowed: a region at least 0.0156 m across on every axis (or a higher resolution or ppc)"),
    ("max_particles = 1000\n",
     "max_particles: only used with [[emitters]] (without them the particle count never grows); allowed: leave "
     "max_particles out, or declare an [[emitters]] table"),
    ("max_particles = 10\n" + EMIT,
     "max_particles: 10 is below the about 20 particles the bodies start with; allowed: max_particles >= 21 "
     "(or leave it out for the default capacity)"),
    ('[[sinks]]\nshape = "sphere"\ncenter = [0.5, 0.97]\nradius = 0.05\n',
     "sinks[0]: the sphere of radius 0.05 at [0.5, 0.97] pokes out of the domain on axis 1; allowed: radius <= "
     "center <= size - radius on every axis (size = [1.0, 1.0])"),
    ('[[sinks]]\nshape = "box"\nmin = [0.0, 0.9]\nmax = [1.0, 1.0]\nradius = 0.1\n',
     "sinks[0].radius: not a key of a box sink; allowed: shape, min, max"),
])
def test_bad_emitters_and_sinks_give_one_exact_line(extra, want):
    # top-level keys must precede the tables in TOML
    top = [ln for ln in extra.splitlines(keepends=True) if ln.startswith("max_particles")]
    rest = "".join(ln for ln in extra.splitlines(keepends=True) if not ln.startswith("max_particles"))
    assert error_of("".join(top) + BASE + rest) == f"{SRC}: {want}"


MPM_SOURCES = '''\
solver = "mpm"
dim = 2
gravity = [0.0, 0.0]
[domain]
size = [1.0, 1.0]
resolution = 32
[materials.snow]
model = "snow"
[materials.fresh]
model = "snow"
[[bodies]]
shape = "box"
material = "snow"
min = [0.4, 0.4]
max = [0.6, 0.6]
[[emitters]]
shape = "box"
material = "fresh"
min = [0.1, 0.1]
max = [0.2, 0.2]
velocity = [1.0, 0.0]
mode = "rate"
rate = 200
[[sinks]]
shape = "box"
min = [0.8, 0.0]
max = [1.0, 1.0]
'''


def test_mpm_scene_plans_emit_first_and_sink_last():
    """Sources are one module for both solvers: an MPM scene with an emitter and a sink plans
    them around the MLS-MPM step, and the emitted particles start undeformed."""
    s = load_text(MPM_SOURCES)
    plan = effects.plan(s)
    assert plan.stage_names() == ["emit", "p2g", "grid_update", "g2p", "plasticity", "sink"]
    assert "F = I" in plan.stages[0].does and plan.dynamic
    assert scene_from_dict(tomllib.loads(scene_to_toml(s)), source=SRC) == s


def test_mpm_emitter_adds_undeformed_particles_and_sink_moves_every_field():
    """The emit stage on MPM particles: floor(rate dt) = 20 new particles, each with the
    emitter's velocity and material, C = 0, F = I and J_p = 1 (the bulk keeps its deformed
    state).  The sink's compaction moves every field of a survivor together (F and J_p tagged
    with the particle's number arrive with its mass tag) and keeps the order."""
    from taichi_apic.simulation import Simulation
    sim = Simulation(load_text(MPM_SOURCES), p2g_mode="atomic", fused=False)
    s = sim.solver
    n0 = s.count()
    F = s.F.to_numpy()
    F[:n0] = 1.1 * np.eye(2)
    s.F.from_numpy(F)
    s.Jp.from_numpy(np.full(s.n, 0.9, np.float32))
    s.sources.emit(0.0, 0.1)
    n1 = s.count()
    assert n1 - n0 == 20 and s.diagnostics()["emitted"] == 20
    new = slice(n0, n1)
    assert np.all(s.F.to_numpy()[new] == np.eye(2)) and np.all(s.Jp.to_numpy()[new] == 1.0)
    assert np.all(s.C.to_numpy()[new] == 0.0) and np.all(s.v.to_numpy()[new] == (1.0, 0.0))
    assert np.all(s.material.to_numpy()[new] == 1)
    x = s.x.to_numpy()[new]
    assert np.all((x >= 0.1) & (x < 0.2))
    assert np.all(s.F.to_numpy()[:n0] == np.float32(1.1) * np.eye(2))      # the bulk untouched
    # the sink: tag every particle through m, F and J_p; move every 3rd one into the sink
    n = s.count()
    tag = np.arange(s.n, dtype=np.float32) + 1
    x = s.x.to_numpy()
    inside = np.zeros(s.n, bool)
    inside[1:n:3] = True
    x[inside, 0] = 0.9
    s.x.from_numpy(x)
    s.m.from_numpy(tag)
    s.Jp.from_numpy(1.0 / tag)
    s.F.from_numpy((tag[:, None, None] * np.eye(2)).astype(np.float32))
    s.sources.sink()
    keep = ~inside[:n]
    m = s.count()
    assert m == int(keep.sum()) and s.diagnostics()["removed"] == int(inside.sum())
    survivors = tag[:n][keep]
    assert np.array_equal(s.m.to_numpy()[:m], survivors)                      # in order
    assert np.array_equal(s.F.to_numpy()[:m, 0, 0], survivors)
    assert np.array_equal(s.F.to_numpy()[:m, 1, 1], survivors)
    assert np.array_equal(s.Jp.to_numpy()[:m], np.float32(1.0) / survivors)


def test_snow_cannon_keeps_its_count_and_energy_budget():
    """The shipped MPM source scene (coarse, 0.5 s): the guard's energy budget (what the
    emitter added is discounted) and finiteness hold every frame, the count is exactly the
    bank plus what was emitted, every particle stays in the domain, and the snow that left
    the nozzle has travelled downstream (none of it lingers behind the muzzle)."""
    from taichi_apic.guard import Guard
    from taichi_apic.simulation import Simulation
    sc = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "snow_cannon_2d.toml")), grid=48, frames=12)
    sim = Simulation(sc)
    guard = Guard(sim)
    end = sim.run([guard])
    assert end.stop is None, end.stop and end.stop.failure.message(sc.source)
    r = sim.diagnostics()
    assert r["emitted"] > 0 and r["n_particles"] == sim.solver.n_init + r["emitted"]
    assert r["not_emitted"] == 0 and r["nonfinite"] == 0
    p = sim.particles()
    fresh = p["material"] == sc.material_index("snow")
    assert fresh.sum() == r["emitted"]
    assert np.all(p["x"][fresh][:, 0] >= 0.13 - 1e-6)
    assert np.median(p["x"][fresh][:, 0]) > 0.2


# ---------------------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------------------
DX = 1.0 / 32
NOZZLE = dict(lo=(4 * DX, 3 * DX), hi=(8 * DX, 6 * DX), v=1.0)   # 4 cells wide, aligned to cells
RATE = 300.0                                                    # particles / s
SINK_Y = 0.6


def source_scene(frames=36):
    mat = S.Material(name="water", model="water")
    jet = S.Material(name="jet", model="water", color=(0.6, 0.8, 1.0))
    body = S.Body(shape="box", material="water", min=(0.45, 0.05), max=(0.55, 0.1), ppc=4)
    fill = S.Emitter(shape="box", material="jet", min=NOZZLE["lo"], max=NOZZLE["hi"], velocity=(0.0, NOZZLE["v"]),
                     mode="fill", ppc=4)
    rate = S.Emitter(shape="box", material="jet", min=(0.6, 0.2), max=(0.8, 0.4), velocity=(0.0, 1.0),
                     mode="rate", rate=RATE, ppc=4, set_velocity=False, seed=5)
    sink = S.Sink(shape="box", min=(0.0, SINK_Y), max=(1.0, 1.0))
    return S.Scene(name="sources", solver="fluid", dim=2,
                   domain=S.Domain(size=(1.0, 1.0), resolution=32, wall_cells=1), gravity=(0.0, 0.0),
                   materials=(mat, jet), bodies=(body,), emitters=(fill, rate), sinks=(sink,),
                   time=S.Time(fps=24, frames=frames))


@pytest.fixture(scope="module")
def run():
    """1.5 s of the source scene, with each frame's row; the kernels the first frame launched."""
    import re

    import taichi as ti
    from taichi.lang import impl

    from taichi_apic.simulation import Simulation
    sim = Simulation(source_scene(), fused=False)
    n0 = sim.n_particles
    ti.profiler.clear_kernel_profiler_info()
    sim.advance_frame()
    ti.sync()
    launched = {re.sub(r"_c\d+_\d+_kernel_\d+_.*$", "", r.name)
                for r in impl.get_runtime().prog.get_kernel_profiler_records()}
    rows = [sim.diagnostics()]
    while sim.frame < sim.scene.time.frames:
        sim.advance_frame()
        rows.append(sim.diagnostics())
    return sim, n0, rows, launched


def test_emission_rates(run):
    """'rate': floor(rate t) particles by time t (the fraction carries over), here 300/s for
    0.5 s before the first particles reach the sink.  'fill': the nozzle is an inflow boundary
    at v, and the projection makes the liquid divergence-free, so the volume leaving its top
    face is v w per second; the refill keeps one particle in every sub-cell the liquid has
    left, ppc / dx^2 particles per unit volume: v w ppc / dx^2 = 1 m/s x 0.125 m x 4096 =
    512 per second.  Where the bounds come from (not from a run):
    - above: the particles may pack denser than ppc (a jittered particle leaves its sub-cell
      before its cell empties) up to the packing the solver's volume correction leaves alone,
      ``fluid.PACKING_SLACK`` = 25 % above rest; more would be pushed apart, so the count rate
      cannot exceed 1.25 x the volume flow for long;
    - below: one sub-cell row of the nozzle (8 of its 48 points) may be in transit when it is
      counted, 8 / 256 = 3 % of the 0.5 s count; 5 %.
    Measured: the nozzle alone 549/s (1.07), both emitters 843/s against 812 (1.04); a per-cell
    refill that over-packed jittered particles gave 1.5, beyond the bound."""
    sim, n0, rows, _ = run
    s = sim.solver
    t = np.array([r["time"] for r in rows])
    emitted = np.array([r["emitted"] for r in rows])
    # before the sink removes anything (t < 0.5 s) the nozzle's share is the total less the
    # rate emitter's floor(rate t) (checked alone in the next test)
    x = sim.particles()["x"]
    assert len(x) == rows[-1]["n_particles"]
    i = np.searchsorted(t, 0.5 - 1e-9)
    flow = NOZZLE["v"] * (NOZZLE["hi"][0] - NOZZLE["lo"][0]) * 4 / DX ** 2     # 512 / s
    fill_slots = 4 * 4 * 3              # the nozzle's lattice points, filled at t = 0
    rate_expected = np.floor(RATE * t[i])
    total = emitted[i]
    nozzle = total - rate_expected
    from taichi_apic.solvers.fluid import PACKING_SLACK
    lo, hi = 0.95, 1.0 + PACKING_SLACK
    assert lo * flow * t[i] < nozzle - fill_slots < hi * flow * t[i], (total, nozzle, flow * t[i])
    # steady rate over the last second: both emitters together (the rate emitter's part is exact)
    j = np.searchsorted(t, 0.5 - 1e-9)
    per_s = (emitted[-1] - emitted[j]) / (t[-1] - t[j])
    assert RATE + lo * flow < per_s < RATE + hi * flow, per_s
    assert s.diagnostics()["not_emitted"] == 0


def test_rate_emitter_alone_counts_exactly():
    """The rate emitter's own count: floor(sum of rate dt) over the substeps (a fraction carries
    over, nothing is owed when there is room), 300/s -> 150 after 0.5 s."""
    from taichi_apic.simulation import Simulation
    sc = source_scene(frames=12)
    sc = sc.with_changes(emitters=sc.emitters[1:], sinks=())
    sim = Simulation(sc)
    for _ in range(12):
        sim.advance_frame()
    assert sim.diagnostics()["emitted"] in (149, 150)
    assert sim.n_particles == sim.solver.n_init + sim.diagnostics()["emitted"]


def test_new_particles_carry_the_emitter_velocity(run):
    """The emit stage alone: every appended particle has the emitter's velocity and C = 0; a
    nozzle also gives its velocity to the particles already inside it."""
    sim, _, _, _ = run
    s = sim.solver
    n_before = s.count()
    s.sources.emit(float(sim.t), 0.01)
    n_after = s.count()
    assert n_after > n_before
    v = s.v.to_numpy()[n_before:n_after]
    C = s.C.to_numpy()[n_before:n_after]
    x = s.x.to_numpy()[n_before:n_after]
    assert np.all(v[:, 0] == 0.0) and np.all(v[:, 1] == 1.0)
    assert np.all(C == 0.0)
    assert np.all(s.material.to_numpy()[n_before:n_after] == 1)
    # inside the emitters' boxes, and the nozzle's old particles move at its velocity
    in_nozzle = np.all((x >= NOZZLE["lo"]) & (x < NOZZLE["hi"]), axis=1)
    in_rate = np.all((x >= (0.6, 0.2)) & (x < (0.8, 0.4)), axis=1)
    assert np.all(in_nozzle | in_rate)
    xa, va = s.x.to_numpy()[:n_before], s.v.to_numpy()[:n_before]
    old = np.all((xa >= NOZZLE["lo"]) & (xa < NOZZLE["hi"]), axis=1)
    assert old.any() and np.all(va[old] == (0.0, 1.0))


def test_sink_keeps_the_count_bounded(run):
    """n = n0 + emitted - removed every frame; no live particle is inside the sink; once the jets
    reach it (about 0.45 s), removal catches up and the count levels off."""
    sim, n0, rows, _ = run
    for r in rows:
        assert r["n_particles"] == n0 + r["emitted"] - r["removed"]
    assert rows[-1]["removed"] > 0
    x = sim.particles()["x"]
    assert not np.any(x[:, 1] >= SINK_Y)
    n = [r["n_particles"] for r in rows]
    t = [r["time"] for r in rows]
    late = [k for k, tt in zip(n, t) if tt >= 1.0]
    assert max(late) - min(late) < 0.1 * max(late), late
    m = rows[-1]["mass"]
    assert m == pytest.approx(n[-1] * 1000.0 * DX ** 2 / 4, rel=1e-5)      # the mass of the live particles


def test_sink_removes_exactly_the_particles_inside_and_keeps_order(run):
    sim, _, _, _ = run
    s = sim.solver
    n = s.count()
    x = s.x.to_numpy()
    tag = np.arange(len(x), dtype=np.float32)
    x[:n, 0] = np.linspace(0.1, 0.9, n)
    x[:n, 1] = 0.3
    inside = np.zeros(len(x), bool)
    inside[3:n:7] = True
    x[inside, 1] = 0.8                  # in the sink (y >= 0.6)
    s.x.from_numpy(x)
    m = s.m.to_numpy()
    m[:] = tag                          # tag particles through a field the compaction moves
    s.m.from_numpy(m)
    removed0 = s.diagnostics()["removed"]
    s.sources.sink()
    keep = ~inside[:n]
    assert s.count() == int(keep.sum())
    assert s.diagnostics()["removed"] - removed0 == int(inside[:n].sum())
    assert np.array_equal(s.m.to_numpy()[:s.count()], tag[:n][keep])   # survivors, in order


def test_emit_and_sink_stages_are_launched_only_when_declared(run):
    """The source scene launches emit and sink; a fluid scene without them launches neither,
    allocates no live count, and its plan has no such stages."""
    import re

    import taichi as ti
    from taichi.lang import impl

    from taichi_apic.simulation import Simulation
    _, _, _, launched = run
    assert {"emit", "sink", "p2g", "build_rhs"} <= launched
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "hydrostatic_tank_2d.toml")), grid=24)
    sim = Simulation(scene, fused=False)
    assert sim.solver.state.n_active is None and sim.solver.sources is None and sim.capacity == sim.n_particles
    assert "emit" not in sim.plan.stage_names() and "sink" not in sim.plan.stage_names()
    ti.profiler.clear_kernel_profiler_info()
    sim.advance_frame()
    ti.sync()
    names = {re.sub(r"_c\d+_\d+_kernel_\d+_.*$", "", r.name)
             for r in impl.get_runtime().prog.get_kernel_profiler_records()}
    assert "p2g" in names and not names & {"emit", "sink", "count_slots"}
    row = sim.diagnostics()
    assert (row["emitted"], row["removed"], row["not_emitted"]) == (0, 0, 0)
    assert row["n_particles"] == sim.n_particles


def test_capacity_full_stops_emitting_and_warns_once():
    """The notice comes once, from the frame where emission first found no room (the CLI
    prints a frame's notices on stderr)."""
    from taichi_apic.simulation import Simulation
    sc = source_scene(frames=10)
    sc = sc.with_changes(emitters=sc.emitters[:1], sinks=(), max_particles=200)
    sim = Simulation(sc)
    notices = []
    for _ in range(10):                 # the nozzle adds about 21 per frame after its first fill
        sim.advance_frame()
        notices += sim.notices
    r = sim.diagnostics()
    assert r["n_particles"] == 200 and r["not_emitted"] > 0
    assert r["emitted"] == 200 - sim.solver.n_init
    assert len(notices) == 1
    assert "max_particles: the capacity of 200 particles is full at t = " in notices[0]


# ---------------------------------------------------------------------------------------
# The fountain through the CLI, interrupted and resumed
# ---------------------------------------------------------------------------------------
def test_emitter_and_sink_in_3d_keep_the_energy_budget():
    """The same stages in 3D: a submerged nozzle (8 ppc) under a pool, a sink along one side.
    The count is n0 + emitted - removed every frame, the jet leaves at the nozzle speed, and the
    total energy minus what the emitter added does not rise (measured: 192.4, 191.5, 189.5 J at
    24^3; a pool seeded into the wall band instead gains about 20 J a frame, from the packing
    correction, which is what the guard would report)."""
    from taichi_apic.simulation import Simulation
    mat = S.Material(name="water", model="water")
    pool = S.Body(shape="box", material="water", min=(0.13, 0.13, 0.13), max=(0.87, 0.3, 0.87), ppc=8)
    jet = S.Emitter(shape="box", material="water", min=(0.42, 0.13, 0.42), max=(0.58, 0.34, 0.58),
                    velocity=(0.0, 2.5, 0.0), mode="fill", ppc=8)
    sink = S.Sink(shape="box", min=(0.0, 0.32, 0.0), max=(0.2, 0.6, 1.0))
    scene = S.Scene(name="sources_3d", solver="fluid", dim=3,
                    domain=S.Domain(size=(1.0, 1.0, 1.0), resolution=24), gravity=(0.0, -9.81, 0.0),
                    materials=(mat,), bodies=(pool,), emitters=(jet,), sinks=(sink,),
                    time=S.Time(fps=24, frames=4))
    sim = Simulation(scene)
    n0 = sim.n_particles
    budget = []
    for _ in range(4):
        sim.advance_frame()
        d = sim.diagnostics()
        c = sim.solver.diagnostics()
        assert d["nonfinite"] == 0
        assert d["n_particles"] == n0 + c["emitted"] - c["removed"]
        budget.append(d["kinetic_energy"] + d["potential_energy"] - c["emitted_energy"])
    assert c["emitted"] > 0
    assert d["max_speed"] == pytest.approx(2.5, rel=0.05)
    assert max(budget[1:]) <= budget[0] * 1.01, budget
    # the guard's scan names a live particle as the fastest, and its advice fits the fluid solver
    from taichi_apic.guard import Guard
    g = Guard(sim)
    assert g.check(d) is None and 0 <= g.last["fastest"] < d["n_particles"]
    advice = g.advice("energy", {})
    assert advice == ("a smaller time.cfl (now 0.5) for more substeps, or a smaller pressure.volume_correction "
                      "(now 20 1/s), and check that no body or emitter reaches into the 3-cell wall band "
                      "(0.125 m from each wall)")


def cli(*args):
    return subprocess.run([sys.executable, "-m", "taichi_apic", "run", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def test_fountain_resume_reproduces_the_run(tmp_path):
    """fountain_2d at 32 cells, one thread (float atomics in P2G are then ordered): 6 frames in
    one go, against 3 frames and a --resume to 6.  Same PNGs, same CSV (counts included)."""
    from test_checkpoint import frames_of
    common = ["--grid", "32", "--res", "48x48", "--video", "none", "--quiet", "--threads", "1",
              "--checkpoint-every", "3"]
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    r = cli(FOUNTAIN, "--frames", "6", "--out", a, *common)
    assert r.returncode == 0, r.stderr
    r = cli(FOUNTAIN, "--frames", "3", "--out", b, *common)
    assert r.returncode == 0, r.stderr
    r = cli("--resume", b, "--frames", "6", "--quiet")
    assert r.returncode == 0, r.stderr
    fa, fb = frames_of(a), frames_of(b)
    assert list(fa) == list(fb) and len(fa) == 7
    for k in fa:
        assert np.array_equal(fa[k], fb[k]), k
    rows = read_diagnostics(os.path.join(a, "diagnostics.csv"))
    rb = read_diagnostics(os.path.join(b, "diagnostics.csv"))
    for x, y in zip(rows, rb):
        for timing in ("wall_s", "pressure_seconds"):       # wall clock, not state
            x.pop(timing), y.pop(timing)
    assert rows == rb
    assert int(rows[-1]["emitted"]) > 0
    n = [int(r["n_particles"]) for r in rows]
    assert all(k == n[0] + int(r["emitted"]) - int(r["removed"]) for k, r in zip(n, rows))
    from taichi_apic import checkpoint as ckpt
    c = ckpt.load(ckpt.latest(a))
    assert {"n_active", "tally", "emitted_energy", "emit_acc"} <= set(c.arrays)
    assert int(c.arrays["n_active"]) == n[-1] == c.meta["n_active"]


def test_binned_p2g_sorts_and_scatters_only_the_live_particles(run):
    """On CPU the fluid's P2G is binned (atomic-free): emission and sinks change the live set,
    so the particles are re-sorted before the next P2G, and the dead slots behind the live
    count are neither sorted nor scattered: each face group receives exactly the mass of the
    live particles, and the dead slots keep their contents."""
    sim = run[0]
    s = sim.solver
    if s.binning is None:
        pytest.skip("float-atomic P2G (not a CPU run)")
    assert s.p2g_mode == "binned" and s.binning.sorts > 10      # re-sorted as particles came and went
    n = s.count()
    assert 0 < n < s.n
    m, x = s.m.to_numpy(), s.x.to_numpy()
    m[n:] = 1.0e6                       # a dead slot scattered would show in the face masses
    x[n:] = x[0]                        # ... at a position on the grid
    s.m.from_numpy(m)
    s.x.from_numpy(x)
    s.binning.flag[None] = 1
    s.mark_cells()
    s.clear_grid()
    dict(s.stages())["p2g"](0.0, 0.0)
    b = s.binning
    assert b.flag[None] == 0 and int(b.slab_p.to_numpy()[-1]) == n
    assert np.all(np.diff(b.row0.to_numpy()[:n]) >= 0)          # live particles sorted by row
    for c in s.chan:
        assert float(c.m.to_numpy().sum()) == pytest.approx(float(m[:n].sum()), rel=1e-4)
    assert np.all(s.m.to_numpy()[n:] == 1.0e6) and np.all(s.x.to_numpy()[n:] == x[0])
