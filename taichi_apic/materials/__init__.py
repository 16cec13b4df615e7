"""Constitutive models, one per file, each a set of ``ti.func`` hooks.

Every model exposes:

* ``kirchhoff(F, J, Jp, C)``: Kirchhoff stress tau = P F^T (what MLS-MPM scatters);
  C is the full velocity gradient (read only where ``uses_velocity_gradient``);
* ``energy(F, J, Jp)``: stored energy per unit reference volume (diagnostics);
* ``plasticity(F, Jp, dt)`` -> (F, Jp): return mapping, only where ``plastic`` (dt: the substep,
  which a rate-dependent flow rule reads);
* optional ``hardening(Jp)``: the factor the model's stiffness grows by (snow), which the time
  step's wave speed follows; optional ``events`` (an i32 field the return mapping counts into)
  with ``EVENTS`` (what each count means, for the run guard's message).

``uses_F`` / ``uses_J`` / ``plastic`` / ``uses_velocity_gradient`` say which particle state the model needs,
so the solver allocates and updates only that.
"""
from taichi_apic.materials.elastic import FixedCorotated
from taichi_apic.materials.sand import Sand
from taichi_apic.materials.snow import Snow
from taichi_apic.materials.viscoplastic import Viscoplastic
from taichi_apic.materials.water import Water

MODELS = {"water": Water, "elastic": FixedCorotated, "snow": Snow, "sand": Sand, "viscoplastic": Viscoplastic}


def build(spec, dim, real, consts=None):
    """The model object for a ``scene.schema.Material``; its numbers go into ``consts`` (a
    solver's ``constants.Constants``, read at run time) or, without one, into the kernels."""
    return MODELS[spec.model](spec, dim, real, consts)
