"""Scene -> pipeline: which stages a step runs, in which order, and what each holds.

This is pure Python (no Taichi), so ``taichi-apic check`` can print the plan
without compiling anything, and the solvers read the same ``Plan`` to decide
their ``ti.static`` branches: an effect that is absent here is never compiled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Tuple

MODEL_LABEL = {"water": "weakly compressible water (J-based)",
               "elastic": "fixed-corotated elastic",
               "snow": "snow (fixed-corotated + hardening)"}


@dataclass(frozen=True)
class Stage:
    name: str          # also the kernel's name, as Taichi's profiler shows it
    does: str          # one line: the equation or effect


@dataclass
class Plan:
    solver: str
    dim: int
    scheme: str
    flip_alpha: float
    order: int
    models: Tuple[str, ...]              # constitutive models present (by bodies)
    gravity: Tuple[float, ...]
    boundary: str
    colliders: Tuple[str, ...]           # collider descriptions
    plastic: bool
    viscous: bool
    stress: bool
    dt_mode: str
    stages: List[Stage] = field(default_factory=list)

    @property
    def has_gravity(self) -> bool:
        return any(g != 0.0 for g in self.gravity)

    def stage_names(self) -> List[str]:
        return [s.name for s in self.stages]

    def describe(self) -> str:
        lines = [f"solver   {self.solver} ({self.dim}D), transfer {self.transfer_label()}, "
                 f"B-spline order {self.order}",
                 f"time     {self.dt_mode}",
                 "pipeline (per substep):"]
        for i, s in enumerate(self.stages, 1):
            lines.append(f"  {i}. {s.name:<14} {s.does}")
        return "\n".join(lines)

    def transfer_label(self) -> str:
        if self.scheme == "flip":
            return f"FLIP (alpha = {self.flip_alpha:g}, PIC blend {1 - self.flip_alpha:g})"
        return self.scheme.upper()


def describe_collider(s) -> str:
    if s.type == "plane":
        geo = f"plane through {tuple(s.point)} normal {tuple(s.normal)}"
    elif s.type == "sphere":
        geo = f"sphere centre {tuple(s.center)} radius {s.radius}"
    else:
        geo = f"box {tuple(s.min)}-{tuple(s.max)}"
    fr = f", friction {s.friction:g}" if s.friction else ""
    return f"{geo} ({s.boundary}{fr})"


def _collider_text(scene):
    return tuple(describe_collider(c) for c in scene.colliders)


CAPACITY_SLACK = 1.25      # default capacity: the interior filled at ppc, plus the volume correction's slack


def interior_cells(scene) -> int:
    """Cells inside the fluid solver's wall band (the band is at least the stencil's minimum)."""
    d = scene.domain
    order = getattr(scene.transfer, "order", 2)
    wall = max(d.wall_cells, 2 if order == 3 else 1)
    n = 1
    for c in d.cells:
        n *= max(c - 2 * wall, 0)
    return n


def particle_capacity(scene, n_initial: int) -> int:
    """How many particles the solver allocates.

    Without emitters: exactly the seeded count.  With emitters: ``max_particles`` if the
    scene sets it, else ``ceil(1.25 * ppc_max * interior cells)``, enough for liquid at the
    densest ppc (emitters and bodies) filling the whole tank inside the wall band, with the
    25 % over-packing the volume correction leaves alone; never below the seeded count."""
    if not getattr(scene, "emitters", ()):
        return int(n_initial)
    if getattr(scene, "max_particles", None) is not None:
        return int(scene.max_particles)
    ppc = max([e.ppc for e in scene.emitters] + [b.ppc for b in scene.bodies])
    return max(int(n_initial), int(math.ceil(CAPACITY_SLACK * ppc * interior_cells(scene))))


def emitter_rate(e, dx: float, dim: int):
    """Particles per second of a 'rate' emitter (flow m^dim/s -> flow ppc / dx^dim); None for 'fill'."""
    if e.mode != "rate":
        return None
    if e.rate is not None:
        return float(e.rate)
    return float(e.flow) * e.ppc / dx ** dim


def describe_region(r) -> str:
    if r.shape == "box":
        return f"box {tuple(r.min)}-{tuple(r.max)}"
    return f"{'disk' if len(r.center) == 2 else 'sphere'} centre {tuple(r.center)} radius {r.radius}"


def plan(scene) -> Plan:
    """The pipeline a scene calls for (see module docstring)."""
    used = []
    for b in scene.bodies:
        m = scene.material(b.material).model
        if m not in used:
            used.append(m)
    mats_used = [scene.material(n) for n in dict.fromkeys(b.material for b in scene.bodies)]
    viscous = any(m.model == "water" and m.viscosity > 0 for m in mats_used)
    t = scene.time
    if t.dt is not None:
        dt_mode = f"fixed dt = {t.dt:g} s, {t.fps:g} frames/s"
    elif scene.solver == "fluid":
        dt_mode = (f"adaptive: dt = min({t.cfl:g} dx/(max|v| + sqrt(5 dx |g|)), {t.max_dt:g} s"
                   + (", dx^2/(2 dim nu)" if viscous else "") + f"), substeps fill each 1/{t.fps:g} s frame exactly")
    else:
        dt_mode = (f"adaptive: dt = min({t.cfl:g} dx/max|v|, {t.wave_cfl:g} dx/c_p, "
                   + ("dx^2/(2 dim nu), " if viscous else "") + f"{t.max_dt:g} s), "
                   f"substeps fill each 1/{t.fps:g} s frame exactly")
    p = Plan(solver=scene.solver, dim=scene.dim, scheme=scene.transfer.scheme,
             flip_alpha=scene.transfer.flip_alpha, order=getattr(scene.transfer, "order", 2),
             models=tuple(used), gravity=tuple(scene.gravity), boundary=scene.domain.boundary,
             colliders=_collider_text(scene), plastic="snow" in used, viscous=viscous,
             stress=scene.solver == "mpm", dt_mode=dt_mode)
    if scene.solver == "mpm":
        p.stages = _mpm_stages(p, mats_used)
    else:
        p.stages = _fluid_stages(p, scene)
    return p


def _transfer_p2g(p: Plan) -> str:
    return {"pic": "PIC momentum", "flip": "FLIP momentum (+ force-free copy for v_old)",
            "apic": "APIC affine momentum m(v + C(x_i - x_p))",
            "rpic": "RPIC momentum m(v + skew(C)(x_i - x_p))"}[p.scheme]


def _transfer_g2p(p: Plan) -> str:
    return {"pic": "PIC velocity", "flip": f"FLIP blend alpha={p.flip_alpha:g}",
            "apic": "APIC velocity + C = B D^-1", "rpic": "RPIC velocity + skew(B D^-1)"}[p.scheme]


def _grid_forces(p: Plan) -> str:
    parts = ["v_i = (m v)_i / m_i"]
    if p.has_gravity:
        parts.append(f"gravity {tuple(p.gravity)}")
    parts.append(f"{p.boundary} walls")
    if p.colliders:
        parts.append(f"{len(p.colliders)} collider(s): " + "; ".join(p.colliders))
    return ", ".join(parts)


def _mpm_stages(p: Plan, mats) -> List[Stage]:
    stress = ", ".join(f"{m.name}: {MODEL_LABEL[m.model]}" + (" + viscosity" if m.model == "water" and m.viscosity > 0 else "")
                       for m in mats)
    state = []
    if any(m in ("elastic", "snow") for m in p.models):
        state.append("F <- (I + dt C) F")
    if "water" in p.models:
        state.append("J <- (1 + dt tr C) J")
    st = [Stage("p2g", f"{_transfer_p2g(p)} + MLS stress -dt V0 D^-1 tau [{stress}]"),
          Stage("grid_update", _grid_forces(p) + "; accumulators back to zero"),
          Stage("g2p", f"{_transfer_g2p(p)}, {', '.join(state)}, x <- x + dt v")]
    if p.plastic:
        st.append(Stage("plasticity", "snow return mapping: clamp singular values, J_p update"))
    return st


def _fluid_stages(p: Plan, scene) -> List[Stage]:
    """The MAC-fluid step (``solvers/fluid.py``); names are the solver's stage kernels."""
    d = scene.domain
    wall = max(d.wall_cells, 2 if p.order == 3 else 1)
    solids = f"{wall}-cell wall band" + (f", {len(p.colliders)} collider(s) (SDF < 0 at the cell centre)"
                                         if p.colliders else "")
    bc = {"slip": "u.n = 0 on solid faces",
          "separate": "u.n = 0 on solid faces, but the fluid may leave (u.n >= 0 kept)",
          "sticky": "u = 0 on solid faces and on tangential faces beside them"}[p.boundary]
    forces = ["u_f = (m u)_f / m_f"]
    if p.scheme == "flip":
        forces.append("u_old = u_f")
    if p.has_gravity:
        forces.append(f"gravity {tuple(p.gravity)}")
    forces.append(f"{p.boundary} walls: {bc}")
    if p.colliders:
        forces.append("colliders: " + "; ".join(p.colliders))
    pr = getattr(scene, "pressure", None)
    kind = getattr(pr, "kind", None) or "mgpcg"
    tol = getattr(pr, "tol", None)
    tol = 1e-5 if tol is None else tol
    st = []
    emitters = getattr(scene, "emitters", ())
    if emitters:
        parts = []
        for e in emitters:
            how = ("keep full" if e.mode == "fill"
                   else f"<= {emitter_rate(e, d.dx, scene.dim):.4g} particles/s")
            on = f", t in [{e.start:g}, {'inf' if e.stop is None else f'{e.stop:g}'}) s"
            nozzle = ", holds v inside" if e.set_velocity else ""
            parts.append(f"{describe_region(e)} {how}, v = {tuple(e.velocity)}{nozzle}{on}")
        st.append(Stage("emit", "new particles in empty sub-cells (ppc^(1/dim) per cell axis, jittered), "
                                "C = 0: " + "; ".join(parts)))
    st += [Stage("mark_cells", f"SOLID: {solids}; FLUID: holds a particle; else AIR"),
          Stage("clear_grid", "zero face mass and momentum"),
          Stage("p2g", _transfer_p2g(p).replace(" (+ force-free copy for v_old)", "") + " per face channel"),
          Stage("grid_update", ", ".join(forces))]
    if p.viscous:
        st.append(Stage("viscosity", "explicit u += dt nu lap u on faces with mass (dt <= dx^2 / (2 dim nu))"))
    st += [Stage("project", f"A q = -dx div u* (+ volume-drift term) on fluid cells, u -= grad q; "
                            f"q = 0 in air, Neumann at solids; {kind}, tol {tol:g}"),
           Stage("extrapolate", f"{p.order + 2} rounds: unknown faces take the mean of known neighbours"),
           Stage("g2p", _transfer_g2p(p) + " per component"),
           Stage("advect", "RK2 midpoint through the grid velocity; out of colliders, into the interior")]
    sinks = getattr(scene, "sinks", ())
    if sinks:
        st.append(Stage("sink", "delete particles inside " + "; ".join(describe_region(s) for s in sinks)
                                + " (stable compaction, order kept)"))
    return st