"""Validation cases: each a scene in ``scenes/validation/``, the knobs that apply to it,
an exact (or measured) reference and the metric that compares a run with it.

A case turns a configuration (a dict of knob values, see ``KNOBS``) into a scene and
its seeded particles, observes the run once per frame and reduces the observations
to metrics.  ``error`` is the one number the accuracy/cost study ranks by; every
case also fills its own secondary columns (``METRICS``).

Geometry that touches a wall is re-anchored to the wall band at every grid (the
band is ``wall_cells`` cells thick, so it moves with dx): the dam-break column
stands on the floor against the back wall, the tanks fill the box inside the band,
the bar starts at the last clamped grid node.  Initial fields the scene format has
no key for (the Taylor-Green velocity, the bar's first mode, the standing wave's
cosine surface) are applied to the seeded particles here.

Knobs
-----
``transfer``   pic | flip<alpha> (flip0.95, flip1 = pure FLIP) | apic | rpic | polypic[<modes>] |
               apic_flip<alpha>
``grid``       cells along the longest side (``domain.resolution``)
``ppc``        particles per cell (perfect squares keep regular sampling)
``order``      B-spline order: 2, 3 (MPM); 1, 2, 3 (fluid)
``cfl``        CFL number: ``time.cfl`` (fluid); ``time.cfl`` and ``time.wave_cfl`` (MPM,
               where the elastic or acoustic wave speed usually sets the step)
``dt``         fixed time step (s), free fall only
``pressure``   fluid only: jacobi | cg | mgpcg
``tol``        fluid only: relative residual tolerance of the pressure solve
``precision``  f32 | f64
``frames``     frames simulated (the scene's by default; tests use fewer)
"""

import math
import os

import numpy as np

from taichi_apic.effects import transfer_settings
from taichi_apic.seeding import taylor_green_velocity

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENE_DIR = os.environ.get("TAICHI_APIC_VALIDATION_SCENES", os.path.join(ROOT, "scenes", "validation"))

KNOBS = ("transfer", "grid", "ppc", "order", "cfl", "dt", "pressure", "tol", "precision", "frames")
# knobs that change no compiled kernel or field: a configuration that differs from the
# previous one only in these, or in a FLIP fraction other than 0 and 1 (``sweep.compiled_transfer``),
# reuses its Simulation (reset to the seeded state)
RUNTIME_KNOBS = ("cfl", "dt", "pressure", "tol")

METRICS = ("pos_err", "L_ratio", "KE_ratio", "energy_err", "energy_drift_max", "decay_rate", "decay_exact",
           "pressure_err", "pressure_err_max", "spurious_speed", "period", "period_exact", "amp_ratio",
           "front_rms", "height_rms", "div_max", "div_mean", "pressure_iters", "pressure_residual",
           "runout", "runout_lo", "runout_hi", "height_ratio", "height_fit", "slope_deg",
           "repose_deg", "friction_deg", "half_length", "half_length_exact", "centre_height", "centre_height_exact")

# fluid cell types (solvers/pressure.py)
_FLUID = 1


def crossings(t, s):
    """Times where s changes sign (linear interpolation between samples)."""
    t = np.asarray(t, float)
    s = np.asarray(s, float)
    out = []
    for i in range(len(s) - 1):
        a, b = s[i], s[i + 1]
        if a == 0.0:
            continue
        if a * b < 0.0 or b == 0.0:
            out.append(t[i] + (t[i + 1] - t[i]) * a / (a - b))
    return np.array(out)


def period_from_crossings(tc):
    """Period from successive zero crossings t_j = t_0 + j P / 2 (least squares); nan if < 3."""
    if len(tc) < 3:
        return float("nan")
    j = np.arange(len(tc), dtype=float)
    slope = np.polyfit(j, tc, 1)[0]
    return float(2.0 * slope)


class Case:
    """One validation case.  Subclasses set the class attributes and override the hooks."""
    name = ""
    title = ""
    scene_file = ""
    solver = "mpm"
    reference = ""           # the exact answer, in words
    error_label = ""         # what `error` measures, in words
    metrics = ()             # secondary columns this case fills
    baseline = {}            # full knob values of the reference configuration
    toy = {}                 # knob overrides for tests (toy size)
    convergence = None       # (knob, expected slope, text) when the error has a known order
    uses_particles = False   # observe() needs the particle arrays every frame

    # ---------------------------------------------------------------- scene
    def knobs(self, cfg):
        k = dict(self.baseline)
        k.update({a: b for a, b in cfg.items() if a in KNOBS and b is not None and b != ""})
        if self.solver != "fluid":
            k.pop("pressure", None)
            k.pop("tol", None)
        return k

    def scene_path(self):
        return os.path.join(SCENE_DIR, self.scene_file)

    def scene_data(self, k):
        """The scene file as a dict with the knobs applied (geometry re-anchored by ``adapt``)."""
        with open(self.scene_path(), "rb") as f:
            data = tomllib.load(f)
        dom = data["domain"]
        dom["resolution"] = int(k["grid"])
        tr = data.setdefault("transfer", {})
        tr.update(transfer_settings(k["transfer"]))
        tr["order"] = int(k["order"])
        tm = data.setdefault("time", {})
        tm["cfl"] = float(k["cfl"])
        if self.solver == "mpm":
            tm["wave_cfl"] = float(k["cfl"])
        if k.get("dt"):
            tm["dt"] = float(k["dt"])
        else:
            tm.pop("dt", None)
        if k.get("frames"):
            tm["frames"] = int(k["frames"])
        if self.solver == "fluid":
            pr = data.setdefault("pressure", {})
            pr["kind"] = k["pressure"]
            pr["tol"] = float(k["tol"])
        ppc = int(k["ppc"])
        root = round(ppc ** 0.5)
        for b in data["bodies"]:
            b["ppc"] = ppc
            if b.get("sampling") == "regular" and root * root != ppc:
                b["sampling"] = "jitter"
        data.setdefault("output", {})["precision"] = k["precision"]
        data["output"]["video"] = "none"
        self.adapt(data, k)
        return data

    def scene(self, k):
        from taichi_apic.scene.loader import scene_from_dict
        return scene_from_dict(self.scene_data(k), source=self.scene_path())

    def dx(self, data):
        return max(data["domain"]["size"]) / data["domain"]["resolution"]

    def wall(self, data, k):
        """Thickness of the wall band in metres."""
        from taichi_apic.effects import wall_band
        return wall_band(int(data["domain"].get("wall_cells", 3)), k["order"]) * self.dx(data)

    # ---------------------------------------------------------------- hooks
    def adapt(self, data, k):
        """Re-anchor geometry to the grid (default: nothing)."""

    def seed(self, scene, seeded):
        """Initial fields the scene format cannot express (default: as seeded)."""
        return seeded

    def observe(self, sim, row, parts):
        """Per-frame observations (row: the diagnostics dict; parts: particle arrays or None)."""
        return {"t": sim.t, "KE": row["kinetic_energy"], "EE": row["elastic_energy"],
                "L": row["angular_momentum"], "vmax": row["max_speed"]}

    def evaluate(self, obs, sim, ctx):
        """Metrics from the observations: a dict with 'error' and this case's columns."""
        raise NotImplementedError

    def full_length(self, obs):
        """Did the run last the scene file's own frames (not a shortened test run)?  Only then is a
        deposit that still moves at the end a fault of the configuration."""
        with open(self.scene_path(), "rb") as f:
            return len(obs) - 1 >= int(tomllib.load(f)["time"]["frames"])


def _filter_seeded(seeded, keep):
    from taichi_apic.seeding import Seeded
    return Seeded(seeded.x[keep], seeded.v[keep], seeded.material[keep], seeded.mass[keep], seeded.volume[keep])


def _stand_on_floor(data, w):
    """Put the first body on the floor of the wall band (its height kept) and the scene's floor
    plane (the rough floor, a collider) on the band's inner face, at any grid."""
    b = data["bodies"][0]
    b["max"][1] = w + (b["max"][1] - b["min"][1])
    b["min"][1] = w
    for c in data.get("colliders", []):
        if c.get("type") == "plane":
            c["point"] = [0.0, w]


def _spacing(scene):
    """The first body's particle spacing, dx / sqrt(ppc) (the 2D cases)."""
    return scene.domain.dx / math.sqrt(scene.bodies[0].ppc)


def _floor_profile(scene, x):
    """``validation.surface_profile`` across the domain above the first body's floor."""
    from taichi_apic.validation import surface_profile
    d = scene.domain
    return surface_profile(x, 0.0, d.size[0], scene.bodies[0].min[1], d.dx, _spacing(scene))


def _ratio(a, b):
    return float(a / b) if b not in (0.0,) and math.isfinite(b) else float("nan")


# ============================================================================ MPM
class FreeFall(Case):
    name = "free_fall"
    title = "Free fall of an elastic block (MPM)"
    scene_file = "free_fall.toml"
    solver = "mpm"
    reference = "y_c(T) = y_c(0) - g T^2 / 2 (T = 0.3 s, no contact)"
    error_label = "|y_c(T) - exact| (m)"
    metrics = ("pos_err",)
    baseline = dict(transfer="apic", grid=64, ppc=4, order=2, cfl=0.5, dt=1e-3, precision="f32")
    toy = dict(grid=32)
    convergence = ("dt", 1.0, "symplectic Euler: error = g T dt / 2, first order in dt")

    def observe(self, sim, row, parts):
        x = sim.solver.x.to_numpy().astype(float)
        return {"t": sim.t, "yc": float(np.mean(x[:, 1])), "ymin": float(x[:, 1].min()),
                "ymax": float(x[:, 1].max())}

    def evaluate(self, obs, sim, ctx):
        g = -float(sim.scene.gravity[1])
        T = obs[-1]["t"]
        exact = obs[0]["yc"] - 0.5 * g * T * T
        err = abs(obs[-1]["yc"] - exact)
        d = sim.scene.domain
        reach = (d.wall_cells + 1.5) * d.dx       # a particle's stencil reaches 1.5 dx
        out = {"error": err, "pos_err": err / (0.5 * g * T * T)}
        if min(o["ymin"] for o in obs) <= reach or max(o["ymax"] for o in obs) >= d.size[1] - reach:
            out["status"] = "the block's stencil reached the wall band (grid too coarse)"
        return out


class RotatingDiskMPM(Case):
    name = "rotating_disk_mpm"
    title = "Rigid rotation of an elastic disk (MPM)"
    scene_file = "rotating_disk_mpm.toml"
    solver = "mpm"
    reference = "L and KE + elastic energy constant (1 s, a third of a turn)"
    error_label = "|1 - E(T)/E(0)|, E = kinetic + elastic"
    metrics = ("L_ratio", "KE_ratio", "energy_err")
    baseline = dict(transfer="apic", grid=64, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=24, frames=4)
    convergence = ("grid", None, "dissipation of the transfer")

    def evaluate(self, obs, sim, ctx):
        e0 = obs[0]["KE"] + obs[0]["EE"]
        e1 = obs[-1]["KE"] + obs[-1]["EE"]
        err = abs(1.0 - _ratio(e1, e0))
        return {"error": err, "energy_err": err, "L_ratio": _ratio(obs[-1]["L"], obs[0]["L"]),
                "KE_ratio": _ratio(obs[-1]["KE"], obs[0]["KE"])}


class VibratingBar(Case):
    name = "vibrating_bar"
    title = "Vibrating elastic bar, fixed-free (MPM)"
    scene_file = "vibrating_bar.toml"
    solver = "mpm"
    reference = "period 4 L / sqrt(E / rho) (nu = 0); total energy constant"
    error_label = "|P / P_exact - 1|"
    metrics = ("period", "period_exact", "energy_err", "energy_drift_max")
    baseline = dict(transfer="apic", grid=96, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=48, frames=60)
    convergence = ("grid", None, "clamp and wave dispersion")
    L = 0.5
    V0 = 0.03

    def adapt(self, data, k):
        b = data["bodies"][0]
        x0 = (int(data["domain"].get("wall_cells", 3)) - 1) * self.dx(data)   # the last clamped node
        b["min"][0] = x0
        b["max"][0] = x0 + self.L

    def seed(self, scene, seeded):
        b = scene.bodies[0]
        v = np.zeros_like(seeded.v)
        v[:, 0] = self.V0 * np.sin(0.5 * math.pi * (seeded.x[:, 0] - b.min[0]) / self.L)
        seeded.v = v
        return seeded

    def observe(self, sim, row, parts):
        x = sim.solver.x.to_numpy().astype(float)
        return {"t": sim.t, "xc": float(np.mean(x[:, 0])), "KE": row["kinetic_energy"],
                "EE": row["elastic_energy"]}

    def evaluate(self, obs, sim, ctx):
        m = sim.scene.materials[0]
        exact = 4.0 * self.L / math.sqrt(m.E / m.density)
        t = np.array([o["t"] for o in obs])
        s = np.array([o["xc"] for o in obs]) - obs[0]["xc"]
        P = period_from_crossings(crossings(t[1:], s[1:]))
        E = np.array([o["KE"] + o["EE"] for o in obs])
        return {"error": abs(P / exact - 1.0), "period": P, "period_exact": exact,
                "energy_err": abs(E[-1] / E[0] - 1.0), "energy_drift_max": float(np.max(np.abs(E / E[0] - 1.0)))}


class CollidingDisks(Case):
    name = "colliding_disks"
    title = "Two colliding elastic disks (MPM, Sulsky et al. 1995)"
    scene_file = "colliding_disks.toml"
    solver = "mpm"
    reference = "total energy (kinetic + elastic) constant through the collision (2.5 s)"
    error_label = "|1 - E(T)/E(0)|"
    metrics = ("KE_ratio", "energy_err", "energy_drift_max")
    baseline = dict(transfer="apic", grid=64, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=24, frames=6)
    convergence = ("grid", None, "dissipation of the transfer")

    def evaluate(self, obs, sim, ctx):
        E = np.array([o["KE"] + o["EE"] for o in obs])
        err = abs(E[-1] / E[0] - 1.0)
        return {"error": err, "energy_err": err, "energy_drift_max": float(np.max(np.abs(E / E[0] - 1.0))),
                "KE_ratio": _ratio(obs[-1]["KE"], obs[0]["KE"])}


class DamBreakCase(Case):
    reference = "Martin & Moyce (1952): surge front Z(T), column height H(tau)"
    error_label = "RMS error over both data sets (Z and H pooled)"
    metrics = ("front_rms", "height_rms")
    uses_particles = True

    def adapt(self, data, k):
        w = self.wall(data, k)
        b = data["bodies"][0]
        a = b["max"][0] - b["min"][0]
        h = b["max"][1] - b["min"][1]
        b["min"] = [w, w]
        b["max"] = [w + a, w + h]

    def observe(self, sim, row, parts):
        from taichi_apic.validation import DamBreak
        dam = DamBreak.of(sim.scene)
        x = parts["x"].astype(float)
        return {"t": sim.t, "Z": dam.front(x), "H": dam.column_height(x)}

    def evaluate(self, obs, sim, ctx):
        from taichi_apic.validation import DamBreak, martin_moyce_front, martin_moyce_height, rms_against
        dam = DamBreak.of(sim.scene)
        t = np.array([o["t"] for o in obs])
        zr, nz = rms_against(martin_moyce_front(), dam.T(t), [o["Z"] for o in obs])
        hr, nh = rms_against(martin_moyce_height(), dam.tau(t), [o["H"] for o in obs])
        pooled = math.sqrt((nz * zr ** 2 + nh * hr ** 2) / max(nz + nh, 1))
        return {"error": pooled, "front_rms": zr, "height_rms": hr}


class DamBreakMPM(DamBreakCase):
    name = "dam_break_mpm"
    title = "Dam break, MPM water (Martin & Moyce)"
    scene_file = "dam_break_mpm.toml"
    solver = "mpm"
    baseline = dict(transfer="apic", grid=128, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=32, frames=12)


class GranularCollapse(Case):
    """A sand column of aspect ratio a = H0 / L0 against the back wall collapses on a rough floor.

    The scene file is the a = 2 column; ``adapt`` gives the column the case's height (L0 kept) and
    puts the sticky floor (a plane collider) on the wall band's inner face.  The metrics are the
    experiments' (``validation.COLLAPSE_FITS``): the final runout (L_inf - L0) / L0 against the band
    between the two fits, the final height H_inf / L0 against Lube et al.'s fit, and the deposit's
    free-surface angle (reported beside the material's friction angle).  The error is the runout's
    distance from the band's geometric centre, relative to it: the band's own half-width (a factor
    1.22 at a = 2, 1.10 at a = 4) is the experiments' spread."""
    solver = "mpm"
    scene_file = "granular_collapse_a2_2d.toml"
    reference = ""
    error_label = "|runout / band centre - 1|, band: Lube et al. 2005 - Lajeunesse et al. 2005 fits"
    metrics = ("runout", "runout_lo", "runout_hi", "height_ratio", "height_fit", "slope_deg")
    baseline = dict(transfer="apic", grid=160, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=64, frames=6)
    uses_particles = True
    settled_speed = 0.05     # of sqrt(g H0): the deposit is at rest below it

    def __init__(self, aspect: float, tag: str):
        self.aspect = float(aspect)
        self.name = f"granular_collapse_{tag}"
        self.title = f"Granular column collapse, a = {aspect:g} (MPM sand)"
        lo, hi = self.band()
        self.reference = (f"runout (L_inf - L0)/L0 in [{lo:.2f}, {hi:.2f}] (Lube et al. 2005, Lajeunesse et al. "
                          f"2005 fits); H_inf/L0 ~ {self.height_ref():.2f} (Lube)")

    def band(self):
        from taichi_apic.validation import collapse_runout_band
        return collapse_runout_band(self.aspect)

    def height_ref(self):
        from taichi_apic.validation import collapse_height_fit
        return collapse_height_fit(self.aspect)

    def adapt(self, data, k):
        w = self.wall(data, k)
        b = data["bodies"][0]
        L0 = b["max"][0] - b["min"][0]
        b["min"][0], b["max"][0] = w, w + L0
        b["max"][1] = b["min"][1] + self.aspect * L0
        _stand_on_floor(data, w)

    def deposit(self, scene):
        from taichi_apic.validation import GranularDeposit
        b = scene.bodies[0]
        return GranularDeposit(x_wall=b.min[0], y_floor=b.min[1], dx=scene.domain.dx, spacing=_spacing(scene))

    def observe(self, sim, row, parts):
        return {"t": sim.t, "vmax": row["max_speed"], **self.deposit(sim.scene).measure(parts["x"].astype(float))}

    def evaluate(self, obs, sim, ctx):
        b = sim.scene.bodies[0]
        L0 = b.max[0] - b.min[0]
        H0 = b.max[1] - b.min[1]
        last = obs[-1]
        runout = (last["front"] - L0) / L0
        lo, hi = self.band()
        centre = math.sqrt(lo * hi)
        out = {"error": abs(runout / centre - 1.0), "runout": runout, "runout_lo": lo, "runout_hi": hi,
               "height_ratio": last["height"] / L0, "height_fit": self.height_ref(), "slope_deg": last["slope"]}
        g = math.sqrt(sum(c * c for c in sim.scene.gravity))
        if self.full_length(obs) and last["vmax"] > self.settled_speed * math.sqrt(g * H0):
            out["status"] = (f"the deposit still moves at the end ({last['vmax']:.3g} m/s): "
                             f"run longer for a final runout")
        return out


class SandPile(Case):
    """Sand poured from a nozzle onto a rough floor builds a heap; its flanks' angle is the angle of
    repose, which for a material at rest is bounded by the steepest slope its yield surface holds:
    for the 2D Drucker-Prager cone a Mohr-Coulomb angle asin(sqrt(2) alpha)
    (``materials.sand.plane_slope_limit``: 27.5 degrees for friction_angle = 30).  A pile poured
    slowly keeps its flanks at or just below it; the error is |repose / limit - 1| (``friction_deg``
    reports the limit).  The scene seeds a small mound under the nozzle (the format needs a body);
    the emitter adds the rest."""
    name = "sand_pile"
    title = "Sand pile poured onto a rough floor (MPM sand)"
    solver = "mpm"
    scene_file = "sand_pile_2d.toml"
    reference = ("angle of repose = the steepest slope the 2D cone holds at rest, asin(sqrt(2) alpha) "
                 "(27.5 degrees for friction_angle = 30)")
    error_label = "|repose angle / slope limit - 1|"
    metrics = ("repose_deg", "friction_deg")
    baseline = dict(transfer="apic", grid=128, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=48)                 # the whole pour: while the stream falls, it tops the profile
    uses_particles = True

    def adapt(self, data, k):
        _stand_on_floor(data, self.wall(data, k))

    def observe(self, sim, row, parts):
        from taichi_apic.validation import flank_angles
        c, h = _floor_profile(sim.scene, parts["x"].astype(float))
        left, right = flank_angles(c, h)
        return {"t": sim.t, "left": left, "right": right, "height": float(h.max()) if len(h) else 0.0,
                "n": int(len(parts["x"])), "vmax": row["max_speed"]}

    def evaluate(self, obs, sim, ctx):
        from taichi_apic.materials.sand import plane_slope_limit
        limit = plane_slope_limit(float(sim.scene.materials[0].friction_angle))
        last = obs[-1]
        repose = 0.5 * (last["left"] + last["right"])
        return {"error": abs(repose / limit - 1.0), "repose_deg": repose, "friction_deg": limit}


class PasteSlump(Case):
    """A square block of Bingham paste (yield stress tau_y) released on a rough floor spreads into a
    thin deposit whose shape the yield stress alone sets: h(s) = sqrt(2 tau_y s / (rho g)) behind each
    front (``validation.yield_stress_deposit``), so a cross-section A ends with half-length
    L = (3 A / (4 sqrt(2 tau_y / (rho g))))^(2/3).  The error is |L / L_exact - 1|; the central height
    is reported too.  The thin-layer balance leaves out the fronts' curvature and the block's
    inertia: with 10 Pa s of plastic viscosity the spread's Reynolds number is about 10 (a slower
    paste, 50 Pa s, was still creeping after 10 s), and the deposit is at rest by 5 s."""
    name = "paste_slump"
    title = "Slump of a yield-stress paste (MPM viscoplastic, Bingham)"
    solver = "mpm"
    scene_file = "paste_slump_2d.toml"
    reference = "lubrication deposit of a yield-stress fluid: h(s) = sqrt(2 tau_y s / (rho g))"
    error_label = "|half-length / exact - 1|"
    metrics = ("half_length", "half_length_exact", "centre_height", "centre_height_exact")
    baseline = dict(transfer="apic", grid=192, ppc=4, order=2, cfl=0.5, precision="f32")
    toy = dict(grid=64, frames=6)
    uses_particles = True

    def adapt(self, data, k):
        _stand_on_floor(data, self.wall(data, k))

    def observe(self, sim, row, parts):
        d = sim.scene.domain
        b = sim.scene.bodies[0]
        c, h = _floor_profile(sim.scene, parts["x"].astype(float))
        filled = np.nonzero(h >= _spacing(sim.scene))[0]
        length = float((filled[-1] - filled[0] + 1) * d.dx) if len(filled) else 0.0
        mid = 0.5 * (b.min[0] + b.max[0])
        centre = float(h[int(np.clip(np.floor(mid / d.dx), 0, len(h) - 1))]) if len(h) else 0.0
        return {"t": sim.t, "length": length, "centre": centre, "vmax": row["max_speed"]}

    def evaluate(self, obs, sim, ctx):
        from taichi_apic.validation import yield_stress_deposit
        b = sim.scene.bodies[0]
        m = sim.scene.materials[0]
        area = (b.max[0] - b.min[0]) * (b.max[1] - b.min[1])
        g = math.sqrt(sum(c * c for c in sim.scene.gravity))
        L, hc = yield_stress_deposit(area, float(m.yield_stress), float(m.density), g)
        last = obs[-1]
        out = {"error": abs(0.5 * last["length"] / L - 1.0), "half_length": 0.5 * last["length"],
               "half_length_exact": L, "centre_height": last["centre"], "centre_height_exact": hc}
        if self.full_length(obs) and last["vmax"] > 0.02 * math.sqrt(g * (b.max[1] - b.min[1])):
            out["status"] = f"the paste still moves at the end ({last['vmax']:.3g} m/s): run longer"
        return out


# ============================================================================ fluid
class FluidCase(Case):
    solver = "fluid"

    def observe(self, sim, row, parts):
        return {"t": sim.t, "KE": row["kinetic_energy"], "L": row["angular_momentum"], "vmax": row["max_speed"]}


class RotatingDiskFluid(FluidCase):
    name = "rotating_disk_fluid"
    title = "Rigid rotation of a free water disk (fluid)"
    scene_file = "rotating_disk_fluid.toml"
    reference = "L and KE constant (1 s)"
    error_label = "|1 - KE(T)/KE(0)|"
    metrics = ("L_ratio", "KE_ratio")
    baseline = dict(transfer="apic", grid=64, ppc=4, order=2, cfl=0.5, pressure="mgpcg", tol=1e-5, precision="f32")
    toy = dict(grid=24, frames=4)
    convergence = ("grid", None, "dissipation of the transfer")

    def evaluate(self, obs, sim, ctx):
        r = _ratio(obs[-1]["KE"], obs[0]["KE"])
        return {"error": abs(1.0 - r), "KE_ratio": r, "L_ratio": _ratio(obs[-1]["L"], obs[0]["L"])}


class TaylorGreen(FluidCase):
    name = "taylor_green"
    title = "Taylor-Green vortex, inviscid (fluid)"
    scene_file = "taylor_green.toml"
    reference = "a steady state: KE(T) = KE(0) (T = 0.5 s)"
    error_label = "|1 - KE(T)/KE(0)|"
    metrics = ("KE_ratio",)
    baseline = dict(transfer="apic", grid=64, ppc=4, order=2, cfl=0.5, pressure="mgpcg", tol=1e-5, precision="f32")
    toy = dict(grid=24, frames=4)
    convergence = ("grid", None, "dissipation of the transfer")

    def box(self, scene):
        b = scene.bodies[0]
        return b.min[0], b.max

    def adapt(self, data, k):
        w = self.wall(data, k)
        size = data["domain"]["size"]
        b = data["bodies"][0]
        b["min"] = [w, w]
        b["max"] = [size[0] - w, size[1] - w]
        b["angular_velocity"] = 0.0

    def seed(self, scene, seeded):
        lo, hi = self.box(scene)
        seeded.v = taylor_green_velocity(seeded.x, lo, hi)
        return seeded

    def evaluate(self, obs, sim, ctx):
        r = _ratio(obs[-1]["KE"], obs[0]["KE"])
        return {"error": abs(1.0 - r), "KE_ratio": r}


class TaylorGreenViscous(TaylorGreen):
    name = "taylor_green_viscous"
    title = "Taylor-Green vortex, viscous (fluid)"
    scene_file = "taylor_green_viscous.toml"
    reference = "KE(t) = KE(0) exp(-4 nu k^2 t), k = pi / L (nu = 0.01 m^2/s, 0.5 s)"
    error_label = "|rate / (4 nu k^2) - 1| (rate fitted to ln KE)"
    metrics = ("KE_ratio", "decay_rate", "decay_exact")

    def evaluate(self, obs, sim, ctx):
        lo, hi = self.box(sim.scene)
        L = hi[0] - lo
        m = sim.scene.materials[0]
        nu = m.viscosity / m.density
        exact = 4.0 * nu * (math.pi / L) ** 2
        t = np.array([o["t"] for o in obs[1:]])
        ke = np.array([o["KE"] for o in obs[1:]])
        rate = float("nan")
        if len(t) >= 2 and np.all(ke > 0):
            rate = -float(np.polyfit(t, np.log(ke), 1)[0])
        return {"error": abs(rate / exact - 1.0), "decay_rate": rate, "decay_exact": exact,
                "KE_ratio": _ratio(obs[-1]["KE"], obs[0]["KE"])}


class Hydrostatic(FluidCase):
    name = "hydrostatic_tank"
    title = "Hydrostatic tank (fluid)"
    scene_file = "hydrostatic_tank.toml"
    reference = "at rest, p = rho g (depth below the free surface) (1 s)"
    error_label = "RMS |p - rho g d| over fluid cells / (rho g H)"
    metrics = ("pressure_err", "pressure_err_max", "spurious_speed")
    baseline = dict(transfer="apic", grid=64, ppc=4, order=2, cfl=0.5, pressure="mgpcg", tol=1e-5, precision="f32")
    toy = dict(grid=16, frames=6)
    convergence = ("grid", 1.0, "p = 0 is imposed at the centre of the first air cell, dx/2 above the surface")
    H = 0.5

    def adapt(self, data, k):
        w = self.wall(data, k)
        size = data["domain"]["size"]
        b = data["bodies"][0]
        b["min"] = [w, w]
        b["max"] = [size[0] - w, w + self.H]

    def observe(self, sim, row, parts):
        return {"t": sim.t, "vmax": row["max_speed"]}

    def evaluate(self, obs, sim, ctx):
        s = sim.solver
        b = sim.scene.bodies[0]
        g = abs(float(sim.scene.gravity[1]))
        rho = s.rho
        p = s.pressure_pa()
        fluid = s.cell_type.to_numpy() == _FLUID
        dx = s.dx
        yc = (np.arange(p.shape[1]) + 0.5) * dx
        surface = b.max[1]
        exact = rho * g * (surface - yc)[None, :] * np.ones_like(p)
        d = (p - exact)[fluid] / (rho * g * self.H)
        if d.size == 0:
            return {"error": float("nan"), "status": "no fluid cells"}
        rms = float(np.sqrt(np.mean(d * d)))
        return {"error": rms, "pressure_err": rms, "pressure_err_max": float(np.max(np.abs(d))),
                "spurious_speed": float(obs[-1]["vmax"])}


class StandingWave(FluidCase):
    name = "standing_wave"
    title = "Standing wave in a tank (fluid)"
    scene_file = "standing_wave.toml"
    reference = "omega^2 = g k tanh(k h) (first mode, h = 0.25 m, A = 0.02 m)"
    error_label = "|P / P_exact - 1|"
    metrics = ("period", "period_exact", "amp_ratio")
    baseline = dict(transfer="apic", grid=128, ppc=4, order=2, cfl=0.5, pressure="mgpcg", tol=1e-5, precision="f32")
    toy = dict(grid=48, frames=64)
    convergence = ("grid", None, "surface resolution and the transfer's damping")
    h = 0.25
    A = 0.02
    uses_particles = False

    def adapt(self, data, k):
        w = self.wall(data, k)
        size = data["domain"]["size"]
        b = data["bodies"][0]
        b["min"] = [w, w]
        b["max"] = [size[0] - w, w + self.h + self.A]

    def geometry(self, scene):
        b = scene.bodies[0]
        L = b.max[0] - b.min[0]
        return b.min[0], b.min[1], math.pi / L

    def seed(self, scene, seeded):
        x0, y0, k = self.geometry(scene)
        top = y0 + self.h + self.A * np.cos(k * (seeded.x[:, 0] - x0))
        return _filter_seeded(seeded, seeded.x[:, 1] < top)

    def observe(self, sim, row, parts):
        x0, y0, k = self.geometry(sim.scene)
        x = sim.solver.x.to_numpy().astype(float)
        return {"t": sim.t, "M": float(np.mean(np.cos(k * (x[:, 0] - x0)) * (x[:, 1] - y0)))}

    def evaluate(self, obs, sim, ctx):
        _x0, _y0, k = self.geometry(sim.scene)
        g = abs(float(sim.scene.gravity[1]))
        exact = 2.0 * math.pi / math.sqrt(g * k * math.tanh(k * self.h))
        t = np.array([o["t"] for o in obs])
        M = np.array([o["M"] for o in obs])
        s = M - M.mean()
        tc = crossings(t, s)
        # half-period extremes; the period is fitted to the crossings while the wave keeps a
        # quarter of its first amplitude (a wave damped away leaves only drift to cross)
        peaks = [float(np.abs(s[(t >= a) & (t <= b)]).max(initial=0.0)) for a, b in zip(tc[:-1], tc[1:])]
        n = len(tc)
        if peaks and peaks[0] > 0:
            last = 0
            while last + 1 < len(peaks) and peaks[last + 1] >= 0.25 * peaks[0]:
                last += 1
            n = last + 2
        P = period_from_crossings(tc[:n])
        amp = float(peaks[-1] / peaks[0]) if len(peaks) >= 2 and peaks[0] > 0 else float("nan")
        out = {"error": abs(P / exact - 1.0), "period": P, "period_exact": exact, "amp_ratio": amp}
        if not math.isfinite(P):
            out["status"] = "no period: the wave was damped out before three zero crossings"
        return out


class DamBreakFluid(DamBreakCase):
    name = "dam_break_fluid"
    title = "Dam break, incompressible fluid (Martin & Moyce)"
    scene_file = "dam_break_fluid.toml"
    solver = "fluid"
    baseline = dict(transfer="apic", grid=128, ppc=4, order=2, cfl=0.5, pressure="mgpcg", tol=1e-5, precision="f32")
    toy = dict(grid=32, frames=12)


GRANULAR_COLLAPSES = (GranularCollapse(0.5, "a05"), GranularCollapse(1.0, "a1"), GranularCollapse(2.0, "a2"),
                      GranularCollapse(4.0, "a4"))

CASES = {c.name: c for c in (FreeFall(), RotatingDiskMPM(), VibratingBar(), CollidingDisks(), DamBreakMPM(),
                             *GRANULAR_COLLAPSES, SandPile(), PasteSlump(),
                             RotatingDiskFluid(), TaylorGreen(), TaylorGreenViscous(), Hydrostatic(),
                             StandingWave(), DamBreakFluid())}
