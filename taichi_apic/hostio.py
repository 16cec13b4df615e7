"""Many fields to and from the host in one kernel launch each way.

Taichi's ``field.to_numpy()``, ``from_numpy()``, ``fill()`` and Python-scope ``f[None]``
each compile a kernel of their own per field (``tensor_to_ext_arr``, ``snode_reader``, ...):
a small 2D scene's run used to compile 70 of them beside its 30 simulation kernels, 40 to
100 ms each on a cold start and 5 to 30 ms each when loaded from the cache.  A ``FieldPack``
moves a fixed set of fields through one flat buffer of 32-bit words instead: one ``pack``
kernel writes every field's bits into it, one ``unpack`` kernel reads them back, so the
whole set costs two kernels (compiled once per process, like any other).

Fields of one shape share one loop: Taichi compiles each top-level loop of a kernel into a
task of its own (about 17 ms each on a cold start, beside some 30 ms a kernel), so a set of
eight particle fields packs in one task, not eight.

Values travel bit for bit (``ti.bit_cast``; 64-bit values as two words, low word first, so
the buffer views as float64 on a little-endian host).  The NumPy arrays have the shapes
``to_numpy`` gives: the field's shape, then (n,) for a vector field, (n, m) for a matrix.
A set larger than 2^31 words (8 GiB) goes field by field through Taichi's own copies.
"""
from typing import Dict

import numpy as np
import taichi as ti

_NUMPY = {ti.f32: np.float32, ti.i32: np.int32, ti.u32: np.uint32,
          ti.f64: np.float64, ti.i64: np.int64, ti.u64: np.uint64}
_WORDS_MAX = 2 ** 31 - 1


class _Slot:
    """Where one field's values lie in the buffer."""

    def __init__(self, name, field, offset):
        self.name, self.field = name, field
        self.shape = tuple(field.shape)
        if isinstance(field, ti.MatrixField):
            self.comps = (field.n,) if field.ndim == 1 else (field.n, field.m)
        else:
            self.comps = ()
        if field.dtype not in _NUMPY:
            raise TypeError(f"field {name!r}: dtype {field.dtype} is not one of {sorted(map(str, _NUMPY))}")
        self.dtype = field.dtype
        self.np_dtype = _NUMPY[field.dtype]
        self.wide = np.dtype(self.np_dtype).itemsize == 8        # two words a value
        self.per_value = 2 if self.wide else 1
        self.values_per_element = int(np.prod(self.comps, dtype=np.int64))
        self.per_element = self.values_per_element * self.per_value
        self.elements = int(np.prod(self.shape, dtype=np.int64))
        self.offset = int(offset)
        self.words = self.elements * self.per_element
        # row-major strides of the element index, for the linear element number
        self.strides = tuple(int(np.prod(self.shape[d + 1:], dtype=np.int64)) for d in range(len(self.shape)))

    def view(self, buf: np.ndarray) -> np.ndarray:
        part = buf[self.offset:self.offset + self.words].view(self.np_dtype)
        return part.reshape(self.shape + self.comps)


class _Group:
    """The fields of one shape: one loop over their common index space."""

    def __init__(self, shape, slots):
        self.shape, self.slots = shape, tuple(slots)
        self.strides = slots[0].strides


@ti.data_oriented
class FieldPack:
    """A fixed set of fields (name -> Taichi field) read and written together.

    ``to_numpy()`` gives {name: array}, ``from_numpy(arrays)`` sets every field from
    arrays of the same shapes (a name left out keeps its field; a wrong shape raises
    ``ValueError`` naming the field), ``read()`` gives 0-d fields as Python numbers
    (vectors as lists)."""

    def __init__(self, fields: Dict[str, object], host_written: bool = False):
        """``host_written``: the fields are written through this pack only (no kernel writes
        them) and start at zero, as Taichi allocates them: a partial ``from_numpy`` then fills
        the fields it leaves out from the words this pack last wrote, with no ``pack`` kernel
        to read them back (one kernel fewer to compile)."""
        self.slots = []
        offset = 0
        for name, f in fields.items():
            slot = _Slot(name, f, offset)
            self.slots.append(slot)
            offset += slot.words
        self.words = offset
        self.by_name = {s.name: s for s in self.slots}
        by_shape = {}
        for s in self.slots:
            if s.shape:
                by_shape.setdefault(s.shape, []).append(s)
        self.scalars = tuple(s for s in self.slots if not s.shape)          # 0-d: serial code
        self.groups = tuple(_Group(shape, slots) for shape, slots in by_shape.items())
        self.one_kernel = 0 < self.words <= _WORDS_MAX
        self.host_written = bool(host_written)
        self._written = None        # host_written: the buffer last unpacked

    def shape(self, name: str) -> tuple:
        """The array shape ``to_numpy`` gives for ``name``."""
        s = self.by_name[name]
        return s.shape + s.comps

    # ------------------------------------------------------------------ kernels
    @ti.func
    def _element(self, I, strides: ti.template()):
        e = 0
        for d in ti.static(range(len(strides))):
            e += I[d] * strides[d]
        return e

    @ti.func
    def _put(self, buf: ti.template(), w, value, wide: ti.template()):
        if ti.static(wide):
            u = ti.bit_cast(value, ti.u64)
            buf[w] = ti.cast(u & ti.u64(0xFFFFFFFF), ti.u32)
            buf[w + 1] = ti.cast(u >> ti.u64(32), ti.u32)
        else:
            buf[w] = ti.bit_cast(value, ti.u32)

    @ti.func
    def _get(self, buf: ti.template(), w, dtype: ti.template(), wide: ti.template()):
        if ti.static(wide):
            u = ti.cast(buf[w], ti.u64) | (ti.cast(buf[w + 1], ti.u64) << ti.u64(32))
            return ti.bit_cast(u, dtype)
        else:
            return ti.bit_cast(buf[w], dtype)

    @ti.kernel
    def _pack(self, buf: ti.types.ndarray(dtype=ti.u32, ndim=1)):
        self.write(buf)

    @ti.func
    def write(self, buf: ti.template()):
        """The pack kernel's body.  A kernel that hands its own results back calls it last,
        with a u32 ndarray argument of ``words`` words (``buffer()``); the host reads them with
        ``read(buf)`` or ``views(buf)``, and no kernel of this pack's is compiled."""
        self._each(buf, True)

    @ti.func
    def _each(self, buf: ti.template(), to_buf: ti.template()):
        """Every field to the buffer (to_buf) or back: the 0-d fields in one serial task, then
        one loop per shape."""
        for k in ti.static(range(len(self.scalars))):
            self._move(buf, self.scalars[k], 0, 0, to_buf)
        for g in ti.static(range(len(self.groups))):
            self._each_in_group(buf, self.groups[g], to_buf)

    @ti.func
    def _each_in_group(self, buf: ti.template(), g: ti.template(), to_buf: ti.template()):
        for I in ti.grouped(ti.ndrange(*g.shape)):
            e = self._element(I, g.strides)
            for k in ti.static(range(len(g.slots))):
                self._move(buf, g.slots[k], I, e, to_buf)

    @ti.func
    def _move(self, buf: ti.template(), s: ti.template(), I, e, to_buf: ti.template()):
        """Element I (number e) of slot s: its words into the buffer, or its value out of it."""
        if ti.static(len(s.shape) == 0):
            if ti.static(to_buf):
                self._pack_element(buf, s.field[None], s.offset, s)
            else:
                s.field[None] = self._value(buf, s.offset, s)
        else:
            if ti.static(to_buf):
                self._pack_element(buf, s.field[I], s.offset + e * s.per_element, s)
            else:
                s.field[I] = self._value(buf, s.offset + e * s.per_element, s)

    @ti.func
    def _pack_element(self, buf: ti.template(), value, w, s: ti.template()):
        if ti.static(len(s.comps) == 0):
            self._put(buf, w, value, s.wide)
        elif ti.static(len(s.comps) == 1):
            for a in ti.static(range(s.comps[0])):
                self._put(buf, w + a * s.per_value, value[a], s.wide)
        else:
            for a in ti.static(range(s.comps[0])):
                for b in ti.static(range(s.comps[1])):
                    self._put(buf, w + (a * s.comps[1] + b) * s.per_value, value[a, b], s.wide)

    @ti.kernel
    def _unpack(self, buf: ti.types.ndarray(dtype=ti.u32, ndim=1)):
        self._each(buf, False)

    @ti.func
    def _value(self, buf: ti.template(), w, s: ti.template()):
        if ti.static(len(s.comps) == 0):
            return self._get(buf, w, s.dtype, s.wide)
        elif ti.static(len(s.comps) == 1):
            v = ti.Vector.zero(s.dtype, s.comps[0])
            for a in ti.static(range(s.comps[0])):
                v[a] = self._get(buf, w + a * s.per_value, s.dtype, s.wide)
            return v
        else:
            v = ti.Matrix.zero(s.dtype, s.comps[0], s.comps[1])
            for a in ti.static(range(s.comps[0])):
                for b in ti.static(range(s.comps[1])):
                    v[a, b] = self._get(buf, w + (a * s.comps[1] + b) * s.per_value, s.dtype, s.wide)
            return v

    # ------------------------------------------------------------------ host side
    def buffer(self) -> np.ndarray:
        """A host buffer of the pack's words (uninitialised): for ``_pack``, ``_unpack``, or a
        kernel that ends with ``write``."""
        return np.empty(self.words, np.uint32)

    def to_numpy(self) -> Dict[str, np.ndarray]:
        if not self.one_kernel:
            return {s.name: s.field.to_numpy() for s in self.slots}
        buf = self.buffer()
        self._pack(buf)
        return self.views(buf)

    def pack_into(self, buf):
        """Every field's words into ``buf`` (a ``ti.ndarray(ti.u32, words)`` on the device,
        or a NumPy array): one kernel launch."""
        if not self.one_kernel:
            raise ValueError(f"{self.words} words do not fit one buffer; allowed: at most {_WORDS_MAX}")
        self._pack(buf)

    def views(self, buf: np.ndarray) -> Dict[str, np.ndarray]:
        """{name: array} viewing the words ``pack_into`` wrote (``buf`` on the host)."""
        return {s.name: s.view(buf) for s in self.slots}

    def from_numpy(self, arrays: Dict[str, np.ndarray]):
        unknown = sorted(set(arrays) - set(self.by_name))
        if unknown:
            raise ValueError(f"no field named {', '.join(unknown)}; allowed: {', '.join(self.by_name)}")
        for name, a in arrays.items():
            if tuple(np.shape(a)) != self.shape(name):
                raise ValueError(f"{name}: shape {tuple(np.shape(a))}, the field's is {self.shape(name)}")
        if not self.one_kernel:
            for name, a in arrays.items():
                self.by_name[name].field.from_numpy(np.ascontiguousarray(a, self.by_name[name].np_dtype))
            return
        if len(arrays) == len(self.slots):
            buf = self.buffer()
        elif self.host_written:
            # the fields left out hold what this pack wrote last (zero before the first write)
            buf = self._written.copy() if self._written is not None else np.zeros(self.words, np.uint32)
        else:
            # a partial set must not overwrite the fields it leaves out: read them first
            buf = self.buffer()
            self._pack(buf)
        for name, a in arrays.items():
            s = self.by_name[name]
            s.view(buf)[...] = np.asarray(a).astype(s.np_dtype, copy=False)
        self._unpack(buf)
        if self.host_written:
            self._written = buf

    def read(self, buf: np.ndarray = None) -> Dict[str, object]:
        """The fields as Python numbers (a vector or matrix, or a field with a shape, as nested
        lists): read now, or from the words a kernel ending with ``write`` put in ``buf``."""
        out = {}
        for name, a in (self.to_numpy() if buf is None else self.views(buf)).items():
            out[name] = a.item() if a.ndim == 0 else a.tolist()
        return out
