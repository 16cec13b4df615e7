"""B-spline stencils: partition of unity, linear reproduction, D_p = dx^2/4 I (quadratic), dx^2/3 I (cubic)."""
import numpy as np
import pytest
import taichi as ti

from taichi_apic.stencil import BSpline


@ti.data_oriented
class Probe:
    def __init__(self, order, dim=2):
        self.s = BSpline(order, dim, ti.f64)
        self.dim = dim
        self.n = 257
        self.X = ti.Vector.field(dim, ti.f64, self.n)
        self.out = ti.field(ti.f64, (self.n, 4 + dim * dim + dim))

    @ti.kernel
    def run(self):
        """Per sample: sum w, sum w * (x_i - X) (should be 0), sum w f(x_i) for linear f, D, sum grad w."""
        for k in self.X:
            base, fx = self.s.base_fx(self.X[k])
            w = self.s.weights(fx)
            dw = self.s.dweights(fx)
            sw = ti.cast(0.0, ti.f64)
            lin = ti.cast(0.0, ti.f64)
            first = ti.Vector.zero(ti.f64, self.dim)
            D = ti.Matrix.zero(ti.f64, self.dim, self.dim)
            gsum = ti.Vector.zero(ti.f64, self.dim)
            for off in ti.static(self.s.offsets()):
                wt = self.s.weight(w, off)
                xi = (base + off).cast(ti.f64)
                r = xi - self.X[k]
                sw += wt
                lin += wt * (3.0 * xi[0] - 2.0 * xi[1] + 0.5)
                first += wt * r
                D += wt * r.outer_product(r)
                gsum += self.s.grad_weight(w, dw, off, 1.0)
            self.out[k, 0] = sw
            self.out[k, 1] = lin - (3.0 * self.X[k][0] - 2.0 * self.X[k][1] + 0.5)
            self.out[k, 2] = first.norm()
            self.out[k, 3] = gsum.norm()
            for a, b in ti.static(ti.ndrange(self.dim, self.dim)):
                self.out[k, 4 + a * self.dim + b] = D[a, b]


@pytest.mark.parametrize("order", [1, 2, 3])
def test_partition_of_unity_and_linear_reproduction(order):
    p = Probe(order)
    rng = np.random.default_rng(order)
    p.X.from_numpy(rng.uniform(4.0, 12.0, (p.n, 2)))
    p.run()
    o = p.out.to_numpy()
    assert np.max(np.abs(o[:, 0] - 1.0)) < 1e-13          # weights sum to one
    assert np.max(np.abs(o[:, 1])) < 1e-12                 # a linear field is reproduced exactly
    assert np.max(o[:, 2]) < 1e-12                         # sum w (x_i - x_p) = 0
    assert np.max(o[:, 3]) < 1e-12                         # gradients of a partition of unity sum to 0
    D = o[:, 4:8].reshape(-1, 2, 2)
    if order == 2:
        np.testing.assert_allclose(D, np.broadcast_to(np.eye(2) / 4, D.shape), atol=1e-13)
    elif order == 3:
        np.testing.assert_allclose(D, np.broadcast_to(np.eye(2) / 3, D.shape), atol=1e-13)
    else:
        # linear: D depends on the position (fx (1 - fx) per axis), which is why APIC uses grad w
        assert np.ptp(D[:, 0, 0]) > 0.1


@ti.data_oriented
class GradProbe:
    """Per sample and stencil node: the analytic weight gradient and its central difference
    (same base node, so the nodes match), and per sample sum_i grad w_i x_i^T."""

    def __init__(self, order, dim=2, h=1e-6):
        self.s = BSpline(order, dim, ti.f64)
        self.dim = dim
        self.h = h
        self.n = 129
        self.nodes = order + 1
        self.X = ti.Vector.field(dim, ti.f64, self.n)
        self.grad = ti.Vector.field(dim, ti.f64, (self.n, self.nodes ** dim))
        self.fd = ti.Vector.field(dim, ti.f64, (self.n, self.nodes ** dim))
        self.M = ti.Matrix.field(dim, dim, ti.f64, self.n)
        self.same_base = ti.field(ti.i32, self.n)

    @ti.kernel
    def run(self):
        for k in self.X:
            X = self.X[k]
            base, fx = self.s.base_fx(X)
            w = self.s.weights(fx)
            dw = self.s.dweights(fx)
            M = ti.Matrix.zero(ti.f64, self.dim, self.dim)
            same = 1
            for off in ti.static(self.s.offsets()):
                j = 0
                for d in ti.static(range(self.dim)):
                    j = j * self.nodes + off[d]
                g = self.s.grad_weight(w, dw, off, 1.0)
                self.grad[k, j] = g
                M += g.outer_product((base + off).cast(ti.f64))
                for d in ti.static(range(self.dim)):
                    e = ti.Vector.zero(ti.f64, self.dim)
                    e[d] = self.h
                    bp, fp = self.s.base_fx(X + e)
                    bm, fm = self.s.base_fx(X - e)
                    if any(bp != base) or any(bm != base):
                        same = 0
                    wp = self.s.weight(self.s.weights(fp), off)
                    wm = self.s.weight(self.s.weights(fm), off)
                    self.fd[k, j][d] = (wp - wm) / (2.0 * self.h)
            self.M[k] = M
            self.same_base[k] = same


@pytest.mark.parametrize("order", [1, 2, 3])
def test_weight_gradients_match_finite_differences_and_reproduce_the_identity(order):
    """grad w_i (per grid unit) against a central difference of the tensor-product weight, at
    points kept 0.05 cells from the knots where the base node changes (there the piecewise
    polynomial has its kinks; linear weights have no derivative on the node itself); and
    sum_i grad w_i x_i^T = grad X = I, the gradient form of linear reproduction, which the
    linear-weight APIC (c_p = sum_i grad w_i u_i) needs to read an affine field exactly."""
    p = GradProbe(order)
    rng = np.random.default_rng(10 + order)
    X = 8.0 + p.s.shift + rng.uniform(0.05, 0.95, (p.n, 2))
    p.X.from_numpy(X)
    p.run()
    assert p.same_base.to_numpy().all()
    grad, fd = p.grad.to_numpy(), p.fd.to_numpy()
    assert np.max(np.abs(grad)) > 0.1
    np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-8)
    np.testing.assert_allclose(p.M.to_numpy(), np.broadcast_to(np.eye(2), (p.n, 2, 2)), rtol=0, atol=1e-12)
