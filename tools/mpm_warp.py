"""An independent NVIDIA Warp port of the MLS-MPM water of Taichi's mpm88.py (2D) and mpm3d.py (3D).

Benchmark-only (``pip install -e '.[bench]'`` brings ``warp-lang``); used by
``tools/bench_mpm.py`` as its "warp" worker.  Written from the algorithm:

* state per particle: position x, velocity v, APIC affine matrix C, volume ratio J;
* quadratic B-spline weights on the 3^dim stencil around base = floor(x/dx - 1/2);
* P2G: momentum m v + (stress + m C) (x_i - x_p) with the equation of state
  stress = -dt * 4/dx^2 * E * p_vol * (J - 1) * I (E = 400), mass m = rho p_vol,
  rho = 1, p_vol = (dx/2)^2 (both examples use the 2D value, also in 3D);
* grid: momentum -> velocity, gravity 9.8 on axis 1, "separate" walls
  3 nodes thick (the velocity component pointing into a wall is zeroed);
* G2P: v = sum w v_i, C = 4/dx^2 sum w v_i (x_i - x_p)^T, x += dt v, J *= 1 + dt tr C.

Single precision, like the Taichi examples (Taichi's default ``float``).  On
Warp's CPU device kernels run on one thread (Warp executes CPU launches
serially); the scatter uses ``wp.atomic_add`` so the same code is also correct
on CUDA.
"""
import numpy as np
import warp as wp

E = 400.0
RHO = 1.0
GRAVITY = 9.8
BOUND = 3


# ----------------------------------------------------------------------- 2D
@wp.func
def _weights(t: float):
    """Quadratic B-spline weights of the three nodes along one axis, t = X - base in [0.5, 1.5)."""
    return wp.vec3(0.5 * (1.5 - t) * (1.5 - t), 0.75 - (t - 1.0) * (t - 1.0), 0.5 * (t - 0.5) * (t - 0.5))


@wp.kernel
def _p2g_2d(x: wp.array(dtype=wp.vec2), v: wp.array(dtype=wp.vec2), C: wp.array(dtype=wp.mat22),
            J: wp.array(dtype=float), grid_v: wp.array2d(dtype=wp.vec2), grid_m: wp.array2d(dtype=float),
            inv_dx: float, dx: float, stress_k: float, p_mass: float):
    p = wp.tid()
    X = x[p] * inv_dx
    bi = int(X[0] - 0.5)
    bj = int(X[1] - 0.5)
    f = X - wp.vec2(float(bi), float(bj))
    # quadratic B-spline weights at distances f, f-1, f-2 (rows: node 0, 1, 2; columns: axis)
    wx = _weights(f[0])
    wy = _weights(f[1])
    s = stress_k * (J[p] - 1.0)
    affine = wp.mat22(s, 0.0, 0.0, s) + p_mass * C[p]
    mv = p_mass * v[p]
    for i in range(3):
        for j in range(3):
            dpos = (wp.vec2(float(i), float(j)) - f) * dx
            w = wx[i] * wy[j]
            wp.atomic_add(grid_v, bi + i, bj + j, w * (mv + affine @ dpos))
            wp.atomic_add(grid_m, bi + i, bj + j, w * p_mass)


@wp.kernel
def _grid_2d(grid_v: wp.array2d(dtype=wp.vec2), grid_m: wp.array2d(dtype=float), dv_g: float, n_grid: int,
             bound: int):
    i, j = wp.tid()
    m = grid_m[i, j]
    gv = grid_v[i, j]
    if m > 0.0:
        gv = gv / m
    vx = gv[0]
    vy = gv[1] - dv_g
    if i < bound and vx < 0.0:
        vx = 0.0
    if i > n_grid - bound and vx > 0.0:
        vx = 0.0
    if j < bound and vy < 0.0:
        vy = 0.0
    if j > n_grid - bound and vy > 0.0:
        vy = 0.0
    grid_v[i, j] = wp.vec2(vx, vy)


@wp.kernel
def _g2p_2d(x: wp.array(dtype=wp.vec2), v: wp.array(dtype=wp.vec2), C: wp.array(dtype=wp.mat22),
            J: wp.array(dtype=float), grid_v: wp.array2d(dtype=wp.vec2), inv_dx: float, dx: float, dt: float):
    p = wp.tid()
    X = x[p] * inv_dx
    bi = int(X[0] - 0.5)
    bj = int(X[1] - 0.5)
    f = X - wp.vec2(float(bi), float(bj))
    wx = _weights(f[0])
    wy = _weights(f[1])
    nv = wp.vec2(0.0)
    nC = wp.mat22(0.0)
    k = 4.0 * inv_dx * inv_dx
    for i in range(3):
        for j in range(3):
            dpos = (wp.vec2(float(i), float(j)) - f) * dx
            w = wx[i] * wy[j]
            gv = grid_v[bi + i, bj + j]
            nv = nv + w * gv
            nC = nC + (k * w) * wp.outer(gv, dpos)
    v[p] = nv
    x[p] = x[p] + dt * nv
    J[p] = J[p] * (1.0 + dt * wp.trace(nC))
    C[p] = nC


# ----------------------------------------------------------------------- 3D
@wp.kernel
def _p2g_3d(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), C: wp.array(dtype=wp.mat33),
            J: wp.array(dtype=float), grid_v: wp.array3d(dtype=wp.vec3), grid_m: wp.array3d(dtype=float),
            inv_dx: float, dx: float, stress_k: float, p_mass: float):
    p = wp.tid()
    X = x[p] * inv_dx
    bi = int(X[0] - 0.5)
    bj = int(X[1] - 0.5)
    bk = int(X[2] - 0.5)
    f = X - wp.vec3(float(bi), float(bj), float(bk))
    wx = _weights(f[0])
    wy = _weights(f[1])
    wz = _weights(f[2])
    s = stress_k * (J[p] - 1.0)
    affine = wp.mat33(s, 0.0, 0.0, 0.0, s, 0.0, 0.0, 0.0, s) + p_mass * C[p]
    mv = p_mass * v[p]
    for i in range(3):
        for j in range(3):
            for l in range(3):
                dpos = (wp.vec3(float(i), float(j), float(l)) - f) * dx
                w = wx[i] * wy[j] * wz[l]
                wp.atomic_add(grid_v, bi + i, bj + j, bk + l, w * (mv + affine @ dpos))
                wp.atomic_add(grid_m, bi + i, bj + j, bk + l, w * p_mass)


@wp.kernel
def _grid_3d(grid_v: wp.array3d(dtype=wp.vec3), grid_m: wp.array3d(dtype=float), dv_g: float, n_grid: int,
             bound: int):
    i, j, k = wp.tid()
    m = grid_m[i, j, k]
    gv = grid_v[i, j, k]
    if m > 0.0:
        gv = gv / m
    vx = gv[0]
    vy = gv[1] - dv_g
    vz = gv[2]
    if (i < bound and vx < 0.0) or (i > n_grid - bound and vx > 0.0):
        vx = 0.0
    if (j < bound and vy < 0.0) or (j > n_grid - bound and vy > 0.0):
        vy = 0.0
    if (k < bound and vz < 0.0) or (k > n_grid - bound and vz > 0.0):
        vz = 0.0
    grid_v[i, j, k] = wp.vec3(vx, vy, vz)


@wp.kernel
def _g2p_3d(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), C: wp.array(dtype=wp.mat33),
            J: wp.array(dtype=float), grid_v: wp.array3d(dtype=wp.vec3), inv_dx: float, dx: float, dt: float):
    p = wp.tid()
    X = x[p] * inv_dx
    bi = int(X[0] - 0.5)
    bj = int(X[1] - 0.5)
    bk = int(X[2] - 0.5)
    f = X - wp.vec3(float(bi), float(bj), float(bk))
    wx = _weights(f[0])
    wy = _weights(f[1])
    wz = _weights(f[2])
    nv = wp.vec3(0.0)
    nC = wp.mat33(0.0)
    kk = 4.0 * inv_dx * inv_dx
    for i in range(3):
        for j in range(3):
            for l in range(3):
                dpos = (wp.vec3(float(i), float(j), float(l)) - f) * dx
                w = wx[i] * wy[j] * wz[l]
                gv = grid_v[bi + i, bj + j, bk + l]
                nv = nv + w * gv
                nC = nC + (kk * w) * wp.outer(gv, dpos)
    v[p] = nv
    x[p] = x[p] + dt * nv
    J[p] = J[p] * (1.0 + dt * wp.trace(nC))
    C[p] = nC


# ------------------------------------------------------------------ driver
class WarpMPM:
    """mpm88 (dim=2) / mpm3d (dim=3) water on ``n_grid^dim`` nodes, particles from ``x0``/``v0``."""

    def __init__(self, dim, n_grid, dt, x0, v0, device="cpu"):
        wp.init()
        self.dim, self.n_grid, self.dt, self.device = dim, n_grid, float(dt), device
        n = len(x0)
        self.n = n
        dx = 1.0 / n_grid
        p_vol = (0.5 * dx) ** 2
        p_mass = p_vol * RHO
        stress_k = -self.dt * 4.0 * E * p_vol / dx ** 2
        vec, mat = (wp.vec2, wp.mat22) if dim == 2 else (wp.vec3, wp.mat33)
        f32 = np.float32
        self.x = wp.array(np.asarray(x0, f32), dtype=vec, device=device)
        self.v = wp.array(np.asarray(v0, f32), dtype=vec, device=device)
        self.C = wp.zeros(n, dtype=mat, device=device)
        self.J = wp.array(np.ones(n, f32), dtype=float, device=device)
        shape = (n_grid,) * dim
        self.grid_v = wp.zeros(shape, dtype=vec, device=device)
        self.grid_m = wp.zeros(shape, dtype=float, device=device)
        p2g, grid, g2p = (_p2g_2d, _grid_2d, _g2p_2d) if dim == 2 else (_p2g_3d, _grid_3d, _g2p_3d)
        inv_dx = float(n_grid)
        # recorded launches: replaying them skips Warp's per-call argument packing
        self._launches = [
            wp.launch(p2g, dim=n, inputs=[self.x, self.v, self.C, self.J, self.grid_v, self.grid_m,
                                          inv_dx, dx, stress_k, p_mass], device=device, record_cmd=True),
            wp.launch(grid, dim=shape, inputs=[self.grid_v, self.grid_m, self.dt * GRAVITY, n_grid, BOUND],
                      device=device, record_cmd=True),
            wp.launch(g2p, dim=n, inputs=[self.x, self.v, self.C, self.J, self.grid_v, inv_dx, dx, self.dt],
                      device=device, record_cmd=True),
        ]

    def substep(self):
        self.grid_v.zero_()
        self.grid_m.zero_()
        for launch in self._launches:
            launch.launch()

    def run(self, k):
        for _ in range(k):
            self.substep()

    def sync(self):
        wp.synchronize()

    def positions(self):
        wp.synchronize()
        return self.x.numpy().astype(np.float64)


if __name__ == "__main__":      # a quick look: python tools/mpm_warp.py
    import time
    rng = np.random.default_rng(1)
    n, g = 8192, 128
    sim = WarpMPM(2, g, 2e-4 * 128 / g, rng.random((n, 2)) * 0.4 + 0.2, np.tile([0.0, -1.0], (n, 1)))
    sim.run(1)
    sim.sync()
    t = time.perf_counter()
    sim.run(200)
    sim.sync()
    el = time.perf_counter() - t
    x = sim.positions()
    print(f"{n * 200 / el / 1e6:.2f} M particle-substeps/s; mean {x.mean(0)}, std {x.std(0)}")
