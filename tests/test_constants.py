"""Run-time scene numbers (``constants.py``): a kernel reads each one as the compiled-in
literal would give it, rounded to the solver's precision, in both precisions and both
modes (table read at run time, numbers compiled in); the table's size is fixed once placed."""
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
    r.slots[1].set(0.7)
    r.read()
    expected = list(VALUES)
    expected[1] = 0.7
    np.testing.assert_array_equal(r.as_f64.to_numpy(), np.array(expected))
    assert float(r.slots[1]) == 0.7
    fixed = Reader(compiled_in(ti.f64))
    with pytest.raises(RuntimeError, match="compiled into the kernels"):
        fixed.slots[0].set(0.7)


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
