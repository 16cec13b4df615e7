"""Sand: Drucker-Prager elastoplasticity in Hencky strain, Klar, Gast, Pradhana, Fu, Schroeder,
Jiang, Teran 2016 ("Drucker-Prager elastoplasticity for sand animation", ACM TOG 35(4)).

Elastic part: St. Venant-Kirchhoff in Hencky strain (``hencky.py``), psi = mu tr(eps^2) +
lambda/2 tr(eps)^2, eps = log Sigma.  Yield surface, on the Kirchhoff stress tau with deviator s:

    y(tau) = ||s||_F + alpha (tr tau - tr tau_apex) <= 0,
    alpha = sqrt(2/3) 2 sin(phi) / (3 - sin(phi))          (phi: the friction angle),

a cone around the hydrostatic axis with its apex at tau_apex = (2 mu + d lambda) c I (c the
cohesion; c = 0: dry sand holds no tension).  In principal Hencky strain e (the trial strain
shifted by the apex, e = eps - c, and, with the volume correction, by the stored dilation) the
return mapping of the paper is, with e^ = e - tr(e)/d and
delta_gamma = ||e^|| + (d lambda + 2 mu) / (2 mu) alpha tr(e):

* expansion, tr(e) >= 0: no cone point holds it, F_E goes to the apex (e = 0);
* inside, delta_gamma <= 0: F_E unchanged;
* outside: the radial return e <- e - delta_gamma e^ / ||e^|| onto the cone, which keeps tr(e)
  (a non-associated flow with no plastic volume change) and the principal directions.

Volume correction (Tampubolon, Gast, Klar, Fu, Teran, Jiang, Museth 2017, "Multi-species simulation
of porous sand and water mixtures", ACM TOG 36(4)): the expansion case throws the dilation of a
separating element into plasticity; without a memory of it, the sand later resists being packed
back to its own density (the elastic state starts at the dilated one) and a pile gains volume.
J_p stores the plastic volume ratio det F_P (so det F_E J_p is the total volume ratio, as for
snow); with ``volume_correction`` the return mapping adds log(J_p)/d to every principal strain
before mapping, so that compression first uses the stored dilation up before it builds pressure,
and J_p goes back to 1 as soon as the element is in compression (case I or III).  Without it,
J_p only records the dilation.  J_p >= 1 either way.

The paper's hardening (the friction angle growing with the plastic strain q) is omitted:
phi is constant.

``events[0]`` counts return mappings that met det F_E <= 0 or a singular value below
``hencky.SIGMA_FLOOR``: the log strain is not finite there; the mapping reads |sigma|
(floored) and keeps the sign, so the inversion stays visible in det F_E (guard check 'plastic').
"""
import math

import taichi as ti

from taichi_apic.constants import compiled_in
from taichi_apic.materials.group import CountsEvents, counters
from taichi_apic.materials.hencky import SIGMA_FLOOR, HenckyElastic, principal_strain, rebuild


def friction_alpha(phi_degrees: float) -> float:
    """Klar et al. 2016: alpha = sqrt(2/3) 2 sin(phi) / (3 - sin(phi))."""
    s = math.sin(math.radians(phi_degrees))
    return math.sqrt(2.0 / 3.0) * 2.0 * s / (3.0 - s)


def plane_slope_limit(phi_degrees: float) -> float:
    """The steepest slope (degrees) a cohesionless layer of this cone holds at rest in 2D.

    With principal stresses s1, s2 the 2D cone reads |s1 - s2| / sqrt(2) <= -alpha (s1 + s2), a
    Mohr-Coulomb criterion of friction angle asin(sqrt(2) alpha), and an infinite Mohr-Coulomb
    slope stands up to its friction angle: 27.5 degrees for phi = 30 (the 3D alpha matches
    Mohr-Coulomb in triaxial compression, not in plane strain)."""
    return math.degrees(math.asin(math.sqrt(2.0) * friction_alpha(phi_degrees)))


@ti.data_oriented
class Sand(HenckyElastic, CountsEvents):
    uses_F = True
    uses_J = False
    uses_velocity_gradient = False
    plastic = True
    solid = True
    EVENTS = ("a return mapping met det F_E <= 0 (the log strain is not finite there)",)

    def __init__(self, spec, dim, real, consts=None):
        self.dim, self.real = dim, real
        c = consts or compiled_in(real)
        mu, lam = float(spec.mu), float(spec.lam)
        self.mu, self.lam = c.add(mu), c.add(lam)
        self.alpha = friction_alpha(float(spec.friction_angle))
        self.cohesion = c.add(spec.cohesion)
        self.cone = c.add((dim * lam + 2.0 * mu) / (2.0 * mu) * self.alpha)   # the return's k
        self.volume_correction = bool(spec.volume_correction)
        self.events = counters(c, 1)       # [degenerate] (see the module docstring)

    @ti.func
    def plasticity(self, F, Jp, dt, row=0):
        """Drucker-Prager return mapping of F_E (the three cases of the module docstring)."""
        dim = ti.static(self.dim)
        U, sig, V, eps = principal_strain(F, dim, self.real)
        c = self.cohesion.get(row)
        v = self.real(0.0)                      # the stored dilation log J_p, read back with the correction
        if ti.static(self.volume_correction):
            v = ti.log(Jp)
        e = eps + (v / self.real(float(dim)) - c)
        tr = e.sum()
        H = e
        Jp_new = Jp
        if tr >= 0:                        # expansion beyond the apex: project to the tip
            H = ti.zero(e)
            Jp_new = Jp * ti.exp(eps.sum() - self.real(float(dim)) * c)
        else:
            e_hat = e - tr / self.real(float(dim))
            nrm = e_hat.norm()
            k = self.cone.get(row)
            dg = nrm + k * tr
            if dg > 0:                     # outside the cone: radial return (tr e kept)
                H = e - (dg / nrm) * e_hat
            if ti.static(self.volume_correction):
                Jp_new = self.real(1.0)         # the stored dilation is now in the elastic state
        if F.determinant() <= 0 or ti.abs(sig).min() < self.real(SIGMA_FLOOR):
            self.count(row, 0)
        return rebuild(U, sig, V, H + c, dim, self.real), Jp_new
