"""Fixed-corotated hyperelasticity ("jelly"), Stomakhin et al. 2012.

psi(F) = mu sum_i (sigma_i - 1)^2 + lambda/2 (J - 1)^2, with mu and lambda
from Young's modulus E and Poisson's ratio nu.  First Piola stress
P = 2 mu (F - R) + lambda (J - 1) J F^-T, so the Kirchhoff stress is
tau = P F^T = 2 mu (F - R) F^T + lambda (J - 1) J I   (R from F = R S).
"""
import taichi as ti

from taichi_apic.constants import compiled_in


@ti.func
def corotated_tau(F, mu, lam, dim: ti.template(), real: ti.template()):
    """tau = 2 mu (F - R) F^T + lam (J - 1) J I; shared by elastic and snow."""
    R, S = ti.polar_decompose(F, real)
    J = F.determinant()
    return 2.0 * mu * (F - R) @ F.transpose() + lam * (J - 1.0) * J * ti.Matrix.identity(real, dim)


@ti.func
def corotated_energy(F, mu, lam, dim: ti.template(), real: ti.template()):
    """mu sum (sigma_i - 1)^2 + lam/2 (J - 1)^2, via ||F - R||_F^2 = sum (sigma_i - 1)^2."""
    R, S = ti.polar_decompose(F, real)
    J = F.determinant()
    D = F - R
    return mu * (D * D).sum() + 0.5 * lam * (J - 1.0) ** 2


@ti.data_oriented
class FixedCorotated:
    uses_F = True
    uses_J = False
    uses_velocity_gradient = False
    plastic = False
    solid = True

    def __init__(self, spec, dim, real, consts=None):
        self.dim, self.real = dim, real
        c = consts or compiled_in(real)
        self.mu, self.lam = c.add(spec.mu), c.add(spec.lam)

    @ti.func
    def kirchhoff(self, F, J, Jp, C, row=0):
        return corotated_tau(F, self.mu.get(row), self.lam.get(row), self.dim, self.real)

    @ti.func
    def energy(self, F, J, Jp, row=0):
        return corotated_energy(F, self.mu.get(row), self.lam.get(row), self.dim, self.real)

    @ti.func
    def plasticity(self, F, Jp, dt, row=0):
        return F, Jp
