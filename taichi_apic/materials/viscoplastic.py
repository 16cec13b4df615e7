"""Viscoplastic paste or mud: von Mises plasticity with a Herschel-Bulkley flow rule.

The model is that of Yue, Smith, Batty, Zheng, Grinspun 2015 ("Continuum foam: a material
point method for shear-dependent flows", ACM TOG 34(5)): an elastic solid below a yield
stress, and above it a plastic flow whose rate grows with the overstress as the
Herschel-Bulkley law says, integrated by a return mapping that solves for the overstress
implicitly.  Two choices differ from the paper, both said in the scene keys' docs:

* the elastic part is St. Venant-Kirchhoff in Hencky strain (``hencky.py``, as ``sand``),
  where Yue et al. use a neo-Hookean energy on the elastic left Cauchy-Green tensor b_E.
  In Hencky strain the deviatoric Kirchhoff stress is s = 2 mu e^ (e^ the deviatoric
  principal log strain), so the von Mises return is an exact radial scaling of e^ (the same
  log-strain radial return that Klar et al. 2016 make onto their Drucker-Prager cone), and
  the closed forms below hold to round-off;
* ``yield_stress`` tau_Y and ``viscosity`` eta are the shear quantities a rheometer fits,
  tau = tau_Y + eta gamma_dot^n in steady simple shear (Yue et al. write the yield in
  terms of a tensile yield stress, sigma_Y = sqrt(3) tau_Y for von Mises).

In tensor form, with ||.|| the Frobenius norm: in simple shear ||s|| = sqrt(2) tau and the
plastic rate of deformation has ||D_p|| = gamma_dot / sqrt(2), so the model is

    yield:  ||s|| <= sqrt(2) tau_Y,
    flow:   ||s|| = sqrt(2) (tau_Y + eta gamma_dot^n),   gamma_dot = sqrt(2) ||D_p||,   D_p || s.

One step: the trial deviatoric strain e^_tr (norm r_tr = ||e^_tr||, trial stress
s_tr = 2 mu r_tr) yields when s_tr > sqrt(2) tau_Y.  Backward Euler on the flow,
r = r_tr - ||D_p|| dt, gives for g = gamma_dot >= 0

    h(g) = sqrt(2) mu dt g + sqrt(2) eta g^n - (s_tr - sqrt(2) tau_Y) = 0,

increasing in g, with one root in [0, (s_tr - sqrt(2) tau_Y) / (sqrt(2) mu dt)].  eta = 0:
the return lands on the yield surface (perfect plasticity); n = 1 (Bingham):
g = (s_tr - sqrt(2) tau_Y) / (sqrt(2) (mu dt + eta)); otherwise a bracketed Newton iteration
(bisection where Newton leaves the bracket) to round-off.  The volume part of the strain is
elastic (no plastic volume change: J_p stays 1).

The overstress is implicit, so the viscous part adds no time-step bound of its own: the stress
after the return is at most the elastic trial stress, and the elastic wave bound
(``stable_dt``) covers it.

``events[0]`` counts return mappings that met det F_E <= 0 or a singular value below
``hencky.SIGMA_FLOOR`` (no finite log strain), as ``sand`` does; ``events[1]`` those whose
Newton iteration did not meet its tolerance within NEWTON_ITERS (the stress is then the
bracket's best, no longer the flow rule's to round-off).
"""
import math

import taichi as ti

from taichi_apic.constants import compiled_in
from taichi_apic.materials.group import CountsEvents, counters
from taichi_apic.materials.hencky import SIGMA_FLOOR, HenckyElastic, principal_strain, rebuild

NEWTON_ITERS = 60
SQRT2 = math.sqrt(2.0)


@ti.data_oriented
class Viscoplastic(HenckyElastic, CountsEvents):
    uses_F = True
    uses_J = False
    uses_velocity_gradient = False
    plastic = True
    solid = True
    EVENTS = ("a return mapping met det F_E <= 0 (the log strain is not finite there)",
              f"the Herschel-Bulkley solve did not converge in {NEWTON_ITERS} iterations")

    def __init__(self, spec, dim, real, consts=None):
        self.dim, self.real = dim, real
        c = consts or compiled_in(real)
        mu = float(spec.mu)
        self.mu, self.lam = c.add(mu), c.add(spec.lam)
        self.eta = float(spec.viscosity)            # 0 and n = 1 choose the solve (compiled in)
        self.n = float(spec.flow_index)
        self.sqrt2_mu, self.two_mu = c.add(SQRT2 * mu), c.add(2.0 * mu)
        self.sqrt2_tau_y = c.add(SQRT2 * float(spec.yield_stress))
        self.sqrt2_eta, self.n_c = c.add(SQRT2 * self.eta), c.add(self.n)
        self.events = counters(c, 2)       # [degenerate, not converged]
        f64 = real == ti.f64
        self.tiny = 1e-300 if f64 else 1e-30     # keeps g^n / g finite at g = 0
        self.ulp = 2.2e-16 if f64 else 1.2e-7

    @ti.func
    def shear_rate(self, excess, dt, row=0):
        """gamma_dot >= 0 with h(gamma_dot) = 0 (module docstring); excess = s_tr - sqrt(2) tau_Y > 0."""
        a = self.sqrt2_mu.get(row) * dt            # h(g) = a g + b g^n - excess
        g = self.real(0.0)
        if ti.static(self.eta == 0.0):
            g = excess / a
        elif ti.static(self.n == 1.0):
            g = excess / (a + self.sqrt2_eta.get(row))
        else:
            b = self.sqrt2_eta.get(row)
            n = self.n_c.get(row)
            lo, hi = self.real(0.0), excess / a
            # start where the larger of the two terms alone would balance the excess
            g = ti.min(hi, ti.pow(excess / b, 1.0 / n))
            done = False
            for _ in range(NEWTON_ITERS):
                if not done:
                    gn = ti.pow(g, n)
                    h = a * g + b * gn - excess
                    if h > 0:
                        hi = g
                    else:
                        lo = g
                    dh = a + b * n * gn / ti.max(g, self.real(self.tiny))
                    step = h / dh
                    g_new = g - step
                    if g_new <= lo or g_new >= hi:
                        g_new = 0.5 * (lo + hi)
                    if ti.abs(g_new - g) <= self.real(4.0 * self.ulp) * ti.abs(g_new) or hi - lo <= 0:
                        done = True
                    g = g_new
            if not done:
                self.count(row, 1)
        return g

    @ti.func
    def plasticity(self, F, Jp, dt, row=0):
        """Von Mises return with the Herschel-Bulkley overstress (module docstring)."""
        dim = ti.static(self.dim)
        U, sig, V, eps = principal_strain(F, dim, self.real)
        tr = eps.sum()
        e_hat = eps - tr / self.real(float(dim))
        r = e_hat.norm()
        s_tr = self.two_mu.get(row) * r
        excess = s_tr - self.sqrt2_tau_y.get(row)
        H = eps
        if excess > 0:
            g = self.shear_rate(excess, dt, row)
            r_new = r - g * dt / self.real(SQRT2)       # ||e^|| after the flow: ||D_p|| dt = g dt / sqrt(2)
            H = tr / self.real(float(dim)) + (r_new / r) * e_hat
        if F.determinant() <= 0 or ti.abs(sig).min() < self.real(SIGMA_FLOOR):
            self.count(row, 0)
        return rebuild(U, sig, V, H, dim, self.real), Jp
