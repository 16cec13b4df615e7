"""Incompressible APIC/FLIP fluid on a MAC grid (``solvers/fluid.py``), at toy sizes.

Every solver instance compiles its own kernels (about 5 s each on 2 cores), so
each scene is built once per module and its tests share it.
"""
import math
import os

import numpy as np
import pytest

from taichi_apic.scene import schema as S
from taichi_apic.scene.loader import apply_overrides, load_scene
from taichi_apic.simulation import Simulation
from taichi_apic.seeding import taylor_green_velocity
from taichi_apic.solvers.pressure import FLUID

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from taichi_apic.validation import martin_moyce_front  # noqa: E402  (data shipped in the package)
G = 9.81
RHO = 1000.0


def with_pressure(scene, **kw):
    """The scene's [pressure] table set to ``kw`` (the rest at its defaults), in place."""
    object.__setattr__(scene, "pressure", S.Pressure(**kw))
    return scene


def box_scene(name, res, body, gravity=(0.0, -G), boundary="slip", scheme="apic", order=2, viscosity=0.0):
    mat = S.Material(name="water", model="water", density=RHO, viscosity=viscosity)
    return S.Scene(name=name, solver="fluid", dim=2,
                   domain=S.Domain(size=(1.0, 1.0), resolution=res, boundary=boundary, wall_cells=1),
                   gravity=gravity, materials=(mat,), bodies=(body,),
                   transfer=S.Transfer(scheme=scheme, order=order), time=S.Time(fps=24, frames=24))


def tank_scene(res=32, depth=0.5):
    dx = 1.0 / res
    body = S.Body(shape="box", material="water", min=(dx, dx), max=(1.0 - dx, dx + depth), ppc=4)
    return box_scene("tank", res, body)


def disk_scene(scheme, res=32, radius=0.3, omega=2.0):
    body = S.Body(shape="sphere", material="water", center=(0.5, 0.5), radius=radius, ppc=4,
                  angular_velocity=(omega,), sampling="regular")
    return box_scene("disk", res, body, gravity=(0.0, 0.0), scheme=scheme)


def divergence_numpy(solver):
    """max over FLUID cells of |sum_a (u_a,i+1/2 - u_a,i-1/2)| / dx, from the face fields."""
    D = 0.0
    for c in solver.chan:
        D = D + np.diff(c.v.to_numpy().astype(float), axis=c.a)
    fluid = solver.cell_type.to_numpy() == FLUID
    return float(np.abs(D[fluid]).max()) / solver.dx


# ---------------------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------------------
def test_projection_leaves_divergence_below_tolerance():
    """The dam break at 32 cells, f64, no volume correction.  PressureSolver stops at
    ||r||_inf <= tol ||b||_inf with b = -dx div u*; after u -= grad q, dx div u = -r on every
    fluid cell, so max|div u| (1/s) <= tol * max|div u*| is the statement to check, step by
    step, on a flow with a moving free surface and 'separate' walls."""
    tol = 1e-6
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "dam_break_2d.toml")), grid=32)
    with_pressure(scene, kind="mgpcg", tol=tol, volume_correction=0.0)
    sim = Simulation(scene, precision="f64")
    s = sim.solver
    steps = 0
    worst = 0.0
    while sim.t < 0.25:
        dt = sim.next_dt(1.0)
        sim.substep(dt)
        sim.t += dt
        steps += 1
        assert s.last_solve.converged, s.last_solve
        assert s.divergence_before > 1.0          # gravity and the collapse make u* divergent
        ratio = s.max_divergence / s.divergence_before
        worst = max(worst, ratio)
        assert ratio <= tol * (1 + 1e-6) + 1e-12, (steps, ratio)
    # independent check of the last step from the face velocities in numpy
    assert divergence_numpy(s) == pytest.approx(s.max_divergence, rel=1e-6, abs=1e-12)
    assert steps > 20 and worst > 0.0
    extra = s.own_diagnostics()
    assert set(extra) == {"pressure_iters", "pressure_residual", "pressure_seconds", "max_divergence"}
    assert 0 < extra["pressure_iters"] < 100 and extra["pressure_residual"] <= tol


# ---------------------------------------------------------------------------------------
# Hydrostatic tank
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tank():
    sim = Simulation(tank_scene(), precision="f32")
    vmax = 0.0
    for _ in range(24):                        # 1 s
        sim.advance_frame()
        vmax = max(vmax, sim.solver.max_speed())
    return sim, vmax


def test_tank_at_rest_stays_at_rest(tank):
    """1 s of a half-full tank, 32 cells, jittered particles, f32.  The projection cancels
    gravity to round-off (measured max speed 9e-8 m/s); the volume-drift correction stays
    off because no jittered cell is packed 25 % above rest.  Bound: 1e-3 m/s, 0.2 % of
    sqrt(g dx) = 0.55 m/s (the speed of fluid falling one cell): a slosh, a leak at the
    walls, or the drift correction firing on sampling noise (kappa (c - 0.25) dx is
    already 6e-3 m/s at c = 0.26) would exceed it."""
    sim, vmax = tank
    assert vmax < 1e-3, vmax
    assert [n for n, _ in sim.solver.stages(fused=False)] == sim.plan.stage_names()
    y = sim.solver.x.to_numpy()[:, 1]
    dx = sim.solver.dx
    assert abs(y.max() - (dx + 0.5)) < 0.5 * dx   # the surface has not moved
    assert int(sim.diagnostics()["nonfinite"]) == 0


def test_tank_pressure_is_rho_g_depth(tank):
    """p = rho g depth.  The free surface is first-order: p = 0 at the centre of the first
    air cell, dx/2 above the true surface, so the discrete p is rho g (depth + dx/2).
    Checked: every fluid cell below the top row within 1 % of that, the vertical gradient
    dp/dy = -rho g within 1 %, and the bottom row (15.5 cells deep) within 4 % of
    rho g depth itself (the half cell is 3.2 % there)."""
    sim, _ = tank
    s = sim.solver
    p = s.pressure_pa()
    fluid = s.cell_type.to_numpy() == FLUID
    dx = s.dx
    surface = dx + 0.5
    yc = (np.arange(s.cells[1]) + 0.5) * dx
    depth = np.broadcast_to(surface - yc, p.shape)
    deep = fluid & (depth > dx)
    assert deep.sum() > 400
    err = p[deep] / (RHO * G * (depth[deep] + 0.5 * dx)) - 1.0
    assert np.abs(err).max() < 0.01, (err.min(), err.max())
    ok = deep[:, :-1] & deep[:, 1:]
    grad = (p[:, 1:] - p[:, :-1])[ok] / dx
    assert np.allclose(grad, -RHO * G, rtol=0.01), (grad.min(), grad.max())
    bottom = p[1:-1, 1] / (RHO * G * depth[1:-1, 1]) - 1.0
    assert np.abs(bottom).max() < 0.04, bottom


# ---------------------------------------------------------------------------------------
# Rigid rotation: APIC vs PIC
# ---------------------------------------------------------------------------------------
def spin(scheme, steps=50, dt=0.01):
    sim = Simulation(disk_scene(scheme), precision="f64")
    L0 = sim.diag.angular_momentum_vector()[0]
    KE0 = sim.diagnostics()["kinetic_energy"]
    for _ in range(steps):
        sim.substep(dt)
    row = sim.diagnostics()
    return row["angular_momentum"] / L0, row["kinetic_energy"] / KE0, sim


def test_apic_keeps_angular_momentum_of_a_spinning_disk_far_better_than_pic():
    """A free water disk (R = 0.3 m = 9.6 dx, omega = 2 rad/s, no gravity) in a closed 32^2
    box, 50 steps of 0.01 s (1 rad).  The incompressible solve supplies the centripetal
    (negative gauge) pressure.  Measured (f64): APIC keeps L at 0.975 and KE at 0.93
    (the loss is the free surface: first-order p = 0, cell-marked interface); PIC keeps
    L at 0.62 and KE at 0.39, the (dx/R)^2-per-step damping of the paper."""
    L_apic, K_apic, sim = spin("apic")
    L_pic, K_pic, _ = spin("pic")
    assert L_apic > 0.95 and K_apic > 0.9, (L_apic, K_apic)
    assert L_pic < 0.7 and K_pic < 0.5, (L_pic, K_pic)
    assert 1 - L_apic < 0.1 * (1 - L_pic)
    # the disk stays a disk (no fling-off within 1 rad) and is divergence-free
    r = np.linalg.norm(sim.solver.x.to_numpy() - 0.5, axis=1)
    assert r.max() < 0.3 + 1.5 * sim.solver.dx
    assert sim.solver.max_divergence < 1e-3


# ---------------------------------------------------------------------------------------
# Dam break against Martin & Moyce (1952)
# ---------------------------------------------------------------------------------------
def test_dam_break_front_follows_martin_moyce():
    """scenes/dam_break_2d.toml at 64 x 32 cells (a = 0.2 m = 12.8 dx, 4 particles per cell),
    f32.  Front: the 0.2 % rightmost particle (a lone droplet does not count), from the
    wall face.  Measured Z / Z_MM - 1 = +11 %, +9 %, +9 %, +8 % at T = 1.5, 2.0, 2.5, 3.0
    (+16 % .. +10 % at 128 cells).  An inviscid, slip-floor solver leads the experiment:
    M&M's gate took time to lift and the floor has friction; the early surge (T < 1.5)
    also depends on how the column is released.  Band: +-25 %, which still rejects a
    front held back by wall suction, or one at Ritter's shallow-water speed 2 sqrt(g 2a)
    (Z = 1 + 2 T: 90 % ahead by T = 3)."""
    ref = martin_moyce_front()                                        # columns T, Z
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "dam_break_2d.toml")), grid=64)
    a = 0.2
    scale = math.sqrt(2 * G / a)            # T = t sqrt(2 g / a)
    sim = Simulation(scene, precision="f32")
    x_wall = sim.solver.x_lo
    out = []
    for T in (1.5, 2.0, 2.5, 3.0):
        t_end = T / scale
        while sim.t < t_end - 1e-12:
            dt = min(sim.next_dt(t_end - sim.t), t_end - sim.t)
            sim.substep(dt)
            sim.t += dt
        x = np.sort(sim.solver.x.to_numpy()[:, 0])
        Z = (x[-max(1, len(x) // 500)] - x_wall) / a
        Z_ref = float(np.interp(T, ref[:, 0], ref[:, 1]))
        out.append((T, Z, Z_ref))
        assert abs(Z / Z_ref - 1) < 0.25, (T, Z, Z_ref)
    # the front advances monotonically and the volume of fluid cells is kept
    assert all(b[1] > a_[1] for a_, b in zip(out, out[1:]))
    cells = int((sim.solver.cell_type.to_numpy() == FLUID).sum())
    column = (a / sim.solver.dx) * (2 * a / sim.solver.dx)
    assert 0.9 * column < cells < 1.4 * column, (cells, column)


# ---------------------------------------------------------------------------------------
# Viscosity and the plan
# ---------------------------------------------------------------------------------------
def test_viscous_taylor_green_decays_at_the_viscous_rate():
    """Taylor-Green vortex (k = pi / L, unit peak speed) filling a closed slip box, 32^2, with
    and without nu = 0.01 m^2/s, 0.5 s.  KE decays as exp(-4 nu k^2 t) = 0.82 from viscosity;
    the transfer's own dissipation is the same in both runs, so their KE ratio isolates it
    (measured ~0.83).  Also: the viscous plan has the 'viscosity' stage, dt obeys
    dx^2 / (2 dim nu)."""
    dx = 1.0 / 32
    ratios = []
    for mu in (0.0, 10.0):
        body = S.Body(shape="box", material="water", min=(dx, dx), max=(1 - dx, 1 - dx), ppc=4,
                      sampling="regular")
        scene = box_scene("tg", 32, body, gravity=(0.0, 0.0), viscosity=mu)
        sim = Simulation(scene, precision="f32")
        s = sim.solver
        assert ("viscosity" in [n for n, _ in s.stages(fused=False)]) == (mu > 0)
        assert ("viscosity" in sim.plan.stage_names()) == (mu > 0)
        s.v.from_numpy(taylor_green_velocity(s.x.to_numpy(), 0.0, (1.0, 1.0)).astype(np.float32))
        s.measure_speed()
        if mu > 0:
            nu = mu / RHO
            assert s.stable_dt(1.0, 1.0, 1.0) <= dx * dx / (4 * nu) + 1e-15
        KE0 = sim.diagnostics()["kinetic_energy"]
        for _ in range(12):
            sim.advance_frame()
        ratios.append(sim.diagnostics()["kinetic_energy"] / KE0)
    k = math.pi
    expected = math.exp(-4 * 0.01 * k * k * 0.5)
    assert ratios[0] > 0.85, ratios                     # inviscid APIC keeps the vortex
    assert ratios[1] / ratios[0] == pytest.approx(expected, abs=0.05), (ratios, expected)


@pytest.mark.parametrize("name", ["dam_break_2d", "dam_break_3d", "rotating_fluid_2d",
                                  "hydrostatic_tank_2d", "taylor_green_2d"])
def test_fluid_scene_plan_matches_solver_stages(name):
    """The plan ``taichi-apic check`` prints names the stages the built solver runs, in order."""
    scene = apply_overrides(load_scene(os.path.join(ROOT, "scenes", f"{name}.toml")), grid=24)
    sim = Simulation(scene)
    assert sim.plan.stage_names() == [n for n, _ in sim.solver.stages()]
    assert sim.plan.stage_names() == ["mark_cells", "clear_grid", "p2g", "grid_update", "project",
                                      "extrapolate", "g2p", "advect"]


# ---------------------------------------------------------------------------------------
# Binned (atomic-free) P2G on CPU
# ---------------------------------------------------------------------------------------
def dam_break(grid=64):
    """scenes/dam_break_2d.toml at 64 x 32 cells: 1310 particles, more than the 512-iteration
    chunk Taichi gives each CPU thread, so a float-atomic P2G has two threads racing."""
    return apply_overrides(load_scene(os.path.join(ROOT, "scenes", "dam_break_2d.toml")), grid=grid)


def test_binned_fluid_runs_are_bit_reproducible():
    """Two runs of the dam break, 12 frames (175 substeps, some 25 re-sorts), 2 CPU threads,
    f32: the same particles bit for bit.  With float atomics in P2G the face sums depend on
    which thread adds first (at 256 cells two 2-thread runs ended 3e-5 m apart after 24
    frames, at 64 cells f64 runs differ by 1e-15 after 12 frames); the binned P2G sums
    every face in one fixed order and the pressure solver's dot products are blocked."""
    from taichi_apic.runtime import cpu_threads
    if cpu_threads() < 2:
        pytest.skip("needs 2 CPU threads (one thread is trivially reproducible)")
    runs = []
    for _ in range(2):
        sim = Simulation(dam_break(), precision="f32")
        s = sim.solver
        assert s.p2g_mode == "binned" and s.binning.T == 2 and not s.transfer.atomic
        for _ in range(12):
            sim.advance_frame()
        runs.append((sim.particles(), s.binning.sorts, sim.steps))
    (a, sorts, steps), (b, sorts_b, steps_b) = runs
    assert (sorts, steps) == (sorts_b, steps_b) and sorts >= 2 and steps > 50
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])
    assert np.abs(a["x"][:, 0]).max() > 0.3                  # the front has moved


def test_binned_and_atomic_p2g_agree_to_round_off():
    """One P2G of the same particles (jittered dam break, random velocities and affine C so
    every APIC term counts), f64, binned against float atomics: every face's momentum and
    mass agree to 1e-12 of the largest (only the summation order differs).  The MAC face
    groups reach one row below the row a particle is sorted by, so the slabs are one row
    wider than the collocated grid's (the width rule covers every group's stencil)."""
    from taichi_apic.solvers.binning import SlabBinning
    sims = {mode: Simulation(dam_break(), precision="f64", p2g_mode=mode) for mode in ("binned", "atomic")}
    a, b = sims["atomic"].solver, sims["binned"].solver
    assert a.p2g_mode == "atomic" and a.transfer.atomic and b.binning is not None
    assert SlabBinning.row_reach(b) == (-1, 2) and b.binning.wmin == 2 * 2 + 3 + 1
    rng = np.random.default_rng(3)
    n = a.n
    a.v.from_numpy(rng.normal(size=(n, 2)))
    a.C.from_numpy(rng.normal(size=(n, 2, 2)) * 10.0)
    b.copy_state_from(a)                                     # copies, then sorts by cell
    xa, xb = a.x.to_numpy(), b.x.to_numpy()
    assert not np.array_equal(xa, xb) and np.array_equal(np.sort(xa, axis=0), np.sort(xb, axis=0))
    for s in (a, b):
        s.mark_cells()
        s.clear_grid()
        dict(s.stages())["p2g"](0.0, 0.0)
    for ca, cb in zip(a.chan, b.chan):
        for name in ("v", "m"):
            fa, fb = getattr(ca, name).to_numpy(), getattr(cb, name).to_numpy()
            scale = np.abs(fa).max()
            assert scale > 0
            assert np.abs(fa - fb).max() <= 1e-12 * scale, (ca.a, name, np.abs(fa - fb).max() / scale)
    # every particle's mass went onto the faces exactly once (no slab skipped or scattered twice)
    m = a.m.to_numpy().sum()
    for c in b.chan:
        assert c.m.to_numpy().sum() == pytest.approx(m, rel=1e-12)


def test_binned_fluid_resume_with_two_threads_is_bit_identical(tmp_path):
    """dam_break_2d at 64 cells through the CLI with 2 threads: 6 frames in one go against 3
    frames and a --resume to 6.  The binning state (sorted rows, slab bounds, re-sort flag)
    is in the checkpoint, so the last checkpoints and the PNGs are the same bit for bit."""
    import subprocess
    import sys

    from taichi_apic import checkpoint as ckpt
    from test_checkpoint import frames_of
    scene = os.path.join(ROOT, "scenes", "dam_break_2d.toml")
    common = ["--grid", "64", "--res", "48x24", "--video", "none", "--quiet", "--threads", "2",
              "--checkpoint-every", "3"]
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    for args in ([scene, "--frames", "6", "--out", a, *common], [scene, "--frames", "3", "--out", b, *common],
                 ["--resume", b, "--frames", "6", "--quiet"]):
        r = subprocess.run([sys.executable, "-m", "taichi_apic", "run", *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
    ca, cb = ckpt.load(ckpt.latest(a)), ckpt.load(ckpt.latest(b))
    assert ca.frame == cb.frame == 6 and ca.meta["p2g_mode"] == "binned"
    assert {"bin_row0", "bin_slab_b", "bin_slab_p", "bin_flag", "grid0_v", "grid1_v"} <= set(ca.arrays)
    assert set(ca.arrays) == set(cb.arrays)
    for k in ca.arrays:
        assert np.array_equal(ca.arrays[k], cb.arrays[k]), k
    fa, fb = frames_of(a), frames_of(b)
    assert list(fa) == list(fb) and len(fa) == 7
    for k in fa:
        assert np.array_equal(fa[k], fb[k]), k


# ---------------------------------------------------------------------------------------
# Velocity extrapolation restricted to the particles' box
# ---------------------------------------------------------------------------------------
def extrapolate_numpy(solver, vels):
    """The full-grid extrapolation (every face, every round), in numpy f64: faces with a
    FLUID side known, ``layers`` rounds of means of known neighbours (summed in the kernel's
    order), unknown faces 0, extrapolated air | solid faces through solid_face ('slip' and
    'separate' only: no sources, no no-slip solids)."""
    from taichi_apic.solvers.pressure import AIR, SOLID
    ct = solver.cell_type.to_numpy()
    st = solver.static_type.to_numpy()
    dim = solver.dim
    out = []
    for c, v0 in zip(solver.chan, vels):
        a = c.a
        v = v0.astype(np.float64).copy()
        shape = v.shape
        pad_ct = np.pad(ct, [(1, 1) if d == a else (0, 1) for d in range(dim)], constant_values=SOLID)
        pad_st = np.pad(st, [(1, 1) if d == a else (0, 1) for d in range(dim)], constant_values=SOLID)
        # left cell of face I is cell I - e_a (pad index I), right cell is I (pad index I + 1)
        sl_l = tuple(slice(0, shape[d]) for d in range(dim))
        sl_r = tuple(slice(1, shape[d] + 1) if d == a else slice(0, shape[d]) for d in range(dim))
        known = (pad_ct[sl_l] == FLUID) | (pad_ct[sl_r] == FLUID)
        layer = np.where(known, 0, 1 << 20)
        for k in range(1, solver.layers + 1):
            s = np.zeros(shape)
            n = np.zeros(shape, int)
            for d in range(dim):
                for sg in (-1, 1):
                    lp = np.pad(layer, [(1, 1) if e == d else (0, 0) for e in range(dim)], constant_values=1 << 30)
                    vp = np.pad(v, [(1, 1) if e == d else (0, 0) for e in range(dim)])
                    sl = tuple(slice(1 + sg, shape[e] + 1 + sg) if e == d else slice(None) for e in range(dim))
                    use = lp[sl] < k
                    s = s + np.where(use, vp[sl], 0.0)
                    n += use
            new = (layer == 1 << 20) & (n > 0)
            v = np.where(new, s / np.maximum(n, 1), v)
            layer = np.where(new, k, layer)
        v = np.where(layer == 1 << 20, 0.0, v)
        sL, sR = pad_st[sl_l], pad_st[sl_r]
        ext = (layer > 0) & (layer < 1 << 20) & ((sL != AIR) != (sR != AIR))
        sep_l, sep_r = sL == 4, sR == 4                        # fluid.SEPARATE
        v = np.where(ext & (sL != AIR), np.where(sep_l, np.maximum(v, 0.0), 0.0), v)
        v = np.where(ext & (sR != AIR), np.where(sep_r, np.minimum(v, 0.0), 0.0), v)
        out.append(v)
    return out


@pytest.mark.parametrize("boundary", ["separate", "slip"])
def test_extrapolation_in_the_particle_box_matches_the_full_grid_sweep(boundary):
    """The extrapolation visits only the faces within layers + 1 of the particles' box; after
    a few dam-break steps (f64) its grid velocity is the full-grid sweep's bit for bit,
    including the zeros far from the fluid, and the box is the particles' cells."""
    sc = dam_break()
    from dataclasses import replace
    sc = replace(sc, domain=replace(sc.domain, boundary=boundary))
    sim = Simulation(sc, precision="f64")
    s = sim.solver
    for _ in range(3):
        sim.advance_frame()
    calls = dict(s.stages())
    dt = 1e-3
    for name in ("mark_cells", "clear_grid", "p2g", "grid_update", "project"):
        calls[name](sim.t, dt)
    cells = np.floor(s.x.to_numpy() / s.dx).astype(int)
    box = s.box.to_numpy()
    assert np.array_equal(box[0], cells.min(axis=0)) and np.array_equal(box[1], cells.max(axis=0))
    assert box[1][1] + 2 * s.layers < s.cells[1]             # the box leaves faces out
    before = [c.v.to_numpy() for c in s.chan]
    for c in s.chan:                                          # stale values outside the band
        c.layer.fill(0)
    ref = extrapolate_numpy(s, before)
    s.extrapolate()
    for c, r in zip(s.chan, ref):
        got = c.v.to_numpy()
        assert np.array_equal(got, r), (c.a, np.abs(got - r).max())
        assert (np.abs(r) > 0).sum() > (np.abs(before[c.a]) > 0).sum()   # it did extrapolate
