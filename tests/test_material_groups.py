"""Materials of one model share one compiled branch (``materials/group.py``): each particle
reads its own material's numbers and counts its own material's events, and the branch is
shared only where the code is alike."""
import numpy as np
import pytest

from taichi_apic.scene import schema as S
from taichi_apic.scene.schema import Material
from tests.util import ModelProbe

N = 48

# each model twice, with other numbers of the same compiled code
PAIRS = {
    "elastic": (Material(name="a", model="elastic", E=1e4, nu=0.3),
                Material(name="b", model="elastic", E=7e4, nu=0.4)),
    "snow": (Material(name="a", model="snow", E=1.4e5, nu=0.2, density=400.0),
             Material(name="b", model="snow", E=3e5, nu=0.25, density=300.0, theta_c=0.05, theta_s=0.01,
                      hardening=7.0)),
    "water": (Material(name="a", model="water", bulk_modulus=2e4, viscosity=0.5),
              Material(name="b", model="water", bulk_modulus=5e4, viscosity=2.0)),
    "sand": (Material(name="a", model="sand", E=3.5e5, nu=0.3, density=1600.0, friction_angle=30.0),
             Material(name="b", model="sand", E=2e5, nu=0.25, density=1500.0, friction_angle=40.0, cohesion=0.01)),
    "viscoplastic": (Material(name="a", model="viscoplastic", E=1e5, nu=0.3, yield_stress=50.0,
                              viscosity=5.0, flow_index=0.5),
                     Material(name="b", model="viscoplastic", E=2e5, nu=0.35, yield_stress=20.0,
                              viscosity=9.0, flow_index=0.7)),
}


def GroupProbe(specs, dim, runtime=True):
    """N particles of ``specs``' materials through the kernels' branch over their groups, the
    numbers read from a table (``runtime``) as a solver reads them."""
    return ModelProbe(specs, dim, N, runtime=runtime)


def strained(dim, rng):
    """Deformation gradients well away from the identity (every return mapping acts) and velocity
    gradients (viscous water reads them)."""
    F = np.eye(dim) + 0.25 * rng.normal(size=(N, dim, dim))
    F[np.linalg.det(F) <= 0.2] = 0.8 * np.eye(dim)
    return F, rng.normal(size=(N, dim, dim))


@pytest.mark.parametrize("model", sorted(PAIRS))
def test_a_shared_branch_reads_each_particles_own_material(model):
    """Two materials of one model, their particles interleaved: one group, and every particle's
    stress, energy and return mapping equal, bit for bit in f64, those of its material evaluated
    alone (its own single-material probe), and the two materials' results differ."""
    dim = 3 if model in ("elastic", "sand") else 2
    a, b = PAIRS[model]
    both = GroupProbe([a, b], dim)
    assert [g.ids for g in both.groups] == [(0, 1)]
    rng = np.random.default_rng(3)
    F, C = strained(dim, rng)
    mat = np.arange(N) % 2
    got = both.eval(F, C=C, mat=mat)
    alone = [GroupProbe([spec], dim).eval(F, C=C) for spec in (a, b)]
    for k in (0, 1):
        for g, w in zip(got, alone[k]):
            assert np.array_equal(g[mat == k], w[mat == k])
    assert not np.allclose(alone[0][0], alone[1][0], rtol=1e-6)


@pytest.mark.parametrize("model", ["snow", "sand", "viscoplastic"])
def test_a_shared_return_mapping_counts_into_each_materials_own_counters(model):
    """Inverted elements (det F < 0), 16 of material b's particles and 7 of a's: each material's
    first counter holds its own count (the run guard names the material from these)."""
    a, b = PAIRS[model]
    pr = GroupProbe([a, b], 2)
    mat = (np.arange(N) % 3 == 0).astype(int)          # a third of the particles are b's
    inverted = (mat == 1) | ((mat == 0) & (np.arange(N) % 5 == 1))
    assert (int(inverted[mat == 0].sum()), int(inverted[mat == 1].sum())) == (7, 16)
    F = np.broadcast_to(np.eye(2), (N, 2, 2)).copy()
    F[inverted] = np.diag([1.0, -0.5])
    for m in pr.models.values():
        m.events.fill(0)
    pr.eval(F, mat=mat)
    for k in (0, 1):
        ev = pr.models[k].events.to_numpy()
        assert ev[0] == int(inverted[mat == k].sum()) and not ev[1:].any(), (k, ev)


def test_only_alike_code_shares_a_branch():
    """A zero viscosity (no viscous term), another model, another volume correction or n = 1 is
    other code: its own group; a table compiled in groups nothing (its numbers are the code)."""
    w0 = Material(name="w0", model="water", bulk_modulus=2e4)
    w1, w2 = PAIRS["water"]
    s1 = PAIRS["sand"][0]
    s2 = Material(name="s2", model="sand", E=3.5e5, nu=0.3, friction_angle=30.0, volume_correction=False)
    p1 = PAIRS["viscoplastic"][0]
    p2 = Material(name="p2", model="viscoplastic", E=1e5, nu=0.3, yield_stress=50.0, viscosity=5.0)
    pr = GroupProbe([w1, w0, s1, w2, s2, p1, p2], 2)
    assert [g.ids for g in pr.groups] == [(0, 3), (1,), (2,), (4,), (5,), (6,)]
    assert [g.ids for g in GroupProbe([w1, w2], 2, runtime=False).groups] == [(0,), (1,)]


def test_two_jellies_in_one_branch_move_as_each_alone():
    """An MPM scene with two elastic blocks of different stiffness, far enough apart that no
    grid node ever holds both: the blocks share one branch, and each moves as in a scene of its
    own, to round-off in f64 (fixed dt, so the stiffer block does not set the softer one's)."""
    from taichi_apic.seeding import Seeded
    from taichi_apic.simulation import Simulation
    soft = S.Material(name="soft", model="elastic", density=1000.0, E=2e4, nu=0.3)
    stiff = S.Material(name="stiff", model="elastic", density=800.0, E=9e4, nu=0.4)
    bodies = (S.Body(shape="box", material="soft", min=(0.15, 0.3), max=(0.35, 0.5), ppc=4,
                     velocity=(0.0, -0.5), angular_velocity=(3.0,)),
              S.Body(shape="box", material="stiff", min=(0.6, 0.55), max=(0.8, 0.75), ppc=4,
                     velocity=(0.3, -0.2), angular_velocity=(-2.0,)))

    def run(mats, bods, seeded=None):
        sc = S.Scene(name="jellies", solver="mpm", dim=2, gravity=(0.0, -9.81), materials=mats,
                     bodies=bods, domain=S.Domain(size=(1.0, 1.0), resolution=48, boundary="slip"),
                     time=S.Time(dt=2e-4))
        sim = Simulation(sc, precision="f64", seeded=seeded)
        for _ in range(40):
            sim.substep(2e-4)
        live = sim.n_particles
        return sim, sim.solver.x.to_numpy()[:live], sim.solver.F.to_numpy()[:live], \
            sim.solver.material.to_numpy()[:live]

    both, x, F, mat = run((soft, stiff), bodies)
    assert [g.ids for g in both.solver.groups] == [(0, 1)]
    s = both.seeded
    for k, m in enumerate((soft, stiff)):
        on = s.material == k            # the two-block scene's particles of this block, alone
        alone = Seeded(s.x[on], s.v[on], np.zeros(on.sum(), s.material.dtype), s.mass[on], s.volume[on])
        _s, xa, Fa, _m = run((m,), (bodies[k],), alone)
        order, order_a = np.lexsort(x[mat == k].T), np.lexsort(xa.T)
        np.testing.assert_allclose(x[mat == k][order], xa[order_a], rtol=0, atol=1e-13)
        np.testing.assert_allclose(F[mat == k][order], Fa[order_a], rtol=0, atol=1e-12)
        assert np.abs(Fa - np.eye(2)).max() > 1e-3          # the blocks did deform
