"""Command line: ``taichi-apic run | check`` (also ``python -m taichi_apic``).

Exit codes: 0 success, 2 bad input (scene file, flags, output folder, checkpoint),
3 the run guard stopped a blow-up (non-finite values, particles outside the domain,
an energy jump: frames and diagnostics written so far are kept, the last good state
is saved as a checkpoint), 130 interrupted (Ctrl-C or SIGTERM: the state of the last
complete frame is saved; ``taichi-apic run --resume DIR`` continues).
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


EXTRA_COMMANDS = [
    ("compare", "taichi_apic.compare", "run variants of one scene side by side (solvers, transfers)"),
    ("study", "taichi_apic.study", "sweeps: accuracy against cost, stability of hard cases"),
]


class UsageError(Exception):
    """A bad command-line value or output folder; printed as one line, exit code 2."""


def _res(text):
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--res: {text!r} is not WIDTHxHEIGHT (e.g. 640x480)")


def build_parser(argv=None) -> argparse.ArgumentParser:
    """The parser; given the command line, only the command it names imports its module
    (``study`` pulls in every study, which a plain ``run`` should not wait for)."""
    p = argparse.ArgumentParser(prog="taichi-apic",
                                description="Hybrid particle/grid simulation: PIC, FLIP, RPIC, APIC on MPM and MAC-fluid solvers.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene headless: frames, video, diagnostics")
    r.add_argument("scene", nargs="?", help="scene file (.toml); left out with --resume")
    r.add_argument("--frames", type=int, help="number of frames to simulate (overrides time.frames)")
    r.add_argument("--out", help="output folder (default: out/<scene name>)")
    r.add_argument("--overwrite", action="store_true", help="allow writing into an existing, non-empty output folder")
    r.add_argument("--transfer", help="pic | flip | apic | rpic")
    r.add_argument("--flip-alpha", type=float, help="FLIP fraction in [0, 1] (with --transfer flip)")
    r.add_argument("--arch", help="cpu | gpu | cuda | vulkan | metal")
    r.add_argument("--precision", help="f32 | f64")
    r.add_argument("--res", type=_res, help="render resolution WIDTHxHEIGHT")
    r.add_argument("--grid", type=int, help="grid cells along the longest side (overrides domain.resolution)")
    r.add_argument("--order", type=int, help="B-spline order: 2 quadratic, 3 cubic (1 linear: fluid only)")
    r.add_argument("--video", help="mp4 | gif | none")
    r.add_argument("--export", help="particle files per frame: ply | vtu | none")
    r.add_argument("--threads", type=int, help="CPU threads (default: all)")
    r.add_argument("--gui", action="store_true", help="show the run live in a window (needs a display)")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.add_argument("--resume", metavar="DIR",
                   help="continue an interrupted run in DIR from its newest checkpoint (same frames "
                        "and diagnostics as an uninterrupted run); --frames N may extend it")
    r.add_argument("--checkpoint-every", type=int, default=10, metavar="N",
                   help="write DIR/checkpoints/frame_NNNNN.npz every N frames (default 10; also at the "
                        "start, the end, on Ctrl-C and on a guard stop; 0: only those)")
    r.add_argument("--keep-checkpoints", type=int, default=2, metavar="K",
                   help="keep the newest K checkpoints (default 2)")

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
    for flag in ("--transfer", "--precision", "--arch"):
        c.add_argument(flag)
    c.add_argument("--flip-alpha", type=float)
    c.add_argument("--grid", type=int)
    c.add_argument("--order", type=int)
    return p


def _load(args):
    from taichi_apic.scene.loader import apply_overrides, load_scene
    scene = load_scene(args.scene)
    kw = {}
    for name in ("frames", "transfer", "flip_alpha", "res", "precision", "arch", "video", "export",
                 "grid", "order"):
        val = getattr(args, name, None)
        if val is not None:
            kw[name] = val
    if kw:
        scene = apply_overrides(scene, **kw)
    return scene


def cmd_check(args) -> int:
    from taichi_apic import effects
    from taichi_apic.seeding import seed_scene
    scene = _load(args)
    plan = effects.plan(scene)
    seeded = seed_scene(scene)
    d = scene.domain
    print(f"{scene.source}: ok — {scene.name}: {scene.description}".rstrip(": "))
    print(f"domain   {' x '.join(f'{s:g}' for s in d.size)} m, {' x '.join(map(str, d.cells))} cells "
          f"(dx = {d.dx:.4g} m), {d.boundary} walls")
    print(f"bodies   {len(scene.bodies)} ({len(seeded.x)} particles); materials: "
          + ", ".join(f"{m.name} ({m.model})" for m in scene.materials))
    if scene.emitters or scene.sinks:
        cap = effects.particle_capacity(scene, len(seeded.x))
        rule = "max_particles" if scene.max_particles is not None else \
            "1.25 x ppc x interior cells" if scene.emitters else "nothing is emitted"
        print(f"sources  {len(scene.emitters)} emitter(s), {len(scene.sinks)} sink(s); capacity {cap} particles ({rule})")
    print(plan.describe())
    print(f"frames   {scene.time.frames} at {scene.time.fps:g} fps ({scene.time.frames / scene.time.fps:g} s)")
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
                    os.remove(os.path.join(d, f))
        if os.path.exists(os.path.join(out, "failure.json")):
            os.remove(os.path.join(out, "failure.json"))
    return out


# options that would change the run; a resumed run takes them from its checkpoint
_RESUME_FIXED = ("scene", "out", "transfer", "flip_alpha", "arch", "precision", "res", "grid", "order",
                 "video", "export")


class _DeferInterrupts:
    """SIGINT / SIGTERM wait until the block ends, so a snapshot is never half taken."""

    def __enter__(self):
        self.pending = None
        self.old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._hold)
        return self

    def _hold(self, signum, frame):
        self.pending = signum

    def __exit__(self, exc_type, exc, tb):
        for sig, h in self.old.items():
            signal.signal(sig, h)
        if self.pending is not None and exc_type is None:
            raise KeyboardInterrupt
        return False


def _clock(seconds: float) -> str:
    """m:ss, or h:mm:ss past an hour."""
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _compile_key(scene, threads) -> str:
    """What decides the compiled kernels of a run: the scene (frame count aside), arch,
    precision, threads, Taichi's version and this package's source files."""
    import hashlib
    from dataclasses import replace

    import taichi as ti

    from taichi_apic.scene.loader import scene_to_toml
    h = hashlib.sha1()
    h.update(scene_to_toml(replace(scene, time=replace(scene.time, frames=1))).encode())
    h.update(repr((scene.output.arch, scene.output.precision, threads, ti.__version__)).encode())
    pkg = os.path.dirname(os.path.abspath(__file__))
    for root, _, files in sorted(os.walk(pkg)):
        for f in sorted(files):
            if f.endswith(".py"):
                st = os.stat(os.path.join(root, f))
                h.update(f"{root}/{f}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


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


def _prepare_resume(args):
    """(scene, out, checkpoint) of the run to continue; one-line UsageError for anything off."""
    from dataclasses import replace

    from taichi_apic import checkpoint as ckpt_mod
    from taichi_apic.scene.loader import apply_overrides, scene_from_dict
    out = args.resume
    given = [n for n in _RESUME_FIXED if getattr(args, n, None) is not None]
    given += [n for n in ("overwrite", "gui") if getattr(args, n, False)]
    if given:
        flags = ", ".join("the scene file" if n == "scene" else "--" + n.replace("_", "-") for n in given)
        raise UsageError(f"--resume: {flags} cannot change a resumed run (it continues with the settings "
                         f"stored in its checkpoint); allowed: --frames, --threads, --quiet, "
                         f"--checkpoint-every, --keep-checkpoints")
    if not os.path.isdir(out):
        raise UsageError(f"--resume: {out} is not a folder; allowed: the output folder of an earlier run")
    path = ckpt_mod.latest(out)
    if path is None:
        raise UsageError(f"--resume: {out} holds no checkpoint ({os.path.join(out, 'checkpoints')}/frame_*.npz); "
                         f"allowed: the output folder of a run started by this version of taichi-apic run")
    try:
        ck = ckpt_mod.load(path)
    except ckpt_mod.CheckpointError as e:
        raise UsageError(f"--resume: {e}")
    from taichi_apic.scene.loader import tomllib   # tomli on Python < 3.11
    source = ck.meta.get("scene_source", path)
    scene = scene_from_dict(tomllib.loads(ck.scene_toml), source=f"{path} (scene of {source})")
    scene = replace(scene, source=source)
    if args.frames is not None:
        if args.frames < ck.frame:
            raise UsageError(f"--frames: {args.frames} is below the checkpoint's frame {ck.frame}; "
                             f"allowed: --frames >= {ck.frame} with --resume")
        scene = apply_overrides(scene, frames=args.frames)
    _check_writable(out, "--resume")
    return scene, out, ck


def cmd_run(args) -> int:
    _check_run_options(args)
    ck = None
    if args.resume is not None:
        scene, out, ck = _prepare_resume(args)
    else:
        if args.scene is None:
            raise UsageError("run: no scene file given; allowed: taichi-apic run SCENE.toml [options], "
                             "or taichi-apic run --resume DIR")
        scene = _load(args)
        out = _prepare_out(scene, args)
    threads = args.threads or (ck.meta.get("threads") if ck is not None else None) or None
    from taichi_apic import runtime
    runtime.init(scene.output.arch, scene.output.precision, threads=threads)
    from taichi_apic import checkpoint as ckpt_mod
    from taichi_apic.guard import DEFAULT_ENERGY_JUMP, Guard
    from taichi_apic.render.writer import FrameWriter
    from taichi_apic.simulation import Simulation
    from taichi_apic.sinks import DiagnosticsCSV, FrameRenderer, ParticleExporter

    t_setup = time.perf_counter()
    key = _compile_key(scene, threads)
    if not args.quiet:
        if runtime.kernels_cached(key):
            print("kernels: loading from Taichi's cache (this configuration ran before)", flush=True)
        else:
            print(f"kernels: compiling (first run of this configuration: seconds in 2D, 5-15 s in 3D); "
                  f"later runs load them from {runtime.cache_folder()} and start in seconds", flush=True)
    sim = Simulation(scene)
    notes = []
    if ck is not None:
        try:
            notes = ckpt_mod.restore(sim, ck)
        except ckpt_mod.CheckpointError as e:
            raise UsageError(f"--resume: {e}")
        ckpt_mod.clean_after(out, ck.frame)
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
    writer = FrameWriter(out, video=scene.output.video, fps=scene.time.fps, name=scene.name,
                         include_existing=ck is not None)
    csv_sink = DiagnosticsCSV(os.path.join(out, "diagnostics.csv"),
                              keep_through=ck.frame if ck is not None else None)
    exporter = ParticleExporter(out, scene.output.export) if scene.output.export != "none" else None
    gui = None
    if args.gui:
        from taichi_apic.playground import Playground
        gui = Playground(sim, renderer)
        sim = gui.sim
    # the playground swaps simulations ('t', 'r') and its pull adds energy: no checkpoints there
    guard = Guard(sim, energy_jump=0.0 if gui is not None else DEFAULT_ENERGY_JUMP)
    snap = ckpts = None
    if gui is None:
        from taichi_apic.solvers.binning import cpu_threads
        snap = ckpt_mod.Snapshot(sim)
        ckpts = ckpt_mod.Checkpointer(out, scene, every=args.checkpoint_every, keep=args.keep_checkpoints,
                                      threads=cpu_threads() if runtime.is_cpu() else 0)
    wall0 = 0.0
    if ck is not None:
        guard.load_state(ck.meta["guard"])
        wall0 = float(ck.meta.get("wall_s", 0.0))

    def emit(row):
        # the CSV row last: a row in the file means its frame's image (and particle file) exists
        parts = sim.particles()
        writer.write(sim.frame, renderer.render(parts))
        if exporter is not None:
            exporter.write(sim.frame, parts)
        csv_sink.write(row)

    def keep_state():
        """Snapshot the frame just written; checkpoint it when due."""
        if snap is None:
            return
        with _DeferInterrupts():
            snap.take(guard=guard.state(), render_vmax=renderer.vmax, wall_s=row["wall_s"])
        if ckpts.due(sim.frame, last=sim.frame >= scene.time.frames):
            ckpts.save(sim, snap)

    status = 0
    t0 = time.perf_counter()
    tty = sys.stdout.isatty()
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    try:
        row = None
        if ck is None:
            row = sim.diagnostics(0.0)
            failure = guard.check(row)
            if failure is None:
                emit(row)
                keep_state()
        else:
            failure = None
        frame0 = sim.frame
        t_first = time.perf_counter()
        while failure is None and sim.frame < scene.time.frames:
            if gui is not None:
                if not gui.poll():
                    break
                if gui.sim is not sim:     # 't' swapped in a solver with another scheme
                    sim = gui.sim
                    guard = Guard(sim, energy_jump=0.0)
            steps, dt = sim.advance_frame()
            row = sim.diagnostics(wall0 + time.perf_counter() - t0)
            failure = guard.check(row)
            if failure is not None:
                break
            emit(row)
            if sim.frame == frame0 + 1:
                runtime.record_cached(key)      # the kernels of every stage are compiled by now
                t_first = time.perf_counter()
            if not args.quiet:
                left = scene.time.frames - sim.frame
                done = sim.frame - frame0 - 1           # frames since the first (which compiles)
                eta = _clock((time.perf_counter() - t_first) / done * left) if done > 0 else "--:--"
                line = (f"frame {sim.frame:4d}/{scene.time.frames}  t = {sim.t:7.3f} s  dt = {dt:.2e} s "
                        f"({steps} substeps)  max|v| = {row['max_speed']:.3g} m/s  wall {row['wall_s']:6.1f} s"
                        f"  eta {eta}")
                print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            keep_state()
        if failure is not None:
            if tty and not args.quiet:
                print()
            msg = failure.message(scene.source)
            if snap is not None and snap.frame is not None:
                path = ckpts.save(sim, snap)
                msg += (f"; frames 0-{snap.frame} and their diagnostics are kept, the last good state "
                        f"(frame {snap.frame}) is in {path}")
                report = dict(failure.as_dict(), message=msg, checkpoint=path)
                ckpt_mod.write_atomic(os.path.join(out, "failure.json"),
                                      lambda f: f.write((json.dumps(report, indent=1) + "\n").encode()))
            print(msg, file=sys.stderr)
            status = EXIT_BLOWUP
    except KeyboardInterrupt:
        msg = "\ninterrupted: frames and diagnostics written so far are kept"
        if snap is not None and snap.frame is not None:
            with _DeferInterrupts():
                path = ckpts.save(sim, snap)
            msg += f"; the state of frame {snap.frame} is in {path}; continue with: taichi-apic run --resume {out}"
        print(msg, file=sys.stderr)
        status = 130
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if tty and not args.quiet:
            print()
        csv_sink.close()
        video = writer.close()
    wall = time.perf_counter() - t0
    if not args.quiet:
        print(f"wrote {writer.frame_count} frames to {os.path.join(out, 'frames')}"
              + (f", video {video}" if video else "") + f", {os.path.join(out, 'diagnostics.csv')}"
              + f" in {wall:.1f} s (set-up {t0 - t_setup:.1f} s)")
    return status


def main(argv=None) -> int:
    from taichi_apic.scene.loader import SceneError
    args = build_parser(sys.argv[1:] if argv is None else argv).parse_args(argv)
    try:
        if args.command == "check":
            return cmd_check(args)
        if args.command == "run":
            return cmd_run(args)
        return args.handler(args)
    except (SceneError, UsageError) as e:
        print(str(e), file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    raise SystemExit(main())
