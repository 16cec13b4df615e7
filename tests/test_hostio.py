"""FieldPack: many fields to and from the host through one kernel each way, bit for bit."""
import re

import numpy as np
import pytest
import taichi as ti
from taichi.lang import impl

from taichi_apic.hostio import FieldPack

KERNEL_PROFILER = True      # the launch count is read from Taichi's kernel profiler (conftest.py)


def mixed_fields():
    return {"x": ti.Vector.field(3, ti.f32, 7), "C": ti.Matrix.field(2, 3, ti.f64, (4, 5)),
            "m": ti.field(ti.i32, 9), "s": ti.field(ti.f64, ()), "v0": ti.Vector.field(2, ti.f64, ()),
            "u": ti.field(ti.u32, 3), "M0": ti.Matrix.field(2, 2, ti.f32, ())}


def values(rng):
    """Edge values included: extreme ints, the largest double, a subnormal, -0.0, inf and NaN."""
    C = rng.standard_normal((4, 5, 2, 3))
    C[0, 0, 0, :] = (np.finfo(np.float64).max, 5e-324, -0.0)
    x = rng.standard_normal((7, 3)).astype(np.float32)
    x[0] = (np.inf, -np.inf, np.nan)
    return {"x": x, "C": C, "m": np.array([-2 ** 31, 2 ** 31 - 1, 0, 1, -1, 5, 6, 7, 8], np.int32),
            "s": np.array(np.pi), "v0": np.array([1e300, -1e-310]), "u": np.array([0, 2 ** 32 - 1, 7], np.uint32),
            "M0": np.array([[1.5, -2.0], [3.25, np.float32(1e-40)]], np.float32)}


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and \
        np.array_equal(a.reshape(-1).view(np.uint8), b.reshape(-1).view(np.uint8))


def test_to_numpy_gives_taichis_arrays_bit_for_bit():
    fs = mixed_fields()
    want = values(np.random.default_rng(1))
    for k, f in fs.items():
        f.from_numpy(want[k])
    got = FieldPack(fs).to_numpy()
    for k, f in fs.items():
        assert same_bits(got[k], f.to_numpy()), k
        assert same_bits(got[k], want[k].astype(got[k].dtype)), k


def test_from_numpy_sets_every_field_and_a_partial_set_keeps_the_rest():
    fs = mixed_fields()
    pack = FieldPack(fs)
    want = values(np.random.default_rng(2))
    pack.from_numpy(want)
    for k, f in fs.items():
        assert same_bits(f.to_numpy(), want[k].astype(f.to_numpy().dtype)), k
    pack.from_numpy({"s": np.array(-0.5), "m": np.arange(9, dtype=np.int32)})
    assert fs["s"][None] == -0.5 and np.array_equal(fs["m"].to_numpy(), np.arange(9))
    for k in ("x", "C", "v0", "u", "M0"):
        assert same_bits(fs[k].to_numpy(), want[k].astype(fs[k].to_numpy().dtype)), k


def test_read_gives_python_numbers_for_0d_fields():
    fs = {"n": ti.field(ti.i32, ()), "e": ti.field(ti.f64, ()), "P": ti.Vector.field(2, ti.f64, ())}
    pack = FieldPack(fs)
    pack.from_numpy({"n": np.array(-7, np.int32), "e": np.array(0.1), "P": np.array([1.0, -2.0])})
    r = pack.read()
    assert r == {"n": -7, "e": 0.1, "P": [1.0, -2.0]}
    assert type(r["n"]) is int and type(r["e"]) is float


def test_wrong_shape_or_name_is_refused_and_nothing_is_written():
    fs = {"a": ti.field(ti.f32, 4), "b": ti.Vector.field(2, ti.f32, 4)}
    pack = FieldPack(fs)
    pack.from_numpy({"a": np.ones(4, np.float32), "b": np.ones((4, 2), np.float32)})
    with pytest.raises(ValueError, match=r"b: shape \(4,\), the field's is \(4, 2\)"):
        pack.from_numpy({"a": np.zeros(4, np.float32), "b": np.zeros(4, np.float32)})
    with pytest.raises(ValueError, match="no field named c"):
        pack.from_numpy({"c": np.zeros(4)})
    assert np.all(fs["a"].to_numpy() == 1) and np.all(fs["b"].to_numpy() == 1)


def test_a_set_of_fields_moves_in_one_kernel_launch_each_way():
    """Eight fields: one pack launch to the host and one unpack launch back (a partial set adds
    the pack that keeps the fields it leaves out), where Taichi's own copies launch one a field."""
    fs = {f"f{k}": ti.Vector.field(2, ti.f32, 16) for k in range(8)}
    pack = FieldPack(fs)
    arrays = {k: np.full((16, 2), i, np.float32) for i, k in enumerate(fs)}

    def launches(action):
        """The kernels (one name per compiled kernel; its offloaded tasks are one record each)."""
        ti.sync()
        ti.profiler.clear_kernel_profiler_info()
        action()
        ti.sync()
        return {re.sub(r"_kernel_\d+.*$", "", r.name) for r in impl.get_runtime().prog.get_kernel_profiler_records()}

    def kinds(names):
        return sorted(re.sub(r"_c\d+_\d+$", "", n) for n in names)
    assert kinds(launches(lambda: pack.from_numpy(arrays))) == ["_unpack"]
    assert kinds(launches(pack.to_numpy)) == ["_pack"]
    assert kinds(launches(lambda: pack.from_numpy({"f3": arrays["f0"]}))) == ["_pack", "_unpack"]
    assert np.array_equal(fs["f3"].to_numpy(), arrays["f0"]) and np.array_equal(fs["f4"].to_numpy(), arrays["f4"])
    assert len(launches(lambda: [f.to_numpy() for f in fs.values()])) == 8


def test_a_host_written_pack_fills_a_partial_set_from_what_it_wrote_without_a_pack_launch():
    """host_written=True (fields only this pack writes, such as the renderer's constants): a
    partial write keeps the other fields at what the pack last wrote (zero, as allocated, before
    the first write), bit for bit, and launches only the unpack kernel: no read-back."""
    fs = mixed_fields()
    pack = FieldPack(fs, host_written=True)
    want = values(np.random.default_rng(4))
    names = lambda: {re.sub(r"_kernel_\d+.*$", "", r.name).rsplit("_c", 1)[0]   # noqa: E731
                     for r in impl.get_runtime().prog.get_kernel_profiler_records()}
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    pack.from_numpy({"x": want["x"], "s": want["s"]})          # before any full write
    ti.sync()
    assert names() == {"_unpack"}
    assert same_bits(fs["x"].to_numpy(), want["x"]) and fs["s"][None] == want["s"]
    assert not fs["C"].to_numpy().any() and not fs["m"].to_numpy().any()
    pack.from_numpy(want)
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    pack.from_numpy({"m": np.arange(9, dtype=np.int32)})
    ti.sync()
    assert names() == {"_unpack"}
    assert np.array_equal(fs["m"].to_numpy(), np.arange(9))
    for k in ("x", "C", "s", "v0", "u", "M0"):
        assert same_bits(fs[k].to_numpy(), want[k].astype(fs[k].to_numpy().dtype)), k


def test_fields_of_one_shape_share_one_loop_each_way():
    """Taichi compiles each top-level loop of a kernel into a task of its own: eight particle
    fields and two grid fields of another shape pack in two loops, three 0-d fields in one
    serial task, each way, and every value arrives bit for bit."""
    fs = {f"p{k}": ti.Vector.field(2, ti.f32, 16) for k in range(8)}
    fs.update({"g0": ti.field(ti.f64, (3, 5)), "g1": ti.Matrix.field(2, 2, ti.i32, (3, 5)),
               "s0": ti.field(ti.f32, ()), "s1": ti.field(ti.i64, ()), "s2": ti.Vector.field(3, ti.f64, ())})
    pack = FieldPack(fs)
    rng = np.random.default_rng(5)
    want = {}
    for k, f in fs.items():
        dtype = f.to_numpy().dtype
        a = rng.standard_normal(pack.shape(k)) * 1e3
        want[k] = a.astype(dtype) if dtype.kind == "f" else np.round(a).astype(dtype)

    def tasks(action):
        ti.sync()
        ti.profiler.clear_kernel_profiler_info()
        action()
        ti.sync()
        return sorted(re.search(r"_kernel_\d+_(\w+)$", r.name).group(1)
                      for r in impl.get_runtime().prog.get_kernel_profiler_records())
    assert tasks(lambda: pack.from_numpy(want)) == ["range_for", "range_for", "serial"]
    for k, f in fs.items():
        assert same_bits(f.to_numpy(), want[k]), k
    got = {}
    assert tasks(lambda: got.update(pack.to_numpy())) == ["range_for", "range_for", "serial"]
    for k in fs:
        assert same_bits(got[k], want[k]), k


@ti.data_oriented
class _Tally:
    """A reduction that ends by packing its results: the host reads them from the kernel's own
    output array."""

    def __init__(self):
        self.total = ti.field(ti.f64, ())
        self.hist = ti.field(ti.i32, 4)
        self.results = FieldPack({"total": self.total, "hist": self.hist})

    @ti.kernel
    def run(self, x: ti.types.ndarray(dtype=ti.f64, ndim=1), out: ti.types.ndarray(dtype=ti.u32, ndim=1)):
        self.total[None] = 0
        for i in range(4):
            self.hist[i] = 0
        for i in range(x.shape[0]):
            self.total[None] += x[i]
            ti.atomic_add(self.hist[i % 4], 1)
        self.results.write(out)


def test_a_kernel_ending_with_write_hands_its_results_back_in_its_own_launch():
    t = _Tally()
    buf = t.results.buffer()
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    t.run(np.arange(10, dtype=np.float64) * 0.5, buf)
    ti.sync()
    assert {re.sub(r"_c\d+_\d+_kernel_\d+_.*$", "", r.name)
            for r in impl.get_runtime().prog.get_kernel_profiler_records()} == {"run"}
    r = t.results.read(buf)
    assert r == {"total": 22.5, "hist": [3, 3, 2, 2]}
    assert type(r["total"]) is float and all(type(c) is int for c in r["hist"])
