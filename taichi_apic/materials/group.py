"""Materials that run the same code share one compiled branch.

A kernel picks each particle's stress, energy and return mapping by its material index.  Two
materials of one model that differ only in numbers read at run time (``constants.py``: E, nu,
density, snow's theta and hardening, ...) would each get a branch of their own, the same code
twice with other table slots: twice the compile, and a slower step than the compiled-in
numbers gave, which LLVM had folded into one branch (``jelly_drop_2d``, two elastic jellies:
0.76 against 0.67 ms a substep).  A ``MaterialGroup`` holds such materials: its first
member's hooks run for all of them, each number read from the particle's row of the table
(``Constant.rows``), and its return mapping counts its events into the particle's own
material's counters (``count``), so the run guard still names the material.

Materials group when their models are of one class and everything a kernel reads of them
other than table slots is alike (``code_signature``: the dimension, precision, the flags
and the numbers that choose code, such as a zero viscosity or n = 1, compared as
``compiled_part`` compares them).  A table whose numbers are compiled in groups nothing.
"""
import taichi as ti

from taichi_apic.constants import Constant, compiled_part


def code_signature(model):
    """What of ``model`` reaches the compiled code other than its table slots."""
    sig = [type(model)]
    for name, v in sorted(vars(model).items()):
        if isinstance(v, (Constant, ti.Field)) or name in ("events", "_event_fields"):
            continue
        sig.append((name, compiled_part(v) if isinstance(v, float) else v))
    return sig


def constants_of(model):
    """The model's table slots, in the order its constructor added them."""
    return sorted((v for v in vars(model).values() if isinstance(v, Constant)), key=lambda c: c.index)


def counters(consts, n):
    """A model's ``n`` event counters (an i32 field); none for a table that only collects the
    model's numbers (``constants.Constants(numbers_only=True)``, ``Solver.renumber``)."""
    return None if consts.numbers_only else ti.field(ti.i32, n)


class CountsEvents:
    """Plastic models' event counters (``events``, an i32 field): ``count(row, i)`` adds one to
    counter i of the particle's material, ``row`` its row in a group (``_event_fields``: one
    field per member, set by the group; else the model's own)."""

    def event_fields(self):
        return getattr(self, "_event_fields", None) or (self.events,)

    @ti.func
    def count(self, row, i: ti.template()):
        fields = ti.static(self.event_fields())
        if ti.static(len(fields) == 1):
            fields[0][i] += 1
        else:
            for q in ti.static(range(len(fields))):
                if row == q:
                    fields[q][i] += 1


@ti.data_oriented
class MaterialGroup:
    """Materials ``ids`` (indices into the scene's materials) whose ``model`` (the first
    member's) runs for all of them; ``row(m)`` is material m's row in the group."""

    def __init__(self, ids, members):
        self.ids = tuple(ids)
        self.members = list(members)
        self.model = self.members[0]
        if len(self.members) > 1:
            own = constants_of(self.model)
            for r, c in enumerate(own):
                c.rows([constants_of(m)[r] for m in self.members[1:]])
            if hasattr(self.model, "events"):
                self.model._event_fields = tuple(m.events for m in self.members)

    @ti.func
    def holds(self, m):
        """Whether material index m (an i32) is one of the group's."""
        s = False
        for k in ti.static(self.ids):
            s = s or m == k
        return s

    @ti.func
    def row(self, m):
        """Material m's row (0 for a group of one, without reading m)."""
        r = 0
        if ti.static(len(self.ids) > 1):
            for q in ti.static(range(1, len(self.ids))):
                if m == self.ids[q]:
                    r = q
        return r

    def slot(self, consts, values):
        """One number per member (``values``, in the order of ``ids``) as one Constant with rows."""
        cs = [consts.add(v) for v in values]
        if len(cs) > 1:
            cs[0].rows(cs[1:])
        return cs[0]


def group(models, consts):
    """``models`` ({material index: model}) as MaterialGroups, in the order of their first
    member; materials whose code is alike share one where ``consts`` is read at run time."""
    groups = []            # [(signature, ids, members)]
    for k, m in models.items():
        sig = code_signature(m)
        mine = len(constants_of(m))
        for g in groups:
            if (consts is not None and consts.runtime and g[0] == sig
                    and len(constants_of(g[2][0])) == mine):
                g[1].append(k)
                g[2].append(m)
                break
        else:
            groups.append((sig, [k], [m]))
    return [MaterialGroup(ids, members) for _sig, ids, members in groups]
