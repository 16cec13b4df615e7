"""Scene numbers that kernels read at run time, so that a new value compiles nothing.

Taichi compiles a Python number used in a kernel into the kernel's IR as a constant, and
its offline cache keys a kernel by its IR: a run that changed only a material's E, the
FLIP fraction or gravity compiled its substep and its diagnostics again (``jelly_3d`` with
another E: 4.2 s to the first frame against 2.6 s for a second run of the same scene), and
a sweep over such a key (``taichi-apic sweep --set materials.jelly.E=...``) paid that for
every value.  A solver instead keeps these numbers in one small f64 field, written when the
solver is set up; its kernels read them from there, so every value of such a key shares the
kernels of the first.

What stays compiled in: whatever changes what a kernel computes (the material model, a
viscosity or gravity component that is zero, Herschel-Bulkley n = 1, PolyPIC's modes,
APIC/FLIP's beta = 0, the FLIP blend's ends alpha = 0 and 1), and sizes (the grid, particle
counts).  A solver adds its slots while it is built and calls ``place()`` once after the last
(a table never placed keeps its numbers compiled in, and ``set`` refuses).  Values reach the kernels as they did as constants: each
is the Python float the model computed (derived values such as ``1 - alpha`` or
``2 mu`` in slots of their own), stored in f64 and rounded to the solver's precision where
it is read: each number a kernel sees is the one it saw compiled in.  Results agree with
compiled-in numbers to round-off, not bit for bit: LLVM folded compiled-in constants into
neighbouring arithmetic (f32 runs differ by about 1e-7 relative after a few frames).

Models built without a table (a test's own kernel) keep their numbers compiled in.
"""
import numpy as np
import taichi as ti


@ti.data_oriented
class Constant:
    """One number of a ``Constants`` table; ``get()`` reads it in a kernel."""

    def __init__(self, table, index):
        self.table, self.index = table, index
        self.offsets = (0,)     # a shared row's slots: row r reads index + offsets[r] (``rows``)

    def __float__(self):
        return self.table.values[self.index]

    def rows(self, others):
        """This slot stands for a row of slots from here on: row 0 is its own, row r the r-th of
        ``others`` (Constants of the same table), read by ``get(r)`` with r known only at run
        time: the materials of one model share one compiled branch (``materials.group``)."""
        if not self.table.runtime or any(o.table is not self.table for o in others):
            raise ValueError("Constant.rows: a row's slots must be read at run time from one table")
        self.offsets = (0,) + tuple(o.index - self.index for o in others)

    @ti.func
    def get(self, row=0):
        """The value in the table's precision (of row ``row`` where the slot has rows)."""
        return self.table.read_row(self.index, self.offsets, row, self.table.real)

    @ti.func
    def get_as(self, dtype: ti.template(), row=0):
        """The value as ``dtype`` (f64 diagnostics read it unrounded)."""
        return self.table.read_row(self.index, self.offsets, row, dtype)


@ti.data_oriented
class Constants:
    """The numbers a solver's kernels read at run time (``runtime=False``: compiled in)."""

    def __init__(self, real, runtime: bool = True, numbers_only: bool = False):
        self.real = real
        self.runtime = bool(runtime) and not numbers_only
        self.numbers_only = bool(numbers_only)   # collects a model's numbers: no fields for it (``renumber``)
        self.values = []
        self.field = None
        self.placed = False         # the values live in ``field`` (else: compiled in)

    def add(self, value) -> Constant:
        """A new slot holding ``value`` (before ``place``)."""
        if self.field is not None:
            raise RuntimeError("Constants.add after place(): the table's size is fixed")
        self.values.append(float(value))
        return Constant(self, len(self.values) - 1)

    def place(self):
        """Allocate the table and write its values (once every slot is added; a table
        that compiles its numbers in, or has none, allocates nothing)."""
        if self.runtime and self.values and self.field is None:
            self.field = ti.field(ti.f64, len(self.values))
            self.placed = True
            self._upload()

    def update(self, values):
        """Slots take new values ({index: value}), which the compiled kernels read from their next
        launch on: the table is written again in one upload (the kernel ``place`` ran).  A table
        that compiles its numbers in refuses: its kernels hold the old values."""
        if not values:
            return
        if not self.placed:
            raise RuntimeError("Constants.update: this table's numbers are compiled into the kernels")
        for i, v in values.items():
            self.values[i] = float(v)
        self._upload()

    def _upload(self):
        self.field.from_numpy(np.array(self.values, dtype=np.float64))

    @ti.func
    def read(self, i: ti.template(), dtype: ti.template()):
        r = dtype(0.0)
        if ti.static(self.placed):
            r = ti.cast(self.field[i], dtype)
        else:
            r = dtype(ti.static(self.values[i]))
        return r

    @ti.func
    def read_row(self, i: ti.template(), offsets: ti.template(), row, dtype: ti.template()):
        """Slot ``i``, or with rows slot i + offsets[row] (row an i32 of the kernel's)."""
        r = dtype(0.0)
        if ti.static(len(offsets) == 1):
            r = self.read(i, dtype)
        else:
            j = i
            for q in ti.static(range(1, len(offsets))):
                if row == q:
                    j = i + offsets[q]
            r = ti.cast(self.field[j], dtype)
        return r


def compiled_part(v: float) -> float:
    """What of a run-time number reaches the compiled code: 0 and 1 themselves (they may choose
    code: a zero gravity component, the FLIP blend's ends), any other value alike (0.5)."""
    v = float(v)
    return v if v in (0.0, 1.0) else 0.5


def compiled_in(real) -> Constants:
    """A table whose numbers are compiled into the kernels (no field)."""
    return Constants(real, runtime=False)


# the material keys whose numbers the kernels read from the table (gravity, the FLIP fraction
# and ASFLIP's beta too, and the time section's numbers are kernel arguments or Python-side)
RUN_TIME_MATERIAL = ("density", "E", "nu", "bulk_modulus", "viscosity", "theta_c", "theta_s", "hardening",
                     "friction_angle", "cohesion", "yield_stress", "flow_index")


def compiled_scene(scene):
    """The scene with its run-time numbers and its time section's numbers set to one value each
    (0 and 1 kept where they choose code): two scenes that differ only there run the same
    kernels (the CLI's compile key, ``Simulation.update``)."""
    from dataclasses import replace

    from taichi_apic.scene.schema import Time

    def zero_or_not(v):         # gravity components and beta choose code only by being zero
        return 0.0 if float(v) == 0.0 else 0.5
    mats = tuple(replace(m, **{k: compiled_part(getattr(m, k)) for k in RUN_TIME_MATERIAL})
                 for m in scene.materials)
    t = scene.transfer
    alpha = compiled_part(t.flip_alpha) if t.scheme in ("flip", "apic_flip") else 0.5   # the others never read it
    tr = replace(t, flip_alpha=alpha, position_beta=zero_or_not(t.position_beta))
    time = Time(dt=None if scene.time.dt is None else 1.0)      # adaptive or fixed may launch other kernels
    return replace(scene, materials=mats, transfer=tr, time=time,
                   gravity=tuple(zero_or_not(g) for g in scene.gravity))
