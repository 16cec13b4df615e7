"""Command line: ``taichi-apic run | check`` (also ``python -m taichi_apic``).

Exit codes: 0 success, 2 bad input (scene file, flags, output folder, checkpoint, or a
scene that does not fit the memory available: ``memory.py`` estimates the particles and
the grid from the scene before anything is seeded or allocated, ``check`` prints the
estimate, ``--max-memory SIZE`` sets the limit), 3 the run guard stopped a blow-up
(non-finite values, particles outside the domain, an energy jump: frames and diagnostics
written so far are kept, the last good state is saved as a checkpoint), 4 an output file
could not be written (a full disk, a folder made read-only: one line names the file and
the cause; the frames and CSV rows written before are complete, the newest complete
checkpoint is kept and ``taichi-apic run --resume DIR`` continues once the cause is
fixed), 130 interrupted (Ctrl-C or SIGTERM: the state of the last complete frame is
saved; ``taichi-apic run --resume DIR`` continues).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import threading
import time

EXIT_BAD_INPUT = 2
EXIT_BLOWUP = 3
EXIT_OUTPUT = 4


EXTRA_COMMANDS = [
    ("compare", "taichi_apic.compare", "run variants of one scene side by side (solvers, transfers)"),
    ("study", "taichi_apic.study", "sweeps: accuracy against cost, stability of hard cases"),
    ("schema", "taichi_apic.scene.keys", "print the scene-file reference (--markdown) or its JSON Schema (--json)"),
    ("sweep", "taichi_apic.scene_sweep", "accuracy against cost of any scene: the product of --set KEY=V1,V2,... values"),
    ("surface", "taichi_apic.surface", "surface meshes (2D: contour lines) from a run's exported particles"),
]


class UsageError(Exception):
    """A bad command-line value or output folder; printed as one line, exit code 2."""


def _res(text):
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--res: {text!r} is not WIDTHxHEIGHT (e.g. 640x480)")


def _size(text):
    from taichi_apic.memory import parse_size
    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--max-memory: {e}")


_MAX_MEMORY_HELP = ("memory the run may take, e.g. 8G or 500M (default: what the machine has "
                    "available, MemAvailable and ulimit -v); a scene estimated above it is refused")


_SET_HELP = ("set one scene key, as the file would (repeatable): e.g. --set materials.jelly.E=5e4, "
             "--set gravity=[0,-5], --set bodies[0].ppc=9, --set time.cfl=0.3, --set transfer=flip0.95")


def build_parser(argv=None) -> argparse.ArgumentParser:
    """The parser; given the command line, only the command it names imports its module
    (``study`` pulls in every study, which a plain ``run`` should not wait for)."""
    p = argparse.ArgumentParser(prog="taichi-apic",
                                description="Hybrid particle/grid simulation: PIC, FLIP, RPIC, APIC on MPM and MAC-fluid solvers.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene headless: frames, video, diagnostics")
    r.add_argument("scene", nargs="?", help="scene file (.toml); left out with --resume")
    r.add_argument("--frames", type=int, help="number of frames to simulate (overrides time.frames)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help=_SET_HELP)
    r.add_argument("--out", help="output folder (default: out/<scene name>)")
    r.add_argument("--overwrite", action="store_true", help="allow writing into an existing, non-empty output folder")
    r.add_argument("--transfer", help="pic | flip | apic | rpic | polypic | apic_flip, or a transfer name "
                                     "such as flip0.95, apic_flip0.9, polypic6")
    r.add_argument("--flip-alpha", type=float, help="FLIP fraction in [0, 1] (with --transfer flip or apic_flip)")
    r.add_argument("--modes", type=int, help="PolyPIC scalar modes per component (with --transfer polypic)")
    r.add_argument("--position-beta", type=float,
                   help="ASFLIP position correction in [0, 1] (with --transfer apic_flip, MPM)")
    r.add_argument("--arch", help="cpu | gpu | cuda | vulkan | metal")
    r.add_argument("--precision", help="f32 | f64")
    r.add_argument("--res", type=_res, help="render resolution WIDTHxHEIGHT")
    r.add_argument("--grid", type=int, help="grid cells along the longest side (overrides domain.resolution)")
    r.add_argument("--order", type=int, help="B-spline order: 2 quadratic, 3 cubic (1 linear: fluid only)")
    r.add_argument("--video", help="mp4 | gif | none")
    r.add_argument("--export", help="particle files per frame: ply | vtu (with a ParaView time index), "
                                   "usd (one time-sampled file), none")
    r.add_argument("--render-mode", help="particles | surface: draw the particles, or the surface reconstructed "
                                        "from them (overrides render.mode)")
    r.add_argument("--threads", type=int, help="CPU threads (default: all)")
    r.add_argument("--gui", action="store_true", help="show the run live in a window (needs a display)")
    r.add_argument("--headless", action="store_true",
                   help="with --gui: no display; the window's frames, widgets included, go to DIR/gui/NNNNN.png")
    r.add_argument("--events", metavar="FILE", help="with --gui: replay this JSON event list (see the README's Playground)")
    r.add_argument("--record-events", metavar="FILE", help="with --gui: write the session's events to FILE (JSON)")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.add_argument("--resume", metavar="DIR",
                   help="continue an interrupted run in DIR from its newest checkpoint (same frames "
                        "and diagnostics as an uninterrupted run); --frames N may extend it")
    r.add_argument("--checkpoint-every", type=int, default=10, metavar="N",
                   help="write DIR/checkpoints/frame_NNNNN.npz every N frames (default 10; also at the "
                        "start, the end, on Ctrl-C and on a guard stop; 0: only those)")
    r.add_argument("--keep-checkpoints", type=int, default=2, metavar="K",
                   help="keep the newest K checkpoints (default 2)")
    r.add_argument("--max-memory", type=_size, metavar="SIZE", help=_MAX_MEMORY_HELP)

    # further commands live in their own modules: each has add_arguments(parser) and run(args) -> int
    wanted = None
    if argv is not None:
        words = [a for a in argv if not a.startswith("-")]
        wanted = words[0] if words and not ({"-h", "--help"} & set(argv[:1])) else None
    for name, module, text in EXTRA_COMMANDS:
        if wanted is not None and wanted != name:
            sub.add_parser(name, help=text)     # listed in --help; its options load when named
            continue
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue
        sp = sub.add_parser(name, help=text)
        mod.add_arguments(sp)
        sp.set_defaults(handler=mod.run)

    c = sub.add_parser("check", help="validate a scene and print the pipeline it would run")
    c.add_argument("scene")
    c.add_argument("--set", action="append", metavar="KEY=VALUE", help=_SET_HELP)
    for flag in ("--transfer", "--precision", "--arch"):
        c.add_argument(flag)
    c.add_argument("--flip-alpha", type=float)
    c.add_argument("--modes", type=int)
    c.add_argument("--position-beta", type=float)
    c.add_argument("--grid", type=int)
    c.add_argument("--order", type=int)
    c.add_argument("--res", type=_res)
    c.add_argument("--max-memory", type=_size, metavar="SIZE", help=_MAX_MEMORY_HELP)
    return p


def _load(args):
    from taichi_apic.scene.loader import SceneError, apply_overrides, load_scene, scene_from_dict, tomllib
    scene = load_scene(args.scene)         # the file's own faults are named as the file's
    if getattr(args, "set", None):
        from taichi_apic.scene_sweep import set_values
        with open(args.scene, "rb") as f:
            data = tomllib.load(f)
        set_values(data, args.set)
        try:
            scene = scene_from_dict(data, source=args.scene)
        except SceneError as e:
            raise UsageError(f"--set {' --set '.join(args.set)}: {e}") from None
    kw = {}
    for name in ("frames", "transfer", "flip_alpha", "res", "precision", "arch", "video", "export",
                 "grid", "order", "modes", "position_beta"):
        val = getattr(args, name, None)
        if val is not None:
            kw[name] = val
    if kw:
        scene = apply_overrides(scene, **kw)
    if getattr(args, "render_mode", None) is not None:
        from dataclasses import replace

        from taichi_apic.scene import keys as K
        from taichi_apic.scene.loader import _Checker
        mode = _Checker(scene.source).value("--render-mode", K.RENDER["mode"], args.render_mode)
        scene = replace(scene, render=replace(scene.render, mode=mode))
    return scene


# seed for ``check`` (to print the exact particle count) only when the seeding is this small
_CHECK_SEED_BYTES = 256 * 1024 ** 2


def _memory_check(scene, args, cpu=None):
    """The memory estimate and the limit; MemoryRefused (one line) if the run cannot fit."""
    from taichi_apic import memory
    est = memory.estimate(scene, cpu=cpu)
    limit = memory.available(getattr(args, "max_memory", None))
    memory.check(scene, est, limit)
    return est, limit


def cmd_check(args) -> int:
    from taichi_apic import effects
    scene = _load(args)
    plan = effects.plan(scene)
    est, limit = _memory_check(scene, args)
    seeded = None
    if est.setup_peak - est.runtime <= min(_CHECK_SEED_BYTES, (limit.bytes if limit else _CHECK_SEED_BYTES) / 4):
        from taichi_apic.seeding import seed_scene
        seeded = seed_scene(scene)
    d = scene.domain
    print(f"{scene.source}: ok — {scene.name}: {scene.description}".rstrip(": "))
    print(f"domain   {' x '.join(f'{s:g}' for s in d.size)} m, {' x '.join(map(str, d.cells))} cells "
          f"(dx = {d.dx:.4g} m), {d.boundary} walls")
    count = f"{len(seeded.x)} particles" if seeded is not None else \
        f"about {est.particles:.4g} particles, estimated from the shapes (not seeded)"
    print(f"bodies   {len(scene.bodies)} ({count}); materials: "
          + ", ".join(f"{m.name} ({m.model})" for m in scene.materials))
    if scene.emitters or scene.sinks:
        n0 = len(seeded.x) if seeded is not None else int(round(est.particles))
        cap = effects.particle_capacity(scene, n0)
        rule = "max_particles" if scene.max_particles is not None else \
            "1.25 x ppc x interior cells" if scene.emitters else "nothing is emitted"
        print(f"sources  {len(scene.emitters)} emitter(s), {len(scene.sinks)} sink(s); capacity {cap} particles ({rule})")
    print(plan.describe())
    print(f"frames   {scene.time.frames} at {scene.time.fps:g} fps ({scene.time.frames / scene.time.fps:g} s)")
    print(f"memory   {est.describe()}"
          + (f"; {limit.describe()} available" if limit is not None else "")
          + ("; device fields not counted (arch " + scene.output.arch + ")" if est.device_only else ""))
    return 0


def _check_writable(out: str, flag: str, make: str = None):
    """Create ``make`` (a folder) if given and write-test ``out``: a one-line UsageError if not."""
    try:
        if make:
            os.makedirs(make, exist_ok=True)
        probe = os.path.join(out, ".write_test")
        with open(probe, "w") as f:
            f.write("")
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"{flag}: cannot write to {out} ({e.strerror}); allowed: a writable folder")


def _prepare_out(scene, args) -> str:
    out = args.out or os.path.join("out", scene.name)
    try:
        if os.path.exists(out) and not os.path.isdir(out):
            raise UsageError(f"--out: {out} exists and is not a folder; allowed: a new or empty folder")
        if os.path.isdir(out) and os.listdir(out) and not args.overwrite:
            raise UsageError(f"--out: {out} already holds files; allowed: a new or empty folder, "
                             f"or pass --overwrite")
        _check_writable(out, "--out", make=os.path.join(out, "frames"))
        if args.overwrite:
            # checkpoints too: a later --resume must never pick up an older run's state
            for sub in ("frames", "particles", "checkpoints"):
                d = os.path.join(out, sub)
                if os.path.isdir(d):
                    for f in os.listdir(d):
                        p = os.path.join(d, f)
                        if os.path.isdir(p) and not os.path.islink(p):
                            raise UsageError(f"--overwrite: {p} is a folder, not a file of an earlier run; "
                                             f"allowed: an output folder of taichi-apic run (move {p} away)")
                        os.remove(p)
            for name in ("failure.json", "run.json", "particles.usdc"):
                if os.path.exists(os.path.join(out, name)):
                    os.remove(os.path.join(out, name))
            sdir = os.path.join(out, "surface")     # surface/<material>/NNNNN.ply|obj
            if os.path.isdir(sdir):
                for m in os.listdir(sdir):
                    d = os.path.join(sdir, m)
                    for f in (os.listdir(d) if os.path.isdir(d) and not os.path.islink(d) else ()):
                        if f.endswith((".ply", ".obj")) or (f.startswith(".") and ".tmp" in f):
                            os.remove(os.path.join(d, f))
    except OSError as e:
        raise UsageError(f"--out: cannot write to {out} ({e.strerror or e}: {e.filename or out}); "
                         f"allowed: a writable folder")
    return out


# options that would change the run; a resumed run takes them from its checkpoint
_RESUME_FIXED = ("scene", "set", "out", "transfer", "flip_alpha", "modes", "position_beta", "arch", "precision", "res", "grid", "order",
                 "video", "export", "render_mode")


def _clock(seconds: float) -> str:
    """m:ss, or h:mm:ss past an hour."""
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _compile_key(scene, threads) -> str:
    """What decides the compiled kernels of a run: the scene (its run-time numbers aside, see
    ``constants.compiled_scene``), arch, precision, threads, Taichi's version and this package's source files."""
    import hashlib

    import taichi as ti

    from taichi_apic.constants import compiled_scene
    from taichi_apic.scene.loader import scene_to_toml
    h = hashlib.sha1()
    h.update(scene_to_toml(compiled_scene(scene)).encode())
    h.update(repr((scene.output.arch, scene.output.precision, threads, ti.__version__)).encode())
    pkg = os.path.dirname(os.path.abspath(__file__))
    for root, _, files in sorted(os.walk(pkg)):
        for f in sorted(files):
            if f.endswith(".py"):
                st = os.stat(os.path.join(root, f))
                h.update(f"{root}/{f}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


class _Progress:
    """The run's console observer: one progress line per frame (eta from the frames after the
    first, which compiles) and, once the first frame ran, the record that this
    configuration's kernels are in Taichi's cache."""

    def __init__(self, scene, key, quiet, tty):
        self.scene, self.key, self.quiet, self.tty = scene, key, quiet, tty
        self.frame0 = None
        self.t_first = None
        self.lines = 0

    def start(self, sim):
        self.frame0 = sim.frame
        self.t_first = time.perf_counter()

    def frame(self, sim, row):
        from taichi_apic import runtime
        if sim.frame == self.frame0:
            return None                 # the first row: no frame computed yet
        if sim.frame == self.frame0 + 1:
            runtime.record_cached(self.key)      # the kernels of every stage are compiled by now
            self.t_first = time.perf_counter()
        if self.quiet:
            return None
        frames = self.scene.time.frames
        left = frames - sim.frame
        done = sim.frame - self.frame0 - 1           # frames since the first (which compiles)
        eta = _clock((time.perf_counter() - self.t_first) / done * left) if done > 0 else "--:--"
        line = (f"frame {sim.frame:4d}/{frames}  t = {sim.t:7.3f} s  dt = {sim.last_dt:.2e} s "
                f"({sim.last_substeps} substeps)  max|v| = {row['max_speed']:.3g} m/s  wall {row['wall_s']:6.1f} s"
                f"  eta {eta}")
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", flush=True)
        self.lines += 1
        return None


def _sigterm_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def _check_run_options(args):
    if args.checkpoint_every is not None and args.checkpoint_every < 0:
        raise UsageError(f"--checkpoint-every: {args.checkpoint_every} is negative; allowed: an integer >= 0 "
                         f"(0: checkpoints only at the start, the end and on a stop)")
    if args.keep_checkpoints is not None and args.keep_checkpoints < 1:
        raise UsageError(f"--keep-checkpoints: {args.keep_checkpoints} is below 1; allowed: an integer >= 1")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads: {args.threads} is below 1; allowed: an integer >= 1")
    for flag, name in (("--headless", "headless"), ("--events", "events"), ("--record-events", "record_events")):
        if getattr(args, name, None) and not getattr(args, "gui", False):
            raise UsageError(f"{flag}: needs --gui; allowed: taichi-apic run SCENE --gui {flag}"
                             + (" FILE" if name != "headless" else ""))
    if getattr(args, "gui", False) and not getattr(args, "headless", False) and sys.platform.startswith("linux") \
            and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("--gui: no display (neither DISPLAY nor WAYLAND_DISPLAY is set); allowed: a desktop "
                         "session, or leave --gui out (the frames go to DIR/frames)")


def latest_checkpoint(folder: str, flag: str, allowed: str, missing: str):
    """(path, checkpoint) of the newest checkpoint in the run folder ``folder``, or a one-line
    UsageError that starts ``flag:``: ``folder`` is not a folder (``allowed``: what would be), it
    holds no checkpoint (``missing`` goes on from "holds no checkpoint"), or that checkpoint does
    not load. For --resume and ``taichi-apic surface``."""
    from taichi_apic import checkpoint as ckpt_mod
    if not os.path.isdir(folder):
        raise UsageError(f"{flag}: {folder} is not a folder; allowed: {allowed}")
    path = ckpt_mod.latest(folder)
    if path is None:
        raise UsageError(f"{flag}: {folder} holds no checkpoint{missing}")
    try:
        return path, ckpt_mod.load(path)
    except ckpt_mod.CheckpointError as e:
        raise UsageError(f"{flag}: {e}") from None


def _prepare_resume(args):
    """(scene, out, checkpoint) of the run to continue; one-line UsageError for anything off."""
    from dataclasses import replace

    from taichi_apic.scene.loader import apply_overrides, scene_from_dict
    out = args.resume
    given = [n for n in _RESUME_FIXED if getattr(args, n, None) is not None]
    given += [n for n in ("overwrite", "gui") if getattr(args, n, False)]
    if given:
        flags = ", ".join("the scene file" if n == "scene" else "--" + n.replace("_", "-") for n in given)
        raise UsageError(f"--resume: {flags} cannot change a resumed run (it continues with the settings "
                         f"stored in its checkpoint); allowed: --frames, --threads, --quiet, "
                         f"--checkpoint-every, --keep-checkpoints, --max-memory")
    path, ck = latest_checkpoint(out, "--resume", "the output folder of an earlier run",
                                 f" ({os.path.join(out, 'checkpoints')}/frame_*.npz); allowed: the output folder "
                                 f"of a run started by this version of taichi-apic run")
    from taichi_apic.scene.loader import SceneError, tomllib   # tomli on Python < 3.11
    source = str(ck.meta.get("scene_source", path))
    try:
        frame = ck.frame
    except (KeyError, TypeError, ValueError) as e:
        raise _foreign(ck, f"its {_what_broke(e, 'frame counter')} does not fit") from None
    try:
        scene = scene_from_dict(tomllib.loads(ck.scene_toml), source=f"{path} (scene of {source})")
    except tomllib.TOMLDecodeError as e:
        raise _foreign(ck, f"its scene is not valid TOML ({e})") from None
    except SceneError as e:
        if _written_here(ck):
            raise
        raise _foreign(ck, f"its scene does not load here ({_reason(e)})") from None
    # the checkpoint holds the scene as run: the scene file itself is not read again
    scene = replace(scene, source=source)
    if args.frames is not None:
        if args.frames < frame:
            raise UsageError(f"--frames: {args.frames} is below the checkpoint's frame {frame}; "
                             f"allowed: --frames >= {frame} with --resume")
        scene = apply_overrides(scene, frames=args.frames)
    _check_writable(out, "--resume")
    return scene, out, ck


def _written_here(ck) -> bool:
    from taichi_apic import __version__
    return ck.meta.get("package_version") == __version__


def _reason(e: BaseException) -> str:
    """A one-line error's reason, without its file name and its 'allowed' part."""
    text = str(e).split("; allowed:")[0]
    return text.split(": ", 1)[-1] if ": " in text else text


def _what_broke(e: BaseException, default: str) -> str:
    if isinstance(e, KeyError):
        return f"meta data (no {e.args[0]!r})" if e.args else "meta data"
    return default


def _foreign(ck, detail: str) -> "UsageError":
    """The one line for a checkpoint whose contents this version cannot use."""
    from taichi_apic import __version__
    v = ck.meta.get("package_version")
    by = f"taichi-apic {v}" if v and v != __version__ else \
        "this version of taichi-apic" if v else "an older taichi-apic that records no version"
    detail = " ".join(str(detail).split())
    return UsageError(f"--resume: {ck.path}: written by {by} (this is {__version__}), and {detail}; "
                      f"allowed: a checkpoint of taichi-apic {__version__}, or start the run again "
                      f"(taichi-apic run SCENE.toml --out DIR --overwrite)")


def _gui_error(e: BaseException) -> "UsageError":
    """The one line for a window Taichi could not open."""
    return UsageError(f"--gui: {' '.join(str(e).split())[:300]}; allowed: a desktop session, "
                      f"or leave --gui out")


def _fix_hint(e) -> str:
    import errno
    if getattr(e, "disk_full", False):
        return "free space"
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "make the folder writable"
    if e.errno == errno.ENOENT:
        return "restore the output folder"
    return "fix that"


def _output_failure(e, out, last_frame, ckpt_path) -> str:
    """The one line for a failed write: the file and the cause, what is kept, how to go on."""
    kept = (f"frames 0-{last_frame} and their diagnostics are kept" if last_frame is not None
            else "no frame of this run was written")
    if ckpt_path is not None:
        return (f"{e}; {kept}, the newest complete checkpoint is {ckpt_path}; {_fix_hint(e)} and "
                f"continue with: taichi-apic run --resume {out}")
    return f"{e}; {kept} and no checkpoint; {_fix_hint(e)} and run again with --overwrite"


def _check_extras(scene):
    """The optional packages the scene's outputs need (MissingExtra: one line, exit 2)."""
    from taichi_apic.extras import require
    if scene.output.export == "usd":
        require("pxr", "usd", "--export usd")
    if scene.output.surface != "none" or (scene.render.mode == "surface" and scene.dim == 3):
        from taichi_apic.surface import pick_backend
        what = (f'[output] surface = "{scene.output.surface}"' if scene.output.surface != "none"
                else '[render] mode = "surface" (3D)')
        pick_backend("auto", scene.dim, what)


def cmd_run(args) -> int:
    """``taichi-apic run``; DIR/run.json says how it ended (``run_record.py``) at every exit
    once the output folder exists."""
    from taichi_apic.run_record import RunRecord
    rec = RunRecord()
    code = None
    try:
        code = _cmd_run(args, rec)
        return code
    except KeyboardInterrupt:            # outside the frame loop (set-up): no checkpoint to add
        code = 130
        rec.message = rec.message or "interrupted during set-up"
        raise
    except Exception as e:
        from taichi_apic.atomic import OutputError
        from taichi_apic.extras import MissingExtra
        from taichi_apic.memory import MemoryRefused
        from taichi_apic.scene.loader import SceneError
        code = EXIT_OUTPUT if isinstance(e, OutputError) else \
            EXIT_BAD_INPUT if isinstance(e, (SceneError, UsageError, MemoryRefused, MissingExtra)) else 1
        rec.message = rec.message or " ".join(str(e).split()) or type(e).__name__
        raise
    finally:
        if code is not None:
            rec.close(code)


def _cmd_run(args, rec) -> int:
    _check_run_options(args)
    ck = None
    if args.resume is not None:
        scene, out, ck = _prepare_resume(args)
    else:
        if args.scene is None:
            raise UsageError("run: no scene file given; allowed: taichi-apic run SCENE.toml [options], "
                             "or taichi-apic run --resume DIR")
        scene = _load(args)
    rec.sets = list(args.set) if args.set else (ck.meta.get("set") if ck is not None else None)
    # before the output folder, Taichi, the seeding or any field: a scene that cannot fit
    # the memory available is refused in one line
    _memory_check(scene, args)
    _check_extras(scene)
    events = None
    if getattr(args, "events", None):       # the playground's event file, checked before any output
        from taichi_apic.gui_events import EventError, load_events
        try:
            events = load_events(args.events, scene)
        except EventError as e:
            raise UsageError(f"--events: {e}") from None
    if ck is None:
        out = _prepare_out(scene, args)
    else:
        rec.resumed_from = ck.path
        rec.wall_before = float(ck.meta.get("wall_s", 0.0) or 0.0)
    rec.started_run(out, scene)
    threads = args.threads or (ck.meta.get("threads") if ck is not None else None) or None
    from taichi_apic import runtime
    runtime.init(scene.output.arch, scene.output.precision, threads=threads)
    if runtime.is_cpu() and scene.output.arch != "cpu":     # no GPU here: Taichi fell back to the CPU
        _memory_check(scene, args, cpu=True)
    from taichi_apic import __version__
    from taichi_apic import checkpoint as ckpt_mod
    from taichi_apic.atomic import OutputError
    from taichi_apic.guard import DEFAULT_ENERGY_JUMP, Guard
    from taichi_apic.render.writer import FrameWriter
    from taichi_apic.simulation import Simulation
    from taichi_apic.outputs import (DiagnosticsCSV, FrameOutputs, FrameRenderer, Notices, ParticleExporter,
                                     SurfaceOutput)

    t_setup = time.perf_counter()
    threads_now = runtime.cpu_threads() if runtime.is_cpu() else 0          # threads in effect
    key = _compile_key(scene, threads_now)
    if not args.quiet:
        if runtime.kernels_cached(key):
            print("kernels: loading from Taichi's cache (this configuration ran before)", flush=True)
        else:
            print(f"kernels: compiling (first run of this configuration: seconds in 2D, 5-15 s in 3D); "
                  f"later runs load them from {runtime.cache_folder()} and start in seconds", flush=True)
    gui = None
    if args.gui:        # the playground registers its pull stage in the plan the solver is built from
        from taichi_apic.playground import Playground
        gui = Playground(scene, out=out, headless=args.headless, events=events, record=args.record_events)
        sim = gui.sim
    else:
        sim = Simulation(scene)
    notes = []
    if ck is not None:
        try:
            notes = ckpt_mod.restore(sim, ck)
        except ckpt_mod.CheckpointError as e:
            if _written_here(ck):
                raise UsageError(f"--resume: {e}")
            raise _foreign(ck, f"its state does not fit this version's solver ({_reason(e)})") from None
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise _foreign(ck, f"its {_what_broke(e, 'state')} does not fit") from None
        v = ck.meta.get("package_version")
        if v != __version__:
            notes.append(f"the checkpoint was written by {'taichi-apic ' + v if v else 'an older taichi-apic'} "
                         f"(this is {__version__}); its state fits, the run continues")
        if not os.path.exists(scene.source):
            notes.append(f"{scene.source} no longer exists: the run continues with the scene stored "
                         f"in the checkpoint")
        try:
            ckpt_mod.clean_after(out, ck.frame)
        except OSError as e:
            rec.message = _output_failure(OutputError(e.filename or out, e), out, ck.frame, ck.path)
            print(rec.message, file=sys.stderr)
            return EXIT_OUTPUT
    if not args.quiet:
        cap = f" (capacity {sim.capacity})" if sim.capacity != sim.n_particles else ""
        print(f"{scene.name}: {sim.n_particles} particles{cap}, {' x '.join(map(str, scene.domain.cells))} cells, "
              f"{sim.plan.transfer_label()}, {scene.output.precision} on {scene.output.arch}")
        print(sim.plan.describe())
        if ck is not None:
            print(f"resuming {out} from frame {ck.frame} ({ck.path})")
        for n in notes:
            print(f"note: {n}")
    renderer = FrameRenderer(scene, sim.capacity)
    if ck is not None:
        renderer.vmax = ck.meta.get("render_vmax", renderer.vmax)
    try:
        writer = FrameWriter(out, video=scene.output.video, fps=scene.time.fps, name=scene.name,
                             include_existing=ck is not None)
        csv_sink = DiagnosticsCSV(os.path.join(out, "diagnostics.csv"),
                                  keep_through=ck.frame if ck is not None else None)
        exporter = (ParticleExporter(out, scene.output.export, sim, resume_frame=ck.frame if ck is not None else None)
                    if scene.output.export != "none" else None)
        surface = (SurfaceOutput(out, scene, renderer.reconstructor) if scene.output.surface != "none" else None)
    except OutputError as e:
        rec.message = _output_failure(e, out, ck.frame if ck is not None else None, ckpt_mod.latest(out))
        print(rec.message, file=sys.stderr)
        return EXIT_OUTPUT
    rec.sim = sim
    rec.setup_s = time.perf_counter() - t_setup
    if gui is not None:
        gui.renderer = renderer
    # the playground's pull adds energy and its 'r' / 't' rewind or rebuild: no checkpoints there
    guard = Guard(sim, energy_jump=0.0 if gui is not None else DEFAULT_ENERGY_JUMP)
    snap = ckpts = None
    if gui is None:
        snap = ckpt_mod.Snapshot(sim)
        ckpts = ckpt_mod.Checkpointer(out, scene, every=args.checkpoint_every, keep=args.keep_checkpoints,
                                      threads=threads_now, sets=rec.sets)
    wall0 = 0.0
    if ck is not None:
        try:
            guard.load_state(ck.meta["guard"])
            wall0 = float(ck.meta.get("wall_s", 0.0))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            csv_sink.close()
            raise _foreign(ck, f"its {_what_broke(e, 'guard state')} does not fit") from None
    # frames 0..outputs.last_written have their image, particle file and CSV row
    outputs = FrameOutputs(writer, renderer, csv_sink, exporter,
                           written_through=ck.frame if ck is not None else None, surface=surface)
    tty = sys.stdout.isatty()
    progress = _Progress(scene, key, quiet=args.quiet, tty=tty)
    # the order is the contract: the guard sees a frame first (a failed frame is not written),
    # then its files, then the console, then the snapshot of what was written
    observers = [rec, Notices(), guard, outputs, progress]
    if gui is not None:
        observers.insert(0, gui)
    if snap is not None:
        observers.append(ckpt_mod.Keeper(snap, ckpts, scene.time.frames, lambda row: dict(
            guard=guard.state(), render_vmax=renderer.vmax, wall_s=row["wall_s"], package_version=__version__)))

    def save_last_good(failed: str = None):
        """After a failed write: checkpoint the last complete frame if no checkpoint has it yet
        (it may not fit either); the newest complete checkpoint's path, or None."""
        found = ckpt_mod.list_checkpoints(out)
        if snap is not None and snap.frame is not None and (not found or found[-1][0] < snap.frame) \
                and failed != ckpt_mod.path_for(out, snap.frame):
            try:
                with ckpt_mod.DeferInterrupts():
                    ckpts.save(sim, snap)
            except OutputError:
                pass
            found = ckpt_mod.list_checkpoints(out)
        return found[-1][1] if found else None

    status = 0
    out_error = None
    t0 = time.perf_counter()
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    try:
        try:
            end = sim.run(observers, wall0=wall0, first_row=ck is None)
        except RuntimeError as e:
            from taichi_apic.playground import WindowError
            if isinstance(e, WindowError):
                raise _gui_error(e) from None
            raise
        failure = end.stop.failure if end.stop is not None and end.stop.reason == "guard" else None
        if failure is not None:
            if tty and not args.quiet and progress.lines:
                print()
            msg = failure.message(scene.source)
            status = EXIT_BLOWUP
            if snap is not None and snap.frame is not None:
                try:
                    path = ckpts.save(sim, snap)
                    msg += (f"; frames 0-{snap.frame} and their diagnostics are kept, the last good state "
                            f"(frame {snap.frame}) is in {path}")
                    report = dict(failure.as_dict(), message=msg, checkpoint=path)
                    ckpt_mod.write_atomic(os.path.join(out, "failure.json"),
                                          lambda f: f.write((json.dumps(report, indent=1) + "\n").encode()))
                except OutputError as e:
                    out_error = e       # the guard's line first, then what could not be written
            rec.message = msg
            print(msg, file=sys.stderr)
    except KeyboardInterrupt:
        msg = "\ninterrupted: frames and diagnostics written so far are kept"
        if snap is not None and snap.frame is not None:
            try:
                with ckpt_mod.DeferInterrupts():
                    path = ckpts.save(sim, snap)
                msg += (f"; the state of frame {snap.frame} is in {path}; continue with: "
                        f"taichi-apic run --resume {out}")
            except OutputError as e:
                path = ckpt_mod.latest(out)
                msg += (f"; the state of frame {snap.frame} could not be saved ({e})"
                        + (f"; continue from {path} with: taichi-apic run --resume {out}" if path else ""))
        rec.message = msg.strip()
        print(msg, file=sys.stderr)
        status = 130
    except OutputError as e:
        out_error = e
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if tty and not args.quiet and progress.lines:
            print()
        csv_sink.close()
        video = None
        if out_error is not None:
            writer.discard()            # no video from a run that could not write
        else:
            try:
                video = writer.close()
            except OutputError as e:
                out_error = e
    if out_error is not None:
        # frames, CSV rows and checkpoints written before are complete (atomic writes)
        path = save_last_good(out_error.path)
        rec.last_written = outputs.last_written
        rec.message = _output_failure(out_error, out, outputs.last_written, path)
        print(rec.message, file=sys.stderr)
        return EXIT_OUTPUT
    rec.last_written, rec.video = outputs.last_written, video
    wall = time.perf_counter() - t0
    if not args.quiet:
        print(f"wrote {writer.frame_count} frames to {os.path.join(out, 'frames')}"
              + (f", video {video}" if video else "") + f", {os.path.join(out, 'diagnostics.csv')}"
              + f" in {wall:.1f} s (set-up {t0 - t_setup:.1f} s)")
    return status


def main(argv=None) -> int:
    from taichi_apic.atomic import OutputError
    from taichi_apic.extras import MissingExtra
    from taichi_apic.memory import MemoryRefused
    from taichi_apic.scene.loader import SceneError
    args = build_parser(sys.argv[1:] if argv is None else argv).parse_args(argv)
    try:
        if args.command == "check":
            return cmd_check(args)
        if args.command == "run":
            return cmd_run(args)
        return args.handler(args)
    except (SceneError, UsageError, MemoryRefused, MissingExtra) as e:
        print(str(e), file=sys.stderr)
        return EXIT_BAD_INPUT
    except OutputError as e:        # a failed write the run did not report itself
        print(f"{e}; {_fix_hint(e)} and run again", file=sys.stderr)
        return EXIT_OUTPUT


if __name__ == "__main__":
    raise SystemExit(main())
