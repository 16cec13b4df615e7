"""Weakly compressible water (MPM): a J-based equation of state.

Energy psi(J) = K/2 (J - 1)^2, so the Kirchhoff stress is
tau = J psi'(J) I = K J (J - 1) I  (a pressure p = -K (J - 1)),
plus an optional Newtonian viscous part tau_v = 2 eta J sym(grad v) = eta J (C + C^T),
where C is the full velocity gradient (under RPIC not the particle's skew C_p: the
solver keeps grad v apart for viscous water).
Only J (volume ratio) is tracked: F's shear part means nothing in a fluid.
"""
import taichi as ti

from taichi_apic.constants import compiled_in


@ti.data_oriented
class Water:
    uses_F = False
    uses_J = True
    plastic = False
    solid = False

    def __init__(self, spec, dim, real, consts=None):
        self.dim, self.real = dim, real
        c = consts or compiled_in(real)
        K = float(spec.bulk_modulus)
        self.eta = float(spec.viscosity)
        self.uses_velocity_gradient = self.eta > 0.0    # the solver must pass the full grad v
        self.K, self.half_K, self.eta_c = c.add(K), c.add(0.5 * K), c.add(self.eta)

    @ti.func
    def kirchhoff(self, F, J, Jp, C, row=0):
        I = ti.Matrix.identity(self.real, self.dim)
        tau = self.K.get(row) * J * (J - 1.0) * I
        if ti.static(self.eta > 0.0):
            tau += self.eta_c.get(row) * J * (C + C.transpose())
        return tau

    @ti.func
    def energy(self, F, J, Jp, row=0):
        return self.half_K.get(row) * (J - 1.0) ** 2

    @ti.func
    def plasticity(self, F, Jp, dt, row=0):
        return F, Jp
