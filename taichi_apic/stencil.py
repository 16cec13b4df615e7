"""B-spline interpolation stencils (linear, quadratic, cubic), any dimension.

A stencil maps a position X, in grid units relative to a channel's sample
origin, to the first node ``base`` it touches, the fractional offset
``fx = X - base`` and the 1-D weights ``w[k, d]`` of node ``base + k`` along
axis d.  Tensor-product weights are ``prod_d w[k_d, d]``.

For quadratic and cubic B-splines the APIC inertia tensor is isotropic and
constant, ``D_p = sum_i w_ip (x_i - x_p)(x_i - x_p)^T = dx^2 / 4 I`` and
``dx^2 / 3 I``; ``D_inv_scale`` is 4 or 3 so that ``D_p^-1 = D_inv_scale / dx^2``.
Linear weights have no such D (it depends on fx); APIC then uses the weight
gradients instead (``has_constant_D`` is False).
"""

import taichi as ti


class BSpline:
    """Compile-time description of a B-spline stencil of a given order."""

    def __init__(self, order: int = 2, dim: int = 2, real=ti.f32):
        if order not in (1, 2, 3):
            raise ValueError(f"B-spline order must be 1, 2 or 3, got {order}")
        self.order = order
        self.support = order + 1
        self.dim = dim
        self.real = real
        self.has_constant_D = order >= 2
        self.D_inv_scale = {1: 0.0, 2: 4.0, 3: 3.0}[order]
        # offset that turns X into the first node: base = floor(X - shift)
        self.shift = {1: 0.0, 2: 0.5, 3: 1.0}[order]

    @ti.func
    def base_fx(self, X):
        """First node and fractional offset: base = floor(X - shift), fx = X - base."""
        base = ti.floor(X - self.shift).cast(ti.i32)
        return base, X - base.cast(self.real)

    @ti.func
    def weights(self, fx):
        """1-D weights w[k, d] for k in [0, support), from fx = X - base."""
        w = ti.Matrix.zero(self.real, self.support, self.dim)
        for d in ti.static(range(self.dim)):
            t = fx[d]
            if ti.static(self.order == 1):
                w[0, d] = 1.0 - t
                w[1, d] = t
            elif ti.static(self.order == 2):
                w[0, d] = 0.5 * (1.5 - t) ** 2
                w[1, d] = 0.75 - (t - 1.0) ** 2
                w[2, d] = 0.5 * (t - 0.5) ** 2
            else:
                # fx in [1, 2): distances to the 4 nodes are t, t-1, t-2, t-3
                a = 2.0 - t        # in (0, 1]
                b = t - 1.0        # in [0, 1)
                w[0, d] = a * a * a / 6.0
                w[1, d] = 0.5 * b * b * b - b * b + self.real(2.0 / 3.0)
                c = 2.0 - t        # |t-2| in (0, 1]
                w[2, d] = 0.5 * c * c * c - c * c + self.real(2.0 / 3.0)
                e = t - 1.0        # 2 - |t-3| = t - 1
                w[3, d] = e * e * e / 6.0
        return w

    @ti.func
    def dweights(self, fx):
        """Derivatives dw[k, d] = d w[k, d] / dX (per grid unit; divide by dx for metres)."""
        dw = ti.Matrix.zero(self.real, self.support, self.dim)
        for d in ti.static(range(self.dim)):
            t = fx[d]
            if ti.static(self.order == 1):
                dw[0, d] = -1.0
                dw[1, d] = 1.0
            elif ti.static(self.order == 2):
                dw[0, d] = t - 1.5
                dw[1, d] = -2.0 * (t - 1.0)
                dw[2, d] = t - 0.5
            else:
                a = 2.0 - t
                b = t - 1.0
                dw[0, d] = -0.5 * a * a
                dw[1, d] = 1.5 * b * b - 2.0 * b
                c = 2.0 - t
                dw[2, d] = -(1.5 * c * c - 2.0 * c)
                e = t - 1.0
                dw[3, d] = 0.5 * e * e
        return dw

    def offsets(self):
        """Static iteration space over the stencil's nodes (use inside ti.static)."""
        return ti.grouped(ti.ndrange(*((self.support,) * self.dim)))

    @ti.func
    def weight(self, w: ti.template(), off: ti.template()):
        """Tensor-product weight of stencil node ``off``."""
        r = ti.cast(1.0, self.real)
        for d in ti.static(range(self.dim)):
            r *= w[off[d], d]
        return r

    @ti.func
    def grad_weight(self, w, dw, off, inv_dx):
        """Gradient (in metres^-1) of the tensor-product weight of node ``off``."""
        g = ti.Vector.zero(self.real, self.dim)
        for d in ti.static(range(self.dim)):
            r = dw[off[d], d] * inv_dx
            for e in ti.static(range(self.dim)):
                if ti.static(e != d):
                    r *= w[off[e], e]
            g[d] = r
        return g
