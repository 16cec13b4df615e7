"""Atomic-free P2G on CPU: particles sorted by cell, scattered slab by slab.

Taichi compiles a float ``+=`` into a grid field inside a parallel loop to a
compare-and-swap loop on CPU; it is what makes P2G most of an MPM substep.  Here:

1. Particles are counting-sorted by their stencil's first node (axis 0 slowest),
   so the particles of a run of axis-0 rows are contiguous in memory.  The sort
   is stable (ranks are handed out serially in storage order), so a run sorts,
   and sums P2G, in the same order every time: CPU runs are bit-reproducible.
2. The grid is cut along axis 0 into ``2 T`` slabs (T = CPU threads, fewer when
   the grid has too few rows for 2 T slabs; one thread at least) holding
   about the same number of particles.  Interior slabs are at least ``W_min``
   rows wide, so two slabs of the same colour (even or odd) never write the same
   node even after particles drift ``margin`` rows since the sort.
3. P2G runs the even slabs in parallel (one task per slab, particles serially
   inside a task, plain ``g = g + d`` adds), then the odd slabs.
4. G2P flags a particle that drifted more than ``margin`` rows from the row it
   was sorted into; the host then sorts again (every few tens of substeps).

Taichi 1.7 hands each thread one contiguous chunk of at least 512 iterations,
so a loop over 4 slabs would run on one thread; ``range(T * 512)`` with work on
every 512th iteration gives exactly one task per thread.
"""
import numpy as np
import taichi as ti

TASK = 512


def clone_field(f):
    """A new field of the same kind, dtype and shape as ``f`` (scalar, vector or matrix)."""
    if isinstance(f, ti.MatrixField):
        if f.ndim == 1:
            return ti.Vector.field(f.n, f.dtype, f.shape)
        return ti.Matrix.field(f.n, f.m, f.dtype, f.shape)
    return ti.field(f.dtype, f.shape)


def cpu_threads() -> int:
    return max(1, int(ti.lang.impl.current_cfg().cpu_max_num_threads))


@ti.data_oriented
class SlabBinning:
    def __init__(self, solver, margin: int = 2):
        s = self.s = solver
        self.dim = s.dim
        self.margin = margin
        self.T = self.slab_threads(solver, margin)
        self.NS = 2 * self.T
        self.wmin = self.min_width(solver, margin)
        self.shape = tuple(s.grid.shape)
        self.rows = self.shape[0]
        self.stride0 = int(np.prod(self.shape[1:]))
        self.ncell = int(np.prod(self.shape))
        self.n = n = s.n
        self.key = ti.field(ti.i32, n)
        self.rank = ti.field(ti.i32, n)
        self.row0 = ti.field(ti.i32, n)
        self.cell_count = ti.field(ti.i32, self.ncell)
        self.cell_start = ti.field(ti.i32, self.ncell + 1)
        self.slab_b = ti.field(ti.i32, self.NS + 1)
        self.slab_p = ti.field(ti.i32, self.NS + 1)
        self.flag = ti.field(ti.i32, ())
        self.fields = s.particle_fields()
        self.tmps = [clone_field(f) for f in self.fields]
        self.sorts = 0

    @staticmethod
    def min_width(solver, margin):
        # a particle sorted into row r writes rows [r - margin, r + margin + support - 1]
        return 2 * margin + solver.stencil.support

    @classmethod
    def slab_threads(cls, solver, margin: int = 2) -> int:
        """Parallel slab tasks: the CPU threads, or fewer on a grid too short for 2 T slabs."""
        return min(cpu_threads(), solver.grid.shape[0] // (2 * cls.min_width(solver, margin)))

    @classmethod
    def fits(cls, solver, margin: int = 2) -> bool:
        return cls.slab_threads(solver, margin) >= 1

    @ti.func
    def cell_of(self, x):
        """Linear index of the first stencil node of a particle at x (axis 0 slowest)."""
        base, _ = self.s.stencil.base_fx(x * self.s.real(self.s.inv_dx))
        k = 0
        for d in ti.static(range(self.dim)):
            k = k * self.shape[d] + ti.min(ti.max(base[d], 0), self.shape[d] - 1)
        return k

    @ti.kernel
    def sort_kernel(self):
        for c in self.cell_count:
            self.cell_count[c] = 0
        for p in self.key:
            self.key[p] = self.cell_of(self.s.x[p])
        for _ in range(1):
            # serial, stable ranks: within a cell particles keep their storage order, so the
            # sort (and P2G's summation order) is the same in every run (bit-identical resume)
            for p in range(self.n):
                k = self.key[p]
                self.rank[p] = self.cell_count[k]
                self.cell_count[k] += 1
            # serial exclusive scan, then slab boundaries at particle-count quantiles
            acc = 0
            for c in range(self.ncell):
                self.cell_start[c] = acc
                acc += self.cell_count[c]
            self.cell_start[self.ncell] = acc
            NS = ti.static(self.NS)
            R = ti.static(self.rows)
            N = acc
            self.slab_b[0] = 0
            self.slab_b[NS] = R
            j = 1
            for r in range(R):
                while j < NS and self.cell_start[r * self.stride0] * NS >= j * N:
                    self.slab_b[j] = r
                    j += 1
            while j < NS:
                self.slab_b[j] = R
                j += 1
            # interior slabs (1 .. NS-2) at least wmin rows wide
            for jj in range(2, NS):
                self.slab_b[jj] = ti.max(self.slab_b[jj], self.slab_b[jj - 1] + self.wmin)
            for q in range(NS - 2):
                jj = NS - 2 - q
                self.slab_b[jj] = ti.min(self.slab_b[jj], self.slab_b[jj + 1] - self.wmin)
            for jj in range(NS + 1):
                self.slab_p[jj] = self.cell_start[ti.min(ti.max(self.slab_b[jj], 0), R) * self.stride0]
        for p in self.key:
            d = self.cell_start[self.key[p]] + self.rank[p]
            for k in ti.static(range(len(self.fields))):
                self.tmps[k][d] = self.fields[k][p]
            self.row0[d] = self.key[p] // self.stride0
        for p in self.key:
            for k in ti.static(range(len(self.fields))):
                self.fields[k][p] = self.tmps[k][p]
        self.flag[None] = 0

    def sort(self):
        self.sort_kernel()
        self.sorts += 1

    def maybe_sort(self):
        if self.flag[None]:
            self.sort()

    @ti.func
    def scatter(self, dt):
        """Even slabs in parallel, then odd slabs: P2G with plain adds."""
        for colour in ti.static(range(2)):
            for it in range(self.T * TASK):
                if it % TASK == 0:
                    sl = 2 * (it // TASK) + colour
                    for p in range(self.slab_p[sl], self.slab_p[sl + 1]):
                        self.s.p2g_particle(p, dt)

    @ti.func
    def check_drift(self, p, x):
        base, _ = self.s.stencil.base_fx(x * self.s.real(self.s.inv_dx))
        if ti.abs(base[0] - self.row0[p]) > self.margin:
            self.flag[None] = 1

    def slab_rows(self):
        return self.slab_b.to_numpy()
