"""Transfers with dt = 0 on a rigidly rotating disk (radius 16 dx, 4 particles per cell).

100 P2G/G2P round trips (no forces, particles do not move).  Angular momentum
includes the APIC spin term.  DESIGN.md: APIC and RPIC conserve it to
round-off; PIC keeps about 0.71 of it (it loses ~(dx/R)^2 per trip);
FLIP with alpha = 0 is PIC.
"""
import numpy as np
import pytest
import taichi as ti

from taichi_apic.simulation import Simulation
from taichi_apic.studies.round_trips import round_trip
from tests.util import disk_scene

TRIPS = 100


def round_trips(scheme, alpha=0.95, precision="f64", trips=TRIPS):
    sim = Simulation(disk_scene(scheme, alpha), precision=precision)
    L0 = sim.diag.angular_momentum_vector()[0]
    KE0 = sim.diagnostics()["kinetic_energy"]
    for _ in range(trips):
        sim.substep(0.0)
    row = sim.diagnostics()
    return sim, L0, row["angular_momentum"], KE0, row["kinetic_energy"]


class Trips:
    """dt = 0 P2G/G2P round trips through a solver's own stage kernels (nothing else runs:
    no projection on the MAC grid, no stress in MPM, where dt = 0 scales it away).
    ``grid_mass()`` is the grid's total mass just after a P2G (every channel's, MAC)."""

    def __init__(self, solver, scheme, order, trips=TRIPS):
        model = "water" if solver == "fluid" else "elastic"
        self.sim = Simulation(disk_scene(scheme, solver=solver, model=model, order=order),
                              precision="f64", fused=False)
        self.s = self.sim.solver
        self.trips = trips
        self.grid_masses = []

    def grid_mass(self):
        return [float(g.m.to_numpy().sum()) for g in self.s.layout.groups]

    def trip(self):
        round_trip(self.sim, lambda: self.grid_masses.append(self.grid_mass()))

    def run(self):
        r0 = self.sim.diagnostics()
        for _ in range(self.trips):
            self.trip()
        return r0, self.sim.diagnostics()


# orders: MLS-MPM needs quadratic or cubic; the MAC grid also takes linear weights, whose
# D_p is per channel and position dependent (the diagnostics compute it)
AFFINE_CASES = [(solver, order, scheme) for solver, orders in (("mpm", (2, 3)), ("fluid", (1, 2, 3)))
                for order in orders for scheme in ("apic", "rpic")]


@pytest.mark.parametrize("solver,order,scheme", AFFINE_CASES,
                         ids=[f"{a}-order{b}-{c}" for a, b, c in AFFINE_CASES])
def test_affine_schemes_conserve_angular_momentum(solver, order, scheme):
    """APIC and RPIC round trips conserve L (with the spin term) exactly in exact arithmetic
    (Jiang et al. 2015, sec. 5.3); in f64, 100 trips hold it to 1e-12 relative (measured
    up to 7e-15).  Mass is a partition of unity: the grid receives every particle's mass
    on every channel, to round-off."""
    t = Trips(solver, scheme, order)
    r0, row = t.run()
    L0, L = r0["angular_momentum"], row["angular_momentum"]
    assert L0 > 0
    assert abs(L / L0 - 1.0) < 1e-12, (L / L0 - 1.0)
    M = r0["mass"]
    assert row["mass"] == M
    masses = np.array(t.grid_masses)
    assert np.max(np.abs(masses / M - 1.0)) < 1e-12, np.max(np.abs(masses / M - 1.0))
    # linear momentum of a disk spinning about its centre stays ~0
    n = t.s.n
    assert abs(row["momentum_x"]) < 1e-9 * n and abs(row["momentum_y"]) < 1e-9 * n
    # and the rotation's energy: a rigid rotation is linear, so only particles whose stencil
    # reaches past the disk's edge lose any (PIC keeps 0.51 of it; APIC and RPIC measured 0.994,
    # 0.992, 0.990 for orders 1, 2, 3: the wider stencil touches more edge particles)
    assert row["kinetic_energy"] / r0["kinetic_energy"] > 0.985


@pytest.fixture(scope="module")
def pic():
    return round_trips("pic")


def test_pic_loses_angular_momentum(pic):
    _, L0, L, KE0, KE = pic
    ratio = L / L0
    assert 0.65 < ratio < 0.77, ratio        # DESIGN.md: about 0.71 after 100 trips
    assert KE / KE0 < ratio                  # energy decays faster than L (both modes damp)


def test_flip_alpha_zero_equals_pic(pic):
    sim_pic, _, L_pic, _, _ = pic
    sim, _, L, _, _ = round_trips("flip", alpha=0.0)
    assert L == pytest.approx(L_pic, rel=1e-12)
    np.testing.assert_allclose(sim.solver.v.to_numpy(), sim_pic.solver.v.to_numpy(), rtol=0, atol=1e-12)


def test_pure_flip_keeps_velocity_without_forces():
    sim, L0, L, _, _ = round_trips("flip", alpha=1.0, trips=5)
    assert abs(L / L0 - 1.0) < 1e-12   # no grid change, so FLIP returns v_p unchanged


@pytest.mark.parametrize("solver,order", [("fluid", 1), ("fluid", 2), ("mpm", 3)])
def test_spin_term_and_affine_energy_use_each_channels_inertia(solver, order):
    """The diagnostics' spin term m_p (B_yx - B_xy) and affine energy 1/2 m_p sum_a c_a . D_a c_a
    against an independent NumPy evaluation, for arbitrary C_p.  Row a of B_p is D_ap c_ap with
    D_ap = sum_i w_aip (x_ai - x_p)(x_ai - x_p)^T over channel a's samples: dx^2/4 I and dx^2/3 I
    for quadratic and cubic weights; for linear weights diag(f (1 - f)) dx^2 per channel, f the
    fractional offset from the channel's samples (the MAC grid's u_x sits at (i, j + 1/2) dx).
    Before, order 1 took D = 0 and the reported L was 0.29 % low on the spinning disk."""
    sim = Simulation(disk_scene("apic", solver=solver, model="water" if solver == "fluid" else "elastic",
                                order=order), precision="f64")
    s = sim.solver
    rng = np.random.default_rng(order)
    C = rng.normal(size=(s.n, 2, 2))
    s.C.from_numpy(C)
    x, v, m = s.x.to_numpy(), s.v.to_numpy(), s.m.to_numpy()
    dx = s.dx
    if order == 1:
        D = []
        for o in [(0.0, 0.5), (0.5, 0.0)]:          # MAC sample offsets of u_x, u_y (in cells)
            f = x / dx - np.asarray(o)
            f -= np.floor(f)
            D.append(f * (1 - f) * dx * dx)          # the diagonal of D_a, per particle
        B = np.stack([D[a] * C[:, a, :] for a in range(2)], axis=1)
    else:
        B = C * dx * dx / {2: 4.0, 3: 3.0}[order]
    L = np.sum(m * (x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0])) + np.sum(m * (B[:, 1, 0] - B[:, 0, 1]))
    KEa = 0.5 * np.sum(m * np.sum(C * B, axis=(1, 2)))
    row = sim.diagnostics()
    assert row["angular_momentum"] == pytest.approx(L, rel=1e-12)
    assert row["affine_kinetic_energy"] == pytest.approx(KEa, rel=1e-12)
    assert KEa > 0


def test_pic_and_flip_particles_carry_no_affine_energy():
    """PIC and FLIP particles keep C (MLS-MPM's velocity gradient) but P2G carries none of it."""
    sim = Simulation(disk_scene("flip", 0.95), precision="f64")
    sim.substep(0.0)
    assert np.abs(sim.solver.C.to_numpy()).max() > 0
    assert sim.diagnostics()["affine_kinetic_energy"] == 0.0


@ti.kernel
def _sample_both(s: ti.template(), xs: ti.template(), gathered: ti.template(), pic: ti.template()):
    for i in xs:
        gathered[i] = s.sampler.gather(xs[i])
        v, _C, _G, _P, _move = s.sampler.g2p(xs[i], ti.Vector.zero(s.real, s.dim))
        pic[i] = v


@pytest.mark.parametrize("order", [1, 2, 3])
def test_advection_gather_is_pic_g2p_velocity_bit_for_bit(order):
    """The fluid's RK2 advection samples the grid with ``Transfer.gather``, which forms only
    sum_i w_ip v_i (per MAC component) and none of the velocity gradient G2P also builds: at
    random points over the disk's grid it returns PIC's G2P velocity, every bit of it."""
    sim = Simulation(disk_scene("apic", solver="fluid", model="water", order=order), precision="f64",
                     fused=False)
    s = sim.solver
    round_trip(sim, lambda: None)                 # a P2G: the grid holds the spinning disk
    n = 512
    pts = 0.25 + 0.5 * np.random.default_rng(3).random((n, 2))
    xs = ti.Vector.field(2, s.real, n)
    gathered = ti.Vector.field(2, s.real, n)
    pic = ti.Vector.field(2, s.real, n)
    xs.from_numpy(pts)
    _sample_both(s, xs, gathered, pic)
    g, p = gathered.to_numpy(), pic.to_numpy()
    assert np.abs(p).max() > 0.1                  # the points see the disk's velocity
    assert np.array_equal(g.view(np.uint64), p.view(np.uint64))
