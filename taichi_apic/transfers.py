"""Particle <-> grid transfers shared by the MPM and MAC-fluid solvers.

Schemes (Jiang, Schroeder, Selle, Teran, Stomakhin 2015):

* PIC   P2G ``m_i v_i = sum_p w_ip m_p v_p``;      G2P ``v_p = sum_i w_ip v_i``
* FLIP  G2P ``v_p = alpha (v_p + sum_i w_ip (v_i - v_i^old)) + (1 - alpha) sum_i w_ip v_i``
* APIC  G2P ``C_p = (sum_i w_ip v_i (x_i - x_p)^T) D_p^-1``;
        P2G ``m_i v_i = sum_p w_ip m_p (v_p + C_p (x_i - x_p))``
* RPIC  APIC with only the skew-symmetric part of C_p kept.

Past APIC:

* PolyPIC (Fu, Guo, Gast, Jiang, Teran 2017): each velocity component carries more
  polynomial modes of the local velocity than APIC's constant and linear ones,
  ``u_a(x) = u_ap + c_ap . (x - x_p) + sum_r s_r(z) P_ap^r``, ``z = (x - x_p) / dx``.
  The modes are tensor products ``s_r(z) = prod_d G_{j_d}(z_d)`` of 1-D polynomials
  orthogonal under the particle's own weights, ``sum_k w_kd G_j(z_k) G_l(z_k) = 0`` for
  j != l (``G_0 = 1``, ``G_1 = z``, then the three-term recurrence); j_d runs up to the
  B-spline order, so the full set, (order + 1)^dim modes, spans every function on the
  stencil's nodes.  G2P projects: ``P_ap^r = sum_i w_ip s_r(z_i) u_ai / sum_i w_ip s_r(z_i)^2``
  (the norm factors per axis); P2G adds ``w_ip m_p sum_r s_r(z_i) P_ap^r``.  The higher
  modes are orthogonal to 1 and z, so they add nothing to the grid's momentum or angular
  momentum: PolyPIC conserves both exactly as APIC does, and APIC is its truncation to
  ``1 + dim`` modes.  A mode whose weighted norm nearly vanishes (a node of almost zero
  weight: the particle half-way between nodes) is ramped out (``POLY_KAPPA``): its coefficient
  would be one weak node's velocity divided by a tiny norm, which blew up MPM runs.  Quadratic
  and cubic weights only.
* APIC/FLIP (AFLIP of Fei, Guo, Wu, Huang, Gao 2021): APIC's P2G (affine momentum) and
  C_p, with the FLIP velocity increment ``v_p = v_PIC^{n+1} + alpha (v_p^n - v_PIC^n)``
  (the FLIP blend over an APIC grid, whose old velocities include the affine part).
  Positions move with the grid velocity ``v_PIC^{n+1}``, plus, with ``beta > 0``, the
  paper's separable correction ``beta (v_p^n - v_PIC^n)`` (ASFLIP); ``move`` is that
  velocity.  With alpha = 0 and beta = 0 it is APIC.

Everything is written once over *channel groups* (``grid.GridLayout``): each
group holds some velocity components sampled at one offset.  Row a of C_p is
the affine vector c_ap of component a, so the MAC form (one scalar channel and
one vector c per component) and the collocated form (one vector channel, one
matrix C) are the same code; ``ti.static`` folds the collocated case into a
single stencil evaluation per particle.

With linear weights D_p is not constant and APIC uses the gradient form
``c_ap = sum_i grad(w_aip) u_ai`` instead.

``atomic=False`` writes grid sums as plain ``g[I] = g[I] + val``: only correct
when the caller guarantees that no two concurrent iterations touch one sample
(serialised loops, coloured blocks).  On CPU, Taichi's float ``+=`` is a
compare-and-swap loop, so this is where P2G's time goes.
"""

import taichi as ti

from taichi_apic.constants import compiled_in, compiled_part
from taichi_apic.grid import GridLayout
from taichi_apic.stencil import BSpline

SCHEMES = ("pic", "flip", "apic", "rpic", "polypic", "apic_flip")


def poly_modes(order: int, dim: int):
    """PolyPIC's modes past APIC's, as per-axis degrees (j_0, .., j_dim-1), j_d <= order, in the
    paper's order: by total degree, then mixed before pure (xy before G2(x)), then axis 0 first.
    The first ``1 + dim`` modes of the full list (the constant and the linear ones) are APIC's
    and are left out here."""
    import itertools
    allm = [t for t in itertools.product(range(order + 1), repeat=dim) if sum(t) > 1]
    return sorted(allm, key=lambda t: (sum(t), max(t), tuple(-j for j in t)))


POLY_KAPPA = 0.1


def centred_norms(order: int):
    """Weighted norms N_j = sum_k w_k G_j(z_k)^2 of the 1-D modes for a particle at the centre
    of its stencil (fx = 1 quadratic, 1.5 cubic), where they are largest: the scale of the
    regularisation (NumPy, the same recurrence as ``Transfer.poly_basis``)."""
    import numpy as np
    t = {2: 1.0, 3: 1.5}[order]
    if order == 2:
        w = np.array([0.5 * (1.5 - t) ** 2, 0.75 - (t - 1) ** 2, 0.5 * (t - 0.5) ** 2])
    else:
        a, b = 2 - t, t - 1
        w = np.array([a ** 3 / 6, 0.5 * b ** 3 - b ** 2 + 2 / 3, 0.5 * a ** 3 - a ** 2 + 2 / 3, b ** 3 / 6])
    z = np.arange(order + 1) - t
    G, N = [np.ones_like(z), z.copy()], [w.sum(), (w * z * z).sum()]
    for j in range(1, order):
        a_j, b_j = (w * z * G[j] ** 2).sum() / N[j], N[j] / N[j - 1]
        G.append((z - a_j) * G[j] - b_j * G[j - 1])
        N.append((w * G[-1] ** 2).sum())
    return [float(n) for n in N]


def full_modes(order: int, dim: int) -> int:
    """Scalar modes per velocity component of the full PolyPIC set: (order + 1)^dim."""
    return (order + 1) ** dim


@ti.data_oriented
class Transfer:
    def __init__(self, scheme: str, layout: GridLayout, stencil: BSpline,
                 flip_alpha: float = 0.95, atomic: bool = True, modes=None, beta: float = 0.0,
                 consts=None):
        if scheme not in SCHEMES:
            raise ValueError(f"unknown transfer scheme {scheme!r}; allowed: {', '.join(SCHEMES)}")
        self.scheme = scheme
        self.layout = layout
        self.stencil = stencil
        self.dim = layout.dim
        self.real = layout.real
        self.dx = layout.dx
        self.inv_dx = layout.inv_dx
        self.flip_alpha = float(flip_alpha)
        self.atomic = atomic
        self.affine = scheme in ("apic", "rpic", "polypic", "apic_flip")   # particles carry C_p
        self.flip = scheme in ("flip", "apic_flip")          # FLIP velocity increment (grid v_old)
        self.aflip = scheme == "apic_flip"
        self.beta = float(beta) if self.aflip else 0.0
        # the blend's numbers read at run time from the solver's table (``constants.py``): another
        # FLIP fraction or beta compiles nothing; the blend's ends (alpha = 0: the PIC or APIC
        # velocity, alpha = 1: pure FLIP) and beta = 0 stay compiled in, so alpha = 0 runs the
        # very arithmetic of APIC (the FLIP increment is not formed)
        c = consts or compiled_in(self.real)
        self.alpha_c, self.one_minus_alpha_c = c.add(self.flip_alpha), c.add(1.0 - self.flip_alpha)
        self.beta_c = c.add(self.beta)
        # PolyPIC: the modes past APIC's (``modes`` counts all of them, APIC's 1 + dim included)
        self.poly = scheme == "polypic"
        self.modes = []
        if self.poly:
            if not stencil.has_constant_D:
                raise ValueError("polypic needs a quadratic or cubic B-spline (transfer.order = 2 or 3)")
            full = full_modes(stencil.order, self.dim)
            n = full if modes is None else int(modes)
            if not 1 + self.dim < n <= full:
                raise ValueError(f"polypic modes = {n}: allowed {2 + self.dim} .. {full} "
                                 f"(order {stencil.order}, {self.dim}D; {1 + self.dim} is APIC)")
            self.modes = poly_modes(stencil.order, self.dim)[:n - 1 - self.dim]
        self.n_poly = len(self.modes)
        # A mode of degree j >= 2 on an axis loses its norm N_j where a node's weight vanishes
        # (quadratic: the particle half-way between nodes), and its coefficient num / N_j is then
        # one weak node's velocity blown up: measured, full PolyPIC blew up the MPM dam break and
        # the impact at frame 10-13 in f32 and f64 alike.  Each such axis factor is ramped by
        # rho = N_j / N_j(centred stencil): 0 below KAPPA, 1 above 2 KAPPA (exact projection),
        # linear between (``mode_inv_norm``).
        self.poly_kappa = POLY_KAPPA
        self.poly_centred = centred_norms(stencil.order) if self.poly else []
        # D_p^-1 (isotropic, constant) for quadratic / cubic; None for linear
        self.D_inv = stencil.D_inv_scale * self.inv_dx ** 2 if stencil.has_constant_D else 0.0
        self.D = 1.0 / self.D_inv if stencil.has_constant_D else 0.0

    def set_blend(self, alpha, beta):
        """Another FLIP fraction and ASFLIP position beta for the kernels already built (the
        solver's table holds them).  What is compiled in needs a new solver (``ValueError``,
        nothing written): the blend's ends (a fraction of 0 or 1, or a change away from one)
        and beta = 0 (no position correction; any scheme but apic_flip has none)."""
        a, b = float(alpha), float(beta)
        if compiled_part(a) != compiled_part(self.flip_alpha):
            raise ValueError(f"transfer.flip_alpha: {self.flip_alpha:g} -> {a:g} changes the compiled blend "
                             f"(0 and 1 are compiled in); build a new solver")
        if b != self.beta and (not self.aflip or (b == 0.0) != (self.beta == 0.0)):
            raise ValueError(f"transfer.position_beta: {self.beta:g} -> {b:g} changes the compiled step "
                             f"(beta = 0, and any scheme but apic_flip, has no position correction); "
                             f"build a new solver")
        c = self.alpha_c.table
        c.update({self.alpha_c.index: a, self.one_minus_alpha_c.index: 1.0 - a, self.beta_c.index: b})
        self.flip_alpha, self.beta = a, b

    # -- helpers -----------------------------------------------------------

    @ti.func
    def accumulate(self, f: ti.template(), I: ti.template(), val: ti.template()):
        """f[I] += val, atomically or as a plain add (see module docstring)."""
        if ti.static(self.atomic):
            f[I] += val
        else:
            f[I] = f[I] + val

    @ti.func
    def affine_part(self, C):
        """The matrix of C_p that P2G carries: C (APIC), skew(C) (RPIC), 0 (PIC/FLIP)."""
        A = ti.Matrix.zero(self.real, self.dim, self.dim)
        if ti.static(self.scheme in ("apic", "polypic", "apic_flip")):
            A = C
        elif ti.static(self.scheme == "rpic"):
            A = 0.5 * (C - C.transpose())
        return A

    # -- PolyPIC's modes ---------------------------------------------------
    @ti.func
    def poly_basis(self, fx, w):
        """The 1-D orthogonal polynomials of every axis at the stencil's nodes and their weighted
        norms: ``G[d * q + j, k] = G_j(z_k)`` on axis d (z_k = k - fx_d, grid units,
        q = order + 1) and ``norms[d * q + j] = sum_k w_kd G_j(z_k)^2``.  G_0 = 1, G_1 = z,
        G_{j+1} = (z - a_j) G_j - b_j G_{j-1} with a_j = <z G_j, G_j> / <G_j, G_j> and
        b_j = <G_j, G_j> / <G_{j-1}, G_{j-1}> (``mode_inv_norm`` regularises their products)."""
        q = ti.static(self.stencil.order + 1)
        S = ti.static(self.stencil.support)
        G = ti.Matrix.zero(self.real, self.dim * q, S)
        norms = ti.Vector.zero(self.real, self.dim * q)
        for d in ti.static(range(self.dim)):
            for k in ti.static(range(S)):
                z = self.real(float(k)) - fx[d]
                G[d * q, k] = 1.0
                G[d * q + 1, k] = z
                norms[d * q] += w[k, d]
                norms[d * q + 1] += w[k, d] * z * z
            for j in ti.static(range(1, q - 1)):
                za = ti.cast(0.0, self.real)
                for k in ti.static(range(S)):
                    za += w[k, d] * G[d * q + 1, k] * G[d * q + j, k] ** 2
                a = za / norms[d * q + j]
                b = norms[d * q + j] / norms[d * q + j - 1]
                for k in ti.static(range(S)):
                    G[d * q + j + 1, k] = (G[d * q + 1, k] - a) * G[d * q + j, k] - b * G[d * q + j - 1, k]
                    norms[d * q + j + 1] += w[k, d] * G[d * q + j + 1, k] ** 2
        return G, norms

    @ti.func
    def poly_tables(self, fx, w):
        """``poly_basis`` for PolyPIC, 1 x 1 placeholders (never read) for the other schemes."""
        if ti.static(self.poly):
            return self.poly_basis(fx, w)
        else:
            return ti.Matrix.zero(self.real, 1, 1), ti.Vector.zero(self.real, 1)

    @ti.func
    def mode_value(self, G: ti.template(), off: ti.template(), r: ti.template()):
        """s_r at stencil node ``off``: prod_d G_{j_d}(z_{off_d})."""
        q = ti.static(self.stencil.order + 1)
        s = ti.cast(1.0, self.real)
        for d in ti.static(range(self.dim)):
            s *= G[d * q + self.modes[r][d], off[d]]
        return s

    @ti.func
    def mode_norm(self, norms, r: ti.template()):
        """N_r = sum_i w_ip s_r(z_i)^2 = prod_d N_{d, j_d} (the weights factor)."""
        q = ti.static(self.stencil.order + 1)
        n = ti.cast(1.0, self.real)
        for d in ti.static(range(self.dim)):
            n *= norms[d * q + self.modes[r][d]]
        return n

    @ti.func
    def mode_inv_norm(self, norms, r: ti.template()):
        """1 / N_r of mode r times the ramp of every axis with degree >= 2 (see __init__):
        the exact projection wherever each such axis keeps 2 KAPPA of its centred norm."""
        q = ti.static(self.stencil.order + 1)
        f = ti.cast(1.0, self.real)
        for d in ti.static(range(self.dim)):
            j = ti.static(self.modes[r][d])
            if ti.static(j >= 2):
                rho = norms[d * q + j] * self.real(1.0 / (self.poly_kappa * self.poly_centred[j]))
                f *= ti.min(ti.max(rho - 1.0, 0.0), 1.0)
        inv = ti.cast(0.0, self.real)
        if f > 0:
            inv = f / self.mode_norm(norms, r)
        return inv

    @ti.func
    def poly_energy(self, xp, mp, Pp):
        """Kinetic energy of particle p's higher modes: 1/2 m_p sum_a sum_r |s_r|_a^2 (P_ap^r)^2,
        |s_r|_a^2 = sum_i w_aip s_r(z_ai)^2 the mode's weighted norm on component a's stencil
        (what the diagnostics add to the affine kinetic energy; 0 unless PolyPIC)."""
        e = ti.cast(0.0, self.real)
        if ti.static(self.poly):
            for g in ti.static(self.layout.groups):
                X = xp * self.real(self.inv_dx) - ti.Vector([self.real(o) for o in ti.static(g.offset)])
                _base, fx = self.stencil.base_fx(X)
                w = self.stencil.weights(fx)
                _G, norms = self.poly_basis(fx, w)
                for r in ti.static(range(self.n_poly)):
                    n = self.mode_norm(norms, r)
                    for a in ti.static(g.components):
                        e += Pp[a, r] ** 2 * n
            e *= 0.5 * mp
        return e

    @ti.func
    def int_times(self, k: ti.template(), x: ti.template()):
        """k x for a small static integer k != 0: x or -x without a product."""
        r = x
        if ti.static(k == -1):
            r = -x
        elif ti.static(k != 1):
            r = self.real(float(k)) * x
        return r

    @ti.func
    def rows(self, M, comps: ti.template()):
        """The rows ``comps`` (a static tuple) of a vector or matrix: the whole of it when they
        are all of its rows, so a collocated group's P2G is unchanged."""
        if ti.static(tuple(comps) == tuple(range(M.get_shape()[0]))):
            return M
        elif ti.static(len(M.get_shape()) == 1):
            return ti.Vector([M[a] for a in ti.static(comps)])
        else:
            return ti.Matrix([[M[a, d] for d in ti.static(range(M.get_shape()[1]))] for a in ti.static(comps)])

    @ti.func
    def times_offset(self, M: ti.template(), off: ti.template()):
        """M @ (off - centre) for a static stencil offset, ``centre`` the stencil's middle node
        (quadratic: 1, cubic: 2): sums and differences of M's columns, no products."""
        r = ti.Vector.zero(self.real, M.n)
        for d in ti.static(range(self.dim)):
            k = ti.static(off[d] - self.stencil.support // 2)
            if ti.static(k != 0):
                for a in ti.static(range(M.n)):
                    r[a] += self.int_times(k, M[a, d])
        return r

    @ti.func
    def add_outer_offset(self, M: ti.template(), u: ti.template(), off: ti.template()):
        """M += u (off - centre)^T in place, for a static stencil offset (``times_offset``'s
        centre): u, -u or a multiple of u added to the columns of M whose offset is not 0."""
        for d in ti.static(range(self.dim)):
            k = ti.static(off[d] - self.stencil.support // 2)
            if ti.static(k != 0):
                for a in ti.static(range(u.n)):
                    M[a, d] += self.int_times(k, u[a])

    # -- particle to grid --------------------------------------------------
    @ti.func
    def p2g(self, xp, mp, vp, Cp, Pp, G, with_force: ti.template()):
        """Scatter one particle:  m_i v_i += w_ip (m_p v_p + (m_p A(C_p) + G_p)(x_i - x_p)
        + m_p sum_r s_r(z_i) P_p^r), m_i += w_ip m_p.  ``G`` is an extra affine momentum
        (MLS-MPM stress ``-dt V_p D^-1 tau_p``), used when ``with_force``; ``Pp`` holds
        PolyPIC's higher-mode coefficients (dim x n_poly; ignored by the other schemes).
        FLIP also scatters the force-free momentum into ``v_old`` so the grid can form
        v_new - v_old (APIC/FLIP: with the affine part, which is in the grid's old velocity)."""
        A = mp * self.affine_part(Cp)
        A_free = A
        if ti.static(with_force):
            A += G
        mv = mp * vp
        Ad = A * self.real(self.dx)             # the affine momentum per grid unit
        for g in ti.static(self.layout.groups):
            X = xp * self.real(self.inv_dx) - ti.Vector([self.real(o) for o in ti.static(g.offset)])
            base, fx = self.stencil.base_fx(X)
            w = self.stencil.weights(fx)
            Gp, _norms = self.poly_tables(fx, w)
            # mv + A (x_i - x_p) = (mv - Ad (fx - c)) + Ad (off - c), c the stencil's middle
            # node: what varies over the stencil is Ad's columns times small integers (adds, no
            # products per node); measured from the middle, both parts stay as small as dpos.
            # Only the group's own components are formed (a MAC face group: one of dim)
            at0 = self.rows(mv - Ad @ (fx - self.real(float(self.stencil.support // 2))), g.components)
            Adg = self.rows(Ad, g.components)
            for off in ti.static(self.stencil.offsets()):
                weight = self.stencil.weight(w, off)
                I = base + off
                mom = weight * (at0 + self.times_offset(Adg, off))
                if ti.static(self.poly):
                    hi = ti.Vector.zero(self.real, ti.static(len(g.components)))
                    for r in ti.static(range(self.n_poly)):
                        s = self.mode_value(Gp, off, r)
                        for c in ti.static(range(len(g.components))):
                            hi[c] += s * Pp[g.components[c], r]
                    mom += (weight * mp) * hi
                if ti.static(g.vector):
                    self.accumulate(g.p2g_target, I, mom)
                else:
                    self.accumulate(g.p2g_target, I, mom[0])
                self.accumulate(g.m, I, weight * mp)
                if ti.static(self.flip and with_force):
                    old = weight * self.rows(mv, g.components)
                    if ti.static(self.aflip):
                        dpos = (off.cast(self.real) - fx) * self.real(self.dx)
                        old = weight * self.rows(mv + A_free @ dpos, g.components)
                    if ti.static(g.vector):
                        self.accumulate(g.p2g_old_target, I, old)
                    else:
                        self.accumulate(g.p2g_old_target, I, old[0])

    # -- grid to particle --------------------------------------------------
    @ti.func
    def gather(self, xp):
        """sum_i w_ip v_i: the grid velocity at xp, PIC's G2P velocity and nothing else (what
        ``g2p`` returns as v_new for PIC, bit for bit, without the gradient it also forms)."""
        v = ti.Vector.zero(self.real, self.dim)
        for g in ti.static(self.layout.groups):
            X = xp * self.real(self.inv_dx) - ti.Vector([self.real(o) for o in ti.static(g.offset)])
            base, fx = self.stencil.base_fx(X)
            w = self.stencil.weights(fx)
            Sv = ti.Vector.zero(self.real, ti.static(len(g.components)))
            for off in ti.static(self.stencil.offsets()):
                if ti.static(g.vector):
                    Sv += self.stencil.weight(w, off) * g.v[base + off]
                else:
                    Sv[0] += self.stencil.weight(w, off) * g.v[base + off]
            for c in ti.static(range(len(g.components))):
                v[g.components[c]] += Sv[c]
        return v

    @ti.func
    def g2p(self, xp, vp):
        """Gather one particle.  Returns (v_new, C_new, grad_v, P_new, v_move):

        grad_v = sum_i w_ip v_i (x_i - x_p)^T D^-1 (or sum_i v_i grad w_ip^T for linear),
        the velocity gradient MLS-MPM uses for F; C_new is what the particle
        keeps (grad_v for APIC, its skew part for RPIC, grad_v for PIC/FLIP,
        where P2G ignores it); v_new is the PIC, FLIP-blend or APIC velocity; P_new
        PolyPIC's higher-mode coefficients (a 1 x 1 zero for the other schemes); v_move the
        velocity positions move with: v_new, except APIC/FLIP's grid velocity (+ beta's
        separable correction).
        """
        v_pic = ti.Vector.zero(self.real, self.dim)
        dv = ti.Vector.zero(self.real, self.dim)
        B = ti.Matrix.zero(self.real, self.dim, self.dim)
        P = ti.Matrix.zero(self.real, self.dim, max(self.n_poly, 1))
        for g in ti.static(self.layout.groups):
            X = xp * self.real(self.inv_dx) - ti.Vector([self.real(o) for o in ti.static(g.offset)])
            base, fx = self.stencil.base_fx(X)
            w = self.stencil.weights(fx)
            dw = ti.Matrix.zero(self.real, self.stencil.support, self.dim)
            if ti.static(not self.stencil.has_constant_D):
                dw = self.stencil.dweights(fx)
            Gp, norms = self.poly_tables(fx, w)
            # constant D: sum_i w_i v_i (x_i - x_p)^T = dx (sum_i w_i v_i (off_i - c)^T - (sum_i w_i v_i)
            # (fx - c)^T), c the stencil's middle node: the first sum takes small integers (adds,
            # no products per node); measured from the middle, both parts stay as small as dpos
            nc = ti.static(len(g.components))
            Mv = ti.Matrix.zero(self.real, nc, self.dim)    # sum_i w_i v_i (off_i - c)^T
            Sv = ti.Vector.zero(self.real, nc)              # sum_i w_i v_i
            for off in ti.static(self.stencil.offsets()):
                weight = self.stencil.weight(w, off)
                I = base + off
                vi = g.v[I]
                if ti.static(self.stencil.has_constant_D):
                    wv = weight * vi
                    if ti.static(g.vector):
                        Sv += wv
                        self.add_outer_offset(Mv, wv, off)
                    else:
                        Sv[0] += wv
                        self.add_outer_offset(Mv, ti.Vector([wv]), off)
                else:
                    # the linear form's lever arm: the weight gradient
                    arm = self.stencil.grad_weight(w, dw, off, self.real(self.inv_dx))
                    if ti.static(g.vector):
                        v_pic += weight * vi
                        B += vi.outer_product(arm)
                    else:
                        a = ti.static(g.components[0])
                        v_pic[a] += weight * vi
                        for d in ti.static(range(self.dim)):
                            B[a, d] += vi * arm[d]
                if ti.static(g.vector):
                    if ti.static(self.flip):
                        if ti.static(g.has_dv):
                            dv += weight * g.dv[I]
                        else:
                            dv += weight * (vi - g.v_old[I])
                    if ti.static(self.poly):
                        for r in ti.static(range(self.n_poly)):
                            s = weight * self.mode_value(Gp, off, r)
                            for a in ti.static(range(self.dim)):
                                P[a, r] += s * vi[a]
                else:
                    a = ti.static(g.components[0])
                    if ti.static(self.flip):
                        if ti.static(g.has_dv):
                            dv[a] += weight * g.dv[I]
                        else:
                            dv[a] += weight * (vi - g.v_old[I])
                    if ti.static(self.poly):
                        for r in ti.static(range(self.n_poly)):
                            P[a, r] += weight * self.mode_value(Gp, off, r) * vi
            if ti.static(self.stencil.has_constant_D):
                fc = fx - self.real(float(self.stencil.support // 2))
                Bg = (Mv - Sv.outer_product(fc)) * self.real(self.dx)
                for c in ti.static(range(nc)):
                    a = ti.static(g.components[c])
                    v_pic[a] += Sv[c]
                    for d in ti.static(range(self.dim)):
                        B[a, d] += Bg[c, d]
            if ti.static(self.poly):
                for r in ti.static(range(self.n_poly)):
                    iv = self.mode_inv_norm(norms, r)
                    for a in ti.static(g.components):
                        P[a, r] *= iv
        grad_v = B
        if ti.static(self.stencil.has_constant_D):
            grad_v = B * self.real(self.D_inv)
        v_new = v_pic
        if ti.static(self.flip and self.flip_alpha == 1.0):
            v_new = vp + dv
        elif ti.static(self.flip and self.flip_alpha != 0.0):
            v_new = self.alpha_c.get() * (vp + dv) + self.one_minus_alpha_c.get() * v_pic
        v_move = v_new
        if ti.static(self.aflip):
            v_move = v_pic
            if ti.static(self.beta != 0.0):
                # v_p^n - v_PIC^n = v_p^n + sum_i w_ip (v_i - v_i^old) - v_PIC^{n+1}
                v_move += self.beta_c.get() * (vp + dv - v_pic)
        C_new = grad_v
        if ti.static(self.scheme == "rpic"):
            C_new = 0.5 * (grad_v - grad_v.transpose())
        return v_new, C_new, grad_v, P, v_move
