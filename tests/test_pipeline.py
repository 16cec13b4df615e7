"""Only the effects a scene calls for are built: the plan lists the stages, and
Taichi's kernel profiler shows that an absent stage is never launched."""
import os
import re

import numpy as np
import pytest

import taichi as ti
from taichi.lang import impl

from taichi_apic import effects, runtime
from taichi_apic.scene.loader import apply_overrides, load_scene
from taichi_apic.simulation import Simulation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KERNEL_PROFILER = True      # the tests count launched kernels (conftest.py starts a profiled program)


def scene(name, grid=24):
    return apply_overrides(load_scene(os.path.join(ROOT, "scenes", name)), grid=grid)


def launched_kernels(sim, frames=1):
    """Names of the kernels launched while the simulation advances ``frames`` frames (the test
    needs Taichi's kernel profiler: ``@pytest.mark.kernel_profiler``)."""
    assert impl.current_cfg().kernel_profiler, "mark the test @pytest.mark.kernel_profiler"
    ti.profiler.clear_kernel_profiler_info()
    for _ in range(frames):
        sim.advance_frame()
    ti.sync()
    records = impl.get_runtime().prog.get_kernel_profiler_records()
    return {re.sub(r"_c\d+_\d+_kernel_\d+_.*$", "", r.name) for r in records}


def test_plan_follows_the_scene():
    jelly = effects.plan(scene("jelly_drop_2d.toml"))
    assert jelly.stage_names() == ["p2g", "grid_update", "g2p"]
    assert not jelly.plastic and jelly.has_gravity and len(jelly.colliders) == 1
    snow = effects.plan(scene("snowball_2d.toml"))
    assert snow.stage_names()[-1] == "plasticity" and snow.plastic
    disk = effects.plan(scene("rotating_disk_2d.toml"))
    assert not disk.has_gravity and disk.colliders == ()
    text = disk.describe()
    assert "gravity" not in text and "collider" not in text and "plasticity" not in text


def test_absent_effects_are_not_compiled_or_launched():
    jelly = Simulation(scene("jelly_drop_2d.toml"), p2g_mode="atomic", fused=False)
    names = launched_kernels(jelly)
    assert {"p2g", "grid_update", "g2p"} <= names
    assert "plasticity" not in names
    # the solver has no plastic state and FLIP's old-velocity grid is not allocated
    assert jelly.solver.Jp is None and jelly.solver.J is None and jelly.solver.grid.mv_old is None
    snow = Simulation(scene("snowball_2d.toml"), p2g_mode="atomic", fused=False)
    assert "plasticity" in launched_kernels(snow)
    assert snow.solver.Jp is not None


def test_gravity_and_colliders_are_compiled_out():
    """A scene without gravity compiles no gravity term.  A gravity term would read the
    solver's gravity components (``gravity_vector``) when its kernel is compiled, so we set
    them to -9.81 m/s^2 after the plan said 'no gravity': a body at rest must stay exactly at
    rest (no term is there to read them).  The control run, the same scene with the gravity
    branch switched on, falls by g t to round-off, which shows the test would see a gravity
    term if one were compiled in.  No collider is built either."""
    from taichi_apic.constants import compiled_in
    rest = {}
    for compiled in (False, True):
        disk = Simulation(scene("rotating_disk_2d.toml"), p2g_mode="atomic")
        s = disk.solver
        assert not disk.plan.has_gravity and not s.has_gravity and s.colliders == []
        assert "gravity" not in disk.plan.describe() and "collider" not in disk.plan.describe()
        # before the first launch: what a compiled term would use
        s.gravity, s.g_consts = (0.0, -9.81), (None, compiled_in(s.real).add(-9.81))
        s.has_gravity = compiled
        s.v.fill(0)
        s.measure_speed()
        x0 = s.x.to_numpy()
        disk.advance_frame()
        rest[compiled] = (s.v.to_numpy(), s.x.to_numpy() - x0, disk.t)
    v, dx, _ = rest[False]
    assert abs(v).max() == 0.0 and abs(dx).max() == 0.0
    v, dx, t = rest[True]
    np.testing.assert_allclose(v[:, 1], -9.81 * t, rtol=1e-4)
    assert abs(v[:, 0]).max() < 1e-6


def test_plan_matches_solver_stages():
    """The plan ``taichi-apic check`` prints names the stage kernels the solver runs, in order
    (unfused), for MPM (elastic, snow, water, viscous water) and the fluid (inviscid, viscous,
    emitters and sinks).  Binned MPM P2G adds a host-side re-sort, which is not a kernel stage."""
    from dataclasses import replace
    cases = ["jelly_drop_2d.toml", "snowball_2d.toml", "mpm_dam_break_2d.toml", "default.toml",
             "dam_break_2d.toml", "fountain_2d.toml", "validation/taylor_green_viscous.toml"]
    seen = set()
    for name in cases:
        sc = scene(name)
        if name == "mpm_dam_break_2d.toml":        # MPM water with viscosity
            mats = tuple(replace(m, viscosity=1e-3) if m.model == "water" else m for m in sc.materials)
            sc = replace(sc, materials=mats)
        sim = Simulation(sc, p2g_mode="binned" if name == "default.toml" else "atomic", fused=False)
        solver_stages = [n for n, _ in sim.solver.stages(fused=False) if n != "rebin"]
        assert sim.plan.stage_names() == solver_stages, (name, sim.plan.stage_names(), solver_stages)
        seen.update(solver_stages)
    assert {"plasticity", "viscosity", "emit", "sink", "project"} <= seen


def test_binned_p2g_matches_atomic_p2g():
    """The atomic-free slab P2G sums the same terms in another order: f64 results agree to round-off."""
    sc = scene("default.toml", grid=48)
    runs = {}
    for mode in ("atomic", "binned"):
        sim = Simulation(sc, precision="f64", p2g_mode=mode)
        assert sim.solver.p2g_mode == mode
        for _ in range(3):
            sim.advance_frame()
        order = sim.solver.x.to_numpy()
        runs[mode] = (order, sim)
    xa, xb = runs["atomic"][0], runs["binned"][0]
    # sorting permutes particles: compare as sets, by sorting on a stable key (mass, then position)
    ka = np.lexsort((xa[:, 1], xa[:, 0]))
    kb = np.lexsort((xb[:, 1], xb[:, 0]))
    assert np.max(np.abs(xa[ka] - xb[kb])) < 1e-9
    assert runs["binned"][1].solver.binning.sorts >= 1


def two_frames(sim):
    """Every particle field (numpy) after two frames."""
    for _ in range(2):
        sim.advance_frame()
    return {k: f.to_numpy() for k, f in sim.solver.state.fields().items()}


def assert_same_fields(a, b, rel=None, what=""):
    """The same particle fields: equal bit for bit, or (``rel``) within rel of each field's scale."""
    assert a.keys() == b.keys()
    for k in a:
        if rel is None:
            assert np.array_equal(a[k], b[k]), (what, k)
        else:
            assert np.max(np.abs(a[k] - b[k])) <= rel * max(np.max(np.abs(b[k])), 1.0), (what, k)


@pytest.mark.parametrize("name,transfer", [("default.toml", None), ("mixer_3d.toml", None),
                                           ("snow_cannon_2d.toml", "flip0.95")])
def test_the_fused_binned_step_equals_its_stage_kernels(name, transfer):
    """The fused MPM step (one launch: binned P2G, the grid update over P2G's box, G2P, the
    return mapping) and the same stages launched one by one (the host re-sorting where the
    fused step does) run the same arithmetic in the same order, for water, jelly and snow in
    2D, a 3D jelly stirred by a moving collider, and FLIP with an emitter (a live count), two
    frames on a grid with two slab tasks per colour.  On Taichi's thread pool the fused step
    is one team loop (``solvers/team.py``): in 2D every particle field is equal bit for bit.
    The 3D jelly's polar decomposition is compiled inside the team's task there and rounds
    apart from the stage kernel's, as with the loops serialised (``runtime.serial_loops``:
    the fused kernel's loops become one serial task, which LLVM compiles as a whole): in f64
    the fields agree to round-off (measured 7e-16 in x and 7e-13 in C for the 2D FLIP case
    serial, 3e-14 in F for the 3D jelly on the pool; bound 1e-12 of the scale)."""
    sc = apply_overrides(scene(name, grid=32), transfer=transfer)
    # (3D serial against the pool: test_serial_and_parallel_step_loops_give_the_same_run)
    runs = (("parallel", "f32"), ("serial", "f64")) if sc.dim == 2 else (("parallel", "f64"),)
    for loops, precision in runs:
        out = []
        for fused in (True, False):
            sim = Simulation(sc, p2g_mode="binned", fused=fused, loops=loops, precision=precision)
            assert sim.solver.binned and sim.solver.binning.T == min(2, runtime.cpu_threads())
            assert sim.solver.teamed is (loops == "parallel")
            out.append(two_frames(sim))
            assert sim.solver.binning.sorts >= 1
        exact = loops == "parallel" and precision == "f32"
        assert_same_fields(*out, rel=None if exact else 1e-12, what=loops)


def test_serial_and_parallel_step_loops_give_the_same_run():
    """A small step runs its loops serialised on the launching thread (``runtime.serial_loops``:
    no thread hand-off); the binned P2G still scatters slab by slab in the same order, and every
    other loop of the step treats each particle, node, face or cell on its own.  MPM water, jelly
    and snow in 2D, the fluid's dam break and its fountain (emitter, sink): two frames equal bit
    for bit to the thread pool's.  3D MPM snow: LLVM compiles the serial loop's polar
    decompositions and return mappings apart from the pool's per-iteration body and rounds them
    differently, so in f64 every field agrees to round-off (measured 1e-13 of the scale in x,
    1e-11 in C after two frames of plastic flow; bound 1e-9)."""
    if runtime.cpu_threads() < 2:
        pytest.skip("one CPU thread: the thread pool has nothing to split")
    for name, precision in (("default.toml", "f32"), ("snow_3d.toml", "f64"), ("dam_break_2d.toml", "f32"),
                            ("fountain_2d.toml", "f32")):
        sc = scene(name, grid=32)                   # two slab tasks per colour
        out = []
        for loops in ("serial", "parallel"):
            sim = Simulation(sc, precision=precision, p2g_mode="binned", loops=loops)
            assert sim.solver.loops == loops and sim.solver.binning.T == 2
            out.append(two_frames(sim))
        assert_same_fields(*out, rel=None if sc.dim == 2 else 1e-9, what=name)


def test_small_steps_run_their_loops_serially_on_two_threads_and_large_ones_on_the_pool(monkeypatch):
    """``runtime.serial_loops``: one CPU thread always serial; two threads serial up to 2^20
    particle-node-component visits a substep, the pool above; more threads the pool; a forced
    choice wins on CPU; never serial on a GPU.  A 3D solid's polar decomposition and a plastic one's
    return mapping count as visits too (``MPMSolver.material_work``).  Shipped scenes on two
    threads: the small 2D ones serial; the 3D snow (8148 particles, 81 visits and 900 for its
    materials each), the 3D jelly and mixer, the 3D dam break and the fountain (room for what its
    nozzle emits) on the pool."""
    monkeypatch.setattr(runtime, "is_cpu", lambda: True)
    for threads, work, want in ((1, 10 ** 9, True), (2, 1 << 20, True), (2, (1 << 20) + 1, False), (4, 1000, False)):
        monkeypatch.setattr(runtime, "cpu_threads", lambda t=threads: t)
        assert runtime.serial_loops(work) is want, (threads, work)
    assert runtime.serial_loops(10, "parallel") is False and runtime.serial_loops(10 ** 9, "serial") is True
    with pytest.raises(ValueError, match="allowed: serial, parallel"):
        runtime.serial_loops(1, "threads")
    monkeypatch.setattr(runtime, "cpu_threads", lambda: 2)
    want = {"default.toml": "serial", "jelly_drop_2d.toml": "serial", "snow_3d.toml": "parallel",
            "jelly_3d.toml": "parallel", "mixer_3d.toml": "parallel", "dam_break_2d.toml": "serial",
            "dam_break_3d.toml": "parallel", "fountain_2d.toml": "parallel"}   # fountain: its emitter's capacity
    for name, loops in want.items():
        assert Simulation(load_scene(os.path.join(ROOT, "scenes", name))).solver.loops == loops, name
    monkeypatch.setattr(runtime, "is_cpu", lambda: False)
    assert runtime.serial_loops(10) is False and runtime.serial_loops(10, "serial") is False


SERIAL_STEPS = """
import sys
from dataclasses import replace
sys.path.insert(0, ROOT)
from taichi_apic import runtime
runtime.init("cpu", "f32")
from taichi_apic.scene.loader import apply_overrides, load_scene
from taichi_apic.simulation import Simulation
def scene(name, boundary=None):
    sc = apply_overrides(load_scene(ROOT + "/scenes/" + name), grid=16)
    return replace(sc, domain=replace(sc.domain, boundary=boundary)) if boundary else sc
gate = scene("dam_break_gate_2d.toml")         # a moving collider, viscous water
gate = replace(gate, materials=tuple(replace(m, viscosity=1e-3) for m in gate.materials))
jelly = scene("jelly_drop_2d.toml", boundary="separate")
mud = scene("mpm_dam_break_2d.toml", boundary="slip")     # viscous MPM water: mirrored slip walls
mud = replace(mud, materials=tuple(replace(m, viscosity=0.05) for m in mud.materials))
runs = [(gate, "binned"), (jelly, "atomic"), (mud, "atomic")]
for sc, p2g in runs:
    sim = Simulation(sc, p2g_mode=p2g, loops="serial")
    assert sim.solver.serial and (sc.solver == "fluid" or not sim.solver.binned)
    assert sim.plan.mirror_walls == (sc is mud)
    for _ in range(3):
        sim.substep(1e-4)
print("stepped", len(runs))
"""


def test_a_serial_step_compiles_every_loop_serial(tmp_path):
    """A small step runs its loops on the launching thread (``ti.loop_config(serialize=True)``);
    Taichi ignores that on a loop over a field's own structure (a struct-for: it warns and runs
    it on the pool, a thread hand-off each).  Compiling the serial fluid step (moving collider,
    viscosity) and the serial MPM step on its atomic path (the plain update, and viscous water's
    mirrored slip walls), in a fresh process on an empty cache, draws no such warning."""
    import subprocess
    import sys
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path / "cache"))
    p = subprocess.run([sys.executable, "-c", f"ROOT = {ROOT!r}" + SERIAL_STEPS], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "stepped 3" in p.stdout, (p.stdout + p.stderr)[-2000:]
    assert "does not have effect on the struct for" not in p.stdout + p.stderr, \
        [ln for ln in (p.stdout + p.stderr).splitlines() if "struct for" in ln][:3]


def test_a_rendered_frame_is_one_kernel_and_a_diagnostics_row_one_more():
    """Each kernel costs its own compile on a cold start: a rendered particle frame (load,
    clear, splat, compose, the image out) is the one kernel ``_draw`` in 2D and 3D, and a
    diagnostics row is the reduction alone, its sums handed back in its own launch."""
    from taichi_apic.outputs import FrameRenderer

    def launched(action):
        ti.sync()
        ti.profiler.clear_kernel_profiler_info()
        action()
        ti.sync()
        return {re.sub(r"_c\d+_\d+_kernel_\d+_.*$", "", r.name)
                for r in impl.get_runtime().prog.get_kernel_profiler_records()}
    for name in ("jelly_drop_2d.toml", "jelly_3d.toml"):
        sc = apply_overrides(scene(name, grid=16), res=(40, 30))
        sim = Simulation(sc)
        renderer = FrameRenderer(sc, sim.capacity)
        parts = sim.particles()
        renderer.render(parts)                      # the first frame uploads the constants
        assert launched(lambda: renderer.render(parts)) == {"_draw"}, name
        assert launched(sim.diagnostics) == {"reduce"}, name
