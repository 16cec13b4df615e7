"""Snow plasticity, Stomakhin, Schroeder, Chai, Teran, Selle 2013.

Elastic part: fixed-corotated with Lame parameters hardened by
h = exp(xi (1 - J_p)), J_p = det(F_plastic).  Return mapping: the singular
values of the elastic F are clamped to [1 - theta_c, 1 + theta_s]; the volume
change removed by the clamp moves into J_p.

Two guards, both reported by the run guard (``guard.py``, check 'snow'):

* an inverted element (det F_E <= 0: in 3D Taichi's SVD returns a negative singular
  value, in 2D a reflection U) would, in 3D, multiply J_p by a negative ratio and un-invert F_E.
  The clamp acts on |sigma| and keeps its sign instead, so J_p stays positive and the
  inversion stays visible in det F_E; ``events[0]`` counts such return mappings.
* h is capped at exp(HARDENING_EXP_CAP) (4.9e8) so that tau stays finite; with J_p > 0
  that needs xi > HARDENING_EXP_CAP, and ``events[1]`` counts the return mappings
  that left J_p beyond it (the stress is then no longer the model's).

``events`` counts since the guard last read and cleared it.
"""
import taichi as ti

from taichi_apic.constants import compiled_in
from taichi_apic.materials.elastic import corotated_energy, corotated_tau
from taichi_apic.materials.group import CountsEvents, counters

HARDENING_EXP_CAP = 20.0      # h <= e^20: tau stays finite


@ti.data_oriented
class Snow(CountsEvents):
    uses_F = True
    uses_J = False
    uses_velocity_gradient = False
    plastic = True
    solid = True

    def __init__(self, spec, dim, real, consts=None):
        self.dim, self.real = dim, real
        c = consts or compiled_in(real)
        self.mu, self.lam = c.add(spec.mu), c.add(spec.lam)
        self.xi = c.add(spec.hardening)
        self.lo = c.add(1.0 - float(spec.theta_c))
        self.hi = c.add(1.0 + float(spec.theta_s))
        self.events = counters(c, 2)       # [inverted, hardening capped] (see module docstring)

    @ti.func
    def hardening(self, Jp, row=0):
        """h = exp(xi (1 - J_p)), the exponent capped at HARDENING_EXP_CAP (counted in plasticity)."""
        return ti.exp(ti.min(self.xi.get(row) * (1.0 - Jp), self.real(HARDENING_EXP_CAP)))

    @ti.func
    def kirchhoff(self, F, J, Jp, C, row=0):
        h = self.hardening(Jp, row)
        return corotated_tau(F, self.mu.get(row) * h, self.lam.get(row) * h, self.dim, self.real)

    @ti.func
    def energy(self, F, J, Jp, row=0):
        h = self.hardening(Jp, row)
        return corotated_energy(F, self.mu.get(row) * h, self.lam.get(row) * h, self.dim, self.real)

    @ti.func
    def plasticity(self, F, Jp, dt, row=0):
        """Clamp singular values: |sigma_i| <- clamp(|sigma_i|, 1 - theta_c, 1 + theta_s), sign kept;
        J_p *= |sigma_i| / |sigma_i|_new, so J_p stays positive (see the module docstring)."""
        U, sig, V = ti.svd(F, self.real)
        Jp_new = Jp
        for d in ti.static(range(self.dim)):
            s = sig[d, d]
            a = ti.abs(s)
            a_new = ti.min(ti.max(a, self.lo.get(row)), self.hi.get(row))
            if a > 0:
                Jp_new *= a / a_new
            sig[d, d] = -a_new if s < 0 else a_new
        if F.determinant() <= 0:
            self.count(row, 0)
        if self.xi.get(row) * (1.0 - Jp_new) > self.real(HARDENING_EXP_CAP):
            self.count(row, 1)
        return U @ sig @ V.transpose(), Jp_new
