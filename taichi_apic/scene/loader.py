"""Read, check and write scene files.

``load_scene(path)`` reads a TOML file and returns a validated, frozen
:class:`~taichi_apic.scene.schema.Scene`.  Everything that is wrong with a file
is reported as a :class:`SceneError` whose message is one line::

    <file>: <key path>: <what is wrong>; allowed: <what is allowed>

for instance ``scenes/x.toml: materials.jelly.nu: 0.5 is out of range; allowed:
-1 < nu < 0.5``.  The format itself is documented in ``docs/scene_format.md``.

Only the standard library and ``schema`` are used here (no Taichi), so loading
and checking a scene is cheap and can run anywhere.
"""
from __future__ import annotations

import difflib
import math
import numbers
import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - older Pythons with tomli installed
    import tomli as tomllib  # type: ignore[no-redef]

from .schema import (
    EMITTER_MODES,
    Emitter,
    Sink,
    PRESSURE_SOLVERS,
    VELOCITY_FIELDS,
    Pressure,
    ARCHS,
    BOUNDARIES,
    COLLIDER_TYPES,
    COLOR_BY,
    EXPORT_FORMATS,
    MATERIAL_MODELS,
    PRECISIONS,
    SHAPES,
    SOLVERS,
    TRANSFERS,
    VIDEO_FORMATS,
    Body,
    Camera,
    Collider,
    Domain,
    Material,
    Output,
    RenderSettings,
    Scene,
    Time,
    Transfer,
)

__all__ = [
    "SceneError",
    "load_scene",
    "scene_from_dict",
    "stable_dt",
    "apply_overrides",
    "scene_to_toml",
    "SAMPLINGS",
]

SAMPLINGS = ("jitter", "regular")

# ---------------------------------------------------------------------------
# Allowed keys, per table (the order is the order used in messages and when writing).
# ---------------------------------------------------------------------------
TOP_KEYS = ("name", "description", "solver", "dim", "gravity", "domain", "transfer", "time",
            "materials", "bodies", "colliders", "render", "output", "pressure", "emitters", "sinks",
            "max_particles")
PRESSURE_KEYS = ("kind", "tol", "max_iters", "jacobi_iters", "volume_correction")
DOMAIN_KEYS = ("size", "resolution", "boundary", "wall_cells")
TRANSFER_KEYS = ("scheme", "flip_alpha", "order")
TIME_KEYS = ("fps", "frames", "dt", "cfl", "wave_cfl", "max_dt", "clamp_dt")
MATERIAL_KEYS = ("model", "density", "E", "nu", "bulk_modulus", "viscosity", "theta_c", "theta_s",
                 "hardening", "color")
MATERIAL_MODEL_KEYS = {
    "water": ("model", "density", "bulk_modulus", "viscosity", "color"),
    "elastic": ("model", "density", "E", "nu", "color"),
    "snow": ("model", "density", "E", "nu", "theta_c", "theta_s", "hardening", "color"),
}
BODY_KEYS = ("shape", "material", "min", "max", "center", "radius", "ppc", "velocity",
             "angular_velocity", "sampling", "seed", "velocity_field", "field_speed")
_BODY_COMMON = ("shape", "material", "ppc", "velocity", "angular_velocity", "sampling", "seed",
                "velocity_field", "field_speed")
BODY_SHAPE_KEYS = {
    "box": ("shape", "material", "min", "max") + _BODY_COMMON[2:],
    "sphere": ("shape", "material", "center", "radius") + _BODY_COMMON[2:],
}
COLLIDER_KEYS = ("type", "boundary", "friction", "point", "normal", "min", "max", "center", "radius")
COLLIDER_TYPE_KEYS = {
    "plane": ("type", "boundary", "friction", "point", "normal"),
    "box": ("type", "boundary", "friction", "min", "max"),
    "sphere": ("type", "boundary", "friction", "center", "radius"),
}
EMITTER_KEYS = ("shape", "material", "min", "max", "center", "radius", "velocity", "mode", "rate", "flow",
                "ppc", "seed", "start", "stop", "set_velocity")
_EMITTER_COMMON = ("velocity", "mode", "rate", "flow", "ppc", "seed", "start", "stop", "set_velocity")
EMITTER_SHAPE_KEYS = {
    "box": ("shape", "material", "min", "max") + _EMITTER_COMMON,
    "sphere": ("shape", "material", "center", "radius") + _EMITTER_COMMON,
}
SINK_KEYS = ("shape", "min", "max", "center", "radius")
SINK_SHAPE_KEYS = {"box": ("shape", "min", "max"), "sphere": ("shape", "center", "radius")}
RENDER_KEYS = ("resolution", "color_by", "particle_radius", "background", "max_speed", "camera")
CAMERA_KEYS = ("position", "look_at", "up", "fov")
OUTPUT_KEYS = ("video", "export", "precision", "arch")

_MISSING = object()
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_NAME_OK = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")
_HEX = re.compile(r"^#([0-9a-fA-F]{2})([0-9a-fA-F]{2})([0-9a-fA-F]{2})$")
_SEED_MAX = 2 ** 32 - 1


class SceneError(Exception):
    """A scene that cannot be loaded or overridden.

    ``str(err)`` is always a single line, normally
    ``"<file>: <key path>: <what is wrong>; allowed: <what is allowed>"``.
    The parts are also kept as attributes: ``source``, ``key`` (the key path, or
    None), ``problem`` and ``allowed`` (None where nothing fits).
    """

    def __init__(self, source: str, key: Optional[str], problem: str,
                 allowed: Optional[str] = None):
        self.source = _one_line(str(source))
        self.key = None if key is None else _one_line(key)
        self.problem = _one_line(problem)
        self.allowed = None if allowed is None else _one_line(allowed)
        parts = [self.source]
        if self.key:
            parts.append(self.key)
        msg = ": ".join(parts + [self.problem])
        if self.allowed:
            msg += "; allowed: " + self.allowed
        super().__init__(msg)


# ---------------------------------------------------------------------------
# Small formatting helpers
# ---------------------------------------------------------------------------
def _one_line(text: str) -> str:
    return " ".join(text.splitlines())


def _num_text(x) -> str:
    """A number as written in messages: integral values without '.0'."""
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, numbers.Integral):
        x = int(x)
        return str(x) if x.bit_length() <= 128 else "a very large integer"
    x = float(x)
    if math.isfinite(x) and x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _fmt(v: Any, limit: int = 60) -> str:
    """A value as it would look in the file, shortened to one line."""
    if isinstance(v, bool):
        s = "true" if v else "false"
    elif isinstance(v, numbers.Integral):
        s = _num_text(v)
    elif isinstance(v, float):
        s = repr(v)
    elif isinstance(v, str):
        s = repr(v)
    elif isinstance(v, (list, tuple)):
        s = "[" + ", ".join(_fmt(x, limit) for x in v[:8]) + (", ..." if len(v) > 8 else "") + "]"
    elif isinstance(v, dict):
        s = "a table"
    else:
        s = type(v).__name__
    if len(s) > limit:
        s = s[: limit - 3] + "..."
    return s


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, numbers.Integral):
        return "integer"
    if isinstance(v, numbers.Real):
        return "float"
    if isinstance(v, str):
        return "string"
    if isinstance(v, (list, tuple)):
        return "array"
    if isinstance(v, dict):
        return "table"
    if v is None:
        return "nothing"
    return "date/time" if type(v).__module__ == "datetime" else type(v).__name__


def _describe(v: Any) -> str:
    """'string '0.3'', 'boolean true', 'a table' ... for 'got ...' phrases."""
    k = _kind(v)
    if k == "table":
        return "a table"
    if k in ("boolean", "integer", "float", "string", "array"):
        return f"{k} {_fmt(v)}"
    return k


def _suggest(word: Any, options: Sequence[str]) -> str:
    if not isinstance(word, str) or not options:
        return ""
    opts = list(options)
    m = difflib.get_close_matches(word, opts, n=1, cutoff=0.6)
    if not m:
        low = {o.lower(): o for o in opts}
        m = [low[x] for x in difflib.get_close_matches(word.lower(), list(low), n=1, cutoff=0.6)]
    return f" (did you mean {m[0]!r}?)" if m else ""


def _key_text(key: Any) -> str:
    key = str(key)
    return key if _BARE_KEY.match(key) else _toml_str(key)


def _join(path: str, key: Any) -> str:
    return f"{path}.{_key_text(key)}" if path else _key_text(key)


class _R:
    """A closed/open interval for messages and checks; None = unbounded."""

    def __init__(self, lo=None, hi=None, lo_open=False, hi_open=False):
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open

    def ok(self, x) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        if self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi):
            return False
        return True

    def text(self, name: str) -> str:
        lo = None if self.lo is None else _num_text(self.lo)
        hi = None if self.hi is None else _num_text(self.hi)
        lt = "<" if self.lo_open else "<="
        ht = "<" if self.hi_open else "<="
        if lo is not None and hi is not None:
            return f"{lo} {lt} {name} {ht} {hi}"
        if lo is not None:
            return f"{name} {'>' if self.lo_open else '>='} {lo}"
        if hi is not None:
            return f"{name} {ht} {hi}"
        return f"any finite {name}"

    @property
    def bounded(self) -> bool:
        return self.lo is not None or self.hi is not None


_ANY = _R()
_POS = _R(0, None, lo_open=True)
_NONNEG = _R(0, None)
_UNIT = _R(0, 1)
_HALF_OPEN_UNIT = _R(0, 1, lo_open=True)


# ---------------------------------------------------------------------------
# The checker: one instance per load, carrying the source name and dim.
# ---------------------------------------------------------------------------
class _Checker:
    def __init__(self, source: str):
        self.src = source
        self.dim = 2

    def fail(self, path: Optional[str], problem: str, allowed: Optional[str] = None):
        raise SceneError(self.src, path, problem, allowed)

    # -- tables -------------------------------------------------------------
    def table(self, path: str, v: Any, allowed: Sequence[str], what: str) -> Dict[str, Any]:
        if not isinstance(v, dict):
            self.fail(path or "(top level)", f"expected a table, got {_describe(v)}",
                      f"{what} with keys {', '.join(allowed)}")
        for k in v:
            if k not in allowed:
                self.fail(_join(path, k), "unknown key", ", ".join(allowed) + _suggest(k, allowed))
        return v

    def only(self, path: str, t: Dict[str, Any], allowed: Sequence[str], what: str):
        """Refuse keys that are known in general but do not belong to this variant."""
        for k in t:
            if k not in allowed:
                self.fail(_join(path, k), f"not a key of {what}", ", ".join(allowed))

    def required(self, path: str, t: Dict[str, Any], key: str, allowed: str):
        if key not in t:
            self.fail(_join(path, key), "missing required key", allowed)
        return t[key]

    # -- scalars ------------------------------------------------------------
    def number(self, path: str, v: Any, r: _R, name: str) -> float:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            self.fail(path, f"expected a number, got {_describe(v)}", r.text(name))
        try:
            x = float(v)
        except (OverflowError, ValueError):
            self.fail(path, f"{_fmt(v)} is too large for a float", r.text(name))
        if not math.isfinite(x):
            self.fail(path, f"{_fmt(v)} is not a finite number", r.text(name))
        if not r.ok(x):
            self.fail(path, f"{_fmt(v)} is out of range", r.text(name))
        return x

    def integer(self, path: str, v: Any, r: _R, name: str) -> int:
        allowed = "integer " + r.text(name)
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            self.fail(path, f"expected an integer, got {_describe(v)}", allowed)
        if not isinstance(v, numbers.Integral):
            x = float(v)
            if not math.isfinite(x) or x != int(x):
                self.fail(path, f"expected an integer, got {_describe(v)}", allowed)
            v = int(x)
        v = int(v)
        if not r.ok(v):
            self.fail(path, f"{_fmt(v)} is out of range", allowed)
        return v

    def boolean(self, path: str, v: Any) -> bool:
        if not isinstance(v, bool):
            self.fail(path, f"expected true or false, got {_describe(v)}", "true, false")
        return v

    def string(self, path: str, v: Any, allowed: str) -> str:
        if not isinstance(v, str):
            self.fail(path, f"expected a string, got {_describe(v)}", allowed)
        return v

    def choice(self, path: str, v: Any, choices: Sequence[str], what: str) -> str:
        allowed = ", ".join(choices)
        if not isinstance(v, str):
            self.fail(path, f"expected a string, got {_describe(v)}", allowed)
        if v not in choices:
            self.fail(path, f"{v!r} is not {what}", allowed + _suggest(v, choices))
        return v

    # -- vectors ------------------------------------------------------------
    def vector(self, path: str, v: Any, n: int, r: _R, name: str) -> Tuple[float, ...]:
        allowed = f"a list of {n} finite numbers" + (f", each with {r.text(name)}" if r.bounded else "")
        if not isinstance(v, (list, tuple)):
            self.fail(path, f"expected a list of {n} numbers, got {_describe(v)}", allowed)
        if len(v) != n:
            self.fail(path, f"{_fmt(v)} has {len(v)} components, expected {n}", allowed)
        return tuple(self.number(f"{path}[{i}]", x, r, name) for i, x in enumerate(v))

    def int_vector(self, path: str, v: Any, n: int, r: _R, name: str) -> Tuple[int, ...]:
        allowed = f"a list of {n} integers, each with {r.text(name)}"
        if not isinstance(v, (list, tuple)):
            self.fail(path, f"expected a list of {n} integers, got {_describe(v)}", allowed)
        if len(v) != n:
            self.fail(path, f"{_fmt(v)} has {len(v)} components, expected {n}", allowed)
        return tuple(self.integer(f"{path}[{i}]", x, r, name) for i, x in enumerate(v))

    def color(self, path: str, v: Any) -> Tuple[float, float, float]:
        allowed = '"#rrggbb" or [r, g, b] with each 0 <= c <= 1'
        if isinstance(v, str):
            m = _HEX.match(v)
            if not m:
                self.fail(path, f"{v!r} is not a colour", allowed)
            return tuple(int(h, 16) / 255.0 for h in m.groups())  # type: ignore[return-value]
        if not isinstance(v, (list, tuple)):
            self.fail(path, f"expected a colour, got {_describe(v)}", allowed)
        if len(v) != 3:
            self.fail(path, f"{_fmt(v)} has {len(v)} components, expected 3", allowed)
        return tuple(self.number(f"{path}[{i}]", x, _UNIT, "c")  # type: ignore[return-value]
                     for i, x in enumerate(v))

    # -- optional-with-default helpers ---------------------------------------
    def opt(self, t: Dict[str, Any], key: str, default, conv):
        return conv(t[key]) if key in t else default


# ---------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------
def _default_name(source: str) -> str:
    if source.startswith("<"):
        return "scene"
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(source).stem).lstrip(".")
    return stem or "scene"


def _domain(c: _Checker, v: Any) -> Domain:
    p = "domain"
    t = c.table(p, v, DOMAIN_KEYS, "a [domain] table")
    size = c.vector(f"{p}.size", c.required(p, t, "size", f"a list of {c.dim} numbers, each > 0 (metres)"),
                    c.dim, _POS, "size")
    res_r = _R(8, 4096)
    res = c.integer(f"{p}.resolution",
                    c.required(p, t, "resolution", "integer 8 <= resolution <= 4096 (cells along the longest side)"),
                    res_r, "resolution")
    boundary = c.opt(t, "boundary", "slip",
                     lambda x: c.choice(f"{p}.boundary", x, BOUNDARIES, "a boundary condition"))
    wall = c.opt(t, "wall_cells", 3, lambda x: c.integer(f"{p}.wall_cells", x, _R(1, 16), "wall_cells"))
    d = Domain(size=size, resolution=res, boundary=boundary, wall_cells=wall)
    if not (d.dx > 0.0 and math.isfinite(d.dx) and all(math.isfinite(x / d.dx) for x in size)):
        c.fail(f"{p}.size", f"{_fmt(list(size))} gives an unusable cell size dx = {d.dx!r}",
               "sizes of ordinary magnitude (metres), each > 0")
    cells = d.cells
    shortest = min(cells)
    if shortest < 2 * wall + 2:
        k = cells.index(shortest)
        most = (shortest - 2) // 2
        if most >= 1:
            c.fail(f"{p}.wall_cells",
                   f"{wall} leaves too few interior cells (axis {k} has {shortest} cells)",
                   f"integer 1 <= wall_cells <= {most} for this domain, or a higher resolution")
        c.fail(f"{p}.size",
               f"{_fmt(list(size))} gives only {shortest} cell(s) on axis {k} at resolution {res}",
               f"at least {2 * wall + 2} cells on every axis (wall_cells = {wall} on each side plus 2)")
    return d


def _order(c: _Checker, path: str, v: Any, solver: str) -> int:
    if solver == "mpm":
        if isinstance(v, numbers.Real) and not isinstance(v, bool) and v == 1:
            c.fail(path, "1 (linear) is for the fluid solver only: MLS-MPM needs a smooth stencil",
                   "2 (quadratic), 3 (cubic) with solver = \"mpm\"")
        return c.integer(path, v, _R(2, 3), "order")
    return c.integer(path, v, _R(1, 3), "order")


def _transfer(c: _Checker, v: Any, solver: str) -> Transfer:
    p = "transfer"
    t = c.table(p, v, TRANSFER_KEYS, "a [transfer] table")
    d = Transfer()
    scheme = c.opt(t, "scheme", d.scheme, lambda x: c.choice(f"{p}.scheme", x, TRANSFERS, "a transfer scheme"))
    alpha = c.opt(t, "flip_alpha", d.flip_alpha, lambda x: c.number(f"{p}.flip_alpha", x, _UNIT, "flip_alpha"))
    order = c.opt(t, "order", d.order, lambda x: _order(c, f"{p}.order", x, solver))
    return Transfer(scheme=scheme, flip_alpha=alpha, order=order)


def _pressure(c: _Checker, v: Any) -> Pressure:
    p = "pressure"
    t = c.table(p, v, PRESSURE_KEYS, "a [pressure] table")
    d = Pressure()
    return Pressure(
        kind=c.opt(t, "kind", d.kind, lambda x: c.choice(f"{p}.kind", x, PRESSURE_SOLVERS, "a pressure solver")),
        tol=c.opt(t, "tol", d.tol, lambda x: c.number(f"{p}.tol", x, _R(0, 1, lo_open=True), "tol")),
        max_iters=c.opt(t, "max_iters", d.max_iters,
                        lambda x: c.integer(f"{p}.max_iters", x, _R(1, 1000000), "max_iters")),
        jacobi_iters=c.opt(t, "jacobi_iters", None,
                           lambda x: c.integer(f"{p}.jacobi_iters", x, _R(1, 1000000), "jacobi_iters")),
        volume_correction=c.opt(t, "volume_correction", d.volume_correction,
                                lambda x: c.number(f"{p}.volume_correction", x, _R(0), "volume_correction")),
    )


def _time(c: _Checker, v: Any) -> Time:
    p = "time"
    t = c.table(p, v, TIME_KEYS, "a [time] table")
    d = Time()
    return Time(
        fps=c.opt(t, "fps", d.fps, lambda x: c.number(f"{p}.fps", x, _POS, "fps")),
        frames=c.opt(t, "frames", d.frames, lambda x: c.integer(f"{p}.frames", x, _R(1), "frames")),
        dt=c.opt(t, "dt", None, lambda x: c.number(f"{p}.dt", x, _POS, "dt")),
        cfl=c.opt(t, "cfl", d.cfl, lambda x: c.number(f"{p}.cfl", x, _HALF_OPEN_UNIT, "cfl")),
        wave_cfl=c.opt(t, "wave_cfl", d.wave_cfl,
                       lambda x: c.number(f"{p}.wave_cfl", x, _HALF_OPEN_UNIT, "wave_cfl")),
        max_dt=c.opt(t, "max_dt", d.max_dt, lambda x: c.number(f"{p}.max_dt", x, _POS, "max_dt")),
        clamp_dt=c.opt(t, "clamp_dt", d.clamp_dt, lambda x: c.boolean(f"{p}.clamp_dt", x)),
    )


def _material(c: _Checker, name: Any, v: Any) -> Material:
    p = _join("materials", name)
    if not isinstance(name, str) or not name:
        c.fail(p, f"{_fmt(name)} is not a usable material name", "a non-empty name")
    t = c.table(p, v, MATERIAL_KEYS, f"a [{p}] table")
    model = c.choice(f"{p}.model", c.required(p, t, "model", ", ".join(MATERIAL_MODELS)),
                     MATERIAL_MODELS, "a material model")
    c.only(p, t, MATERIAL_MODEL_KEYS[model], f"a {model} material")
    d = Material(name=name, model=model)
    num = lambda key, r: c.opt(t, key, getattr(d, key), lambda x: c.number(f"{p}.{key}", x, r, key))  # noqa: E731
    kw: Dict[str, Any] = dict(name=name, model=model, density=num("density", _POS))
    if model in ("elastic", "snow"):
        kw["E"] = num("E", _POS)
        kw["nu"] = num("nu", _R(-1, 0.5, lo_open=True, hi_open=True))
    if model == "water":
        kw["bulk_modulus"] = num("bulk_modulus", _POS)
        kw["viscosity"] = num("viscosity", _NONNEG)
    if model == "snow":
        kw["theta_c"] = num("theta_c", _R(0, 1, lo_open=True, hi_open=True))
        kw["theta_s"] = num("theta_s", _POS)
        kw["hardening"] = num("hardening", _NONNEG)
    kw["color"] = c.opt(t, "color", d.color, lambda x: c.color(f"{p}.color", x))
    m = Material(**kw)
    try:
        cp = m.wave_speed
    except (OverflowError, ZeroDivisionError, ValueError):
        cp = math.inf
    if not (math.isfinite(cp) and cp > 0):
        key = "bulk_modulus" if model == "water" else "E"
        c.fail(p, f"the P-wave speed c_p is not a finite positive number ({key} = {_fmt(getattr(m, key))}, "
                  f"density = {_fmt(m.density)})", "parameters giving a finite c_p")
    return m


def _materials(c: _Checker, v: Any) -> Tuple[Material, ...]:
    if not isinstance(v, dict):
        c.fail("materials", f"expected a table, got {_describe(v)}",
               "one [materials.<name>] table per material")
    if not v:
        c.fail("materials", "no materials declared", "at least one [materials.<name>] table")
    return tuple(_material(c, k, x) for k, x in v.items())


def _volume_and_count(dim: int, b: Body, dx: float) -> Tuple[float, float]:
    """Body volume (m^dim) and the particles it holds, ppc * volume / dx^dim.

    The count is formed from ratios to dx so that tiny or huge scenes do not
    underflow or overflow where the physical answer is ordinary.
    """
    vol, cells = 1.0, 1.0
    if b.shape == "box":
        for lo, hi in zip(b.min, b.max):
            vol *= hi - lo
            cells *= (hi - lo) / dx
    else:
        r, q = b.radius, b.radius / dx
        k = math.pi if dim == 2 else 4.0 / 3.0 * math.pi
        vol, cells = k, k
        for _ in range(dim):
            vol *= r
            cells *= q
    return vol, cells * b.ppc


def _shape(c: _Checker, p: str, t: Dict[str, Any], shape_keys, what: str) -> str:
    """The required ``shape`` of a body, emitter or sink, and only the keys that shape allows."""
    art = "an" if what[0] in "aeiou" else "a"
    shape = c.choice(f"{p}.shape", c.required(p, t, "shape", ", ".join(SHAPES)), SHAPES, f"{art} {what} shape")
    c.only(p, t, shape_keys[shape], f"a {shape} {what}")
    return shape


def _body(c: _Checker, i: int, v: Any, domain: Domain, materials: Tuple[Material, ...]) -> Body:
    p = f"bodies[{i}]"
    t = c.table(p, v, BODY_KEYS, "a [[bodies]] table")
    dim = c.dim
    shape = _shape(c, p, t, BODY_SHAPE_KEYS, "body")
    names = [m.name for m in materials]
    mat = c.string(f"{p}.material", c.required(p, t, "material", ", ".join(names)), ", ".join(names))
    if mat not in names:
        c.fail(f"{p}.material", f"{mat!r} is not a declared material", ", ".join(names) + _suggest(mat, names))
    kw: Dict[str, Any] = dict(shape=shape, material=mat)
    kw.update(_region(c, p, t, shape, domain))
    kw["ppc"] = c.opt(t, "ppc", 4, lambda x: c.integer(f"{p}.ppc", x, _R(1, 64), "ppc"))
    kw["velocity"] = c.opt(t, "velocity", (0.0,) * dim,
                           lambda x: c.vector(f"{p}.velocity", x, dim, _ANY, "velocity"))
    kw["angular_velocity"] = c.opt(t, "angular_velocity", (0.0,) * (1 if dim == 2 else 3),
                                   lambda x: _angular(c, f"{p}.angular_velocity", x))
    kw["sampling"] = c.opt(t, "sampling", "jitter",
                           lambda x: c.choice(f"{p}.sampling", x, SAMPLINGS, "a sampling method"))
    kw["seed"] = c.opt(t, "seed", 0, lambda x: c.integer(f"{p}.seed", x, _R(0, _SEED_MAX), "seed"))
    kw["velocity_field"] = c.opt(t, "velocity_field", "none",
                                 lambda x: c.choice(f"{p}.velocity_field", x, VELOCITY_FIELDS, "a velocity field"))
    kw["field_speed"] = c.opt(t, "field_speed", 1.0,
                              lambda x: c.number(f"{p}.field_speed", x, _ANY, "field_speed"))
    b = Body(**kw)
    k = round(b.ppc ** (1.0 / dim))
    if b.sampling == "regular" and k ** dim != b.ppc:
        powers = ", ".join(str(j ** dim) for j in range(1, 65) if j ** dim <= 64)
        c.fail(f"{p}.sampling", f"'regular' needs ppc to be a whole number to the power {dim}, "
                                f"got ppc = {b.ppc}",
               f"ppc in {powers} for 'regular', or sampling = 'jitter'")
    dx = domain.dx
    vol, count = _volume_and_count(dim, b, dx)
    if not count >= 1.0:
        unit = "m^2" if dim == 2 else "m^3"
        cell = 1.0
        for _ in range(dim):
            cell *= dx
        c.fail(p, f"would get no particles (volume {vol:.3g} {unit} holds {count:.3g} particles at "
                  f"ppc = {b.ppc}, dx = {dx:.6g} m)",
               f"a body of at least dx^{dim} / ppc = {cell / b.ppc:.3g} {unit}")
    # Particles sit on a sub-lattice of spacing h = dx / ppc^(1/dim) (seeding.py); a body thinner
    # than h on some axis (a box) or narrower than the lattice's covering radius (a sphere) can
    # fall between the lattice points and get no particle at all.
    h = dx / b.ppc ** (1.0 / dim)
    if shape == "box":
        for ax in range(dim):
            if not b.max[ax] - b.min[ax] >= h:
                c.fail(p, f"is {b.max[ax] - b.min[ax]:.3g} m thin on axis {ax}, less than the particle "
                          f"spacing dx / ppc^(1/{dim}) = {h:.3g} m, so it may get no particles",
                       f"max - min >= {h:.3g} m on every axis (or a higher resolution or ppc)")
    elif not b.radius > 0.5 * math.sqrt(dim) * h:
        c.fail(p, f"radius {_fmt(b.radius)} is below the particle spacing's covering radius "
                  f"sqrt({dim})/2 * dx / ppc^(1/{dim}) = {0.5 * math.sqrt(dim) * h:.3g} m, so it may get no particles",
               f"radius > {0.5 * math.sqrt(dim) * h:.3g} m (or a higher resolution or ppc)")
    return b


def _angular(c: _Checker, path: str, v: Any) -> Tuple[float, ...]:
    if c.dim == 2:
        if isinstance(v, (list, tuple)):
            if len(v) != 1:
                c.fail(path, f"{_fmt(v)} has {len(v)} components, expected 1",
                       "in 2D a number (rad/s, counter-clockwise) or a list of 1 number")
            v = v[0]
            return (c.number(f"{path}[0]", v, _ANY, "angular_velocity"),)
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            c.fail(path, f"expected a number, got {_describe(v)}",
                   "in 2D a number (rad/s, counter-clockwise) or a list of 1 number")
        return (c.number(path, v, _ANY, "angular_velocity"),)
    return c.vector(path, v, 3, _ANY, "angular_velocity")


def _bodies(c: _Checker, v: Any, domain: Domain, materials) -> Tuple[Body, ...]:
    if not isinstance(v, (list, tuple)):
        c.fail("bodies", f"expected an array of tables, got {_describe(v)}", "one [[bodies]] table per body")
    if not v:
        c.fail("bodies", "no bodies", "at least one [[bodies]] table")
    return tuple(_body(c, i, x, domain, materials) for i, x in enumerate(v))


def _normalise(n: Tuple[float, ...]) -> Optional[Tuple[float, ...]]:
    big = max(abs(x) for x in n)
    if big == 0.0:
        return None
    s = tuple(x / big for x in n)                       # scale first: no overflow/underflow
    norm = math.sqrt(sum(x * x for x in s))
    if abs(math.sqrt(sum(x * x for x in n)) - 1.0) <= 1e-12:
        return n                                         # already unit: keep it bit-exact (round trips)
    return tuple(x / norm for x in s)


def _collider(c: _Checker, i: int, v: Any) -> Collider:
    p = f"colliders[{i}]"
    t = c.table(p, v, COLLIDER_KEYS, "a [[colliders]] table")
    dim = c.dim
    typ = c.choice(f"{p}.type", c.required(p, t, "type", ", ".join(COLLIDER_TYPES)), COLLIDER_TYPES,
                   "a collider type")
    c.only(p, t, COLLIDER_TYPE_KEYS[typ], f"a {typ} collider")
    kw: Dict[str, Any] = dict(type=typ)
    kw["boundary"] = c.opt(t, "boundary", "slip",
                           lambda x: c.choice(f"{p}.boundary", x, BOUNDARIES, "a boundary condition"))
    kw["friction"] = c.opt(t, "friction", 0.0, lambda x: c.number(f"{p}.friction", x, _NONNEG, "friction"))
    vec_allowed = f"a list of {dim} numbers (metres)"
    if typ == "plane":
        kw["point"] = c.vector(f"{p}.point", c.required(p, t, "point", vec_allowed), dim, _ANY, "point")
        n = c.vector(f"{p}.normal", c.required(p, t, "normal", f"a non-zero list of {dim} numbers"),
                     dim, _ANY, "normal")
        unit = _normalise(n)
        if unit is None:
            c.fail(f"{p}.normal", f"{_fmt(list(n))} is the zero vector",
                   f"a non-zero list of {dim} numbers (it is normalised)")
        kw["normal"] = unit
    elif typ == "box":
        lo = c.vector(f"{p}.min", c.required(p, t, "min", vec_allowed), dim, _ANY, "min")
        hi = c.vector(f"{p}.max", c.required(p, t, "max", vec_allowed), dim, _ANY, "max")
        for k in range(dim):
            if not lo[k] < hi[k]:
                c.fail(f"{p}.max", f"{_fmt(list(hi))} is not above min {_fmt(list(lo))} on axis {k}",
                       "min < max on every axis")
        kw.update(min=lo, max=hi)
    else:
        kw["center"] = c.vector(f"{p}.center", c.required(p, t, "center", vec_allowed), dim, _ANY, "center")
        kw["radius"] = c.number(f"{p}.radius", c.required(p, t, "radius", "radius > 0 (metres)"), _POS,
                                "radius")
    return Collider(**kw)


def _colliders(c: _Checker, v: Any) -> Tuple[Collider, ...]:
    if not isinstance(v, (list, tuple)):
        c.fail("colliders", f"expected an array of tables, got {_describe(v)}",
               "one [[colliders]] table per collider")
    return tuple(_collider(c, i, x) for i, x in enumerate(v))


def _region(c: _Checker, p: str, t: Dict[str, Any], shape: str, domain: Domain) -> Dict[str, Any]:
    """min/max (box) or center/radius (sphere) of a body, an emitter or a sink, inside the domain box."""
    dim, size = c.dim, domain.size
    if shape == "box":
        lo = c.vector(f"{p}.min", c.required(p, t, "min", f"a list of {dim} numbers (metres)"), dim, _ANY, "min")
        hi = c.vector(f"{p}.max", c.required(p, t, "max", f"a list of {dim} numbers (metres)"), dim, _ANY, "max")
        for k in range(dim):
            if not lo[k] < hi[k]:
                c.fail(f"{p}.max", f"{_fmt(list(hi))} is not above min {_fmt(list(lo))} on axis {k}",
                       "min < max on every axis")
        for key, vec in (("min", lo), ("max", hi)):
            for k in range(dim):
                if not 0.0 <= vec[k] <= size[k]:
                    c.fail(f"{p}.{key}", f"{_fmt(list(vec))} lies outside the domain on axis {k}",
                           f"0 <= {key} <= size on every axis (size = {_fmt(list(size))})")
        return dict(min=lo, max=hi)
    ctr = c.vector(f"{p}.center", c.required(p, t, "center", f"a list of {dim} numbers (metres)"),
                   dim, _ANY, "center")
    rad = c.number(f"{p}.radius", c.required(p, t, "radius", "radius > 0 (metres)"), _POS, "radius")
    for k in range(dim):
        if not (ctr[k] - rad >= 0.0 and ctr[k] + rad <= size[k]):
            c.fail(p, f"the sphere of radius {_fmt(rad)} at {_fmt(list(ctr))} pokes out of the domain "
                      f"on axis {k}",
                   f"radius <= center <= size - radius on every axis (size = {_fmt(list(size))})")
    return dict(center=ctr, radius=rad)


def _emitter(c: _Checker, i: int, v: Any, domain: Domain, materials, solver: str,
             bodies: Tuple[Body, ...]) -> Emitter:
    p = f"emitters[{i}]"
    t = c.table(p, v, EMITTER_KEYS, "an [[emitters]] table")
    dim = c.dim
    shape = _shape(c, p, t, EMITTER_SHAPE_KEYS, "emitter")
    names = [m.name for m in materials]
    by_name = {m.name: m for m in materials}
    default_mat = bodies[0].material
    mat = c.opt(t, "material", default_mat,
                lambda x: c.string(f"{p}.material", x, ", ".join(names)))
    if mat not in names:
        c.fail(f"{p}.material", f"{mat!r} is not a declared material", ", ".join(names) + _suggest(mat, names))
    m = by_name[mat]
    if solver == "fluid" and m.model != "water":
        c.fail(f"{p}.material",
               f"{mat!r} is {'an' if m.model[0] in 'aeiou' else 'a'} {m.model} material but solver = \"fluid\" simulates water only",
               "materials with model = \"water\"")
    kw: Dict[str, Any] = dict(shape=shape, material=mat)
    kw.update(_region(c, p, t, shape, domain))
    kw["velocity"] = c.opt(t, "velocity", (0.0,) * dim,
                           lambda x: c.vector(f"{p}.velocity", x, dim, _ANY, "velocity"))
    mode = c.opt(t, "mode", "fill", lambda x: c.choice(f"{p}.mode", x, EMITTER_MODES, "an emitter mode"))
    kw["mode"] = mode
    unit = "m^2/s" if dim == 2 else "m^3/s"
    if mode == "fill":
        for key in ("rate", "flow"):
            if key in t:
                c.fail(f"{p}.{key}", "not a key of a fill emitter (it keeps its region full)",
                       ", ".join(k for k in EMITTER_SHAPE_KEYS[shape] if k not in ("rate", "flow"))
                       + "; or mode = \"rate\"")
    else:
        if "rate" in t and "flow" in t:
            c.fail(f"{p}.flow", "rate and flow both given", f"one of rate (particles/s) or flow ({unit})")
        if "rate" not in t and "flow" not in t:
            c.fail(f"{p}.rate", "missing required key (mode = \"rate\")",
                   f"rate > 0 (particles/s) or flow > 0 ({unit})")
        if "rate" in t:
            kw["rate"] = c.number(f"{p}.rate", t["rate"], _POS, "rate")
        else:
            kw["flow"] = c.number(f"{p}.flow", t["flow"], _POS, "flow")
    ppc_default = next((b.ppc for b in bodies if b.material == mat), bodies[0].ppc)
    ppc = c.opt(t, "ppc", ppc_default, lambda x: c.integer(f"{p}.ppc", x, _R(1, 64), "ppc"))
    k = round(ppc ** (1.0 / dim))
    if k ** dim != ppc:
        powers = ", ".join(str(j ** dim) for j in range(1, 65) if j ** dim <= 64)
        key = f"{p}.ppc" if "ppc" in t else p
        c.fail(key, f"an emitter needs ppc to be a whole number to the power {dim} (one particle per "
                    f"sub-cell), got ppc = {ppc}" + ("" if "ppc" in t else " (from the bodies)"),
               f"ppc in {powers}")
    kw["ppc"] = ppc
    kw["seed"] = c.opt(t, "seed", 0, lambda x: c.integer(f"{p}.seed", x, _R(0, _SEED_MAX), "seed"))
    start = c.opt(t, "start", 0.0, lambda x: c.number(f"{p}.start", x, _NONNEG, "start"))
    stop = c.opt(t, "stop", None, lambda x: c.number(f"{p}.stop", x, _NONNEG, "stop"))
    if stop is not None and not stop > start:
        c.fail(f"{p}.stop", f"{_fmt(stop)} is not after start = {_fmt(start)}",
               f"stop > start (s), or leave stop out (never stops)")
    kw.update(start=start, stop=stop)
    kw["set_velocity"] = c.opt(t, "set_velocity", mode == "fill", lambda x: c.boolean(f"{p}.set_velocity", x))
    e = Emitter(**kw)
    # the region must hold sub-lattice points (as for bodies)
    probe = Body(shape=shape, material=mat, min=e.min, max=e.max, center=e.center, radius=e.radius, ppc=ppc)
    vol, count = _volume_and_count(dim, probe, domain.dx)
    h = domain.dx / k
    if not count >= 1.0 or (shape == "box" and any(e.max[a] - e.min[a] < h for a in range(dim))) or (
            shape == "sphere" and not e.radius > 0.5 * math.sqrt(dim) * h):
        c.fail(p, f"is smaller than its particle spacing dx / ppc^(1/{dim}) = {h:.3g} m, so it would emit nothing",
               f"a region at least {h:.3g} m across on every axis (or a higher resolution or ppc)")
    return e


def _emitters(c: _Checker, v: Any, domain: Domain, materials, solver: str, bodies) -> Tuple[Emitter, ...]:
    if not isinstance(v, (list, tuple)):
        c.fail("emitters", f"expected an array of tables, got {_describe(v)}", "one [[emitters]] table per emitter")
    if v and solver != "fluid":
        c.fail("emitters", f"emitters are implemented for the fluid solver only, not solver = {solver!r}",
               "solver = \"fluid\", or leave [[emitters]] out")
    return tuple(_emitter(c, i, x, domain, materials, solver, bodies) for i, x in enumerate(v))


def _sink(c: _Checker, i: int, v: Any, domain: Domain) -> Sink:
    p = f"sinks[{i}]"
    t = c.table(p, v, SINK_KEYS, "a [[sinks]] table")
    shape = _shape(c, p, t, SINK_SHAPE_KEYS, "sink")
    return Sink(shape=shape, **_region(c, p, t, shape, domain))


def _sinks(c: _Checker, v: Any, domain: Domain, solver: str) -> Tuple[Sink, ...]:
    if not isinstance(v, (list, tuple)):
        c.fail("sinks", f"expected an array of tables, got {_describe(v)}", "one [[sinks]] table per sink")
    if v and solver != "fluid":
        c.fail("sinks", f"sinks are implemented for the fluid solver only, not solver = {solver!r}",
               "solver = \"fluid\", or leave [[sinks]] out")
    return tuple(_sink(c, i, x, domain) for i, x in enumerate(v))


def _camera(c: _Checker, v: Any) -> Camera:
    p = "render.camera"
    if c.dim != 3:
        c.fail(p, "a camera is only used when dim = 3", "leave [render.camera] out of a 2D scene")
    t = c.table(p, v, CAMERA_KEYS, "a [render.camera] table")
    d = Camera()
    pos = c.opt(t, "position", d.position, lambda x: c.vector(f"{p}.position", x, 3, _ANY, "position"))
    look = c.opt(t, "look_at", d.look_at, lambda x: c.vector(f"{p}.look_at", x, 3, _ANY, "look_at"))
    up = c.opt(t, "up", d.up, lambda x: c.vector(f"{p}.up", x, 3, _ANY, "up"))
    fov = c.opt(t, "fov", d.fov,
                lambda x: c.number(f"{p}.fov", x, _R(1, 179, lo_open=True, hi_open=True), "fov"))
    view = tuple(a - b for a, b in zip(look, pos))
    if not any(view) or not all(math.isfinite(x) for x in view):
        c.fail(f"{p}.look_at", f"{_fmt(list(look))} is not usable with position {_fmt(list(pos))}",
               "a point different from position")
    ub, vb = max(abs(x) for x in up), max(abs(x) for x in view)
    if ub == 0.0:
        c.fail(f"{p}.up", f"{_fmt(list(up))} is the zero vector", "a direction not parallel to look_at - position")
    u = tuple(x / ub for x in up)
    w = tuple(x / vb for x in view)
    cross = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
    if math.sqrt(sum(x * x for x in cross)) <= 1e-9 * math.sqrt(sum(x * x for x in u)) * math.sqrt(
            sum(x * x for x in w)):
        c.fail(f"{p}.up", f"{_fmt(list(up))} is parallel to the view direction",
               "a direction not parallel to look_at - position")
    return Camera(position=pos, look_at=look, up=up, fov=fov)


def _render(c: _Checker, v: Any) -> RenderSettings:
    p = "render"
    t = c.table(p, v, RENDER_KEYS, "a [render] table")
    d = RenderSettings()
    return RenderSettings(
        resolution=c.opt(t, "resolution", d.resolution,
                         lambda x: c.int_vector(f"{p}.resolution", x, 2, _R(16, 8192), "resolution")),
        color_by=c.opt(t, "color_by", d.color_by,
                       lambda x: c.choice(f"{p}.color_by", x, COLOR_BY, "a colouring mode")),
        particle_radius=c.opt(t, "particle_radius", d.particle_radius,
                              lambda x: c.number(f"{p}.particle_radius", x, _NONNEG, "particle_radius")),
        background=c.opt(t, "background", d.background, lambda x: c.color(f"{p}.background", x)),
        max_speed=c.opt(t, "max_speed", d.max_speed,
                        lambda x: c.number(f"{p}.max_speed", x, _NONNEG, "max_speed")),
        camera=c.opt(t, "camera", d.camera, lambda x: _camera(c, x)),
    )


def _output(c: _Checker, v: Any) -> Output:
    p = "output"
    t = c.table(p, v, OUTPUT_KEYS, "an [output] table")
    d = Output()
    return Output(
        video=c.opt(t, "video", d.video, lambda x: c.choice(f"{p}.video", x, VIDEO_FORMATS, "a video format")),
        export=c.opt(t, "export", d.export,
                     lambda x: c.choice(f"{p}.export", x, EXPORT_FORMATS, "an export format")),
        precision=c.opt(t, "precision", d.precision,
                        lambda x: c.choice(f"{p}.precision", x, PRECISIONS, "a precision")),
        arch=c.opt(t, "arch", d.arch, lambda x: c.choice(f"{p}.arch", x, ARCHS, "a Taichi arch")),
    )


# ---------------------------------------------------------------------------
# Stability bound
# ---------------------------------------------------------------------------
def _wave_bound(scene: Scene) -> Optional[Tuple[float, Material]]:
    """(wave_cfl * dx / max c_p, the material with that c_p) over materials used by bodies."""
    if scene.solver != "mpm":
        return None
    used = {b.material for b in scene.bodies}
    mats = [m for m in scene.materials if m.name in used]
    if not mats:
        return None
    fastest = max(mats, key=lambda m: m.wave_speed)
    return scene.time.wave_cfl * scene.domain.dx / fastest.wave_speed, fastest


def stable_dt(scene: Scene) -> Optional[float]:
    """The explicit elastic-wave bound ``wave_cfl * dx / max c_p`` (seconds).

    The maximum of ``Material.wave_speed`` runs over the materials that bodies
    use.  ``None`` for the fluid solver (its step is limited by the velocity
    CFL only) and for a scene without bodies.
    """
    wb = _wave_bound(scene)
    return None if wb is None else wb[0]


def _round_down(x: float, digits: int = 4) -> str:
    """x written with ``digits`` significant digits, never above x (for 'allowed: dt <= ...')."""
    s = f"{x:.{digits}g}"
    if float(s) <= x:
        return s
    e = math.floor(math.log10(x))
    step = 10.0 ** (e - digits + 1)
    return f"{math.floor(x / step) * step * (1 - 1e-12):.{digits}g}"


def _check_dt(c: _Checker, scene: Scene) -> Scene:
    dt = scene.time.dt
    wb = _wave_bound(scene)
    if dt is None or wb is None:
        return scene
    bound, mat = wb
    if dt <= bound:
        return scene
    if scene.time.clamp_dt and bound > 0.0:
        return replace(scene, time=replace(scene.time, dt=bound))
    c.fail("time.dt",
           f"{_fmt(dt)} is above the stable bound wave_cfl * dx / c_p = {_round_down(bound)} s "
           f"(c_p = {mat.wave_speed:.4g} m/s for material {mat.name!r}, dx = {scene.domain.dx:.6g} m)",
           f"0 < dt <= {_round_down(bound)}, or leave dt out (adaptive), or set time.clamp_dt = true")
    return scene  # pragma: no cover


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------
def scene_from_dict(data: Any, source: str = "<memory>") -> Scene:
    """Convert and check a parsed scene (the dict ``tomllib`` gives) into a :class:`Scene`.

    Every problem raises :class:`SceneError` with a one-line message naming
    ``source``, the key path, what is wrong and what is allowed.  A fixed
    ``time.dt`` above :func:`stable_dt` is refused, unless ``time.clamp_dt`` is
    true: then the scene keeps a fixed dt equal to the bound.
    """
    source = str(source)
    c = _Checker(source)
    t = c.table("", data, TOP_KEYS, "a scene")
    # dim first: every vector's length depends on it.
    c.dim = c.integer("dim", c.required("", t, "dim", "2, 3"), _R(2, 3), "dim")
    dim = c.dim
    solver = c.opt(t, "solver", "mpm", lambda x: c.choice("solver", x, SOLVERS, "a solver"))
    name = c.opt(t, "name", _default_name(source),
                 lambda x: c.string("name", x, "letters, digits, '_', '-', '.' (a file-name-safe string)"))
    if not _NAME_OK.match(name):
        c.fail("name", f"{name!r} is not usable as a file name",
               "letters, digits, '_', '-', '.' (not starting with '.')")
    description = c.opt(t, "description", "", lambda x: c.string("description", x, "any string"))
    default_g = (0.0, -9.81) if dim == 2 else (0.0, -9.81, 0.0)
    gravity = c.opt(t, "gravity", default_g, lambda x: c.vector("gravity", x, dim, _ANY, "gravity"))
    domain = _domain(c, c.required("", t, "domain", "a [domain] table with size and resolution"))
    transfer = c.opt(t, "transfer", Transfer(), lambda x: _transfer(c, x, solver))
    time = c.opt(t, "time", Time(), lambda x: _time(c, x))
    materials = _materials(c, c.required("", t, "materials", "at least one [materials.<name>] table"))
    bodies = _bodies(c, c.required("", t, "bodies", "at least one [[bodies]] table"), domain, materials)
    colliders = c.opt(t, "colliders", (), lambda x: _colliders(c, x))
    render = c.opt(t, "render", RenderSettings(), lambda x: _render(c, x))
    output = c.opt(t, "output", Output(), lambda x: _output(c, x))
    pressure = c.opt(t, "pressure", Pressure(), lambda x: _pressure(c, x))
    emitters = c.opt(t, "emitters", (), lambda x: _emitters(c, x, domain, materials, solver, bodies))
    sinks = c.opt(t, "sinks", (), lambda x: _sinks(c, x, domain, solver))
    max_particles = None
    if "max_particles" in t:
        if not emitters:
            c.fail("max_particles", "only used with [[emitters]] (without them the particle count never grows)",
                   "leave max_particles out, or declare an [[emitters]] table")
        max_particles = c.integer("max_particles", t["max_particles"], _R(1, 2 ** 31 - 1), "max_particles")
        est = sum(_volume_and_count(dim, b, domain.dx)[1] for b in bodies)
        if max_particles < est:
            c.fail("max_particles", f"{max_particles} is below the about {est:.0f} particles the bodies start with",
                   f"max_particles >= {math.ceil(est)} (or leave it out for the default capacity)")

    if solver == "fluid":
        by_name = {m.name: m for m in materials}
        for i, b in enumerate(bodies):
            m = by_name[b.material]
            if m.model != "water":
                c.fail(f"bodies[{i}].material",
                       f"{m.name!r} is {'an' if m.model[0] in 'aeiou' else 'a'} {m.model} material but solver = \"fluid\" simulates water only",
                       "materials with model = \"water\" (or use solver = \"mpm\")")

    scene = Scene(name=name, solver=solver, dim=dim, domain=domain, gravity=gravity, materials=materials,
                  bodies=bodies, colliders=colliders, transfer=transfer, time=time, render=render,
                  output=output, pressure=pressure, emitters=emitters, sinks=sinks,
                  max_particles=max_particles, description=description, source=source)
    return _check_dt(c, scene)


def load_scene(path) -> Scene:
    """Read and check a scene file; raise :class:`SceneError` (one line) on any problem."""
    source = str(path)
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise SceneError(source, None, "file not found") from None
    except IsADirectoryError:
        raise SceneError(source, None, "is a directory, not a scene file") from None
    except OSError as e:
        raise SceneError(source, None, f"cannot read the file ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(source, None, f"not UTF-8 text (byte {e.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(source, None, f"invalid TOML: {e}") from None
    return scene_from_dict(data, source=source)


def apply_overrides(scene: Scene, *, frames=None, transfer=None, flip_alpha=None, res=None,
                    precision=None, arch=None, video=None, export=None, order=None,
                    grid=None) -> Scene:
    """Return ``scene`` with command-line overrides applied (``None`` = keep).

    Each value is checked like the file key it replaces; a bad one raises
    :class:`SceneError` whose key path is the option name, e.g.
    ``scenes/x.toml: --transfer: 'foo' is not a transfer scheme; allowed: pic, flip, apic, rpic``.
    ``res`` is the render resolution ``(width, height)`` (a ``"WxH"`` string is also accepted).
    ``grid`` replaces ``domain.resolution``; the whole scene is then checked again,
    since particle counts and the stable dt depend on dx.
    """
    c = _Checker(scene.source)
    c.dim = scene.dim
    tm, tr, rd, out = scene.time, scene.transfer, scene.render, scene.output
    if frames is not None:
        tm = replace(tm, frames=c.integer("--frames", frames, _R(1), "frames"))
    if transfer is not None:
        tr = replace(tr, scheme=c.choice("--transfer", transfer, TRANSFERS, "a transfer scheme"))
    if flip_alpha is not None:
        tr = replace(tr, flip_alpha=c.number("--flip-alpha", flip_alpha, _UNIT, "flip_alpha"))
    if order is not None:
        tr = replace(tr, order=_order(c, "--order", order, scene.solver))
    if res is not None:
        if isinstance(res, str):
            m = re.match(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$", res)
            if not m:
                c.fail("--res", f"{res!r} is not WIDTHxHEIGHT", "two integers 16..8192, e.g. 640x480")
            res = (int(m.group(1)), int(m.group(2)))
        rd = replace(rd, resolution=c.int_vector("--res", res, 2, _R(16, 8192), "resolution"))
    if precision is not None:
        out = replace(out, precision=c.choice("--precision", precision, PRECISIONS, "a precision"))
    if arch is not None:
        out = replace(out, arch=c.choice("--arch", arch, ARCHS, "a Taichi arch"))
    if video is not None:
        out = replace(out, video=c.choice("--video", video, VIDEO_FORMATS, "a video format"))
    if export is not None:
        out = replace(out, export=c.choice("--export", export, EXPORT_FORMATS, "an export format"))
    scene = replace(scene, time=tm, transfer=tr, render=rd, output=out)
    if grid is not None:
        n = c.integer("--grid", grid, _R(8, 4096), "resolution")
        scene = replace(scene, domain=replace(scene.domain, resolution=n))
        scene = scene_from_dict(tomllib.loads(scene_to_toml(scene)), source=scene.source)
    return scene


# ---------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------
def _toml_str(s: str) -> str:
    out = ['"']
    esc = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}
    for ch in s:
        if ch in esc:
            out.append(esc[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_num(x) -> str:
    if isinstance(x, bool):
        raise ValueError("a boolean is not a number")
    if isinstance(x, numbers.Integral):
        return str(int(x))
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot write the non-finite number {x!r}")
    return repr(x)


def _toml_vec(v: Sequence) -> str:
    return "[" + ", ".join(_toml_num(x) for x in v) + "]"


def _toml_val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return _toml_vec(v)
    return _toml_num(v)


def scene_to_toml(scene: Scene) -> str:
    """Write ``scene`` in the scene-file format.

    Every key is written explicitly (defaults included), so
    ``scene_from_dict(tomllib.loads(scene_to_toml(s)), s.source) == s`` for any
    scene the loader produced.  Keys that do not belong to a material model or
    shape are not written (the loader refuses them), and ``[render.camera]``
    only appears in 3D.  Colours are written as ``[r, g, b]`` floats.
    """
    L: List[str] = []

    def kv(key: str, value) -> None:
        L.append(f"{key} = {_toml_val(value)}")

    def header(h: str) -> None:
        L.append("")
        L.append(h)

    kv("name", scene.name)
    kv("description", scene.description)
    kv("solver", scene.solver)
    kv("dim", scene.dim)
    kv("gravity", tuple(scene.gravity))
    if scene.max_particles is not None:
        kv("max_particles", int(scene.max_particles))

    d = scene.domain
    header("[domain]")
    kv("size", tuple(d.size))
    kv("resolution", d.resolution)
    kv("boundary", d.boundary)
    kv("wall_cells", d.wall_cells)

    header("[transfer]")
    kv("scheme", scene.transfer.scheme)
    kv("flip_alpha", float(scene.transfer.flip_alpha))
    kv("order", int(scene.transfer.order))

    t = scene.time
    header("[time]")
    kv("fps", float(t.fps))
    kv("frames", t.frames)
    if t.dt is not None:
        kv("dt", float(t.dt))
    kv("cfl", float(t.cfl))
    kv("wave_cfl", float(t.wave_cfl))
    kv("max_dt", float(t.max_dt))
    kv("clamp_dt", bool(t.clamp_dt))

    for m in scene.materials:
        header(f"[materials.{_key_text(m.name)}]")
        for key in MATERIAL_MODEL_KEYS[m.model]:
            value = getattr(m, key)
            kv(key, value if key == "model" else (tuple(float(x) for x in value) if key == "color"
                                                   else float(value)))

    def region(r):
        """The box corners or the sphere of a body, emitter or sink."""
        if r.shape == "box":
            kv("min", tuple(r.min))
            kv("max", tuple(r.max))
        else:
            kv("center", tuple(r.center))
            kv("radius", float(r.radius))

    for b in scene.bodies:
        header("[[bodies]]")
        kv("shape", b.shape)
        kv("material", b.material)
        region(b)
        kv("ppc", b.ppc)
        kv("velocity", tuple(b.velocity) if b.velocity is not None else (0.0,) * scene.dim)
        w = tuple(b.angular_velocity)
        kv("angular_velocity", float(w[0]) if scene.dim == 2 else w)
        kv("sampling", b.sampling)
        kv("seed", b.seed)
        if b.velocity_field != "none":
            kv("velocity_field", b.velocity_field)
            kv("field_speed", float(b.field_speed))

    for col in scene.colliders:
        header("[[colliders]]")
        kv("type", col.type)
        kv("boundary", col.boundary)
        kv("friction", float(col.friction))
        for key in COLLIDER_TYPE_KEYS[col.type][3:]:
            value = getattr(col, key)
            kv(key, float(value) if key == "radius" else tuple(value))

    for e in scene.emitters:
        header("[[emitters]]")
        kv("shape", e.shape)
        kv("material", e.material)
        region(e)
        kv("velocity", tuple(e.velocity))
        kv("mode", e.mode)
        if e.rate is not None:
            kv("rate", float(e.rate))
        if e.flow is not None:
            kv("flow", float(e.flow))
        kv("ppc", e.ppc)
        kv("seed", e.seed)
        kv("start", float(e.start))
        if e.stop is not None:
            kv("stop", float(e.stop))
        kv("set_velocity", bool(e.set_velocity))

    for sk in scene.sinks:
        header("[[sinks]]")
        kv("shape", sk.shape)
        region(sk)

    r = scene.render
    header("[render]")
    kv("resolution", tuple(int(x) for x in r.resolution))
    kv("color_by", r.color_by)
    kv("particle_radius", float(r.particle_radius))
    kv("background", tuple(float(x) for x in r.background))
    kv("max_speed", float(r.max_speed))
    if scene.dim == 3:
        cam = r.camera
        header("[render.camera]")
        kv("position", tuple(cam.position))
        kv("look_at", tuple(cam.look_at))
        kv("up", tuple(cam.up))
        kv("fov", float(cam.fov))

    pr = scene.pressure
    if pr != Pressure():
        header("[pressure]")
        kv("kind", pr.kind)
        kv("tol", float(pr.tol))
        kv("max_iters", int(pr.max_iters))
        if pr.jacobi_iters is not None:
            kv("jacobi_iters", int(pr.jacobi_iters))
        kv("volume_correction", float(pr.volume_correction))

    o = scene.output
    header("[output]")
    kv("video", o.video)
    kv("export", o.export)
    kv("precision", o.precision)
    kv("arch", o.arch)
    return "\n".join(L) + "\n"
