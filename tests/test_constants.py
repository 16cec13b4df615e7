"""Run-time scene numbers (``constants.py``): a kernel reads each one as the compiled-in
literal would give it, rounded to the solver's precision, in both precisions and both
modes (table read at run time, numbers compiled in); the table's size is fixed once placed."""
import re

import numpy as np
import pytest
import taichi as ti

from taichi_apic.constants import Constants, compiled_in

# numbers with no exact f32 (or f64) form, of several magnitudes and both signs
VALUES = (0.1, 1.0 / 3.0, -9.81, 2.5e-7, 123456789.123, 1.0 - 0.95, 3e4 / (2.0 * 1.3))


@ti.data_oriented
class Reader:
    def __init__(self, table):
        self.table = table
        self.slots = [table.add(v) for v in VALUES]
        self.table.place()
        n = len(VALUES)
        self.as_real = ti.field(table.real, n)
        self.as_f64 = ti.field(ti.f64, n)

    @ti.kernel
    def read(self):
        for i in ti.static(range(len(self.slots))):
            self.as_real[i] = self.slots[i].get()
            self.as_f64[i] = self.slots[i].get_as(ti.f64)


@pytest.mark.parametrize("real", [ti.f32, ti.f64], ids=["f32", "f64"])
@pytest.mark.parametrize("run_time", [True, False], ids=["run_time", "compiled_in"])
def test_a_kernel_reads_each_number_as_its_compiled_in_literal_rounds_it(real, run_time):
    r = Reader(Constants(real) if run_time else compiled_in(real))
    assert r.table.placed == run_time and (r.table.field is not None) == run_time
    r.read()
    np_real = np.float32 if real == ti.f32 else np.float64
    # the literal real(v) is v rounded to nearest in the precision: numpy's cast computes that
    np.testing.assert_array_equal(r.as_real.to_numpy(), np.array(VALUES, dtype=np.float64).astype(np_real))
    np.testing.assert_array_equal(r.as_f64.to_numpy(), np.array(VALUES, dtype=np.float64))
    assert [float(s) for s in r.slots] == list(VALUES)


def test_a_slot_added_after_place_is_refused():
    t = Constants(ti.f32)
    t.add(1.5)
    t.place()
    with pytest.raises(RuntimeError, match="after place"):
        t.add(2.5)


def test_a_table_without_numbers_allocates_no_field():
    t = Constants(ti.f64)
    t.place()
    assert t.field is None and not t.placed


def test_a_new_value_is_read_by_the_compiled_kernel_at_its_next_launch():
    r = Reader(Constants(ti.f64))
    r.read()
    r.slots[1].table.update({r.slots[1].index: 0.7})
    r.read()
    expected = list(VALUES)
    expected[1] = 0.7
    np.testing.assert_array_equal(r.as_f64.to_numpy(), np.array(expected))
    assert float(r.slots[1]) == 0.7
    fixed = Reader(compiled_in(ti.f64))
    with pytest.raises(RuntimeError, match="compiled into the kernels"):
        fixed.slots[0].table.update({fixed.slots[0].index: 0.7})


def test_another_flip_fraction_on_a_built_simulation_equals_a_fresh_build():
    """Simulation.retime takes a new FLIP fraction into the built kernels: the run then equals,
    array for array, a Simulation built for that fraction; a fraction of 1 (pure FLIP, compiled
    in) is refused."""
    import os
    from dataclasses import replace

    from taichi_apic.scene.loader import load_scene
    from taichi_apic.simulation import Simulation
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    base = load_scene(os.path.join(root, "scenes", "jelly_drop_2d.toml"))
    base = replace(base, domain=replace(base.domain, resolution=24))

    def with_alpha(a):
        return replace(base, transfer=replace(base.transfer, scheme="flip", flip_alpha=a))

    def run(sim):
        for _ in range(20):
            sim.substep(1e-3)
        return {k: f.to_numpy() for k, f in sim.solver.state.fields().items()}

    reused = Simulation(with_alpha(0.9))
    first = run(reused)
    reused.retime(with_alpha(0.97))
    reused.reset()
    again = run(reused)
    fresh = run(Simulation(with_alpha(0.97)))
    assert again.keys() == fresh.keys()
    for k in fresh:
        assert np.array_equal(again[k], fresh[k]), k
    assert not np.array_equal(first["v"], again["v"])       # the new fraction took effect
    with pytest.raises(ValueError, match="compiled blend"):
        reused.retime(with_alpha(1.0))


def _state(sim, substeps=20, dt=2e-4):
    for _ in range(substeps):
        sim.substep(dt)
    return {k: f.to_numpy() for k, f in sim.solver.state.fields().items()}


def test_new_materials_and_gravity_on_a_built_simulation_equal_a_fresh_build():
    """Simulation.update takes every solid's E and nu, snow's clamp and hardening, water's bulk
    modulus and gravity into the built kernels (three models: water, jelly, snow): the solver is
    kept, its stable dt follows the new materials, and the run from the seeded state equals, array
    for array, a Simulation built for the new scene; the new numbers took effect."""
    import os
    from dataclasses import replace

    from taichi_apic.scene.loader import load_scene
    from taichi_apic.simulation import Simulation
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    base = load_scene(os.path.join(root, "scenes", "default.toml"))
    base = replace(base, domain=replace(base.domain, resolution=24))

    def stiffer(m):
        if m.model == "water":
            return replace(m, bulk_modulus=0.7 * m.bulk_modulus)
        m = replace(m, E=1.6 * m.E, nu=0.27)
        return replace(m, theta_c=0.03, theta_s=0.006, hardening=6.0) if m.model == "snow" else m
    new = replace(base, materials=tuple(stiffer(m) for m in base.materials),
                  gravity=(0.0, 0.6 * base.gravity[1]))
    assert {m.model for m in new.materials} == {"water", "elastic", "snow"}

    sim = Simulation(base)
    solver = sim.solver
    first = _state(sim)
    sim.update(new)
    sim.reset()
    again = _state(sim)
    fresh = Simulation(new)
    assert sim.solver is solver and sim.scene is new
    assert solver.stable_dt(0.5, 0.5, 1e-2) == fresh.solver.stable_dt(0.5, 0.5, 1e-2)
    fresh_state = _state(fresh)
    for k in fresh_state:
        assert np.array_equal(again[k], fresh_state[k]), k
    assert not np.array_equal(first["v"], again["v"])       # the new numbers took effect


def test_an_update_that_changes_compiled_code_or_the_seeded_masses_is_refused_and_changes_nothing():
    """A gravity component to zero, a viscosity from zero, a density (it seeded the particles'
    masses) and any material change on the fluid solver (which takes its water's numbers only
    when built): ValueError naming the key, the table and the scene as they were."""
    import os
    from dataclasses import replace

    from taichi_apic.scene.loader import apply_overrides, load_scene
    from taichi_apic.simulation import Simulation
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    base = apply_overrides(load_scene(os.path.join(root, "scenes", "default.toml")), grid=24)
    water = base.material_index("water")

    def with_water(**kw):
        return replace(base, materials=tuple(replace(m, **kw) if i == water else m
                                             for i, m in enumerate(base.materials)))
    sim = Simulation(base)
    table = sim.solver.consts.field.to_numpy()
    for bad, what in ((replace(base, gravity=(0.0, 0.0)), "gravity[1]"),
                      (with_water(viscosity=0.5), "materials.water.viscosity"),
                      (with_water(density=900.0), "materials.water.density")):
        with pytest.raises(ValueError, match=re.escape(what) + ":"):
            sim.update(bad)
        assert sim.scene is base and np.array_equal(sim.solver.consts.field.to_numpy(), table)
    fluid = apply_overrides(load_scene(os.path.join(root, "scenes", "dam_break_2d.toml")), grid=16)
    fsim = Simulation(fluid)
    ftable = fsim.solver.consts.field.to_numpy()
    heavier = replace(fluid, materials=tuple(replace(m, density=1.1 * m.density) for m in fluid.materials))
    with pytest.raises(ValueError, match="fluid solver takes its materials' numbers only when built"):
        fsim.update(heavier)
    assert np.array_equal(fsim.solver.consts.field.to_numpy(), ftable)
    fsim.update(replace(fluid, gravity=(0.0, -3.0)))         # gravity it takes
    assert fsim.solver.consts.field.to_numpy()[fsim.solver.g_consts[1].index] == -3.0


def test_update_takes_asflips_beta_and_the_fluids_gravity_and_refuses_what_retime_cannot_honour():
    """ASFLIP's beta is read at run time: another beta reaches the table (beta to 0, compiled
    out, is refused).  The fluid takes gravity, and its stable dt follows it (the free-fall bound
    sqrt(5 dx |g|)).  The projection's kind and tolerance are retimed; its iteration caps and
    volume correction are built into the solver and refused.  The solver's own gravity check
    refuses a component to zero even when called without ``Simulation.update``."""
    import math
    import os
    from dataclasses import replace

    from taichi_apic.scene.loader import apply_overrides, load_scene
    from taichi_apic.simulation import Simulation
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    disk = apply_overrides(load_scene(os.path.join(root, "scenes", "rotating_disk_2d.toml")), grid=16,
                           transfer="apic_flip", flip_alpha=0.9, position_beta=0.3)
    sim = Simulation(disk)
    t = sim.solver.transfer
    sim.update(apply_overrides(disk, position_beta=0.6))
    assert sim.solver.consts.field.to_numpy()[t.beta_c.index] == 0.6 and t.beta == 0.6
    with pytest.raises(ValueError, match="position_beta"):
        sim.update(apply_overrides(disk, position_beta=0.0))
    assert sim.solver.consts.field.to_numpy()[t.beta_c.index] == 0.6

    tank = apply_overrides(load_scene(os.path.join(root, "scenes", "dam_break_2d.toml")), grid=16)
    fsim = Simulation(tank)
    s = fsim.solver
    dt0 = s.stable_dt(0.5, 0.5, 1.0)
    assert dt0 == pytest.approx(0.5 * s.dx / math.sqrt(5 * s.dx * 9.81), rel=1e-12)   # at rest
    fsim.update(replace(tank, gravity=(0.0, -2.0)))
    assert s.stable_dt(0.5, 0.5, 1.0) == pytest.approx(0.5 * s.dx / math.sqrt(5 * s.dx * 2.0), rel=1e-12)
    fsim.update(replace(tank, gravity=(0.0, -2.0), pressure=replace(tank.pressure, tol=1e-6)))
    assert s.pressure.tol == 1e-6
    for p, what in ((replace(tank.pressure, max_iters=7), "pressure.max_iters:"),
                    (replace(tank.pressure, volume_correction=0.0), "pressure.volume_correction:")):
        with pytest.raises(ValueError, match=re.escape(what)):
            fsim.update(replace(tank, gravity=(0.0, -2.0), pressure=p))
    with pytest.raises(ValueError, match="gravity:"):
        s.renumber(fsim._plan(replace(tank, gravity=(0.0, 0.0))))
    assert s.gravity == (0.0, -2.0)
