"""PolyPIC (Fu, Guo, Gast, Jiang, Teran 2017) and the APIC/FLIP hybrid (AFLIP / ASFLIP of
Fei, Guo, Wu, Huang, Gao 2021) in the shared transfer module, on both grids.

What the papers' authors check first: PolyPIC reproduces every velocity field its modes
span after a dt = 0 round trip and conserves momentum and angular momentum like APIC
(the modes past APIC's are orthogonal to 1 and x - x_p under the weights); it keeps more
kinetic energy per round trip the more modes it keeps.  AFLIP with its blend at zero is
APIC, and it conserves linear momentum to round-off (the FLIP increment has zero total
momentum because APIC's P2G conserves it).
"""
from dataclasses import replace

import numpy as np
import pytest

from taichi_apic.simulation import Simulation
from taichi_apic.studies.round_trips import energy_kept_per_trip, round_trip, taylor_green_block, trip_stages
from taichi_apic.transfers import poly_modes
from tests.util import disk_scene


def node_positions(sim, g):
    """Sample positions (metres) of every sample of channel group ``g``: (I + offset) dx."""
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij"), -1).astype(float)
    return (idx + np.asarray(g.offset)) * sim.solver.dx


def set_grid(sim, f):
    """Grid velocity = f(x) on every sample of every channel."""
    for g in sim.solver.layout.groups:
        vals = f(node_positions(sim, g))
        if g.vector:
            g.v.from_numpy(vals)
        else:
            g.v.from_numpy(np.ascontiguousarray(vals[..., g.components[0]]))


def bspline_1d(X, order):
    """First node and the 1-D B-spline weights of quadratic / cubic interpolation (NumPy)."""
    shift = {2: 0.5, 3: 1.0}[order]
    base = np.floor(X - shift)
    t = X - base
    if order == 2:
        w = [0.5 * (1.5 - t) ** 2, 0.75 - (t - 1) ** 2, 0.5 * (t - 0.5) ** 2]
    else:
        a, b = 2 - t, t - 1
        w = [a ** 3 / 6, 0.5 * b ** 3 - b ** 2 + 2 / 3, 0.5 * a ** 3 - a ** 2 + 2 / 3, b ** 3 / 6]
    return base, np.stack(w, -1)


def stencil_average(sim, f, xp):
    """sum_i w_ip f_a(x_ai) per component a, over each channel's own samples: the velocity a
    PIC gather of the grid field f gives (PolyPIC's and APIC's v_p, the constant mode)."""
    s = sim.solver
    dx, order = s.dx, s.stencil.order
    out = np.zeros_like(xp)
    for g in s.layout.groups:
        X = xp / dx - np.asarray(g.offset)
        base, w = zip(*[bspline_1d(X[:, d], order) for d in range(2)])
        for i in range(order + 1):
            for j in range(order + 1):
                node = (np.stack([base[0] + i, base[1] + j], 1) + np.asarray(g.offset)) * dx
                wij = (w[0][:, i] * w[1][:, j])[:, None]
                for a in g.components:
                    out[:, a] += wij[:, 0] * f(node)[:, a]
    return out


def round_trip_error(sim, f):
    """dt = 0: G2P from the grid field f, then P2G and the grid update.  Returns the largest
    error of the particles' velocities against the stencil average of f (an independent NumPy
    gather), and of the grid's velocities against f at every sample that received mass (no
    forces: the grid update only divides by mass).  The grid error is the claim: P2G of the
    particles' polynomial fields returns f wherever the modes span it."""
    stages = trip_stages(sim)
    set_grid(sim, f)
    stages[-1][1](0.0, 0.0)                          # g2p
    s = sim.solver
    xp = s.x.to_numpy()
    err_p = np.abs(s.v.to_numpy() - stencil_average(sim, f, xp)).max()
    masses = []
    for name, call in stages[:-1]:                  # P2G (after marking cells) and the grid update
        call(0.0, 0.0)
        if name == "p2g":
            masses = [g.m.to_numpy() for g in s.layout.groups]
    err_g = 0.0
    for g, m in zip(s.layout.groups, masses):
        want = f(node_positions(sim, g))
        got = g.v.to_numpy()
        if not g.vector:
            want = want[..., g.components[0]]
        has = m > 0
        err_g = max(err_g, np.abs(got[has] - want[has]).max())
    return err_p, err_g


def field(degrees):
    """A velocity field whose components are polynomials with the given per-axis degrees
    (x^i y^j terms with i <= dx, j <= dy), with unequal coefficients per component."""
    dxd, dyd = degrees

    def f(x):
        X, Y = x[..., 0] - 0.5, x[..., 1] - 0.5
        u = np.zeros(X.shape)
        w = np.zeros(X.shape)
        for i in range(dxd + 1):
            for j in range(dyd + 1):
                u += (1.0 + i + 2 * j) * X ** i * Y ** j
                w += (0.5 - i + j) * X ** i * Y ** j
        return np.stack([u, w], -1)
    return f


def sim_for(solver, scheme, order, modes=None, alpha=0.95):
    sc = disk_scene(scheme, alpha, solver=solver, model="water" if solver == "fluid" else "elastic", order=order)
    sc = replace(sc, transfer=replace(sc.transfer, modes=modes))
    return Simulation(sc, precision="f64", fused=False)


# (solver, order, modes, per-axis degrees of a field the modes span, one they do not)
SPAN_CASES = [("mpm", 2, 9, (2, 2), None),          # the full quadratic set: every field on the stencil
              ("mpm", 2, 4, (1, 1), (2, 0)),        # 1, x, y, xy: bilinear, not x^2
              ("fluid", 2, 6, (2, 0), (2, 1)),      # + G2(x), G2(y): x^2, not x^2 y
              ("fluid", 3, 16, (3, 3), None),       # the full cubic set on the MAC grid
              ("mpm", 3, 10, (3, 0), (2, 2))]       # cubic weights, modes to total degree 3


@pytest.mark.parametrize("solver,order,modes,spanned,outside", SPAN_CASES,
                         ids=[f"{a}-order{b}-{c}modes" for a, b, c, _, _ in SPAN_CASES])
def test_polypic_round_trip_reproduces_the_fields_its_modes_span(solver, order, modes, spanned, outside):
    """A field in the span of the particle's modes (a polynomial in x - x_p of those per-axis
    degrees, since x = x_p + z) comes back exactly from G2P and, after P2G, exactly on the
    grid: the projection onto an orthogonal basis that contains the field is the field, and
    then m_i v_i = sum_p w_ip m_p f(x_i) = m_i f(x_i).  f64 round-off here is ~1e-15 on
    O(1) values; a field outside the span is missed by 1e-7 or more (the disk sits within 0.34 of the
    expansion point, so high powers are small), which shows the test sees
    a missing mode (and that APIC, 3 modes, misses the bilinear field)."""
    sim = sim_for(solver, "polypic", order, modes)
    assert sim.solver.state.P.m == modes - 3            # the modes past APIC's 1 + dim
    err_p, err_g = round_trip_error(sim, field(spanned))
    assert err_p < 1e-12 and err_g < 1e-12, (err_p, err_g)
    if outside is not None:
        err_p, err_g = round_trip_error(sim, field(outside))
        assert err_p < 1e-12 and err_g > 1e-7, (err_p, err_g)
    apic = sim_for(solver, "apic", order)
    err_p, err_g = round_trip_error(apic, field((1, 1)))
    assert err_p < 1e-12 and err_g > 1e-7, (err_p, err_g)


def test_mode_order_is_the_papers():
    """Fu et al. 2017 list the 2D quadratic modes as 1, x, y, xy, G2(x), G2(y), G2(x) y,
    x G2(y), G2(x) G2(y); past APIC's three that is this list of per-axis degrees."""
    assert poly_modes(2, 2) == [(1, 1), (2, 0), (0, 2), (2, 1), (1, 2), (2, 2)]
    assert len(poly_modes(3, 3)) == 64 - 4 and len(poly_modes(2, 3)) == 27 - 4


@pytest.mark.parametrize("solver,order", [("mpm", 2), ("fluid", 3)])
def test_polypic_keeps_more_energy_per_round_trip_than_apic_on_taylor_green(solver, order):
    """Energy kept per dt = 0 round trip on the Taylor-Green mode at 8 and 16 cells per period
    (measured, MPM quadratic / MAC cubic):

        8 cells:   PIC 0.587 / 0.510, APIC 0.9375 / 0.8955, PolyPIC 4 modes 0.970 / 0.944,
                   6 modes 0.9958 / 0.9884, full set 1 - 1e-15
        16 cells:  PIC 0.869 / 0.832, APIC 0.9953 / 0.9915, PolyPIC 4 modes 0.9979 / 0.9960,
                   6 modes 0.99992 / 0.99976, full set 1 - 1e-15

    Fu et al. 2017 claim dissipation falls as modes are added and that the full set loses
    nothing in a grid-particle-grid cycle: each particle then reproduces the grid values on
    its whole stencil, so P2G returns the grid it read (the test above), and the energy is
    kept to round-off.  APIC is the 3-mode truncation and sits below every PolyPIC."""
    full = (order + 1) ** 2
    sims = {name: taylor_green_block(solver, scheme, order, modes)
            for name, scheme, modes in (("pic", "pic", None), ("apic", "apic", None), ("poly4", "polypic", 4),
                                        ("poly6", "polypic", 6), ("full", "polypic", full))}
    for cells in (8, 16):
        kept = {name: energy_kept_per_trip(sim, cells) for name, sim in sims.items()}
        assert kept["pic"] < kept["apic"] < kept["poly4"] < kept["poly6"] < kept["full"], kept
        assert abs(kept["full"] - 1.0) < 1e-12, kept
        assert kept["apic"] < 1.0 - 1e-3 if cells == 8 else kept["apic"] < 1.0 - 1e-4


@pytest.mark.parametrize("solver,order", [("mpm", 2), ("mpm", 3), ("fluid", 2), ("fluid", 3)])
def test_polypic_conserves_angular_momentum_and_mass(solver, order):
    """The modes past APIC's are orthogonal to 1 and x - x_p under the weights, so they put no
    momentum and no angular momentum on the grid: PolyPIC conserves L (with APIC's spin term)
    exactly, as APIC does (Fu et al. 2017); in f64, 50 round trips of the spinning disk hold it
    to 1e-12 relative (measured ~3e-15).  Mass is a partition of unity, to round-off."""
    sim = sim_for(solver, "polypic", order)
    s = sim.solver
    r0 = sim.diagnostics()
    grid_mass = []
    for _ in range(50):
        round_trip(sim, lambda: grid_mass.append([g.m.to_numpy().sum() for g in s.layout.groups]))
    r = sim.diagnostics()
    assert abs(r["angular_momentum"] / r0["angular_momentum"] - 1) < 1e-12
    assert np.max(np.abs(np.array(grid_mass) / r0["mass"] - 1)) < 1e-12
    assert abs(r["momentum_x"]) < 1e-12 * s.n and abs(r["momentum_y"]) < 1e-12 * s.n
    assert np.abs(s.state.P.to_numpy()).max() > 0        # the modes carry something


def fields_of(sim):
    s = sim.solver
    return {k: f.to_numpy() for k, f in s.state.fields().items()}


@pytest.mark.parametrize("solver", ["mpm", "fluid"])
def test_apic_flip_with_zero_blend_is_apic_bit_for_bit(solver):
    """alpha = 0, beta = 0: v_p = v_PIC^{n+1} + 0 (v_p - v_PIC^n) and x moves with v_PIC, which
    is APIC's update; with forces (gravity, walls, stress or projection) every MPM particle
    array is identical after 30 steps.  On the MAC grid the FLIP family's RK2 advection gathers
    the grid velocity again (APIC reuses its G2P velocity), the same sums compiled in another
    kernel, so positions differ by round-off (1.1e-16 after the second step) and every array
    then agrees to 1e-13."""
    runs = {}
    for scheme in ("apic", "apic_flip"):
        sc = disk_scene(scheme, 0.0, solver=solver, model="water" if solver == "fluid" else "elastic")
        sc = replace(sc, gravity=(0.0, -9.81))
        sim = Simulation(sc, precision="f64")
        for _ in range(30):
            sim.substep(2e-3)
        runs[scheme] = fields_of(sim)
    assert runs["apic"].keys() == runs["apic_flip"].keys()
    for k in runs["apic"]:
        if solver == "fluid":
            assert np.abs(runs["apic"][k] - runs["apic_flip"][k]).max() < 1e-13, k
        else:
            assert np.array_equal(runs["apic"][k], runs["apic_flip"][k]), k


def moving_disk(scheme, alpha, beta=0.0):
    sc = disk_scene(scheme, alpha)
    b = replace(sc.bodies[0], velocity=(0.3, -0.2))
    return replace(sc, bodies=(b,), transfer=replace(sc.transfer, position_beta=beta))


@pytest.mark.parametrize("alpha,beta", [(0.95, 0.0), (1.0, 0.0), (0.95, 0.5)])
def test_apic_flip_conserves_linear_momentum(alpha, beta):
    """A spinning, translating elastic disk, free of walls and gravity: the grid update
    conserves momentum (MLS-MPM's internal forces sum to zero), APIC's P2G conserves it, and
    the FLIP increment alpha (v_p^n - v_PIC^n) sums to zero over particles, because
    sum_p m_p v_PIC^n = sum_i m_i v_i^n = sum_p m_p v_p^n.  150 steps hold the momentum to
    1e-13 relative (round-off); ASFLIP's position correction moves particles, not momentum."""
    sim = Simulation(moving_disk("apic_flip", alpha, beta), precision="f64")
    r0 = sim.diagnostics()
    p0 = np.array([r0["momentum_x"], r0["momentum_y"]])
    for _ in range(150):
        sim.substep(2e-3)
    r = sim.diagnostics()
    p = np.array([r["momentum_x"], r["momentum_y"]])
    assert np.abs(p - p0).max() < 1e-13 * np.abs(p0).max(), (p - p0)


def test_apic_flip_keeps_angular_momentum_and_energy_on_the_rotating_disk():
    """The rotating elastic disk (no gravity, no walls), 300 steps of 2 ms.  APIC conserves L
    to round-off.  The APIC/FLIP increment changes L by alpha sum_p (x_p x m_p (v_p^n -
    v_PIC^n)), which is the difference between the spin of the particles' C_p and that of the
    grid they scattered, small for a smooth rotation: measured +0.37 % (alpha = 0.95) and
    +0.39 % (alpha = 1) while FLIP 0.95 loses 6.1 % and PIC 69 %.  Energy (kinetic, affine and
    elastic): APIC 0.9962, APIC/FLIP 0.95 1.0035, FLIP 0.95 0.883, pure FLIP 0.9991.  Fei et
    al. 2021 present AFLIP as keeping APIC's stability with FLIP's low dissipation; here it is
    the only scheme that keeps both L and energy within 0.5 %."""
    out = {}
    for name, scheme, alpha in (("apic", "apic", 0.0), ("aflip", "apic_flip", 0.95), ("flip", "flip", 0.95)):
        sim = Simulation(disk_scene(scheme, alpha), precision="f64")
        r0 = sim.diagnostics()
        for _ in range(300):
            sim.substep(2e-3)
        r = sim.diagnostics()
        e = lambda q: q["kinetic_energy"] + q["affine_kinetic_energy"] + q["elastic_energy"]  # noqa: E731
        out[name] = (r["angular_momentum"] / r0["angular_momentum"], e(r) / e(r0))
    assert abs(out["apic"][0] - 1) < 1e-12
    assert abs(out["aflip"][0] - 1) < 5e-3 and abs(out["aflip"][1] - 1) < 5e-3, out
    assert out["flip"][0] < 0.96 and out["flip"][1] < 0.95, out
    assert abs(out["aflip"][1] - 1) < abs(out["apic"][1] - 1) + 1e-3


@pytest.mark.parametrize("solver,transfer,key,allowed", [
    ("fluid", {"scheme": "polypic", "order": 1}, "transfer.order", "order = 2 or 3 with polypic"),
    ("fluid", {"scheme": "polypic", "modes": 10}, "transfer.modes", "4 <= modes <= 9"),
    ("mpm", {"scheme": "polypic", "modes": 6}, "transfer.modes", "modes <= 4 with solver = \"mpm\""),
    ("fluid", {"scheme": "apic_flip", "position_beta": 0.5}, "transfer.position_beta", "solver = \"mpm\""),
])
def test_loader_says_where_a_scheme_is_not_defined(solver, transfer, key, allowed):
    """One line naming the key and what is allowed: PolyPIC needs quadratic or cubic weights
    (its modes are orthogonal under them), MPM takes the multilinear modes only, ASFLIP's
    position update is defined for MPM."""
    from tests.test_scene import error_of
    msg = error_of(water_scene(solver, **transfer))
    assert key in msg and allowed in msg, msg


def test_transfer_names_on_the_command_line():
    """``--transfer`` takes the names compare and the studies use; the plan describes them."""
    from taichi_apic import effects
    from taichi_apic.scene.loader import SceneError, apply_overrides, scene_from_dict
    from tests.test_scene import small_2d
    base = scene_from_dict(small_2d(), source="x.toml")
    sc = apply_overrides(base, transfer="polypic4")
    assert (sc.transfer.scheme, sc.transfer.modes) == ("polypic", 4)
    sc = apply_overrides(base, transfer="apic_flip0.9", position_beta=0.25)
    assert (sc.transfer.scheme, sc.transfer.flip_alpha, sc.transfer.position_beta) == ("apic_flip", 0.9, 0.25)
    assert effects.plan(sc).transfer_label() == "APIC/FLIP (alpha = 0.9, beta = 0.25)"
    assert effects.plan(apply_overrides(base, transfer="polypic")).transfer_label() == \
        "PolyPIC (4 modes per component)"                       # MPM's default: 1, x, y, xy
    for bad in ("polypic99", "polypic3", "apic_flip2", "polyp"):
        with pytest.raises(SceneError) as e:
            apply_overrides(base, transfer=bad)
        assert "--transfer" in str(e.value) or "transfer.modes: 3" in str(e.value)
    assert effects.parse_transfer("polypic6") == ("polypic", 6)
    assert effects.transfer_token("apic_flip", 0.95) == "apic_flip0.95"
    assert effects.transfer_label("apic_flip0.95") == "APIC/FLIP 0.95"


def test_polypic_refuses_mpm_water_in_one_line():
    """MPM water's stress is a pressure from tr C and it has no shear stiffness, so PolyPIC's
    higher modes are undamped zero-energy modes there (measured: the 10 s MPM slosh blew up at
    frame 17 with the multilinear modes); the loader refuses the pair, from the file and from
    --transfer, naming the body, and still takes PolyPIC for MPM solids and for the fluid."""
    from tests.test_scene import error_of
    from taichi_apic.scene.loader import SceneError, apply_overrides, scene_from_dict
    msg = error_of(water_scene("mpm", scheme="polypic"))
    assert "bodies[0].material" in msg and "solver = \"fluid\" for PolyPIC water" in msg, msg
    water = scene_from_dict(water_scene("mpm", scheme="apic"), source="x.toml")
    with pytest.raises(SceneError) as e:
        apply_overrides(water, transfer="polypic")
    assert "bodies[0].material" in str(e.value)
    assert scene_from_dict(water_scene("fluid", scheme="polypic"), source="x.toml").transfer.scheme == "polypic"
    from tests.test_scene import small_2d
    d = small_2d()
    d["transfer"] = {"scheme": "polypic"}
    assert scene_from_dict(d, source="x.toml").transfer.scheme == "polypic"


# last in the module: it needs a profiled Taichi program, and switching to one drops the
# module's cached simulations (conftest.py)
@pytest.mark.kernel_profiler
def test_only_the_chosen_scheme_is_compiled():
    """PolyPIC carries its mode coefficients and no FLIP old-velocity grid; APIC/FLIP carries
    the old-velocity grid (MPM: its force-free momentum and dv; MAC: u_old per face) and no
    modes; APIC neither.  The stage kernels launched are the same three (MPM) in each."""
    from tests.test_pipeline import launched_kernels
    built = {}
    for scheme in ("apic", "polypic", "apic_flip"):
        mpm = sim_for("mpm", scheme, 2)
        fluid = sim_for("fluid", scheme, 2)
        g = mpm.solver.grid
        built[scheme] = (mpm.solver.state.P is not None, g.mv_old is not None, g.dv is not None,
                         fluid.solver.state.P is not None,
                         all(c.v_old is not None for c in fluid.solver.layout.groups))
        assert {"p2g", "grid_update", "g2p"} <= launched_kernels(mpm)
        assert "P" in mpm.solver.state.fields() if scheme == "polypic" else "P" not in mpm.solver.state.fields()
    assert built["apic"] == (False, False, False, False, False)
    assert built["polypic"] == (True, False, False, True, False)
    assert built["apic_flip"] == (False, True, True, False, True)


# ---------------------------------------------------------------------------------- the loader
def water_scene(solver, **transfer):
    from tests.test_scene import small_2d
    d = small_2d()
    d["solver"] = solver
    d["materials"] = {"water": {"model": "water"}}
    d["bodies"][0]["material"] = "water"
    d["transfer"] = transfer
    return d
