"""``taichi-apic compare SCENE --solvers fluid,mpm --transfers pic,flip,flip0.95,apic``

Runs the variants of one scene (every solver x transfer pair asked for) with
the same geometry, frames and render settings, then writes:

* ``DIR/<variant>/frames/*.png`` and ``DIR/<variant>/metrics.csv`` per variant;
* ``DIR/compare.mp4`` (or .gif): the variants side by side, labelled, frame by frame;
* ``DIR/contact_sheet.png``: rows = a few frame numbers, columns = variants;
* ``DIR/summary.csv`` and ``DIR/summary.md``: per variant, wall time per simulated
  second, kinetic energy and angular momentum kept, volume drift, max divergence
  (fluid), and for a dam break the RMS error of the front Z(T) and the column
  height H(tau) against Martin & Moyce (1952).

Transfer names: pic, flip (pure FLIP, alpha = 1), flip<alpha> (e.g. flip0.95), apic, rpic,
polypic (every mode), polypic<modes> (e.g. polypic6), apic_flip, apic_flip<alpha>.
The MPM variant of a fluid scene uses MPM water (the scene's water material,
its bulk modulus) in the same geometry; a fluid variant needs water materials only.
"""
from __future__ import annotations

import csv
import math
import os
import shutil
import time
from dataclasses import replace

import numpy as np

METRIC_COLUMNS = ["frame", "time", "wall_s", "kinetic_energy", "angular_momentum", "mass", "volume",
                  "max_divergence", "front_Z", "height_H"]


from taichi_apic.cli import UsageError as CompareError  # one line on stderr, exit code 2


def add_arguments(p):
    p.add_argument("scene", help="scene file (.toml)")
    p.add_argument("--solvers", help="comma list of mpm, fluid (default: the scene's solver)")
    p.add_argument("--transfers", help="comma list: pic, flip, flip<alpha>, apic, rpic, polypic, polypic<modes>, "
                                       "apic_flip, apic_flip<alpha> (default: the scene's)")
    p.add_argument("--frames", type=int, help="frames per variant (default: the scene's)")
    p.add_argument("--moving", default="with", help="comma list of with, without: run each variant with the "
                                                     "scene's moving colliders, and/or with them left out (a gate "
                                                     "that releases a dam break against an instant release)")
    p.add_argument("--grid", type=int, help="grid cells along the longest side")
    p.add_argument("--res", help="panel resolution WIDTHxHEIGHT (default: the scene's, at most 480 wide)")
    p.add_argument("--out", help="output folder (default: out/compare_<scene name>)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--video", default="mp4", help="mp4 | gif | none")
    p.add_argument("--sheet-frames", type=int, default=4, help="frames shown in the contact sheet")
    p.add_argument("--precision", default=None)
    p.add_argument("--arch", default=None)
    p.add_argument("--threads", type=int)
    p.add_argument("--quiet", action="store_true")


def parse_transfer(token: str, source: str):
    """(scheme, value, label) of one ``--transfers`` name (``effects.parse_transfer``): value is
    the FLIP fraction (flip, apic_flip) or PolyPIC's modes (None: the scene's or every mode)."""
    from taichi_apic.effects import parse_transfer as parse, transfer_label
    try:
        scheme, alpha = parse(token)
    except ValueError as e:
        raise CompareError(f"{source}: --transfers: {e}") from None
    return scheme, alpha, transfer_label(token)


def _revalidate(scene):
    from taichi_apic.scene.loader import scene_from_dict, scene_to_toml, tomllib
    return scene_from_dict(tomllib.loads(scene_to_toml(scene)), source=scene.source)


def variant_scene(scene, solver, scheme, alpha, frames=None, grid=None):
    sc = scene
    if solver != sc.solver:
        sc = replace(sc, solver=solver)
    from taichi_apic.effects import scheme_settings
    tr = replace(sc.transfer, **scheme_settings(scheme, alpha))
    if solver == "mpm" and tr.order < 2:
        tr = replace(tr, order=2)
    sc = replace(sc, transfer=tr)
    if frames:
        sc = replace(sc, time=replace(sc.time, frames=frames))
    if grid:
        sc = replace(sc, domain=replace(sc.domain, resolution=grid))
    return _revalidate(sc)


def variants(scene, solvers, transfers, moving=("with",)):
    """(name, label, solver, scheme, alpha, with moving colliders) of every variant asked for."""
    out = []
    for solver in solvers:
        for scheme, alpha, label in transfers:
            for mv in moving:
                name = f"{solver}_{scheme}" + (f"{alpha:g}" if alpha is not None else "")
                where = solver.upper() if solver == "mpm" else "fluid"
                if len(moving) > 1 or mv == "without":
                    name += "_" + mv + "_moving"
                    where += ", " + ("with" if mv == "with" else "without") + " moving colliders"
                out.append((name, f"{label} ({where})", solver, scheme, alpha, mv == "with"))
    return out


def without_moving(scene):
    """``scene`` with its moving colliders left out (e.g. a dam released at once, not by its gate)."""
    return replace(scene, colliders=tuple(c for c in scene.colliders if not c.moving))


def volume_of(sim) -> float:
    """Material volume: sum of V0 J (MPM water) or V0 det F (solids), V0 = m / rho of the
    particle's material; fluid: fluid cells x dx^dim."""
    s = sim.solver
    if sim.scene.solver == "fluid":
        from taichi_apic.solvers.pressure import FLUID
        return float(np.count_nonzero(s.cell_type.to_numpy() == FLUID)) * s.dx ** s.dim
    st = s.state
    n = st.count()
    if not (st.has("F") or st.has("J")):
        return float("nan")
    mat = st.material.to_numpy()[:n]
    rho = np.array([m.density for m in sim.plan.materials], float)
    vol0 = st.m.to_numpy()[:n].astype(float) / rho[mat]
    if st.has("F"):
        J = np.linalg.det(st.F.to_numpy()[:n].astype(float))
        if st.has("J"):
            water = np.array([m.model == "water" for m in sim.plan.materials])[mat]
            J = np.where(water, st.J.to_numpy()[:n], J)
    else:
        J = st.J.to_numpy()[:n]
    return float(np.sum(vol0 * J))


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont
    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    size = max(12, img.shape[1] // 28)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:
        font = ImageFont.load_default()
    d.rectangle([0, 0, img.shape[1], size + 8], fill=(0, 0, 0))
    d.text((6, 3), text, fill=(235, 235, 235), font=font)
    return np.asarray(im)


def run(args) -> int:
    from taichi_apic.scene.loader import apply_overrides, load_scene
    scene = load_scene(args.scene)
    solvers = [s.strip() for s in (args.solvers or scene.solver).split(",") if s.strip()]
    for s in solvers:
        if s not in ("mpm", "fluid"):
            raise CompareError(f"{scene.source}: --solvers: {s!r} is not a solver; allowed: mpm, fluid")
    transfers = [parse_transfer(t, scene.source) for t in (args.transfers or scene.transfer.scheme).split(",")
                 if t.strip()]
    if args.precision or args.arch:
        scene = apply_overrides(scene, precision=args.precision, arch=args.arch)
    panel = args.res
    if panel:
        scene = apply_overrides(scene, res=panel)
    else:
        w, h = scene.render.resolution
        if w > 480:
            scene = replace(scene, render=replace(scene.render, resolution=(480, max(16, round(h * 480 / w)))))
    moving = [m.strip() for m in (args.moving or "with").split(",") if m.strip()]
    for m in moving:
        if m not in ("with", "without"):
            raise CompareError(f"{scene.source}: --moving: {m!r} is not with or without; allowed: with, without")
    if "without" in moving and not any(c.moving for c in scene.colliders):
        raise CompareError(f"{scene.source}: --moving: the scene has no moving collider to leave out; "
                           "allowed: --moving with (the default) for this scene")
    vs = variants(scene, solvers, transfers, tuple(dict.fromkeys(moving)))
    v_scenes = [(name, label, variant_scene(scene if mv else without_moving(scene), solver, scheme, alpha,
                                            args.frames, args.grid))
                for name, label, solver, scheme, alpha, mv in vs]

    out = args.out or os.path.join("out", f"compare_{scene.name}")
    if os.path.isdir(out) and os.listdir(out):
        if not args.overwrite:
            raise CompareError(f"--out: {out} already holds files; allowed: a new or empty folder, or pass --overwrite")
        for name, _, _ in v_scenes:
            shutil.rmtree(os.path.join(out, name), ignore_errors=True)
    os.makedirs(out, exist_ok=True)

    from taichi_apic import runtime
    runtime.init(scene.output.arch, scene.output.precision, threads=args.threads)
    results = []
    for name, label, vsc in v_scenes:
        if not args.quiet:
            print(f"== {label}: {vsc.solver}, {vsc.transfer.scheme}"
                  + (f" alpha={vsc.transfer.flip_alpha:g}" if vsc.transfer.scheme in ("flip", "apic_flip") else "")
                  + (f" modes={vsc.transfer.modes}" if vsc.transfer.scheme == "polypic" and vsc.transfer.modes else ""),
                  flush=True)
        results.append(run_variant(name, label, vsc, os.path.join(out, name), args.quiet))

    frames = min(r["frames"] for r in results)
    write_summary(out, results)
    write_sheet(out, results, frames, args.sheet_frames)
    if args.video != "none":
        write_video(out, results, frames, v_scenes[0][2].time.fps, args.video)
    if not args.quiet:
        print(open(os.path.join(out, "summary.md")).read())
        print(f"wrote {out}/contact_sheet.png, summary.md, summary.csv"
              + (f", compare.{args.video}" if args.video != "none" else ""))
    return 0


class Reuse:
    """What one variant built, kept for the next: its Simulation, frame renderer and guard scan.

    A scene that differs from the last one's only in numbers ``Simulation.update`` takes (the
    materials' numbers but density, gravity, the time section, a FLIP fraction, the projection's
    tolerance) runs on the same Simulation, reset to its seeded state: no kernel is compiled or
    loaded again, as a variant on a fresh program still loads its kernels from the cache and
    turns their source into IR.  Any other scene is built anew, after ``new_program()`` (a
    fresh Taichi program: its fields get the ids a new process gives them, so its kernels load
    from the cache).  ``builds`` counts the Simulations built."""

    def __init__(self, new_program=None, program_is_fresh=False):
        self.new_program = new_program
        self.fresh = program_is_fresh       # the first build needs no new program
        self.builds = 0
        self.drop()

    def drop(self):
        """Build the next variant anew (after a failure: nothing of this run is trusted)."""
        self.sim = self.renderer = self.scan = None

    def simulation(self, scene):
        from taichi_apic.simulation import Simulation
        if self.sim is not None:
            try:
                self.sim.update(scene)
            except ValueError:
                self.drop()
            else:
                self.sim.reset()
                return self.sim
        if self.new_program is not None and not self.fresh:
            self.new_program()
        self.fresh = False
        self.sim = Simulation(scene)
        self.builds += 1
        return self.sim

    def frame_renderer(self, scene, capacity):
        from taichi_apic.outputs import FrameRenderer
        if self.renderer is None:
            self.renderer = FrameRenderer(scene, capacity)
        return self.renderer

    def guard(self, sim):
        from taichi_apic.guard import Guard
        g = Guard(sim, scan=self.scan)
        self.scan = g.scan
        return g


def run_variant(name, label, scene, out, quiet, images=True, guard=False, diagnostics_csv=None, reuse=None):
    """Run one variant with a recording observer; returns its rows, timings and status.

    ``images``: write ``out/frames/*.png`` (compare needs them).  ``guard``: put the run guard
    (``guard.Guard``) before the recorder, so a blow-up stops the run there and ``status`` is
    the guard's one-line diagnosis (``failure`` too).  ``diagnostics_csv``: a path that gets
    every frame's diagnostics row (``outputs.DiagnosticsCSV``).  ``cpu`` in the result: the
    process CPU seconds of the steps, measured as ``wall`` is (compile time taken out).
    ``reuse``: a ``Reuse`` carrying the last variant's Simulation over (dropped after a run that
    did not end ok); without one, everything is built for this variant alone."""
    from taichi_apic.render.writer import write_png_atomic
    from taichi_apic.outputs import Notices
    from taichi_apic.validation import DamBreak
    os.makedirs(os.path.join(out, "frames") if images else out, exist_ok=True)
    reuse = reuse if reuse is not None else Reuse()
    sim = reuse.simulation(scene)
    renderer = reuse.frame_renderer(scene, sim.capacity) if images else None
    dam = DamBreak.of(scene)
    rows = []
    wall = 0.0
    cpu = 0.0

    import sys

    import taichi as ti
    from taichi_apic.simulation import Stop

    tty = sys.stdout.isatty() and not quiet
    frame_walls = []
    frame_cpus = []
    diag = None
    if diagnostics_csv is not None:
        from taichi_apic.outputs import DiagnosticsCSV
        diag = DiagnosticsCSV(diagnostics_csv)

    class Recorder:
        """Observer: metrics, frame image and timing of every frame; stops at non-finite values."""

        def before_frame(self, sim):
            self.t0 = time.perf_counter()
            self.c0 = time.process_time()

        def computed(self, sim):
            nonlocal wall, cpu
            ti.sync()
            frame_walls.append(time.perf_counter() - self.t0)
            frame_cpus.append(time.process_time() - self.c0)
            wall += frame_walls[-1]
            cpu += frame_cpus[-1]

        def frame(self, sim, d):
            parts = sim.particles()
            x = parts["x"]
            rows.append({"frame": sim.frame, "time": sim.t, "wall_s": wall, "kinetic_energy": d["kinetic_energy"],
                         "angular_momentum": d["angular_momentum"], "mass": d["mass"], "volume": volume_of(sim),
                         "max_divergence": d["max_divergence"] if d["max_divergence"] != "" else float("nan"),
                         "front_Z": dam.front(x) if dam else float("nan"),
                         "height_H": dam.column_height(x) if dam else float("nan")})
            if diag is not None:
                diag.write(d)
            if images:
                write_png_atomic(os.path.join(out, "frames", f"{sim.frame:05d}.png"), renderer.render(parts, t=sim.t))
            if d["nonfinite"]:
                return Stop(f"non-finite values at frame {sim.frame}")
            if tty and sim.frame > 0:
                print(f"   frame {sim.frame}/{scene.time.frames}  wall {wall:.1f} s", end="\r", flush=True)
            return None

    observers = [Notices(), Recorder()]
    if guard:
        observers.insert(1, reuse.guard(sim))
    try:
        end = sim.run(observers)
    except BaseException:
        reuse.drop()
        raise
    finally:
        if diag is not None:
            diag.close()
    status = "ok" if end.stop is None else end.stop.reason
    if end.stop is not None:
        reuse.drop()
    failure = None
    if end.stop is not None and end.stop.reason == "guard":
        failure = status = end.stop.failure.message(scene.source)
    if tty:
        print()
    # the first frame includes compiling the kernels: time it apart
    steady = frame_walls[1:] or frame_walls
    compile_s = max(0.0, frame_walls[0] - float(np.median(steady))) if frame_walls else 0.0
    steady_cpu = frame_cpus[1:] or frame_cpus
    compile_cpu = max(0.0, frame_cpus[0] - float(np.median(steady_cpu))) if frame_cpus else 0.0
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})
    return {"name": name, "label": label, "scene": scene, "rows": rows, "frames": rows[-1]["frame"] if rows else 0,
            "wall": wall - compile_s, "compile": compile_s, "status": status, "dam": dam, "n": sim.n_particles,
            "cpu": cpu - compile_cpu, "failure": failure}


def summarize(r):
    from taichi_apic.validation import martin_moyce_front, martin_moyce_height, rms_against
    rows = r["rows"]
    t = np.array([q["time"] for q in rows])
    first, last = rows[0], rows[-1]

    def ratio(key):
        a, b = first[key], last[key]
        return b / a if a not in (0.0,) and math.isfinite(a) and abs(a) > 1e-300 else float("nan")
    vols = np.array([q["volume"] for q in rows])
    s = {"variant": r["label"], "particles": r["n"], "frames": r["frames"],
         "wall_per_sim_s": r["wall"] / max(t[-1], 1e-12), "compile_s": r["compile"],
         "KE_end_over_max": last["kinetic_energy"] / max(max(q["kinetic_energy"] for q in rows), 1e-300),
         "L_end_over_start": ratio("angular_momentum"),
         "volume_drift_pct": 100.0 * (vols[-1] / vols[0] - 1.0) if vols[0] else float("nan"),
         "mass_drift": last["mass"] / first["mass"] - 1.0,
         "max_divergence": max((q["max_divergence"] for q in rows if math.isfinite(q["max_divergence"])),
                               default=float("nan")),
         "front_rms": float("nan"), "front_points": 0, "height_rms": float("nan"), "height_points": 0,
         "status": r["status"]}
    dam = r["dam"]
    if dam is not None:
        s["front_rms"], s["front_points"] = rms_against(martin_moyce_front(), dam.T(t),
                                                        [q["front_Z"] for q in rows])
        s["height_rms"], s["height_points"] = rms_against(martin_moyce_height(), dam.tau(t),
                                                          [q["height_H"] for q in rows])
    return s


def _fmt(v, spec):
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    return format(v, spec)


def write_summary(out, results):
    sums = [summarize(r) for r in results]
    keys = list(sums[0].keys())
    with open(os.path.join(out, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for s in sums:
            w.writerow(s)
    dam = results[0]["dam"] is not None
    head = ["variant", "particles", "wall s / sim s", "compile s", "KE end / max", "L end / start", "volume drift",
            "max div (1/s)"]
    if dam:
        head += ["front Z RMS (pts)", "height H RMS (pts)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in sums:
        cells = [s["variant"], str(s["particles"]), _fmt(s["wall_per_sim_s"], ".2f"), _fmt(s["compile_s"], ".1f"),
                 _fmt(s["KE_end_over_max"], ".3f"), _fmt(s["L_end_over_start"], ".4f"),
                 _fmt(s["volume_drift_pct"], "+.2f") + "%" if math.isfinite(s["volume_drift_pct"]) else "–",
                 _fmt(s["max_divergence"], ".2e")]
        if dam:
            cells += [f"{_fmt(s['front_rms'], '.3f')} ({s['front_points']})",
                      f"{_fmt(s['height_rms'], '.3f')} ({s['height_points']})"]
        if s["status"] != "ok":
            cells[0] += f" [{s['status']}]"
        lines.append("| " + " | ".join(cells) + " |")
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return sums


def _frame_image(out, r, k):
    import imageio.v2 as iio
    k = min(k, r["frames"])
    img = iio.imread(os.path.join(out, r["name"], "frames", f"{k:05d}.png"))[..., :3]
    t = r["rows"][k]["time"]
    return _label(img, f"{r['label']}  frame {k}  t = {t:.2f} s")


def write_sheet(out, results, frames, n_rows):
    from taichi_apic.render.writer import write_png_atomic
    picks = sorted(set(int(round(v)) for v in np.linspace(0, frames, max(2, n_rows))))
    rows = [np.concatenate([_frame_image(out, r, k) for r in results], axis=1) for k in picks]
    write_png_atomic(os.path.join(out, "contact_sheet.png"), np.concatenate(rows, axis=0))


def write_video(out, results, frames, fps, fmt):
    import imageio.v2 as iio
    path = os.path.join(out, f"compare.{fmt}")
    tmp = os.path.join(out, f".compare.tmp.{fmt}")
    if fmt == "mp4":
        w = iio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7, pixelformat="yuv420p",
                           macro_block_size=1)
    else:
        w = iio.get_writer(tmp, format="GIF", duration=1.0 / fps, loop=0)
    for k in range(frames + 1):
        img = np.concatenate([_frame_image(out, r, k) for r in results], axis=1)
        if fmt == "mp4":
            h, wd = img.shape[:2]
            img = np.pad(img, ((0, h % 2), (0, wd % 2), (0, 0)))
        w.append_data(img)
    w.close()
    os.replace(tmp, path)
