"""Snow plasticity, Stomakhin, Schroeder, Chai, Teran, Selle 2013.

Elastic part: fixed-corotated with Lame parameters hardened by
h = exp(xi (1 - J_p)), J_p = det(F_plastic).  Return mapping: the singular
values of the elastic F are clamped to [1 - theta_c, 1 + theta_s]; the volume
change removed by the clamp moves into J_p.
"""
import taichi as ti

from taichi_apic.materials.elastic import corotated_energy, corotated_tau


@ti.data_oriented
class Snow:
    uses_F = True
    uses_J = False
    uses_velocity_gradient = False
    plastic = True
    solid = True

    def __init__(self, spec, dim, real):
        self.dim, self.real = dim, real
        self.mu = float(spec.mu)
        self.lam = float(spec.lam)
        self.xi = float(spec.hardening)
        self.lo = 1.0 - float(spec.theta_c)
        self.hi = 1.0 + float(spec.theta_s)

    @ti.func
    def hardening(self, Jp):
        """h = exp(xi (1 - J_p)), capped so a very compressed sample stays finite."""
        return ti.exp(ti.min(self.real(self.xi) * (1.0 - Jp), 20.0))

    @ti.func
    def kirchhoff(self, F, J, Jp, C):
        h = self.hardening(Jp)
        return corotated_tau(F, self.real(self.mu) * h, self.real(self.lam) * h, self.dim, self.real)

    @ti.func
    def energy(self, F, J, Jp):
        h = self.hardening(Jp)
        return corotated_energy(F, self.real(self.mu) * h, self.real(self.lam) * h, self.dim, self.real)

    @ti.func
    def plasticity(self, F, Jp):
        """Clamp singular values: sigma_i <- clamp(sigma_i, 1 - theta_c, 1 + theta_s)."""
        U, sig, V = ti.svd(F, self.real)
        Jp_new = Jp
        for d in ti.static(range(self.dim)):
            s = sig[d, d]
            s_new = ti.min(ti.max(s, self.real(self.lo)), self.real(self.hi))
            Jp_new *= s / s_new
            sig[d, d] = s_new
        return U @ sig @ V.transpose(), Jp_new
