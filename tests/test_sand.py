"""Sand (Drucker-Prager in Hencky strain, Klar et al. 2016): the return mapping's three cases
against the yield surface computed independently in NumPy (f64, to round-off), idempotence and
principal directions, the Hencky stress against the energy's derivative, the volume correction;
a pile below its angle of repose stays, a sand column spreads less than the same column of
water; the plan names the model and only sand scenes compile and launch the return mapping."""
import math
import os
from dataclasses import replace

import numpy as np
import pytest
import taichi as ti

from taichi_apic import effects, materials
from taichi_apic.materials.sand import Sand, friction_alpha
from taichi_apic.materials.viscoplastic import Viscoplastic
from taichi_apic.scene.loader import apply_overrides, load_scene, scene_from_dict
from taichi_apic.scene.schema import Material
from taichi_apic.simulation import Simulation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 400


@ti.data_oriented
class MappingProbe:
    """tau(F) and the return mapping (F, J_p) -> (F_E, J_p) of one model on N states, in f64."""

    def __init__(self, spec, dim):
        self.model = materials.build(spec, dim, ti.f64)
        self.dim = dim
        self.F = ti.Matrix.field(dim, dim, ti.f64, N)
        self.Jp = ti.field(ti.f64, N)
        self.tau = ti.Matrix.field(dim, dim, ti.f64, N)
        self.Fn = ti.Matrix.field(dim, dim, ti.f64, N)
        self.Jpn = ti.field(ti.f64, N)

    @ti.kernel
    def run(self, dt: ti.f64):
        for p in self.F:
            C = ti.Matrix.zero(ti.f64, self.dim, self.dim)
            self.tau[p] = self.model.kirchhoff(self.F[p], 1.0, self.Jp[p], C)
            self.Fn[p], self.Jpn[p] = self.model.plasticity(self.F[p], self.Jp[p], dt)

    def eval(self, F, Jp=None, dt=1e-3):
        n = len(F)
        pad = lambda a, fill: np.concatenate([a, np.broadcast_to(fill, (N - n,) + a.shape[1:])])
        self.F.from_numpy(pad(np.asarray(F, float), np.eye(self.dim)))
        self.Jp.from_numpy(pad(np.ones(n) if Jp is None else np.asarray(Jp, float), 1.0))
        self.run(dt)
        return self.tau.to_numpy()[:n], self.Fn.to_numpy()[:n], self.Jpn.to_numpy()[:n]


# ----------------------------------------------------------------------------- NumPy references
def hencky_energy_np(F, mu, lam):
    s = np.linalg.svd(F, compute_uv=False)
    e = np.log(s)
    return mu * (e * e).sum() + 0.5 * lam * e.sum() ** 2


def tau_by_differences(F, mu, lam, h=1e-6):
    """tau = (d psi / d F) F^T with d psi / d F by central differences (independent of any SVD formula)."""
    d = F.shape[0]
    P = np.zeros((d, d))
    for i in range(d):
        for j in range(d):
            Fp, Fm = F.copy(), F.copy()
            Fp[i, j] += h
            Fm[i, j] -= h
            P[i, j] = (hencky_energy_np(Fp, mu, lam) - hencky_energy_np(Fm, mu, lam)) / (2 * h)
    return P @ F.T


def hencky_tau_np(F, mu, lam):
    U, s, Vt = np.linalg.svd(F)
    e = np.log(s)
    return U @ np.diag(2 * mu * e + lam * e.sum()) @ U.T


def dp_yield(tau, alpha, apex_trace):
    """Drucker-Prager function ||dev tau|| + alpha (tr tau - tr tau_apex)."""
    d = tau.shape[0]
    s = tau - np.trace(tau) / d * np.eye(d)
    return np.linalg.norm(s) + alpha * (np.trace(tau) - apex_trace)


def random_F(dim, n, rng, spread):
    """Deformation gradients with det > 0: rotations times stretches exp(eps), eps ~ spread."""
    out = []
    for _ in range(n):
        q1, _r = np.linalg.qr(rng.normal(size=(dim, dim)))
        q2, _r = np.linalg.qr(rng.normal(size=(dim, dim)))
        q1 *= np.sign(np.linalg.det(q1))
        q2 *= np.sign(np.linalg.det(q2))
        out.append(q1 @ np.diag(np.exp(spread * rng.normal(size=dim))) @ q2.T)
    return np.array(out)


SAND = Material(name="sand", model="sand", E=3.5e5, nu=0.3, density=1600.0, friction_angle=30.0)


@pytest.fixture(scope="module", params=[(2, 0.0), (3, 0.0), (2, 0.01), (3, 0.01)],
                ids=lambda p: f"{p[0]}d-c{p[1]:g}")
def sand(request):
    dim, c = request.param
    spec = Material(**{**SAND.__dict__, "cohesion": c, "volume_correction": False})
    return spec, dim, MappingProbe(spec, dim)


def test_friction_coefficient_is_the_papers():
    """alpha = sqrt(2/3) 2 sin(phi) / (3 - sin(phi)): 30 degrees gives sqrt(2/3) * 2 * 0.5 / 2.5."""
    assert friction_alpha(30.0) == pytest.approx(math.sqrt(2 / 3) * 0.4, rel=1e-15)


def test_hencky_stress_is_the_energy_derivative(sand):
    spec, dim, pr = sand
    rng = np.random.default_rng(10 + dim)
    F = random_F(dim, 40, rng, 0.15)
    tau, _, _ = pr.eval(F)
    for k in range(len(F)):
        ref = tau_by_differences(F[k], spec.mu, spec.lam)
        assert np.allclose(tau[k], ref, rtol=0, atol=1e-7 * np.abs(ref).max())
        # and the closed form U (2 mu eps + lam tr eps) U^T, from NumPy's SVD, to round-off
        assert np.allclose(tau[k], hencky_tau_np(F[k], spec.mu, spec.lam), rtol=0,
                           atol=1e-12 * np.abs(ref).max())


def classify(F, spec, dim):
    """'expand' | 'inside' | 'outside' from the trial strain (the paper's cases), in NumPy."""
    e = np.log(np.linalg.svd(F, compute_uv=False)) - spec.cohesion
    tr = e.sum()
    if tr >= 0:
        return "expand"
    dg = np.linalg.norm(e - tr / dim) + (dim * spec.lam + 2 * spec.mu) / (2 * spec.mu) * friction_alpha(
        spec.friction_angle) * tr
    return "inside" if dg <= 0 else "outside"


def test_return_mapping_lands_on_the_cone_keeps_inside_and_sends_expansion_to_the_apex(sand):
    spec, dim, pr = sand
    rng = np.random.default_rng(dim)
    F = random_F(dim, N, rng, 0.03)
    # compress half of them so that the inside of the cone is visited too
    F[: N // 2] *= np.exp(-0.04 * rng.random(N // 2))[:, None, None]
    tau_tr, Fn, Jpn = pr.eval(F)
    alpha = friction_alpha(spec.friction_angle)
    K = 2 * spec.mu + dim * spec.lam
    apex = K * spec.cohesion * np.eye(dim)
    cases = [classify(f, spec, dim) for f in F]
    assert {c: cases.count(c) for c in ("expand", "inside", "outside")}.keys() == {"expand", "inside", "outside"}
    assert min(cases.count(c) for c in ("expand", "inside", "outside")) >= 20
    for k, case in enumerate(cases):
        tau_new = hencky_tau_np(Fn[k], spec.mu, spec.lam)
        scale = np.abs(tau_tr[k]).max()
        if case == "expand":
            assert np.allclose(tau_new, apex, rtol=0, atol=1e-12 * max(scale, K))
            assert Jpn[k] == pytest.approx(np.linalg.det(F[k]) / np.exp(dim * spec.cohesion), rel=1e-13)
        elif case == "inside":
            assert np.allclose(Fn[k], F[k], rtol=0, atol=1e-14)
            assert Jpn[k] == 1.0
        else:
            assert dp_yield(tau_tr[k], alpha, np.trace(apex)) > 1e-6 * scale       # the trial was outside
            assert abs(dp_yield(tau_new, alpha, np.trace(apex))) <= 1e-12 * scale   # the result on the cone
            # a radial return: no plastic volume change, the same pressure
            assert np.linalg.det(Fn[k]) == pytest.approx(np.linalg.det(F[k]), rel=1e-13)
            # (round-off of a strain, 1e-15, times the modulus K: tr tau = K tr eps)
            assert np.trace(tau_new) == pytest.approx(np.trace(tau_tr[k]), rel=0, abs=1e-13 * K)
            assert Jpn[k] == 1.0


def test_return_mapping_is_idempotent_and_keeps_principal_directions(sand):
    spec, dim, pr = sand
    rng = np.random.default_rng(100 + dim)
    F = random_F(dim, N, rng, 0.05)
    _, F1, _ = pr.eval(F)
    _, F2, _ = pr.eval(F1)
    assert np.abs(F2 - F1).max() <= 1e-14 * np.abs(F1).max()
    for k in range(N):
        # F_E = U exp(H) V^T with the trial's U and V: F_E F_E^T shares the eigenvectors of F F^T
        # and F_E^T F_E those of F^T F (commuting symmetric matrices)
        b, b1 = F[k] @ F[k].T, F1[k] @ F1[k].T
        c, c1 = F[k].T @ F[k], F1[k].T @ F1[k]
        assert np.abs(b @ b1 - b1 @ b).max() <= 1e-13 * np.abs(b).max() * np.abs(b1).max()
        assert np.abs(c @ c1 - c1 @ c).max() <= 1e-13 * np.abs(c).max() * np.abs(c1).max()


@pytest.mark.parametrize("dim", [2, 3])
def test_volume_correction_hands_the_dilation_back(dim):
    """An element dilated by 1.2 per axis goes to the apex and stores J_p = 1.2^dim; pressed back
    to its first volume it is stress-free with the correction (J_p back to 1), and under
    the pressure tr tau = (2 mu + dim lam) dim log(1/1.2) of an elastic compression from the
    dilated state without it."""
    I = np.eye(dim)
    out = {}
    for vc in (True, False):
        spec = Material(**{**SAND.__dict__, "volume_correction": vc})
        pr = MappingProbe(spec, dim)
        _, F1, Jp1 = pr.eval([1.2 * I])
        assert np.allclose(F1[0], I, atol=1e-14) and Jp1[0] == pytest.approx(1.2 ** dim, rel=1e-14)
        tau, F2, Jp2 = pr.eval([F1[0] / 1.2], Jp=Jp1)
        tau2 = hencky_tau_np(F2[0], spec.mu, spec.lam)
        out[vc] = (tau2, Jp2[0], np.linalg.det(F2[0]) * Jp2[0])
    tau_vc, Jp_vc, J_vc = out[True]
    assert np.abs(tau_vc).max() <= 1e-9 and Jp_vc == pytest.approx(1.0, rel=1e-14)
    assert J_vc == pytest.approx(1.0, rel=1e-14)                   # the total volume ratio is the first one
    tau_no, Jp_no, J_no = out[False]
    K = 2 * SAND.mu + dim * SAND.lam
    assert np.trace(tau_no) == pytest.approx(K * dim * math.log(1 / 1.2), rel=1e-12)
    assert Jp_no == pytest.approx(1.2 ** dim, rel=1e-14) and J_no == pytest.approx(1.0, rel=1e-14)


def test_degenerate_element_is_counted():
    """det F_E <= 0: the log strain is not finite; the mapping stays finite and counts it."""
    pr = MappingProbe(SAND, 2)
    pr.model.events.fill(0)
    tau, Fn, _ = pr.eval([np.diag([1.0, -0.5]), np.diag([1.0, 0.0]), np.eye(2)])
    assert np.isfinite(tau).all() and np.isfinite(Fn).all()
    assert int(pr.model.events[0]) == 2
    assert np.linalg.det(Fn[0]) < 0        # the inversion stays visible


# ----------------------------------------------------------------------------- simulations
def pile_scene(slope_deg, frames, grid=48):
    """A symmetric trapezoid pile of sand (side slopes slope_deg) on a rough floor."""
    h, top = 0.12, 0.15
    run = h / math.tan(math.radians(slope_deg))
    y0 = 0.0234375 * 2
    x0 = 0.5 - top / 2 - run
    verts = [[x0, y0], [1 - x0, y0], [0.5 + top / 2, y0 + h], [0.5 - top / 2, y0 + h]]
    data = {
        "name": "sand_pile", "solver": "mpm", "dim": 2, "gravity": [0.0, -9.81],
        "domain": {"size": [1.0, 0.5], "resolution": grid, "boundary": "sticky"},
        "time": {"fps": 30, "frames": frames},
        "materials": {"sand": {"model": "sand", "density": 1600, "E": 3.5e5, "nu": 0.3, "friction_angle": 30}},
        "bodies": [{"shape": "polygon", "material": "sand", "vertices": verts, "ppc": 4, "sampling": "regular"}],
    }
    return scene_from_dict(data, "sand_pile.toml")


def test_pile_below_its_angle_of_repose_settles_and_stays():
    """Sides at 20 degrees, below the 27.5 degrees at which the 2D cone (alpha = 0.327,
    sin(phi_2D) = sqrt(2) alpha) lets a dry slope slide: after the elastic settling (the static
    strain rho g h / (lambda + 2 mu) = 4e-3 over 0.12 m, a sag of 0.25 mm = 0.03 dx, made in the
    first frames) nothing may move.  Bound: no particle travels more than 0.1 dx over the
    last second (a creeping slope at even 1 mm/s would move 0.05 dx; the grid's dx is 2.1 cm)."""
    sim = Simulation(pile_scene(20.0, 60), precision="f64")
    dx = sim.plan.dx
    for _ in range(30):
        sim.advance_frame()
    x1 = sim.particles()["x"].copy()
    for _ in range(30):
        sim.advance_frame()
    x2 = sim.particles()["x"]
    assert np.abs(x2 - x1).max() < 0.1 * dx
    # and the RMS speed (the remaining elastic ringing) is below 1 mm/s, the creep that bound allows
    d = sim.diagnostics()
    assert math.sqrt(2 * d["kinetic_energy"] / d["mass"]) < 1e-3


def column_runs(grid=64, frames=30):
    """Mass fraction beyond x = 0.7 m (2.5 column widths past the wall), the height kept at the
    wall and the diagnostics after ``frames`` frames, for the shipped sand column and the same
    column (same box, floor, wall and grid) made of MPM water."""
    from taichi_apic.scene.loader import tomllib
    path = os.path.join(ROOT, "scenes", "sand_column_2d.toml")
    data = tomllib.loads(open(path).read())
    # water: c = sqrt(K / rho) = 14 m/s, five times the free-fall speed of the column's top
    data["materials"] = {"sand": {"model": "water", "density": 1000, "bulk_modulus": 2e5}}
    out = {}
    for key, sc in (("sand", load_scene(path)), ("water", scene_from_dict(data, path))):
        sim = Simulation(apply_overrides(sc, grid=grid, frames=frames))
        for _ in range(frames):
            sim.advance_frame()
        x = sim.particles()["x"]
        out[key] = (float(np.mean(x[:, 0] > 0.7)), float(x[x[:, 0] < 0.15, 1].max()) - 0.1, sim.diagnostics())
    return out


def test_sand_column_spreads_less_than_water():
    """Water has no static shear strength: released against a wall, a column of it runs to the
    far wall and sloshes; sand stops in a pile that its friction holds.  After 1 s the water has
    put most of its mass beyond x = 0.7 m (level over the 1.4 m floor: 0.057 m) and keeps no
    column at the wall; sand keeps at least half its 0.4 m height at the wall (measured 0.18 m
    at 64 cells, 0.21 m at the scene's 205), at most a fifth of its mass beyond 0.7 m (0.10
    measured), and is at rest while the water still moves."""
    r = column_runs()
    far_s, h_s, d_s = r["sand"]
    far_w, h_w, d_w = r["water"]
    assert far_w > 0.5 and far_s < 0.2
    assert h_s > 0.15 and h_s > 2 * h_w
    assert d_s["kinetic_energy"] < 1e-3 * d_w["kinetic_energy"]


def test_volume_correction_keeps_the_collapsed_pile_at_its_density():
    """After the collapse the deposit's volume ratio det F_E J_p (its packing against the
    column's) should be back near 1: the grains that dilated in the flowing layer are pressed
    together again under the pile's weight (elastic compression there: about 1 %).  Without the
    correction the dilation stays in J_p and the pile keeps it (measured median 1.021 at 64
    cells); with it, 1.004."""
    gain = {}
    for vc in (True, False):
        sc = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "sand_column_2d.toml")), grid=64)
        sc = replace(sc, materials=(replace(sc.materials[0], volume_correction=vc),))
        sim = Simulation(sc)
        for _ in range(sc.time.frames):
            sim.advance_frame()
        n = sim.solver.count()
        J = np.linalg.det(sim.solver.F.to_numpy()[:n].astype(np.float64)) * sim.solver.Jp.to_numpy()[:n]
        gain[vc] = float(np.median(J)) - 1.0
    assert abs(gain[True]) < 0.01
    assert gain[False] > 0.01 and gain[True] < 0.5 * gain[False]


# ----------------------------------------------------------------------------- plan and compilation
def test_plan_names_the_model_and_its_return_mapping():
    p = effects.plan(load_scene(os.path.join(ROOT, "scenes", "sand_column_2d.toml")))
    assert p.plastic and p.stage_names() == ["p2g", "grid_update", "g2p", "plasticity"]
    text = p.describe()
    assert "sand: sand (St. Venant-Kirchhoff in Hencky strain)" in text
    assert "sand: Drucker-Prager in Hencky strain, friction angle 30 deg, volume correction" in text


@pytest.mark.kernel_profiler
def test_only_sand_scenes_compile_and_launch_the_drucker_prager_mapping():
    """A jelly scene builds no Sand model and launches no plasticity stage (so no
    Drucker-Prager code is compiled: the mapping lives in the sand model's plasticity hook,
    which only the plasticity stage calls); the sand scene launches it, and the mapping acts
    (the collapsing column's expanding front stores dilation in J_p); nor does it build the
    viscoplastic model it does not use."""
    from tests.test_pipeline import launched_kernels, scene
    jelly = Simulation(scene("jelly_drop_2d.toml"), p2g_mode="atomic", fused=False)
    assert "plasticity" not in launched_kernels(jelly)
    assert not any(isinstance(m, Sand) for m in jelly.solver.models.values())
    sand = Simulation(scene("sand_column_2d.toml"), p2g_mode="atomic", fused=False)
    assert any(isinstance(m, Sand) for m in sand.solver.models.values())
    assert not any(isinstance(m, Viscoplastic) for m in sand.solver.models.values())
    assert "plasticity" in launched_kernels(sand, frames=3)
    assert sand.solver.Jp.to_numpy().max() > 1.0


# ----------------------------------------------------------------------------- loader
@pytest.mark.parametrize("line, want", [
    ("friction_angle = 90", "materials.s.friction_angle: 90 is out of range; allowed: 0 < friction_angle < 90"),
    ("friction_angle = 0", "materials.s.friction_angle: 0 is out of range; allowed: 0 < friction_angle < 90"),
    ("cohesion = -0.01", "materials.s.cohesion: -0.01 is out of range; allowed: cohesion >= 0"),
    ("yield_stress = 10", "materials.s.yield_stress: not a key of a sand material; allowed: model, density, E, nu, "
                          "friction_angle, cohesion, volume_correction, color"),
    ("volume_correction = 1", "materials.s.volume_correction: expected true or false"),
])
def test_bad_sand_keys_give_one_line_and_exit_2(tmp_path, capsys, line, want):
    from taichi_apic.cli import main
    bad = tmp_path / "bad.toml"
    bad.write_text('dim = 2\n[domain]\nsize = [1.0, 1.0]\nresolution = 32\n'
                   f'[materials.s]\nmodel = "sand"\n{line}\n'
                   '[[bodies]]\nshape = "box"\nmaterial = "s"\nmin = [0.2, 0.2]\nmax = [0.4, 0.4]\n')
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{bad}: {want}"), err


def test_time_step_follows_the_elastic_wave_speed():
    """Sand does not harden: the wave bound is wave_cfl dx / c_p with the small-strain P-wave
    speed c_p = sqrt((lambda + 2 mu) / rho) of its Hencky elasticity, before and after it yields."""
    from taichi_apic.scene.loader import stable_dt
    sc = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "sand_column_2d.toml")), grid=48)
    m = sc.materials[0]
    cp = math.sqrt((m.lam + 2 * m.mu) / m.density)
    bound = sc.time.wave_cfl * sc.domain.dx / cp
    assert stable_dt(sc) == pytest.approx(bound, rel=1e-14)
    sim = Simulation(sc)
    sim.advance_frame()
    assert sim.solver.Jp.to_numpy().max() > 1.0                   # it has yielded (expansion at the front)
    t = sc.time
    assert sim.solver.stable_dt(t.cfl, t.wave_cfl, t.max_dt) == pytest.approx(
        min(bound, t.cfl * sc.domain.dx / sim.solver.max_speed()), rel=1e-12)
