"""Per-particle values for the exports (``[output] attributes``), read between frames.

``ParticleAttributes(sim, names)`` gives, after any frame, a dict name -> NumPy array of
the live particles for the names asked:

``velocity`` (N, 3) float (2D: z = 0), ``speed`` (N,), ``material`` (N,) int32, ``color``
(N, 3) uint8 (the material's display colour), ``J`` (the volume ratio: MPM water's tracked
J, det F of solids), ``det_F`` (the same numbers: a water particle's only tracked part of
F is its J), ``J_p`` (snow's plastic volume ratio, 1 elsewhere), ``pressure``
(``-tr(sigma) / dim``) and ``von_mises`` (``sqrt(3/2 s:s)``, s the deviatoric part of sigma),
with the Cauchy stress ``sigma = tau / J`` and tau the Kirchhoff stress of each material's
own ``kirchhoff`` hook (``materials/``), evaluated in one kernel here on the particle state
(F, J, J_p and the velocity gradient C as the last G2P left them).  Nothing runs inside
the step, and the kernel is compiled only when a stress or volume attribute is asked for.

Which names a scene may ask for is the loader's rule (``loader.allowed_attributes``).
"""
from typing import Dict, Sequence

import numpy as np
import taichi as ti

from taichi_apic import materials as materials_mod
from taichi_apic.constants import Constants

KERNEL_ATTRIBUTES = ("J", "det_F", "J_p", "pressure", "von_mises")


@ti.data_oriented
class StressProbe:
    """J (det F for solids), Cauchy pressure and von Mises stress of every live particle."""

    def __init__(self, plan, state):
        self.state = state
        self.dim = state.dim
        self.real = state.real
        self.mat_ids = list(plan.used)
        # the materials' numbers read at run time from a table of the probe's own, as the
        # solver's kernels read theirs (``constants.py``)
        self.consts = Constants(self.real)
        self.models, self.groups = materials_mod.build_groups(plan.materials, self.mat_ids, self.dim,
                                                              self.real, self.consts)
        self.vol = ti.field(self.real, state.n)          # J: volume ratio
        self.pressure = ti.field(self.real, state.n)
        self.von_mises = ti.field(self.real, state.n)
        self.consts.place()

    @ti.kernel
    def compute(self):
        """sigma = tau(F, J, J_p, grad v) / J; p = -tr(sigma) / dim; s = sigma - p' I (p' = tr/dim);
        von Mises = sqrt(3/2 s:s)."""
        st = self.state
        dim = ti.static(self.dim)
        I = ti.Matrix.identity(self.real, dim)
        for p in range(st.live()):
            F, J, Jp, grad_v = st.deformation(p)
            tau = ti.Matrix.zero(self.real, dim, dim)
            vol = J
            for g in ti.static(self.groups):
                if g.holds(st.material[p]):
                    tau = g.model.kirchhoff(F, J, Jp, grad_v, g.row(st.material[p]))
                    if ti.static(g.model.solid):
                        vol = F.determinant()
            sigma = tau / vol
            mean = sigma.trace() / dim
            s = sigma - mean * I
            self.vol[p] = vol
            self.pressure[p] = -mean
            self.von_mises[p] = ti.sqrt(1.5 * (s * s).sum())


class ParticleAttributes:
    """The attribute arrays of ``sim``'s live particles (see the module docstring)."""

    def __init__(self, sim, names: Sequence[str]):
        self.sim = sim
        self.names = tuple(names)
        scene = sim.scene
        self.palette = np.array([m.color for m in scene.materials], np.float64)
        self.probe = None
        if set(self.names) & {"J", "det_F", "pressure", "von_mises"}:
            self.probe = StressProbe(sim.plan, sim.solver.state)

    def arrays(self, parts=None) -> Dict[str, np.ndarray]:
        """name -> array (N,) or (N, 3) for the names asked; ``parts``: ``sim.particles()``
        if already read."""
        parts = self.sim.particles() if parts is None else parts
        state = self.sim.solver.state
        n = len(parts["x"])
        out: Dict[str, np.ndarray] = {}
        want = set(self.names)
        if self.probe is not None:
            self.probe.compute()
        for name in self.names:
            if name == "velocity":
                v = np.zeros((n, 3), parts["v"].dtype)
                v[:, :parts["v"].shape[1]] = parts["v"]
                out[name] = v
            elif name == "speed":
                out[name] = np.linalg.norm(np.asarray(parts["v"], np.float64), axis=1).astype(parts["v"].dtype)
            elif name == "material":
                out[name] = np.asarray(parts["material"], np.int32)
            elif name == "color":
                out[name] = color_bytes(self.palette, parts["material"])
            elif name in ("J", "det_F"):
                out[name] = self.probe.vol.to_numpy()[:n]
            elif name == "pressure":
                out[name] = self.probe.pressure.to_numpy()[:n]
            elif name == "von_mises":
                out[name] = self.probe.von_mises.to_numpy()[:n]
            elif name == "J_p":
                out[name] = (state.Jp.to_numpy()[:n] if state.Jp is not None
                             else np.ones(n, parts["v"].dtype))
        assert want == set(out), (want, set(out))
        return out


def color_bytes(palette: np.ndarray, material: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 display RGB of each particle's material (``#rrggbb`` back to bytes)."""
    rgb = np.asarray(palette, np.float64)[np.asarray(material, np.int64)]
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8).reshape(-1, 3)
