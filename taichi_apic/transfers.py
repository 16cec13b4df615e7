"""Particle <-> grid transfers shared by the MPM and MAC-fluid solvers.

Schemes (Jiang, Schroeder, Selle, Teran, Stomakhin 2015):

* PIC   P2G ``m_i v_i = sum_p w_ip m_p v_p``;      G2P ``v_p = sum_i w_ip v_i``
* FLIP  G2P ``v_p = alpha (v_p + sum_i w_ip (v_i - v_i^old)) + (1 - alpha) sum_i w_ip v_i``
* APIC  G2P ``C_p = (sum_i w_ip v_i (x_i - x_p)^T) D_p^-1``;
        P2G ``m_i v_i = sum_p w_ip m_p (v_p + C_p (x_i - x_p))``
* RPIC  APIC with only the skew-symmetric part of C_p kept.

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

from taichi_apic.grid import GridLayout
from taichi_apic.stencil import BSpline

SCHEMES = ("pic", "flip", "apic", "rpic")


@ti.data_oriented
class Transfer:
    def __init__(self, scheme: str, layout: GridLayout, stencil: BSpline,
                 flip_alpha: float = 0.95, atomic: bool = True):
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
        self.affine = scheme in ("apic", "rpic")       # particles carry affine momentum
        self.flip = scheme == "flip"
        # D_p^-1 (isotropic, constant) for quadratic / cubic; None for linear
        self.D_inv = stencil.D_inv_scale * self.inv_dx ** 2 if stencil.has_constant_D else 0.0
        self.D = 1.0 / self.D_inv if stencil.has_constant_D else 0.0

    # -- helpers -----------------------------------------------------------
    @ti.func
    def accumulate(self, f: ti.template(), I, val):
        """f[I] += val, atomically or as a plain add (see module docstring)."""
        if ti.static(self.atomic):
            f[I] += val
        else:
            f[I] = f[I] + val

    @ti.func
    def affine_part(self, C):
        """The matrix of C_p that P2G carries: C (APIC), skew(C) (RPIC), 0 (PIC/FLIP)."""
        A = ti.Matrix.zero(self.real, self.dim, self.dim)
        if ti.static(self.scheme == "apic"):
            A = C
        elif ti.static(self.scheme == "rpic"):
            A = 0.5 * (C - C.transpose())
        return A

    # -- particle to grid --------------------------------------------------
    @ti.func
    def p2g(self, xp, mp, vp, Cp, G, with_force: ti.template()):
        """Scatter one particle:  m_i v_i += w_ip (m_p v_p + (m_p A(C_p) + G_p)(x_i - x_p)),
        m_i += w_ip m_p.  ``G`` is an extra affine momentum (MLS-MPM stress
        ``-dt V_p D^-1 tau_p``), used when ``with_force``.  FLIP also scatters the
        force-free momentum into ``v_old`` so the grid can form v_new - v_old."""
        A = mp * self.affine_part(Cp)
        if ti.static(with_force):
            A += G
        mv = mp * vp
        for g in ti.static(self.layout.groups):
            X = xp * self.real(self.inv_dx) - ti.Vector([self.real(o) for o in ti.static(g.offset)])
            base, fx = self.stencil.base_fx(X)
            w = self.stencil.weights(fx)
            for off in ti.static(self.stencil.offsets()):
                weight = self.stencil.weight(w, off)
                dpos = (off.cast(self.real) - fx) * self.real(self.dx)
                I = base + off
                mom = weight * (mv + A @ dpos)
                if ti.static(g.vector):
                    self.accumulate(g.p2g_target, I, mom)
                else:
                    self.accumulate(g.p2g_target, I, mom[g.components[0]])
                self.accumulate(g.m, I, weight * mp)
                if ti.static(self.flip and with_force):
                    if ti.static(g.vector):
                        self.accumulate(g.p2g_old_target, I, weight * mv)
                    else:
                        self.accumulate(g.p2g_old_target, I, weight * mv[g.components[0]])

    # -- grid to particle --------------------------------------------------
    @ti.func
    def g2p(self, xp, vp):
        """Gather one particle.  Returns (v_new, C_new, grad_v):

        grad_v = sum_i w_ip v_i (x_i - x_p)^T D^-1 (or sum_i v_i grad w_ip^T for linear),
        the velocity gradient MLS-MPM uses for F; C_new is what the particle
        keeps (grad_v for APIC, its skew part for RPIC, grad_v for PIC/FLIP,
        where P2G ignores it); v_new is the PIC, FLIP-blend or APIC velocity.
        """
        v_pic = ti.Vector.zero(self.real, self.dim)
        dv = ti.Vector.zero(self.real, self.dim)
        B = ti.Matrix.zero(self.real, self.dim, self.dim)
        for g in ti.static(self.layout.groups):
            X = xp * self.real(self.inv_dx) - ti.Vector([self.real(o) for o in ti.static(g.offset)])
            base, fx = self.stencil.base_fx(X)
            w = self.stencil.weights(fx)
            dw = ti.Matrix.zero(self.real, self.stencil.support, self.dim)
            if ti.static(not self.stencil.has_constant_D):
                dw = self.stencil.dweights(fx)
            for off in ti.static(self.stencil.offsets()):
                weight = self.stencil.weight(w, off)
                I = base + off
                # lever arm (constant-D form) or weight gradient (linear form)
                arm = ti.Vector.zero(self.real, self.dim)
                if ti.static(self.stencil.has_constant_D):
                    arm = weight * (off.cast(self.real) - fx) * self.real(self.dx)
                else:
                    arm = self.stencil.grad_weight(w, dw, off, self.real(self.inv_dx))
                vi = g.v[I]
                if ti.static(g.vector):
                    v_pic += weight * vi
                    B += vi.outer_product(arm)
                    if ti.static(self.flip):
                        if ti.static(g.has_dv):
                            dv += weight * g.dv[I]
                        else:
                            dv += weight * (vi - g.v_old[I])
                else:
                    a = ti.static(g.components[0])
                    v_pic[a] += weight * vi
                    for d in ti.static(range(self.dim)):
                        B[a, d] += vi * arm[d]
                    if ti.static(self.flip):
                        if ti.static(g.has_dv):
                            dv[a] += weight * g.dv[I]
                        else:
                            dv[a] += weight * (vi - g.v_old[I])
        grad_v = B
        if ti.static(self.stencil.has_constant_D):
            grad_v = B * self.real(self.D_inv)
        v_new = v_pic
        if ti.static(self.flip):
            v_new = self.real(self.flip_alpha) * (vp + dv) + self.real(1.0 - self.flip_alpha) * v_pic
        C_new = grad_v
        if ti.static(self.scheme == "rpic"):
            C_new = 0.5 * (grad_v - grad_v.transpose())
        return v_new, C_new, grad_v
