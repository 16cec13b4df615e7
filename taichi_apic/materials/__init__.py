"""Constitutive models, one per file, each a set of ``ti.func`` hooks.

Every model exposes:

* ``kirchhoff(F, J, Jp, C, row)``: Kirchhoff stress tau = P F^T (what MLS-MPM scatters);
  C is the full velocity gradient (read only where ``uses_velocity_gradient``);
* ``energy(F, J, Jp, row)``: stored energy per unit reference volume (diagnostics);
* ``plasticity(F, Jp, dt, row)`` -> (F, Jp): return mapping, only where ``plastic`` (dt: the substep,
  which a rate-dependent flow rule reads);
* optional ``hardening(Jp, row)``: the factor the model's stiffness grows by (snow), which the time
  step's wave speed follows; optional ``events`` (an i32 field the return mapping counts into,
  through ``group.CountsEvents.count``) with ``EVENTS`` (what each count means, for the run
  guard's message).

``row`` (default 0) is the particle's row in its ``group.MaterialGroup``: materials of one
model and one compiled code run one model's hooks, each reading its own numbers.

``uses_F`` / ``uses_J`` / ``plastic`` / ``uses_velocity_gradient`` say which particle state the model needs,
so the solver allocates and updates only that.
"""
from taichi_apic.materials.elastic import FixedCorotated
from taichi_apic.materials.group import group
from taichi_apic.materials.sand import Sand
from taichi_apic.materials.snow import Snow
from taichi_apic.materials.viscoplastic import Viscoplastic
from taichi_apic.materials.water import Water

MODELS = {"water": Water, "elastic": FixedCorotated, "snow": Snow, "sand": Sand, "viscoplastic": Viscoplastic}


def build(spec, dim, real, consts=None):
    """The model object for a ``scene.schema.Material``; its numbers go into ``consts`` (a
    solver's ``constants.Constants``, read at run time) or, without one, into the kernels."""
    return MODELS[spec.model](spec, dim, real, consts)


def build_groups(mats, used, dim, real, consts):
    """The models of materials ``used`` (indices into ``mats``), each material's own
    ({index: model}, its numbers in ``consts``), and their ``MaterialGroup`` list: what a
    kernel branches over."""
    models = {k: build(mats[k], dim, real, consts) for k in used}
    return models, group(models, consts)
