"""Constitutive models: zero stress at rest, frame indifference (every model), snow clamp bounds."""
import math

import numpy as np
import pytest
import taichi as ti

from taichi_apic.scene.schema import Material
from tests.util import ModelProbe

N = 64


def MaterialProbe(spec, dim):
    """One material's hooks in a test's own kernel, its numbers compiled in."""
    return ModelProbe([spec], dim, N)


def rotations(dim, rng):
    Q = []
    for _ in range(N):
        q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
        q = q @ np.diag(np.sign(np.diag(r)))
        if np.linalg.det(q) < 0:
            q[:, 0] *= -1
        Q.append(q)
    return np.array(Q)


SPECS = [Material(name="jelly", model="elastic", E=1e4, nu=0.3),
         Material(name="snow", model="snow", E=1.4e5, nu=0.2, density=400.0),
         Material(name="water", model="water", bulk_modulus=2e4),
         Material(name="sand", model="sand", E=3.5e5, nu=0.3, density=1600.0, friction_angle=30.0),
         Material(name="paste", model="viscoplastic", E=1e5, nu=0.3, yield_stress=50.0, viscosity=5.0,
                  flow_index=0.5)]


@pytest.fixture(scope="module", params=[(s, d) for s in SPECS for d in (2, 3)],
                ids=lambda p: f"{p[0].model}-{p[1]}d")
def probe(request):
    spec, dim = request.param
    return spec, dim, MaterialProbe(spec, dim)


def test_zero_stress_and_energy_at_rest(probe):
    spec, dim, pr = probe
    tau, psi, _, _ = pr.eval(np.broadcast_to(np.eye(dim), (N, dim, dim)).copy())
    assert np.max(np.abs(tau)) < 1e-9 * spec.E
    assert np.max(np.abs(psi)) < 1e-12 * spec.E


def test_stress_is_frame_indifferent(probe):
    """tau(Q F) = Q tau(F) Q^T and psi(Q F) = psi(F) for rotations Q."""
    spec, dim, pr = probe
    rng = np.random.default_rng(dim)
    F = np.eye(dim) + 0.2 * rng.normal(size=(N, dim, dim))
    F[np.linalg.det(F) < 0.3] = np.eye(dim)
    Q = rotations(dim, rng)
    tau, psi, _, _ = pr.eval(F)
    tau_r, psi_r, _, _ = pr.eval(Q @ F)
    expect = Q @ tau @ np.transpose(Q, (0, 2, 1))
    scale = np.max(np.abs(tau)) + 1.0
    assert np.max(np.abs(tau_r - expect)) < 1e-9 * scale
    np.testing.assert_allclose(psi_r, psi, rtol=1e-9, atol=1e-12 * spec.E)
    if spec.model != "water":
        assert np.min(psi) >= -1e-12 and np.max(psi) > 0


def test_elastic_stress_matches_energy_derivative():
    """tau = (d psi / d F) F^T: check the fixed-corotated stress against a finite difference of the energy."""
    spec = SPECS[0]
    pr = MaterialProbe(spec, 2)
    rng = np.random.default_rng(5)
    F0 = np.eye(2) + 0.15 * rng.normal(size=(2, 2))
    h = 1e-6
    Fs = np.broadcast_to(F0, (N, 2, 2)).copy()
    for k, (a, b) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        Fs[1 + 2 * k, a, b] += h
        Fs[2 + 2 * k, a, b] -= h
    tau, psi, _, _ = pr.eval(Fs)
    P = np.zeros((2, 2))
    for k, (a, b) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        P[a, b] = (psi[1 + 2 * k] - psi[2 + 2 * k]) / (2 * h)
    np.testing.assert_allclose(tau[0], P @ F0.T, rtol=1e-5, atol=1e-6 * spec.E)


def test_snow_clamps_singular_values_and_moves_volume_into_Jp():
    spec = SPECS[1]
    pr = MaterialProbe(spec, 2)
    rng = np.random.default_rng(3)
    F = np.eye(2) + 0.1 * rng.normal(size=(N, 2, 2))
    _, _, Fp, Jp = pr.eval(F)
    sig = np.linalg.svd(Fp, compute_uv=False)
    assert sig.min() >= 1 - spec.theta_c - 1e-12
    assert sig.max() <= 1 + spec.theta_s + 1e-12
    # det F = det F_E * J_p is preserved by the return mapping (Jp started at 1)
    np.testing.assert_allclose(np.linalg.det(Fp) * Jp, np.linalg.det(F), rtol=1e-10)
    # inside the elastic region the mapping is the identity
    Fe = np.broadcast_to(np.diag([1.005, 0.99]), (N, 2, 2)).copy()
    _, _, Fp2, Jp2 = pr.eval(Fe)
    np.testing.assert_allclose(Fp2, Fe, atol=1e-12)
    np.testing.assert_allclose(Jp2, 1.0)
    # compression hardens: h = exp(xi (1 - Jp)) scales the stress
    tau1, _, _, _ = pr.eval(Fe, Jp=np.full(N, 1.0))
    tau2, _, _, _ = pr.eval(Fe, Jp=np.full(N, 0.9))
    np.testing.assert_allclose(tau2, tau1 * math.exp(spec.hardening * 0.1), rtol=1e-10)


# ---------------------------------------------------------------------------------------
# MPM water viscosity: the stress gets the full velocity gradient under every transfer
# ---------------------------------------------------------------------------------------
@ti.kernel
def _stress_affine(s: ti.template(), out: ti.template()):
    for p in s.x:
        out[p] = s.stress_affine(p, s.real(1.0)).cast(ti.f64)


@pytest.mark.parametrize("scheme", ["apic", "rpic", "pic", "flip"])
def test_viscous_water_stress_is_newtonian_under_every_transfer(scheme):
    """A linear flow v = A x (traceless, with strain and spin) through one P2G/G2P round trip
    (dt = 0: nothing moves, J stays 1, so there is no pressure).  Away from the body's edge the
    quadratic B-spline reproduces a linear field exactly, so the velocity gradient is A and
    the Kirchhoff stress of a Newtonian fluid is tau = 2 eta sym(A) = eta (A + A^T) (the spin
    part of A carries no stress).  The solver scatters G_p = -dt V_p D^-1 tau_p; with dt = 1,
    tau = -G / (V_p D^-1).  RPIC keeps only skew(C) on the particle: the stress must still see
    the full gradient (it once got skew(C), whose symmetric part is 0: no viscosity at all)."""
    from taichi_apic.scene import schema as S
    from taichi_apic.simulation import Simulation
    res, eta, rho = 32, 3.0, 1000.0
    dx = 1.0 / res
    mat = S.Material(name="w", model="water", density=rho, bulk_modulus=1e4, viscosity=eta)
    body = S.Body(shape="box", material="w", min=(8 * dx, 8 * dx), max=(24 * dx, 24 * dx), ppc=4,
                  sampling="regular")
    sc = S.Scene(name="shear", solver="mpm", dim=2, domain=S.Domain(size=(1.0, 1.0), resolution=res),
                 gravity=(0.0, 0.0), materials=(mat,), bodies=(body,), transfer=S.Transfer(scheme=scheme))
    A = np.array([[0.3, 0.8], [-0.2, -0.3]])
    sim = Simulation(sc, precision="f64")
    s = sim.solver
    x = s.x.to_numpy()
    s.v.from_numpy(x @ A.T)
    sim.substep(0.0)
    out = ti.Matrix.field(2, 2, ti.f64, s.n)
    _stress_affine(s, out)
    x = s.x.to_numpy()
    inner = np.all((x > 12 * dx) & (x < 20 * dx), axis=1)
    assert inner.sum() >= 100
    V = s.m.to_numpy() / rho
    tau = -out.to_numpy()[inner] / (V[inner, None, None] * s.D_inv)
    np.testing.assert_allclose(tau, np.broadcast_to(eta * (A + A.T), tau.shape), rtol=0, atol=1e-9 * eta)


def _viscous_box(eta, dt=None, res=24, scheme="apic"):
    """MPM water (nu = eta / 1000) filling a closed slip box with a Taylor-Green vortex, no gravity."""
    from taichi_apic.scene import schema as S
    dx = 1.0 / res
    mat = S.Material(name="w", model="water", density=1000.0, bulk_modulus=1e4, viscosity=eta)
    body = S.Body(shape="box", material="w", min=(dx, dx), max=(1 - dx, 1 - dx), ppc=4, sampling="regular",
                  velocity_field="taylor_green", field_speed=0.1)
    return S.Scene(name="tg", solver="mpm", dim=2,
                   domain=S.Domain(size=(1.0, 1.0), resolution=res, wall_cells=1),
                   gravity=(0.0, 0.0), materials=(mat,), bodies=(body,), transfer=S.Transfer(scheme=scheme),
                   time=S.Time(fps=24, dt=dt))


def test_mpm_viscosity_bounds_the_time_step():
    """Explicit viscosity is an explicit step of momentum diffusion, stable (von Neumann, 5-point
    Laplacian) for dt <= dx^2 / (2 dim nu), the fluid solver's bound.  Here nu = 1 m^2/s makes
    it 15 times tighter than the wave bound (c = 3.2 m/s): the adaptive dt must obey it, and
    the vortex then only loses energy (viscosity cannot add any).  Without the bound the run
    blew up in the first frame.  The bound is also about the true limit of MLS-MPM's viscous
    operator, not a needlessly small one: a fixed dt of twice the bound blows up within two
    frames (measured with the mirrored slip walls: 1.75 x the bound stays stable over 4 frames,
    1.9 x blows up in the third; before the mirror, the nearly massless wall nodes blew up in
    the first frame at 2 x)."""
    from taichi_apic.simulation import Simulation
    res, eta = 24, 1000.0
    dx, nu = 1.0 / res, eta / 1000.0
    bound = dx * dx / (2 * 2 * nu)
    sim = Simulation(_viscous_box(eta, res=res))
    assert sim.solver.stable_dt(0.5, 0.5, 1e-2) == pytest.approx(bound, rel=1e-12)
    KE = [sim.diagnostics()["kinetic_energy"]]
    for _ in range(2):
        sim.advance_frame()
        assert sim.last_dt <= bound * (1 + 1e-12)
        KE.append(sim.diagnostics()["kinetic_energy"])
    assert KE[2] < KE[1] < KE[0], KE
    fast = Simulation(_viscous_box(eta, dt=2 * bound, res=res))
    for _ in range(2):
        fast.advance_frame()
    ke = fast.diagnostics()["kinetic_energy"]
    assert not (ke < KE[0]), ke           # grows or turns non-finite


def _exact_tg_gradient(x, lo, L, U):
    """grad v of U (sin kX cos kY, -cos kX sin kY), X = x - lo, k = pi / L, per particle."""
    k = math.pi / L
    X, Y = k * (x[:, 0] - lo), k * (x[:, 1] - lo)
    G = np.empty((len(x), 2, 2))
    G[:, 0, 0], G[:, 0, 1] = U * k * np.cos(X) * np.cos(Y), -U * k * np.sin(X) * np.sin(Y)
    G[:, 1, 0], G[:, 1, 1] = U * k * np.sin(X) * np.sin(Y), -U * k * np.cos(X) * np.cos(Y)
    return G


def test_mpm_slip_walls_mirror_the_viscous_velocity_gradient():
    """The viscous stress of a particle next to a slip wall reads a velocity gradient gathered
    from nodes on both sides of the wall.  A slip wall is a mirror of the flow, so the nodes
    beyond it must hold the mirrored velocities (normal part reversed), and the node beside it
    the average of the particles and their images.  With the walls' plain projection (zeroed
    normal velocities, one-sided node averages) the gradient of the Taylor-Green vortex, whose
    strain is largest at the walls, came out 35-45 % small in the first cell (the dissipation
    sum |sym grad v|^2 at 0.60 of the exact one there, 0.98 inside).  After one transfer
    (dt = 0) it must match the exact gradient as well next to the walls as inside: within 5 %
    in each band of distance (the quadratic B-spline smooths this k dx = 0.14 mode by ~2 %)."""
    from taichi_apic.simulation import Simulation
    res, U = 24, 0.1
    dx = 1.0 / res
    sim = Simulation(_viscous_box(10.0, res=res), precision="f64")
    assert sim.plan.mirror_walls and "mirror" in sim.plan.describe()
    sim.substep(0.0)
    x, C = sim.solver.x.to_numpy(), sim.solver.C.to_numpy()
    G = _exact_tg_gradient(x, dx, 1.0 - 2 * dx, U)
    sym = lambda A: 0.5 * (A + A.transpose(0, 2, 1))
    got, want = (sym(C) ** 2).sum(axis=(1, 2)), (sym(G) ** 2).sum(axis=(1, 2))
    dist = np.minimum(x - dx, 1.0 - dx - x).min(axis=1) / dx
    for a, b in [(0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, res)]:
        band = (dist >= a) & (dist < b)
        assert band.sum() >= 100
        assert got[band].sum() / want[band].sum() == pytest.approx(1.0, abs=0.05), (a, b)


def test_mpm_viscous_taylor_green_decay_rate_is_4_nu_k2():
    """MPM water's Taylor-Green vortex (U = 0.1 m/s) in a free-slip box at 24 cells (22 across
    the vortex), APIC: KE decays as exp(-4 nu k^2 t), k = pi / L, nu = 0.01 m^2/s (see
    test_accuracy.test_viscous_taylor_green_decay_rate_is_4_nu_k2, the fluid solver's).  The
    rate is a least-squares fit of ln KE over 0.5 s; the same run with nu = 0 (0.018 /s: the
    transfer's own decay and the weak compressibility's sloshing) is subtracted, and what
    viscosity adds must be 4 nu k^2 to 5 %.  Measured 0.987 in f32.  With the walls' plain
    projection instead of the mirror it was 0.64 (the near-wall gradients too small:
    test_mpm_slip_walls_mirror_the_viscous_velocity_gradient).  The nu = 0 run compiles no
    mirror (it is viscous water's only), but at this speed its decay barely depends on it:
    0.016 /s with the mirror (at nu = 1e-6 m^2/s).  At U = 1 m/s it would (0.20 /s with the
    plain walls, 0.066 /s mirrored), and the subtraction would no longer isolate viscosity;
    runs at nu and 2 nu, which share their walls, then give 0.984 (tools/mpm_viscous_tg.py)."""
    from taichi_apic.simulation import Simulation
    res, frames = 24, 12
    dx = 1.0 / res
    rates = {}
    for eta in (0.0, 10.0):
        sim = Simulation(_viscous_box(eta, res=res))
        assert sim.plan.mirror_walls == (eta > 0)
        t, ke = [], []
        for _ in range(frames):
            sim.advance_frame()
            t.append(sim.t)
            ke.append(sim.diagnostics()["kinetic_energy"])
        assert t[-1] == pytest.approx(0.5)
        rates[eta] = -np.polyfit(t, np.log(ke), 1)[0]
    exact = 4.0 * (10.0 / 1000.0) * (math.pi / (1.0 - 2 * dx)) ** 2
    assert 0 < rates[0.0] < 0.1 * exact, rates               # the grid resolves the vortex
    assert rates[10.0] - rates[0.0] == pytest.approx(exact, rel=0.05), (rates, exact)


def test_mpm_mirror_walls_leave_the_interior_alone():
    """The mirror folds only nodes within a stencil's reach of a wall plane; elsewhere the grid
    update is the plain one.  A spinning, drifting viscous drop far from every wall (0.2 m of
    clearance over the 2 frames' drift of 0.03 m) runs the same under mirrored slip walls and
    under the plain projection (``separate``, which compiles no mirror): bit-identical
    particles, and linear and angular momentum conserved to round-off (f64)."""
    from taichi_apic.scene import schema as S
    from taichi_apic.simulation import Simulation
    mat = S.Material(name="w", model="water", density=1000.0, bulk_modulus=1e4, viscosity=5.0)
    body = S.Body(shape="sphere", material="w", center=(0.5, 0.5), radius=0.2, ppc=4,
                  velocity=(0.3, -0.2), angular_velocity=(2.0,))
    runs = {}
    for boundary in ("slip", "separate"):
        sc = S.Scene(name="drop", solver="mpm", dim=2, gravity=(0.0, 0.0), materials=(mat,), bodies=(body,),
                     domain=S.Domain(size=(1.0, 1.0), resolution=32, boundary=boundary))
        sim = Simulation(sc, precision="f64")
        assert sim.plan.mirror_walls == (boundary == "slip")
        d0 = sim.diagnostics()
        for _ in range(2):
            sim.advance_frame()
        d1 = sim.diagnostics()
        for k in ("momentum_x", "momentum_y", "angular_momentum"):
            assert d1[k] == pytest.approx(d0[k], rel=1e-12, abs=1e-12 * abs(d0["momentum_x"])), k
        runs[boundary] = (sim.solver.x.to_numpy(), sim.solver.v.to_numpy(), sim.solver.C.to_numpy())
    for a, b in zip(runs["slip"], runs["separate"]):
        assert np.array_equal(a, b)


# ---------------------------------------------------------------------------------------
# Snow: an inverted element keeps J_p positive; capped hardening is counted
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
def test_snow_inverted_element_keeps_Jp_positive_and_is_counted(dim):
    """F = Q diag(1, .., 1, -1/2): det F < 0, an element crushed through itself.  The singular
    values' magnitudes are (1, .., 1, 1/2); the clamp to [1 - theta_c, 1 + theta_s] moves the
    volume 0.5 / 0.975 into J_p, which must stay positive (Taichi's 3D SVD returns sigma = -1/2,
    and J_p *= sigma / clamp(sigma) made it -0.51), and the inversion stays in F_E (det < 0),
    where the run guard sees it.  The return mapping counts it in ``events[0]``."""
    spec = SPECS[1]
    pr = MaterialProbe(spec, dim)
    rng = np.random.default_rng(7)
    Q = rotations(dim, rng)
    D = np.eye(dim)
    D[-1, -1] = -0.5
    F = Q @ D
    pr.model.events.fill(0)
    _, _, Fp, Jp = pr.eval(F)
    lo = 1 - spec.theta_c
    np.testing.assert_allclose(Jp, 0.5 / lo, rtol=1e-10)
    np.testing.assert_allclose(np.linalg.det(Fp), -lo, rtol=1e-10)
    assert pr.model.events.to_numpy()[0] == N and pr.model.events.to_numpy()[1] == 0


def test_snow_hardening_cap_is_counted():
    """h = exp(xi (1 - J_p)) is capped at exp(20) so tau stays finite; with J_p > 0 only
    xi > 20 reaches it.  xi = 50, F = 0.7 I: J_p = (0.7 / 0.975)^2 = 0.515, xi (1 - J_p) = 24:
    the stress uses e^20 (not e^24) and the return mapping counts the capped particle."""
    spec = Material(name="hard", model="snow", E=1.4e5, nu=0.2, density=400.0, hardening=50.0)
    pr = MaterialProbe(spec, 2)
    pr.model.events.fill(0)
    F = np.broadcast_to(0.7 * np.eye(2), (N, 2, 2)).copy()
    _, _, Fp, Jp = pr.eval(F)
    lo = 1 - spec.theta_c
    np.testing.assert_allclose(Jp, (0.7 / lo) ** 2, rtol=1e-10)
    assert pr.model.events.to_numpy()[1] == N
    tau1, _, _, _ = pr.eval(Fp, Jp=np.ones(N))
    tauc, _, _, _ = pr.eval(Fp, Jp=Jp)
    np.testing.assert_allclose(tauc, tau1 * math.exp(20.0), rtol=1e-10)
