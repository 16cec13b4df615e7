"""Playground event logic, driven headless by synthetic events (no window)."""
import os

import numpy as np

from taichi_apic.playground import Playground
from taichi_apic.scene.loader import apply_overrides, load_scene
from taichi_apic.simulation import Simulation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_pause_reset_cycle_pull_quit():
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "rotating_disk_2d.toml")), grid=24)
    pg = Playground(Simulation(scene), renderer=None)
    # the pull is a grid stage: after the grid update has formed v_i, before G2P reads it
    names = [n for n, _ in pg.sim.calls]
    assert names.count("pull") == 1
    assert names[names.index("pull") - 1:names.index("pull") + 2] == ["grid_update", "pull", "g2p"], names

    pg.handle("press", "space")
    assert pg.paused
    pg.handle("press", "space")
    assert not pg.paused

    # pull: a body at rest is dragged toward the cursor, only near it
    s = pg.sim.solver
    s.v.fill(0)
    s.measure_speed()
    x0 = s.x.to_numpy()
    cursor = (0.7, 0.5)
    pg.handle("press", "LMB", cursor)
    assert pg.pulling and pg.cursor == cursor
    pg.sim.advance_frame()
    v = s.v.to_numpy()
    r = np.asarray(cursor) - x0
    near = np.linalg.norm(r, axis=1) < 0.06
    assert near.sum() > 5
    assert np.mean(np.sum(v[near] * r[near], axis=1)) > 0   # toward the cursor
    pg.handle("motion", "", (0.85, 0.55))
    assert pg.cursor == (0.85, 0.55)
    pg.handle("release", "LMB")
    assert not pg.pulling

    # a pull far from the material writes nodes P2G never touches; the binned grid update
    # visits only P2G's node box joined with the last one, so the pull must widen that to the
    # whole grid: after the next update no node outside the particles' stencils keeps a velocity
    def stencil_nodes():
        st = s.stencil
        base = np.floor(s.x.to_numpy() * s.inv_dx - st.shift).astype(int)
        mask = np.zeros(tuple(c + 1 for c in s.cells), bool)
        for off in np.ndindex(*(st.support,) * s.dim):
            mask[tuple((base + np.array(off)).T)] = True
        return mask
    pg.handle("press", "LMB", (0.9, 0.9))
    touched = stencil_nodes()
    pg.sim.substep(1e-3)
    assert np.abs(s.grid.v.to_numpy()[~touched]).max() > 0     # the pull reached past them
    pg.handle("release", "LMB")
    touched = stencil_nodes()
    pg.sim.substep(1e-3)
    gv = s.grid.v.to_numpy()
    assert np.all(gv[~touched] == 0.0) and np.abs(gv[touched]).max() > 0

    # cycle the transfer: a new solver with the next scheme, same particle state
    before = pg.sim.solver.x.to_numpy()
    t_before = pg.sim.t
    assert pg.sim.scene.transfer.scheme == "apic"
    pg.handle("press", "t")
    assert pg.sim.scene.transfer.scheme == "rpic"
    np.testing.assert_array_equal(np.sort(pg.sim.solver.x.to_numpy(), axis=0), np.sort(before, axis=0))
    names = [n for n, _ in pg.sim.calls]
    assert pg.sim.t == t_before and names[names.index("pull") - 1:names.index("pull") + 2] == ["grid_update", "pull", "g2p"]

    # reset: back to the seeded state at t = 0
    pg.handle("press", "r")
    assert pg.sim.t == 0.0 and pg.sim.frame == 0
    np.testing.assert_allclose(np.sort(pg.sim.solver.x.to_numpy(), axis=0),
                               np.sort(pg.sim.seeded.x, axis=0), atol=1e-6)

    pg.handle("press", "escape")
    assert not pg.running


def test_pull_works_on_a_fluid_scene():
    """The pull is a plan stage for both solvers.  On the MAC fluid it acts on the face
    velocities after the grid update, before the projection, which keeps the pulled flow
    divergence-free.  A tank at rest stays at rest without the pull (the control); with the
    cursor inside the water the liquid near it moves toward the cursor, and the projection
    still leaves max|div u| at its tolerance of the divergence before it.  (A pull toward a
    point, k r, is a gradient field: the projection removes most of it, and what moves the
    water is the part the radius cut-off, the damping and the free surface leave; it still
    moves the tank at rest by ten times its rest speed within one frame.)"""
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "hydrostatic_tank_2d.toml")), grid=24)
    pg = Playground(scene)
    names = [n for n, _ in pg.sim.calls]
    assert names[names.index("pull") - 1:names.index("pull") + 2] == ["grid_update", "pull", "project"], names
    s = pg.sim.solver
    pg.sim.advance_frame()
    rest = s.max_speed()
    assert rest < 1e-3                                # no pull: the tank is at rest
    x0 = s.x.to_numpy()[:s.count()]
    cursor = (0.7, 0.25)
    pg.handle("press", "LMB", cursor)
    pg.sim.advance_frame()
    v = s.v.to_numpy()[:s.count()]
    r = np.asarray(cursor) - x0
    near = np.linalg.norm(r, axis=1) < pg.pull_radius
    assert near.sum() > 20
    assert np.mean(np.sum(v[near] * r[near], axis=1)) > 0       # toward the cursor
    assert s.max_speed() > max(10 * rest, 1e-2)
    assert s.max_divergence <= s.plan.pressure.tol * s.divergence_before * (1 + 1e-6) + 1e-9


def test_a_flip_fraction_slider_applies_to_the_built_solver():
    """The kernels read the FLIP fraction at run time: a new fraction keeps the solver (no
    rebuild) and writes alpha and 1 - alpha into its table on the device, and the next frame
    runs; moving it to 1 (pure FLIP, compiled in) rebuilds."""
    from dataclasses import replace
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "rotating_disk_2d.toml")), grid=24)
    scene = replace(scene, transfer=replace(scene.transfer, scheme="flip", flip_alpha=0.9))
    pg = Playground(Simulation(scene), renderer=None)
    solver = pg.sim.solver
    pg.set_value("transfer.flip_alpha", 0.8)
    pg.apply_pending()
    assert pg.sim.solver is solver and pg.sim.scene.transfer.flip_alpha == 0.8
    table = solver.consts.field.to_numpy()
    assert table[solver.transfer.alpha_c.index] == 0.8 and table[solver.transfer.one_minus_alpha_c.index] == 1.0 - 0.8
    pg.sim.advance_frame()
    assert pg.sim.frame == 1 and np.isfinite(solver.v.to_numpy()).all()
    pg.set_value("transfer.flip_alpha", 1.0)
    pg.apply_pending()
    assert pg.sim.solver is not solver and pg.sim.solver.transfer.flip_alpha == 1.0


def test_material_and_gravity_sliders_apply_to_the_built_solver():
    """E, nu and gravity are read at run time: moving them keeps the solver (nothing compiles),
    the jelly's new mu = E / (2 (1 + nu)) is in its table on the device and the stable dt follows
    the stiffer jelly at once; a gravity component moved to zero (compiled out) rebuilds."""
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "jelly_drop_2d.toml")), grid=24)
    pg = Playground(Simulation(scene), renderer=None)
    solver = pg.sim.solver
    dt0 = pg.stable_dt()
    for key, value in (("materials.stiff_jelly.E", 3.2e5), ("materials.stiff_jelly.nu", 0.3), ("gravity[1]", -4.0)):
        pg.set_value(key, value)
    pg.apply_pending()
    assert pg.sim.solver is solver
    k = scene.material_index("stiff_jelly")
    table = solver.consts.field.to_numpy()
    assert table[solver.models[k].mu.index] == 3.2e5 / (2 * 1.3)
    assert table[solver.g_consts[1].index] == -4.0
    assert pg.stable_dt() < dt0 and pg.stable_dt() == Simulation(pg.sim.scene).solver.stable_dt(
        scene.time.cfl, scene.time.wave_cfl, scene.time.max_dt)
    pg.sim.advance_frame()
    assert pg.sim.frame == 1 and np.isfinite(solver.v.to_numpy()).all()
    pg.set_value("gravity[1]", 0.0)
    pg.apply_pending()
    assert pg.sim.solver is not solver and pg.sim.scene.gravity[1] == 0.0


def test_reset_and_rebuild_carry_the_snow_hardening_the_next_dt_reads():
    """The MPM dt follows snow's hardening (the largest h = exp(xi (1 - J_p)) of the last step).
    A reset goes back to undeformed snow (h = 1: its first frame equals a fresh build's, array
    for array); a rebuild keeps the particles, so it keeps their hardening too and the next dt
    is the old solver's, not the unhardened snow's longer one."""
    from dataclasses import replace
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "snowball_2d.toml")), grid=24)
    sim = Simulation(scene)
    sim.advance_frame()
    sim.solver.hmax[None] = 9.0                 # as after a hard impact
    old_dt = sim.solver.stable_dt(scene.time.cfl, scene.time.wave_cfl, scene.time.max_dt)
    sim.rebuild(replace(scene, transfer=replace(scene.transfer, scheme="pic")))
    assert sim.solver.hmax[None] == 9.0
    assert sim.solver.stable_dt(scene.time.cfl, scene.time.wave_cfl, scene.time.max_dt) == old_dt
    sim.rebuild(scene)
    sim.reset()
    assert sim.solver.hmax[None] == 1.0
    sim.advance_frame()
    fresh = Simulation(scene)
    fresh.advance_frame()
    assert sim.last_substeps == fresh.last_substeps
    for k, f in fresh.solver.state.fields().items():
        assert np.array_equal(sim.solver.state.fields()[k].to_numpy(), f.to_numpy()), k
