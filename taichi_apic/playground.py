"""Interactive playground (``taichi-apic run --gui``): an instrument for PIC, FLIP and APIC.

The window shows the offscreen renderer's frames (2D and 3D alike) in a ``ti.GUI`` window,
so it needs a display but no Vulkan, with ``ti.GUI``'s own widgets in a panel on the right:

    sliders  transfer.flip_alpha, gravity[0..dim-1], time.cfl, pull.strength, pull.radius,
             and for the selected solid material log10 E and nu (``m`` picks the
             material; the ``dt ms`` label is the stable dt recomputed at once)
    buttons  pause, step, reset, transfer

Keys:

    space  pause / resume               n      step one frame (while paused)
    r      reset to the initial state   t      cycle the transfer scheme (PIC -> FLIP -> APIC ->
                                                RPIC -> PolyPIC -> APIC/FLIP), keeping the state
                                                (PolyPIC is skipped with linear weights)
    c      cycle the colour field: material, speed, compression (J or det F), pressure,
           plastic J_p (those the scene has), with a colour bar and its range
    m      next material for the E and nu sliders
    s      save the scene with every slider value to DIR/scene_saved.toml
    p      write a PNG of the window to DIR/screenshot_NNNNN.png
    v      reset the 3D view     = / -  zoom in / out (3D; also the mouse wheel)
    arrow keys  orbit the 3D view        esc, q  quit
    mouse  2D: left drag pulls the material toward the cursor; 3D: left drag orbits the camera
           around look_at, right drag pulls (toward the cursor on the plane through look_at)

A slider names its scene key; moving it changes the live scene on the built solver
(``Simulation.update``: the kernels read the time settings, the FLIP fraction, gravity and the
materials' E and nu from the solver's table, ``constants.py``, and the solver's Python-side
bounds, the stable dt among them, follow the materials), compiling nothing; a value that
changes compiled code (a gravity component to or from zero, the FLIP fraction to or from 0 or
1) rebuilds the solver from the new plan keeping the particles (``Simulation.rebuild``, as the
transfer switch does), which compiles the new solver's kernels (about 3 s for a 2D scene on 2
cores).  Live, a slider applies when the mouse button is released;
``pull.*`` apply at once.

Headless replay (``--gui --headless --events FILE``): the same window with
``ti.GUI(show_gui=False)``; events come from a JSON list instead of the mouse and keyboard,
each with the window frame before which it applies (``gui_events.py`` has the format), and
each window frame is written to ``DIR/gui/NNNNN.png``.  Taichi draws its widgets only into a
window on screen, so headless the playground draws the same panel (Taichi's widget layout
and colours) into the frame itself.  ``--record-events FILE`` writes what a live session did
in that format.

The event logic (``Playground.handle``, ``press``, ``set_value``, ``drag``) is separate from the
window, so tests drive it headless.  The pull is a stage registered in the plan (after the grid
update: MPM nodes, or the fluid's faces before the projection keeps the pulled flow
divergence-free) that exists only while the playground runs: batch runs never compile it; a
solver whose plan has no grid update has no pull, and the playground says so.  The playground
is an observer of ``Simulation.run``: before each frame it polls the window.  The camera and the
colour field live here and in the renderer; the simulation never sees them.
"""
from __future__ import annotations

import json
import math
import os
import re
import tomllib
from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from taichi_apic.effects import Stage

CYCLE = ("pic", "flip", "apic", "rpic", "polypic", "apic_flip")
KEYS = ("space", "n", "r", "t", "c", "m", "s", "p", "v", "=", "-", "left", "right", "up", "down",
        "escape", "q")
BUTTONS = ("pause", "step", "reset", "transfer")
BUTTON_KEY = {"pause": "space", "step": "n", "reset": "r", "transfer": "t"}
PANEL_W, ROW_H = 200, 40            # ti.GUI's widget size (a label is half a row)
LEGEND_H = 76                       # the colour bar (or material legend) under the widgets
ORBIT_KEY_STEP = math.radians(10.0)
WIDGET_BG, TEXT, BAR = 0xCCCCCC, 0x111111, 0x333333     # ti.GUI's widget colours (its slider knob
                                                        # is never drawn on screen in Taichi 1.7.4)


class WindowError(RuntimeError):
    """Taichi could not open or drive the window (no display, no GL)."""


@dataclass(frozen=True)
class Knob:
    """A slider: the value it sets (a scene key path, or ``pull.*``), its range in the key's
    units, and whether the widget shows log10 of the value."""
    key: str
    lo: float
    hi: float
    step: float
    log: bool = False

    @property
    def label(self) -> str:
        if self.key.startswith("materials."):
            return ("log10 E" if self.log else self.key.rsplit(".", 1)[1])
        return self.key

    def to_widget(self, v: float) -> float:
        return math.log10(v) if self.log else v

    def from_widget(self, w: float) -> float:
        return 10.0 ** w if self.log else w

    def widget_range(self):
        return self.to_widget(self.lo), self.to_widget(self.hi)

    def allowed(self) -> str:
        return f"{self.lo:g} <= value <= {self.hi:g}"


def solid_materials(scene) -> List[str]:
    """The materials with E and nu (every model but water) that bodies or emitters use."""
    used = {b.material for b in scene.bodies} | {e.material for e in scene.emitters}
    return [m.name for m in scene.materials if m.model != "water" and m.name in used]


def knobs(scene) -> List[Knob]:
    """Every slider a scene offers (``materials.NAME.E`` / ``.nu`` for each solid material; the
    window shows one material's pair at a time)."""
    size = max(scene.domain.size)
    g = [float(x) for x in scene.gravity]
    out = [Knob("transfer.flip_alpha", 0.0, 1.0, 0.01)]
    out += [Knob(f"gravity[{i}]", min(-20.0, g[i]), max(20.0, g[i]), 0.1) for i in range(scene.dim)]
    out += [Knob("time.cfl", 0.05, 1.0, 0.01),
            Knob("pull.strength", 0.0, 200.0, 1.0),
            Knob("pull.radius", round(0.01 * size, 6), round(0.5 * size, 6), round(0.005 * size, 6))]
    for name in solid_materials(scene):
        m = scene.materials[scene.material_index(name)]
        out += [Knob(f"materials.{name}.E", min(1e2, m.E), max(1e8, m.E), 0.01, log=True),
                Knob(f"materials.{name}.nu", min(0.0, m.nu), max(0.49, m.nu), 0.01)]
    return out


_PATH = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?")


def split_path(path: str):
    """'gravity[1]' -> ['gravity', 1]; 'materials.jelly.E' -> ['materials', 'jelly', 'E']."""
    out = []
    for part in path.split("."):
        m = _PATH.fullmatch(part)
        if not m:
            raise ValueError(f"{path!r} is not a key path")
        out.append(m.group(1))
        if m.group(2) is not None:
            out.append(int(m.group(2)))
    return out


def scene_value(scene, path: str) -> float:
    """The value of a slider's key in ``scene``."""
    parts = split_path(path)
    if parts[0] == "materials":
        return float(getattr(next(m for m in scene.materials if m.name == parts[1]), parts[2]))
    obj = scene
    for p in parts:
        obj = obj[p] if isinstance(p, int) else getattr(obj, p)
    return float(obj)


def with_values(scene, values: dict):
    """``scene`` with key paths set (``{'gravity[1]': 0.0}``), validated by the loader as a
    scene file would be (the dict round trip of ``scene_to_toml`` / ``scene_from_dict``)."""
    from taichi_apic.scene.loader import scene_from_dict, scene_to_toml
    data = tomllib.loads(scene_to_toml(scene))
    for path, v in values.items():
        parts = split_path(path)
        d = data
        for p in parts[:-1]:
            d = d[p]
        d[parts[-1]] = float(v)
    return scene_from_dict(data, scene.source)


class Playground:
    def __init__(self, sim, renderer=None, window=None, pull_strength=30.0, pull_radius=None,
                 out=None, headless=False, events=None, record=None):
        """``sim``: a Simulation (rebuilt with the pull stage if its plan lacks it), or a scene
        to build one for.  ``out``: the run's folder (saved scenes, screenshots, headless
        frames in ``out/gui``).  ``headless``: ``ti.GUI(show_gui=False)``, driven by ``events``
        (a list of event dicts, see ``gui_events.py``).  ``record``: a path to write the live
        session's events to."""
        from taichi_apic.simulation import Simulation
        self.pull_available = True
        self.pull_note = ""
        if not isinstance(sim, Simulation):
            try:
                sim = Simulation(sim, extra_stages=[self.pull_stage()])
            except ValueError:               # a plan without a grid update has nowhere to pull
                sim = Simulation(sim)
                self._no_pull(f"the {sim.solver.kind} solver's plan has no grid update")
        elif "pull" not in sim.plan.stage_names():
            try:
                sim = sim.with_stages([self.pull_stage()])
            except ValueError:
                self._no_pull(f"the {sim.solver.kind} solver's plan has no grid update")
        self.sim = sim
        self.renderer = renderer
        self.window = window
        self.paused = False
        self.running = True
        self.pulling = False
        self.cursor = None                       # world position of the pull target
        self.pull_strength = pull_strength      # acceleration per metre of distance (1/s^2)
        self.pull_radius = pull_radius or 0.1 * max(sim.scene.domain.size)
        # the instrument
        self.out = out
        self.headless = headless
        self.script = {}
        for ev in events or ():
            self.script.setdefault(int(ev["frame"]), []).append(ev)
        self.record_path = record
        self.recorded = []
        self.tick = 0                            # window frames shown
        self.knobs = {k.key: k for k in knobs(sim.scene)}
        self.materials = solid_materials(sim.scene)
        self.material = self.materials[0] if self.materials else None
        self.pending = {}                        # scene key -> value, applied before the next frame
        self.step_request = False
        self.shot_request = None
        self.notice = self.pull_note
        import taichi_apic.render.fields as fields
        self.modes = fields.available(sim)
        self.mode = sim.scene.render.color_by if sim.scene.render.color_by in self.modes else "material"
        self.last_colored = None                 # the last frame's colour field and its bar's range
        self.orbit = None
        if sim.scene.dim == 3:
            from taichi_apic.render.orbit import OrbitCamera
            from taichi_apic.render.raster import _default_camera
            cam = sim.scene.render.camera
            self.orbit = OrbitCamera(cam if cam is not None else _default_camera(sim.scene.domain.size))
        self.camera_dirty = False
        self.widgets = {}
        self._dragging = None                    # live: (button, last window position)
        self._dragged = False                    # live: a drag was recorded this window frame
        self._pull_until = None                  # replay: the tick the scripted pull ends
        self.saved = []                          # paths written by 's' and 'p'
        self.last_row = None                     # the last frame's diagnostics (the HUD's numbers)
        self.dt_preview = None                   # live: the dt an E / nu slider being dragged would give

    def _no_pull(self, why: str):
        self.pull_available = False
        self.pull_note = f"pull: unavailable ({why})"

    # -- the pull stage --------------------------------------------------------
    def pull_stage(self) -> Stage:
        return Stage("pull", "playground: grid velocity within the radius of the cursor accelerates "
                             "toward it (a damped spring)", after="grid_update", call=self._pull)

    def _pull(self, solver, t, dt):
        if self.pulling and self.cursor is not None:
            c = np.zeros(3)
            c[:len(self.cursor)] = self.cursor
            try:
                solver.pull(dt, c, self.pull_strength, self.pull_radius)
            except NotImplementedError as e:
                self._no_pull(str(e))
                self.pulling = False

    # -- event logic -----------------------------------------------------------
    def handle(self, kind: str, key: str = "", pos=None):
        """kind: 'press' | 'release' | 'motion'; key: a key name (``KEYS``), a button name
        (``BUTTONS``) or 'LMB' (the pull); pos: world position."""
        if kind == "press":
            if key == "LMB":
                if not self.pull_available:
                    self.notice = self.pull_note
                    return
                self.pulling = True
                self.cursor = pos
            else:
                self.press(key)
        elif kind == "release" and key == "LMB":
            self.pulling = False
        elif kind == "motion" and self.pulling:
            self.cursor = pos

    def press(self, key: str):
        """A key (``KEYS``) or a button (``BUTTONS``)."""
        key = BUTTON_KEY.get(key, key)
        if key == "space":
            self.paused = not self.paused
        elif key == "n":
            self.step_request = True
        elif key == "r":
            self.reset()
        elif key == "t":
            self.cycle_transfer()
        elif key == "c":
            self.cycle_color()
        elif key == "m":
            self.next_material()
        elif key == "s":
            self.save_scene()
        elif key == "p":
            self.shot_request = self._path(f"screenshot_{self.tick:05d}.png")
        elif key == "v" and self.orbit is not None:
            self.orbit.reset()
            self.camera_dirty = True
        elif key in ("=", "+", "-") and self.orbit is not None:
            self.orbit.zoom(1 if key != "-" else -1)
            self.camera_dirty = True
        elif key in ("left", "right", "up", "down") and self.orbit is not None:
            da = {"left": ORBIT_KEY_STEP, "right": -ORBIT_KEY_STEP}.get(key, 0.0)
            de = {"up": ORBIT_KEY_STEP, "down": -ORBIT_KEY_STEP}.get(key, 0.0)
            self.orbit.rotate(da, de)
            self.camera_dirty = True
        elif key in ("escape", "q"):
            self.running = False

    def reset(self):
        self.apply_pending()
        self.sim.reset()

    def cycle_transfer(self):
        self.apply_pending()
        cycle = [c for c in CYCLE if c != "polypic" or self.sim.scene.transfer.order >= 2]
        scheme = cycle[(cycle.index(self.sim.scene.transfer.scheme) + 1) % len(cycle)]
        self.sim.switch_transfer(scheme)
        return scheme

    def cycle_color(self):
        self.mode = self.modes[(self.modes.index(self.mode) + 1) % len(self.modes)]
        return self.mode

    def next_material(self):
        if self.materials:
            self.material = self.materials[(self.materials.index(self.material) + 1) % len(self.materials)]
            self._sync_widgets()
        return self.material

    # -- sliders -----------------------------------------------------------------
    def value(self, key: str) -> float:
        """A slider's live value (what the next frame uses, pending changes included)."""
        if key == "pull.strength":
            return float(self.pull_strength)
        if key == "pull.radius":
            return float(self.pull_radius)
        if key in self.pending:
            return float(self.pending[key])
        return scene_value(self.sim.scene, key)

    def set_value(self, key: str, value: float):
        """A slider moved: ``pull.*`` at once, scene keys before the next frame (``apply_pending``)."""
        knob = self.knobs.get(key)
        if knob is None:
            raise KeyError(f"no slider {key!r}; allowed: {', '.join(self.knobs)}")
        value = float(value)
        if key == "pull.strength":
            self.pull_strength = value
        elif key == "pull.radius":
            self.pull_radius = value
        else:
            self.pending[key] = value
            if key.startswith("materials."):
                self.material = split_path(key)[1]
        self._sync_widgets()

    def apply_pending(self):
        """Apply the slider changes made since the last frame: a new scene validated by the
        loader, taken by the built solver (``Simulation.update``), or by a new one keeping the
        state where a value changes compiled code (``Simulation.rebuild``).
        A value the loader refuses (a fixed dt made unstable) is dropped with a notice."""
        if not self.pending:
            return
        from taichi_apic.scene.loader import SceneError
        values, self.pending = self.pending, {}
        self.dt_preview = None
        old = self.sim.scene
        try:
            scene = with_values(old, values)
        except SceneError as e:
            self.notice = f"refused: {' '.join(str(e).split())}"
            self._sync_widgets()
            return
        try:
            self.sim.update(scene)          # every slider's number is read at run time (``constants.py``)
        except ValueError:                  # a zero, or the FLIP blend's ends, are compiled in
            self.sim.rebuild(scene)
        self.notice = ", ".join(f"{k} = {v:g}" for k, v in values.items())

    def preview_dt(self, values: dict):
        """The stable dt (s) a scene change would give, from the host's bounds (the velocity CFL
        at the current speed, the new materials' elastic-wave and viscous bounds, max_dt), before any
        rebuild; None when the loader refuses the change."""
        from taichi_apic.scene.loader import SceneError
        from taichi_apic.scene.loader import stable_dt as wave_dt
        try:
            scene = with_values(self.sim.scene, values)
        except SceneError:
            return None
        tm = scene.time
        if tm.dt is not None:
            return float(tm.dt)
        dt = tm.max_dt
        vm = self.sim.solver.max_speed()
        if vm > 0:
            dt = min(dt, tm.cfl * scene.domain.dx / vm)
        w = wave_dt(scene)
        return float(min(dt, w) if w else dt)

    def stable_dt(self) -> float:
        """The dt the next substep would take, from the live scene (seconds)."""
        tm = self.sim.scene.time
        if tm.dt is not None:
            return float(tm.dt)
        return float(self.sim.solver.stable_dt(tm.cfl, tm.wave_cfl, tm.max_dt))

    # -- saving --------------------------------------------------------------------
    def _path(self, name: str) -> str:
        return os.path.join(self.out or ".", name)

    def save_scene(self, path=None) -> str:
        """The live scene, every slider value in it, as a scene file the loader reads back
        (``DIR/scene_saved.toml``); the pull's settings, which are not scene keys, as a comment."""
        from taichi_apic.atomic import write_atomic
        from taichi_apic.scene.loader import scene_to_toml
        self.apply_pending()
        path = path or self._path("scene_saved.toml")
        text = (f"# saved by the taichi-apic playground at frame {self.sim.frame} (t = {self.sim.t:g} s); "
                f"pull.strength = {self.pull_strength:g}, pull.radius = {self.pull_radius:g}\n"
                + scene_to_toml(self.sim.scene))
        write_atomic(path, lambda f: f.write(text.encode()))
        self.saved.append(path)
        self.notice = f"saved {path}"
        return path

    # -- window-coordinate events (the live window and the replay share them) ------------
    def _layout(self):
        """(render width, render height, window width, window height) in pixels."""
        w, h = (int(x) for x in self.sim.scene.render.resolution)
        return w, h, w + PANEL_W, max(h, self._panel_rows() + LEGEND_H)

    def _panel_rows(self) -> int:
        """Pixels the widgets take from the panel's top (the colour bar sits below them)."""
        return sum(ROW_H // 2 if kind == "label" else ROW_H for kind, _ in self._widget_rows())

    def in_view(self, pos) -> Optional[tuple]:
        """Window position (0..1, y up) -> position in the rendered image (0..1, y up), or None
        when it falls on the widget panel or below the image."""
        w, h, W, H = self._layout()
        px, py = pos[0] * W, (1.0 - pos[1]) * H            # pixels from the top left
        if not (0 <= px < w and 0 <= py < h):
            return None
        return px / w, 1.0 - py / h

    def _world(self, view_pos):
        """Image position (0..1, y up) -> world point (2D: the domain; 3D: the plane through
        look_at facing the camera)."""
        sc = self.sim.scene
        w, h = (int(x) for x in sc.render.resolution)
        if sc.dim == 2:
            if self.renderer is not None:
                r = self.renderer.raster
                s, (ox, oy) = r.scale, r.origin
            else:
                size = np.asarray(sc.domain.size, float)
                s = min(w / size[0], h / size[1])
                ox, oy = (w - s * size[0]) / 2, (h - s * size[1]) / 2
            return ((view_pos[0] * w - ox) / s, (view_pos[1] * h - oy) / s)
        return tuple(float(c) for c in self.orbit.pick(view_pos[0], view_pos[1], w / h))

    def drag(self, button: str, start, end, hold: int = 1):
        """A mouse drag from ``start`` to ``end`` (window coordinates): in 3D a left drag orbits
        the camera; otherwise it pulls toward ``end`` for ``hold`` window frames."""
        a, b = self.in_view(start), self.in_view(end)
        if a is None or b is None:
            return
        if self.orbit is not None and button == "left":
            self.orbit.drag(a, b)
            self.camera_dirty = True
            return
        self.handle("press", "LMB", self._world(a))
        self.handle("motion", "", self._world(b))
        self._pull_until = self.tick + max(int(hold), 1)

    def wheel(self, delta: float):
        if self.orbit is not None:
            self.orbit.zoom(delta)
            self.camera_dirty = True

    def apply_event(self, ev: dict):
        """One event of an event file (``gui_events.py``)."""
        self._record({k: v for k, v in ev.items() if k != "frame"})
        t = ev["type"]
        if t == "slider":
            self.set_value(ev["key"], ev["value"])
        elif t == "key":
            self.press(ev["key"])
        elif t == "button":
            self.press(ev["key"])
        elif t == "drag":
            self.drag(ev["button"], ev["from"], ev["to"], ev.get("hold", 1))
        elif t == "wheel":
            self.wheel(ev["delta"])

    def _record(self, ev: dict):
        if self.record_path is not None:
            self.recorded.append(dict({"frame": self.tick}, **ev))

    # -- as an observer of Simulation.run ----------------------------------------
    def before_frame(self, sim):
        from taichi_apic.simulation import Stop
        try:
            alive = self.poll()          # opens the window on the first call
        except RuntimeError as e:
            raise WindowError(str(e)) from None
        return None if alive else Stop("closed")

    def frame(self, sim, row):
        """Keep the frame's diagnostics row for the HUD (energies, angular momentum)."""
        self.last_row = row

    def finish(self, sim, end):
        """Show the last frame (headless: write it) and write the recorded events."""
        try:
            if self.window is not None and self.running and self.renderer is not None:
                self.show()
        except RuntimeError:
            pass
        if self.record_path is not None:
            from taichi_apic.atomic import write_atomic
            text = "[" + ",\n ".join(json.dumps(e) for e in self.recorded) + "]\n"
            write_atomic(self.record_path, lambda f: f.write(text.encode()))

    # -- the window ------------------------------------------------------------
    def _widget_rows(self):
        """(kind, name) of the panel's widgets, top to bottom."""
        rows = [("slider", k) for k in self.knobs if not k.startswith("materials.")]
        if self.material is not None:
            rows += [("slider", "E"), ("slider", "nu")]
        rows.append(("label", "dt ms"))
        rows += [("button", b) for b in BUTTONS]
        return rows

    def _knob_for(self, name: str) -> Knob:
        if name in ("E", "nu"):
            return self.knobs[f"materials.{self.material}.{name}"]
        return self.knobs[name]

    def open(self):
        import taichi as ti
        if self.window is not None:
            return
        w, h, W, H = self._layout()
        self.window = gui = ti.GUI(f"taichi-apic: {self.sim.scene.name}", res=(W, H),
                                   background_color=0x11161e, show_gui=not self.headless)
        for kind, name in self._widget_rows():
            if kind == "slider":
                k = self._knob_for(name)
                lo, hi = k.widget_range()
                self.widgets[name] = ("slider", gui.slider(k.label, lo, hi, k.step), k)
            elif kind == "label":
                self.widgets[name] = ("label", gui.label(name), None)
            else:
                self.widgets[name] = ("button", gui.button(name), None)
        self._sync_widgets()

    def _sync_widgets(self):
        """Widget values from the live values (after a change, a refused value, a new material)."""
        for name, (kind, w, _) in self.widgets.items():
            if kind == "slider":
                k = self._knob_for(name)
                if k.key != _.key:
                    self.widgets[name] = (kind, w, k)
                w.value = k.to_widget(self.value(k.key))
            elif kind == "label":
                w.value = 1e3 * self.stable_dt()
        self._widget_seen = {n: float(w.value) for n, (kind, w, _) in self.widgets.items() if kind == "slider"}

    def _live_events(self):
        """Drain the window's events into the event logic (and the recording)."""
        import taichi as ti
        gui = self.window
        names = {ti.GUI.SPACE: "space", ti.GUI.ESCAPE: "escape", ti.GUI.LEFT: "left",
                 ti.GUI.RIGHT: "right", ti.GUI.UP: "up", ti.GUI.DOWN: "down", ti.GUI.EXIT: "escape"}
        for e in gui.get_events():
            key = str(e.key)
            if e.type == ti.GUI.PRESS and key.startswith("WidgetButton_"):
                name = key[len("WidgetButton_"):]
                self._record({"type": "button", "key": name})
                self.press(name)
            elif e.key == ti.GUI.WHEEL:
                d = float(e.delta[1]) if e.delta else 0.0          # X11: +-120 per notch
                steps = math.copysign(max(1.0, abs(d) / 120.0), d) if d else 0.0
                if steps:
                    self._record({"type": "wheel", "delta": steps})
                    self.wheel(steps)
            elif e.key in (ti.GUI.LMB, ti.GUI.RMB, ti.GUI.MOVE):
                pos = tuple(round(float(c), 4) for c in e.pos)
                if e.key == ti.GUI.MOVE:
                    if self._dragging is not None:
                        self._drag_to(pos)
                elif e.type == ti.GUI.PRESS and self.in_view(pos) is not None:
                    button = "left" if e.key == ti.GUI.LMB else "right"
                    self._dragging = (button, pos)
                    self._dragged = False
                    if not (self.orbit is not None and button == "left"):
                        self._record({"type": "drag", "button": button, "from": list(pos), "to": list(pos)})
                        self._dragged = True
                        self.drag(button, pos, pos)
                elif e.type == ti.GUI.RELEASE:
                    if self._dragging is not None:
                        self._drag_to(pos)
                    self._dragging = None
                    self.handle("release", "LMB")
            elif e.type == ti.GUI.PRESS:
                name = names.get(e.key, key.lower())
                if name in KEYS or name == "+":
                    self._record({"type": "key", "key": name})
                    self.press(name)
        if self._dragging is not None and self.pulling and not self._dragged:
            button, last = self._dragging       # a pull held still: one drag per window frame
            self._record({"type": "drag", "button": button, "from": list(last), "to": list(last)})
            self.drag(button, last, last)
        self._dragged = False
        # sliders: applied once the mouse button is up (the built kernels take them; a value
        # that changes compiled code rebuilds, which compiles);
        # while E or nu is dragged, the dt label previews the new material's stable dt
        held = gui.is_pressed(ti.GUI.LMB)
        if not held:
            self.dt_preview = None
        for name, (kind, w, k) in self.widgets.items():
            if kind == "slider" and abs(float(w.value) - self._widget_seen[name]) > 0.25 * k.step:
                on_step = round(round(float(w.value) / k.step) * k.step, 10)     # float32 widget
                value = float(f"{k.from_widget(on_step):.6g}")
                if held:
                    if k.key.startswith("materials."):
                        self.dt_preview = self.preview_dt({k.key: value})
                    continue
                self._record({"type": "slider", "key": k.key, "value": value})
                self.set_value(k.key, value)

    def _drag_to(self, pos):
        """The mouse moved to ``pos`` with a button held: orbit or pull, and record it."""
        button, last = self._dragging
        if pos != last and self.in_view(pos) is not None:
            self._record({"type": "drag", "button": button, "from": list(last), "to": list(pos)})
            self.drag(button, last, pos)
            self._dragging = (button, pos)
            self._dragged = True

    def _script_events(self):
        if self._pull_until is not None and self.tick >= self._pull_until:
            self.handle("release", "LMB")
            self._pull_until = None
        for ev in self.script.pop(self.tick, []):
            self.apply_event(ev)

    def poll(self) -> bool:
        """Process this window frame's events, show it; while paused, keep showing frames (no
        simulation frames) until resumed or stepped.  False: quit."""
        self.open()
        while True:
            if self.headless:
                self._script_events()
            else:
                self._live_events()
            self.apply_pending()
            if not self.running or not (self.headless or self.window.running):
                return False
            go = not self.paused or self.step_request
            self.step_request = False
            self.show()
            if go:
                return True
            if self.headless and not any(t >= self.tick for t in self.script):
                self.notice = "paused with no events left: the replay ends"
                self.running = False
                return False

    # -- drawing ------------------------------------------------------------------
    def colored(self, parts=None):
        from taichi_apic.render import fields
        parts = parts if parts is not None else self.sim.particles()
        palette = self.renderer.palette if self.renderer is not None else \
            np.array([m.color for m in self.sim.scene.materials], np.float32)
        self.last_colored = fields.color(self.sim, self.mode, palette, parts)
        return self.last_colored

    def frame_image(self) -> np.ndarray:
        """The rendered particles, coloured by the current field, from the current camera."""
        r = self.renderer
        if self.orbit is not None and self.camera_dirty:
            r.raster.set_camera(self.orbit.view())
            self.camera_dirty = False
        parts = self.sim.particles()
        r.raster.at_time(self.sim.t)                   # moving colliders where they are now
        if r.surface_mode:
            self.last_colored = None
            return r.render(parts)
        col = self.colored(parts)
        x = np.asarray(parts["x"], np.float32)
        ok = np.all(np.isfinite(x), axis=1)
        return r.raster.draw(x[ok], col.colors[ok].astype(np.float32), r.radius)

    def compose(self):
        """The window's image (rows top down) and the texts to draw on it: (image, [(text,
        (col, row) from the top left, size, colour)])."""
        w, h, W, H = self._layout()
        bg = np.array([0x11, 0x16, 0x1e], np.float32) / 255
        img = np.empty((H, W, 3), np.float32)
        img[:] = bg
        frame = np.asarray(self.frame_image())
        if frame.dtype.kind in "ui":
            frame = frame.astype(np.float32) / np.iinfo(frame.dtype).max
        img[:h, :w] = frame[:h, :w, :3]
        texts = []
        sim = self.sim
        hud = [f"frame {sim.frame}  t = {sim.t:.3f} s  {sim.plan.transfer_label()}"
               + ("  [paused]" if self.paused else ""),
               f"colour: {self.mode} (c)" + (f"   E, nu of: {self.material} (m)" if self.material else "")]
        row = self.last_row
        if row is not None and row.get("frame") == sim.frame:
            ke, ka = row["kinetic_energy"], row["affine_kinetic_energy"]
            unit = "J/m" if sim.scene.dim == 2 else "J"     # 2D: per metre of depth
            hud.append(f"KE {ke + ka:.4g} {unit} (affine {ka:.3g})  L {row['angular_momentum']:.4g}  "
                       f"dt {1e3 * row['dt']:.3g} ms x {row['substeps']}")
        if self.notice:
            hud.append(self.notice)
        fit = max(int((w - 12) / 7.5), 8)                 # characters that stay inside the image
        for i, line in enumerate(hud):
            texts.append((line if len(line) <= fit else line[:fit - 3] + "...", (8, 6 + 18 * i), 15, 0xFFFFFF))
        if self.pulling and self.cursor is not None:
            self._pull_marker(img, w, h)
        col = self.last_colored
        if col is not None:
            self._colorbar(img, texts, col, w, self._panel_rows())
        if self.headless:
            self.open()
            self._panel(img, texts, w, H)
        return img, texts

    def _pull_marker(self, img, w, h):
        """A ring at the pull target, as wide as the pull radius (2D; 3D: a small ring)."""
        r = self.renderer.raster
        c = np.zeros((1, self.sim.scene.dim))
        c[0, :len(self.cursor)] = self.cursor
        col, row = r.world_to_pixel(c)[0][:2]
        rad = r.scale * self.pull_radius if self.sim.scene.dim == 2 else 8.0
        yy, xx = np.mgrid[0:h, 0:w]
        d = np.sqrt((xx + 0.5 - col) ** 2 + (yy + 0.5 - row) ** 2)
        ring = (np.abs(d - rad) < 1.0) | (d < 2.5)
        img[:h, :w][ring] = np.array([1.0, 0.85, 0.4], np.float32)

    def _colorbar(self, img, texts, col, w, top):
        """The colour bar and its range (or the material legend) in the panel under the widgets."""
        from taichi_apic.render import fields
        x0, bw = w + 10, PANEL_W - 20
        texts.append((col.label, (x0, top + 6), 14, 0xDDDDDD))
        y0 = top + 28
        y1 = y0 + 14
        if col.mode == "material":
            used = sorted(set(np.asarray(self.sim.particles()["material"]).tolist()))
            pal = self.renderer.palette if self.renderer is not None else \
                np.array([m.color for m in self.sim.scene.materials], np.float32)
            for i, k in enumerate(used[:4]):
                x, y = x0 + (i % 2) * (bw // 2), y0 + (i // 2) * 22
                img[y:y + 12, x:x + 12] = pal[k]
                texts.append((self.sim.scene.materials[k].name[:12], (x + 16, y - 3), 14, 0xFFFFFF))
            return
        img[y0:y1, x0:x0 + bw] = fields.bar_colors(bw)[None, :, :]
        if col.lo is None:
            texts.append(("no particle has this field", (x0, y1 + 3), 13, 0xFFFFFF))
            return
        lo, hi = fields.fmt(col.lo), fields.fmt(col.hi)
        texts.append((lo, (x0, y1 + 3), 14, 0xFFFFFF))
        texts.append((hi, (x0 + bw - 7 * len(hi), y1 + 3), 14, 0xFFFFFF))

    def _panel(self, img, texts, w, H):
        """Taichi's widget panel as it draws it on screen (its layout and colours), for the
        headless frames: Taichi draws widgets only into a window it shows."""
        def rgb(c):
            return np.array([(c >> 16) & 255, (c >> 8) & 255, c & 255], np.float32) / 255
        top = 0
        for kind, name in self._widget_rows():
            rh = ROW_H // 2 if kind == "label" else ROW_H
            x = w
            img[top + 1:top + rh - 1, x + 1:x + PANEL_W - 1] = rgb(WIDGET_BG)
            wkind, wid, k = self.widgets[name]
            if kind == "slider":
                val = float(wid.value)
                texts.append((f"{k.label}: {val:.3f}", (x + 2, top + 2), 16, TEXT))
                bar_top = top + rh - 13                          # 10..13 px above the row's bottom
                img[bar_top:bar_top + 3, x + 10:x + PANEL_W - 10] = rgb(BAR)
            elif kind == "label":
                texts.append((f"{name}: {float(wid.value):.3f}", (x + 2, top + 2), 16, TEXT))
            else:
                texts.append((name, (x + 2, top + 2), 32, TEXT))
            top += rh

    def show(self):
        """Draw this window frame; headless, write it to ``DIR/gui/NNNNN.png``."""
        gui = self.window
        if "dt ms" in self.widgets:                     # the stable dt now (after any rebuild)
            dt = self.dt_preview if self.dt_preview is not None else self.stable_dt()
            self.widgets["dt ms"][1].value = 1e3 * dt
        img, texts = self.compose()
        H, W = img.shape[:2]
        gui.set_image(np.ascontiguousarray(np.flipud(img).swapaxes(0, 1)))
        for text, (cx, cy), size, color in texts:
            gui.text(text, (cx / W, 1.0 - cy / H), font_size=size, color=color)
        path = None
        if self.headless and self.out is not None:
            os.makedirs(os.path.join(self.out, "gui"), exist_ok=True)
            path = os.path.join(self.out, "gui", f"{self.tick:05d}.png")
        shot, self.shot_request = self.shot_request, None
        gui.show(path or shot)
        if shot is not None:
            if path is not None:
                import shutil
                shutil.copyfile(path, shot)
            self.saved.append(shot)
            self.notice = f"wrote {shot}"
        self.tick += 1
