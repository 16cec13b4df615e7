"""Grid layouts as velocity *channels* with per-component sample offsets.

A channel group is a set of velocity components that share sample positions
(and so one stencil evaluation and one mass field).  Sample ``I`` of a group
with offset ``o`` (in cells) sits at ``(I + o) * dx``.

* Collocated (MPM): one group with every component, offset 0: nodes at cell
  corners, momentum stored as a vector field.
* MAC (staggered fluid): one group per component a, offset 0.5 on every axis
  but a: component a sits on the centres of the faces normal to axis a.

The transfer module loops over groups with ``ti.static``, so the collocated
case folds to a single stencil per particle.
"""

from dataclasses import dataclass
from typing import Tuple

import taichi as ti


@ti.func
def inside(J, shape: ti.template()):
    """Is the integer index J inside a grid of ``shape`` (0 <= J < shape on every axis)?"""
    ok = True
    for d in ti.static(range(len(shape))):
        if J[d] < 0 or J[d] >= shape[d]:
            ok = False
    return ok


@dataclass
class ChannelGroup:
    components: Tuple[int, ...]     # which velocity components live here
    offset: Tuple[float, ...]       # sample offset in cells, per axis
    shape: Tuple[int, ...]          # sample counts per axis
    v: object = None                # velocity: Vector field (collocated) or scalar field
    m: object = None                # mass (or weight) per sample
    v_old: object = None            # velocity before forces/projection (FLIP only)
    # Optional split between what P2G accumulates and what G2P reads (MPM): P2G
    # adds into ``mv`` (and FLIP's force-free ``mv_old``); the grid update reads,
    # zeroes them and writes ``v`` (and ``dv = v - v_old``).  One grid pass, no
    # separate clearing pass.
    mv: object = None
    mv_old: object = None
    dv: object = None

    @property
    def has_dv(self) -> bool:
        return self.dv is not None

    @property
    def split(self) -> bool:
        return self.mv is not None

    @property
    def p2g_target(self):
        return self.mv if self.mv is not None else self.v

    @property
    def p2g_old_target(self):
        return self.mv_old if self.mv_old is not None else self.v_old

    @property
    def vector(self) -> bool:
        return len(self.components) > 1


class GridLayout:
    """Allocates the grid channels for a domain of ``cells`` cells of edge ``dx``."""

    def __init__(self, kind: str, dim: int, cells: Tuple[int, ...], dx: float, real,
                 need_old: bool = False, split: bool = False):
        self.kind = kind
        self.dim = dim
        self.cells = tuple(cells)
        self.dx = dx
        self.inv_dx = 1.0 / dx
        self.real = real
        if kind == "collocated":
            shape = tuple(n + 1 for n in cells)
            g = ChannelGroup(tuple(range(dim)), (0.0,) * dim, shape)
            g.v = ti.Vector.field(dim, real, shape)
            g.m = ti.field(real, shape)
            if split:
                g.mv = ti.Vector.field(dim, real, shape)
                if need_old:
                    g.mv_old = ti.Vector.field(dim, real, shape)
                    g.dv = ti.Vector.field(dim, real, shape)
            elif need_old:
                g.v_old = ti.Vector.field(dim, real, shape)
            self.groups = [g]
        elif kind == "mac":
            self.groups = []
            for a in range(dim):
                shape = tuple(n + 1 if d == a else n for d, n in enumerate(cells))
                off = tuple(0.0 if d == a else 0.5 for d in range(dim))
                g = ChannelGroup((a,), off, shape)
                g.v = ti.field(real, shape)
                g.m = ti.field(real, shape)
                if need_old:
                    g.v_old = ti.field(real, shape)
                self.groups.append(g)
        else:
            raise ValueError(f"unknown grid layout {kind!r}")
        self.collocated = kind == "collocated"
