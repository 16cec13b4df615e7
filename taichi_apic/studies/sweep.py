"""The sweep runner: configurations in, one CSV row per finished configuration out.

A configuration is a dict ``{"case": name, <knob>: value, ...}``; its key
(:func:`config_key`) is the case and every knob value, resolved against the case's
baseline, in a fixed order and a fixed number format, so the same configuration
always has the same key whichever sweep asked for it.

``results.csv`` gets one row per configuration, written atomically (the file is
rewritten to a temporary name and renamed over the old one), so an interrupted
study loses at most the configuration that was running.  With ``resume`` (the
default) keys already in the file are skipped.

Timing, per configuration:

* ``setup_s``: building the Simulation (seeding, fields) -- not counted;
* ``compile_s``: the first frame of a fresh Simulation minus the same frame run
  again once compiled -- not counted (a Simulation reused from the previous
  configuration, which differs only in a run-time knob, reports its own compile
  time with ``sim_reused = 1``);
* ``wall_s``: median over ``repeats`` runs (more for runs shorter than a third of a
  second, until they add up to ``min_total_s``) of the frames, each from the seeded
  state (``solver.load``), ``ti.sync()`` after each frame; measuring (particle
  reads, diagnostics) happens between frames and is not counted;
* ``cpu_s``: the same runs' median process CPU time (the machine may be shared);
* ``stages``: seconds per pipeline stage, from a run of the unfused stage kernels
  with ``ti.sync()`` after each (fluid: the timed runs themselves, whose stages are
  separate kernels anyway; MPM: one extra run, since its timed runs use the fused
  substep kernel).
"""

import csv
import io
import math
import os
import sys
import time

from taichi_apic.effects import transfer_settings
from taichi_apic.studies.cases import CASES, KNOBS, METRICS, RUNTIME_KNOBS

KEY_KNOBS = KNOBS
COLUMNS = (["key", "case", "status"] + list(KNOBS) + ["flip_alpha", "error", "error_label"] + list(METRICS)
           + ["wall_s", "wall_min_s", "wall_max_s", "cpu_s", "repeats", "compile_s", "setup_s", "sim_reused",
              "steps", "dt_mean", "sim_time", "us_per_step", "particles", "cells", "stages", "loadavg",
              "threads", "finished", "timing", "seq_wall_s", "seq_cpu_s"])


# ---------------------------------------------------------------------------- keys
def fmt_value(v):
    """Canonical text of a knob value (keys and CSV)."""
    if v is None or v == "":
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v == int(v) and abs(v) < 1e6 and "e" not in repr(v):
            return repr(float(v))
        return f"{v:.6g}"
    return str(v)


def resolve(cfg):
    """The configuration with every knob of its case filled in from the baseline."""
    case = CASES[cfg["case"]]
    k = case.knobs(cfg)
    out = {"case": case.name}
    for name in KNOBS:
        v = k.get(name, "")
        if v is None or v == "":
            v = ""
        elif name in _INT_KNOBS:
            v = int(v)
        elif name in _FLOAT_KNOBS:
            v = float(v)
        else:
            v = str(v)
        out[name] = v
    return out


_INT_KNOBS = ("grid", "ppc", "order", "frames")
_FLOAT_KNOBS = ("cfl", "dt", "tol")


def config_key(cfg):
    r = resolve(cfg)
    return r["case"] + ":" + ";".join(f"{n}={fmt_value(r[n])}" for n in KEY_KNOBS if fmt_value(r[n]) != "")


def compile_key(cfg):
    """Configurations with equal compile keys share kernels and fields (differ in run-time knobs
    only, or in a FLIP fraction other than 0 and 1, which the kernels read at run time)."""
    r = resolve(cfg)
    r["transfer"] = compiled_transfer(r["transfer"])
    return r["case"] + ":" + ";".join(f"{n}={fmt_value(r[n])}" for n in KEY_KNOBS if n not in RUNTIME_KNOBS)


def compiled_transfer(token):
    """What of a transfer name decides the compiled kernels: 'flip0.9' and 'flip0.95' alike
    ('flip*'), the blend's ends ('flip1', 'apic_flip0') and every other name themselves."""
    from taichi_apic.constants import compiled_part
    from taichi_apic.effects import parse_transfer, transfer_token
    if not token:
        return token
    scheme, v = parse_transfer(token)
    if scheme in ("flip", "apic_flip"):
        c = compiled_part(v)
        return scheme + "*" if c not in (0.0, 1.0) else transfer_token(scheme, c)    # 'flip' is 'flip1'
    return token


def label(cfg, knobs=None):
    """Short text for plots: 'APIC g64 ppc4 o2 cfl0.5 f32' (only the knobs asked for)."""
    from taichi_apic.effects import transfer_label
    r = resolve(cfg)
    parts = []
    for n in knobs or ("transfer", "grid", "ppc", "order", "cfl", "dt", "pressure", "tol", "precision"):
        v = r.get(n, "")
        if v == "" or v is None:
            continue
        if n == "transfer":
            parts.append(transfer_label(v))
        elif n == "grid":
            parts.append(f"g{v}")
        elif n == "ppc":
            parts.append(f"ppc{v}")
        elif n == "order":
            parts.append(f"o{v}")
        elif n == "cfl":
            parts.append(f"cfl{fmt_value(float(v))}")
        elif n == "dt":
            parts.append(f"dt{float(v):g}")
        elif n == "tol":
            parts.append(f"tol{float(v):g}")
        else:
            parts.append(str(v))
    return " ".join(parts)


# ---------------------------------------------------------------------------- CSV
def read_results(path):
    """Rows of results.csv as dicts (strings); [] when absent."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_rows_atomic(path, rows):
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in COLUMNS})
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        f.write(buf.getvalue())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def append_row(path, row):
    """Add (or replace, by key) one row; the file is replaced atomically."""
    rows = [r for r in read_results(path) if r.get("key") != row["key"]]
    rows.append({c: _csv_text(row.get(c, "")) for c in COLUMNS})
    write_rows_atomic(path, rows)


def _csv_text(v):
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(float(v))           # full precision (a numpy float's repr names its type)
    return "" if v is None else str(v)


def num(row, key, default=float("nan")):
    v = row.get(key, "")
    if isinstance(v, str) and v.startswith("np.float"):     # written by an earlier version
        v = v[v.find("(") + 1:v.rfind(")")]
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


# ---------------------------------------------------------------------------- progress
class Progress:
    """One line on stderr: bar, counts, elapsed, estimate, what runs now (a TTY redraws it;
    otherwise one line per finished configuration)."""

    def __init__(self, total, done=0, stream=None, enabled=True, width=24):
        self.total, self.done = total, done
        self.start_done = done
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.width = width
        self.t0 = time.perf_counter()
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.what = ""
        self.last = 0.0
        self.label = "accuracy"
        self.running = None             # distributed runs: tasks in flight, and configurations failed
        self.failed = 0

    @staticmethod
    def clock(s):
        s = int(max(0, s))
        return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"

    def line(self, extra=""):
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        el = time.perf_counter() - self.t0
        ran = self.done - self.start_done
        eta = el / ran * (self.total - self.done) if ran > 0 else float("nan")
        eta_t = self.clock(eta) if math.isfinite(eta) else "?"
        counts = "" if self.running is None else f" ({self.running} running, {self.failed} failed)"
        return (f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {self.done}/{self.total} {100 * frac:3.0f}%"
                f"{counts}  {self.clock(el)} elapsed, ~{eta_t} left  {self.what}{extra}")

    def update(self, what=None, extra="", force=False):
        if what is not None:
            self.what = what
        if not self.tty:
            return
        now = time.perf_counter()
        if not force and now - self.last < 0.2:
            return
        self.last = now
        text = self.line(extra)
        cols = 160
        try:
            cols = os.get_terminal_size(self.stream.fileno()).columns
        except (OSError, ValueError, AttributeError):
            pass
        self.stream.write("\r" + text[: cols - 1].ljust(cols - 1))
        self.stream.flush()

    def step(self, note=""):
        self.done += 1
        if not self.enabled:
            return
        if self.tty:
            self.update(force=True)
        else:
            self.stream.write(self.line(f"  {note}") + "\n")
            self.stream.flush()

    def close(self):
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ---------------------------------------------------------------------------- running
class _Entry:
    """A built Simulation and what it was built from."""

    def __init__(self, ckey, sim, seeded, setup_s):
        self.ckey, self.sim, self.seeded = ckey, sim, seeded
        self.setup_s = setup_s
        self.compile_s = float("nan")
        self.fresh = True


def _copy_seeded(s):
    from taichi_apic.seeding import Seeded
    return Seeded(s.x.copy(), s.v.copy(), s.material.copy(), s.mass.copy(), s.volume.copy())


class _FluidProbe:
    """A stage after the fluid's 'project' (registered in the plan): per-solve iterations,
    residual and divergence left."""

    def __init__(self):
        self.clear()

    def clear(self):
        self.solves = 0
        self.iters = 0
        self.res_max = 0.0
        self.div_max = 0.0
        self.div_sum = 0.0

    def stage(self):
        from taichi_apic.effects import Stage
        return Stage("probe_projection", "study probe: the pressure solve's iterations, residual and the "
                                         "divergence it left", after="project", call=self.record)

    def record(self, solver, t, dt):
        st = solver.last_solve
        if st is not None:
            self.solves += 1
            self.iters += int(st.iterations)
            self.res_max = max(self.res_max, float(st.residual))
        d = solver.max_divergence
        self.div_max = max(self.div_max, d)
        self.div_sum += d

    def metrics(self):
        n = max(self.solves, 1)
        return {"div_max": self.div_max, "div_mean": self.div_sum / n, "pressure_iters": self.iters / n,
                "pressure_residual": self.res_max}


class Runner:
    """Runs configurations one after another in this process, reusing a Simulation when
    only run-time knobs change, and appends each result to ``csv_path`` (None: returns the
    rows only, as a Dask worker does, whose client writes them)."""

    def __init__(self, csv_path, repeats=3, stages=True, progress=None, max_repeat_s=60.0, log=None,
                 min_total_s=1.0):
        self.csv_path = csv_path
        self.min_total_s = min_total_s
        self.repeats = max(1, int(repeats))
        self.stages = stages
        self.progress = progress
        self.max_repeat_s = max_repeat_s
        self.entry = None
        self.sims_built = 0
        self.log = log

    # ------------------------------------------------------------ building
    def _build(self, case, k, ckey):
        from taichi_apic.seeding import seed_scene
        from taichi_apic.simulation import Simulation
        self.entry = None
        t0 = time.perf_counter()
        scene = case.scene(k)
        seeded = case.seed(scene, seed_scene(scene))
        probe = _FluidProbe() if case.solver == "fluid" else None
        sim = Simulation(scene, precision=k["precision"], seeded=_copy_seeded(seeded),
                         extra_stages=[probe.stage()] if probe is not None else ())
        import taichi as ti
        ti.sync()
        self.sims_built += 1
        e = _Entry(ckey, sim, seeded, time.perf_counter() - t0)
        # a solver that fuses stages is timed per stage in a separate unfused run; stages that
        # are separate kernels anyway (fluid) are timed in the timed runs themselves
        e.fuses = [n for n, _ in sim.solver.stages(fused=True)] != [n for n, _ in sim.solver.stages(fused=False)]
        e.probe = probe
        sim.stage_timing = bool(self.stages and not e.fuses)
        self.entry = e
        return e

    def _set_runtime(self, e, case, k):
        """Run-time knobs on a built Simulation: the time table, the pressure solver, the FLIP
        fraction."""
        scene = case.scene(k)
        e.sim.retime(scene)
        return scene

    # ------------------------------------------------------------ one run
    def _run_frames(self, e, frames, case=None, observe=False, what=""):
        import taichi as ti

        from taichi_apic.simulation import Stop
        sim = e.sim
        sim.reset()
        if e.probe is not None:
            e.probe.clear()
        out = {"wall": 0.0, "cpu": 0.0, "steps": 0, "obs": [], "status": "ok", "frame_walls": []}
        progress = self.progress

        class Timer:
            """Observer: wall and CPU time of each frame's step alone; the case's observations."""

            def before_frame(self, sim):
                self.t0 = time.perf_counter()
                self.c0 = time.process_time()

            def computed(self, sim):
                ti.sync()
                dw = time.perf_counter() - self.t0
                out["wall"] += dw
                out["cpu"] += time.process_time() - self.c0
                out["frame_walls"].append(dw)
                out["steps"] += sim.last_substeps

            def frame(self, sim, row):
                if observe:
                    parts = sim.particles() if case.uses_particles else None
                    out["obs"].append(case.observe(sim, row, parts))
                    if row["nonfinite"]:
                        return Stop(f"non-finite values at frame {sim.frame}")
                if progress is not None and sim.frame > 0:
                    progress.update(extra=f"  {what} frame {sim.frame}/{frames}")
                return None

        end = sim.run([Timer()], frames=frames, first_row=observe, rows=observe)
        if end.stop is not None:
            out["status"] = end.stop.reason
        out["stages"] = dict(sim.stage_seconds) if sim.stage_timing else None
        return out

    def _warm_up(self, e, frames_hint):
        """Compile: one frame of the fused path (timed), one of the unfused stage kernels."""
        import taichi as ti
        sim = e.sim
        sim.reset()
        t0 = time.perf_counter()
        sim.advance_frame()
        sim.diagnostics()
        ti.sync()
        first = time.perf_counter() - t0
        if self.stages and e.fuses:
            sim.use_fused(False)
            sim.reset()
            sim.advance_frame()
            sim.use_fused(True)
        return first

    def run_config(self, cfg):
        """Run one configuration; returns its CSV row (a dict)."""
        case = CASES[cfg["case"]]
        k = case.knobs(cfg)
        key = config_key(cfg)
        ckey = compile_key(cfg)
        row = config_row(cfg)
        row["threads"] = _threads()
        what = key.split(":", 1)[1]
        try:
            e = self.entry
            reused = e is not None and e.ckey == ckey
            if not reused:
                e = self._build(case, k, ckey)
            scene = self._set_runtime(e, case, k)
            frames = scene.time.frames
            first = None
            if e.fresh:
                first = self._warm_up(e, frames)
            # the measured run: observations for the metrics, also the first timed repeat
            runs = [self._run_frames(e, frames, case, observe=True, what=what)]
            status = runs[0]["status"]
            metrics = case.evaluate(runs[0]["obs"], e.sim, {}) if status == "ok" else {"error": float("nan")}
            status = metrics.pop("status", status)
            probe = e.probe.metrics() if e.probe is not None else {}
            stages = None
            if status == "ok":
                # at least `repeats` runs; short runs are repeated until they add up to min_total_s
                # (timer and scheduler noise), long ones stop after max_repeat_s
                while True:
                    total = sum(x["wall"] for x in runs)
                    if total >= self.max_repeat_s:
                        break
                    if len(runs) >= self.repeats and (total >= self.min_total_s or len(runs) >= 15):
                        break
                    runs.append(self._run_frames(e, frames, what=what))
                if self.stages and e.fuses:
                    stages = self._stage_run(e, frames, what)
                elif self.stages:
                    by_wall = sorted(runs, key=lambda x: x["wall"])
                    stages = by_wall[len(by_wall) // 2]["stages"]
            if e.fresh and first is not None:
                fw = runs[0]["frame_walls"]
                e.compile_s = max(0.0, first - (sorted(x["frame_walls"][0] for x in runs)[len(runs) // 2]
                                                if fw else 0.0))
                e.fresh = False
            walls = sorted(x["wall"] for x in runs)
            cpus = sorted(x["cpu"] for x in runs)
            med = _median(walls)
            steps = runs[0]["steps"]
            sim_time = e.sim.t
            row.update(metrics)
            row.update(probe)
            row.update(status=status, wall_s=med, wall_min_s=walls[0], wall_max_s=walls[-1], cpu_s=_median(cpus),
                       repeats=len(runs), compile_s=e.compile_s, setup_s=e.setup_s, sim_reused=int(reused),
                       steps=steps, dt_mean=sim_time / max(steps, 1), sim_time=sim_time,
                       us_per_step=1e6 * med / max(steps, 1), particles=e.sim.n_particles,
                       cells="x".join(str(c) for c in scene.domain.cells),
                       stages=_stage_text(stages))
        except Exception as exc:  # a configuration that cannot run is recorded, not fatal
            if isinstance(exc, KeyboardInterrupt):  # pragma: no cover
                raise
            self.entry = None
            row.update(status=f"error: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}",
                       error=float("nan"))
        try:
            row["loadavg"] = f"{os.getloadavg()[0]:.2f}"
        except OSError:  # pragma: no cover
            pass
        row["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        if self.csv_path is not None:
            append_row(self.csv_path, row)
        return row

    def _stage_run(self, e, frames, what):
        """Seconds per stage: one run of the unfused stage kernels, synchronised after each."""
        sim = e.sim
        sim.use_fused(False)
        sim.stage_timing = True
        try:
            self._run_frames(e, frames, what=what + " (stages)")
            return dict(sim.stage_seconds)
        finally:
            sim.stage_timing = False
            sim.use_fused(True)


def config_row(cfg):
    """A configuration's CSV row before it runs: its key, case, knob values and FLIP fraction,
    every other column empty (what the runner fills, or what a failed task leaves)."""
    case = CASES[cfg["case"]]
    r = resolve(cfg)
    row = {c: "" for c in COLUMNS}
    row.update({n: fmt_value(r[n]) for n in KNOBS})
    row.update(key=config_key(cfg), case=case.name, error_label=case.error_label)
    alpha = transfer_settings(case.knobs(cfg)["transfer"]).get("flip_alpha")
    row["flip_alpha"] = "" if alpha is None else fmt_value(alpha)
    return row


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def _stage_text(stages):
    if not stages:
        return ""
    return ";".join(f"{n}={s:.4g}" for n, s in stages.items())


def parse_stages(text):
    out = {}
    for part in (text or "").split(";"):
        if "=" in part:
            n, v = part.split("=", 1)
            try:
                out[n] = float(v)
            except ValueError:
                pass
    return out


def _threads():
    try:
        import taichi as ti
        return str(ti.lang.impl.current_cfg().cpu_max_num_threads)
    except Exception:  # pragma: no cover
        return ""


def order_for_reuse(configs):
    """Stable order that puts configurations sharing a compile key next to each other
    (first appearance of each compile key decides its place)."""
    groups = {}
    order = []
    for c in configs:
        ck = compile_key(c)
        if ck not in groups:
            groups[ck] = []
            order.append(ck)
        groups[ck].append(c)
    return [c for ck in order for c in groups[ck]]


def pending(configs, path, resume=True, retry_failed=False):
    """(configurations to run, in reuse order; keys already done; distinct keys in all)."""
    existing = {r["key"]: r for r in read_results(path)}
    todo, skipped, seen = [], [], set()
    for c in configs:
        key = config_key(c)
        if key in seen:
            continue
        seen.add(key)
        old = existing.get(key)
        if resume and old is not None and not (retry_failed and old.get("status") != "ok"):
            skipped.append(key)
        else:
            todo.append(c)
    return order_for_reuse(todo), skipped, len(seen)


def compile_groups(configs):
    """Runs of consecutive configurations (in ``order_for_reuse`` order) that share a compile
    key: one Simulation serves each run, so a run is the unit of distributed work."""
    groups = []
    for c in configs:
        if groups and compile_key(groups[-1][-1]) == compile_key(c):
            groups[-1].append(c)
        else:
            groups.append([c])
    return groups


def run_sweep(configs, out_dir, resume=True, retry_failed=False, repeats=3, stages=True, progress=True,
              max_sims=None, stream=None):
    """Run every configuration not yet in ``out_dir/results.csv``.

    Returns a dict: ``ran`` (keys run now), ``skipped`` (keys found done), ``remaining``
    (keys left when ``max_sims`` Simulations were built and the run stopped early).
    """
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "results.csv")
    todo, skipped, total = pending(configs, path, resume, retry_failed)
    prog = Progress(total, done=len(skipped), stream=stream, enabled=progress)
    runner = Runner(path, repeats=repeats, stages=stages, progress=prog if progress else None)
    ran = []
    remaining = []
    for i, c in enumerate(todo):
        if max_sims is not None and runner.sims_built >= max_sims and (
                runner.entry is None or runner.entry.ckey != compile_key(c)):
            remaining = [config_key(x) for x in todo[i:]]
            break
        key = config_key(c)
        prog.update(what=key.split(":", 1)[1][:90], force=True)
        row = runner.run_config(c)
        ran.append(key)
        note = (f"{key}  error={_csv_text(row.get('error', ''))}  wall={_csv_text(row.get('wall_s', ''))} s  "
                f"cpu={_csv_text(row.get('cpu_s', ''))} s  {row['status'][:200]}")
        prog.step(note)
    prog.close()
    return {"ran": ran, "skipped": skipped, "remaining": remaining, "csv": path}


# ---------------------------------------------------------------------------- re-timing
def retime(configs, out_dir, rounds=3, progress=True, stream=None, cases_per_process=None):
    """Time again, interleaved, the configurations already in results.csv: per case, every
    Simulation is built first, then ``rounds`` rounds each run every configuration once
    (short ones several times, averaged), and the medians over the rounds replace
    wall_s / cpu_s.  On a shared machine the speed drifts over minutes; interleaving spreads
    the drift over all configurations of a case alike, so their ratios stay meaningful.
    The sequential medians are kept in seq_wall_s / seq_cpu_s; ``timing`` records the method.

    Returns the cases left when ``cases_per_process`` cases were done (the caller restarts)."""
    path = os.path.join(out_dir, "results.csv")
    by_case, rows = retimable(configs, path, rounds)
    cases = list(by_case)
    total = sum(len(v) for v in by_case.values())
    prog = Progress(total, stream=stream, enabled=progress)
    prog.t0 = time.perf_counter()
    for ci, name in enumerate(cases):
        if cases_per_process is not None and ci >= cases_per_process:
            prog.close()
            return cases[ci:]
        cfgs = list(by_case[name].values())
        est = {config_key(c): num(rows[config_key(c)], "wall_s") for c in cfgs}
        samples = retime_case(cfgs, est, rounds, prog if progress else None)
        apply_retime(path, samples, rounds)
    prog.close()
    return []


def retimable(configs, path, rounds):
    """Per case, the configurations of results.csv not yet re-timed with ``rounds`` rounds:
    {case: {key: config}}, and the rows by key."""
    tag = f"interleaved x{rounds}"
    rows = {r["key"]: r for r in read_results(path)}
    by_case = {}
    for c in configs:
        k = config_key(c)
        r = rows.get(k)
        if r is not None and r.get("status") == "ok" and r.get("timing") != tag:
            by_case.setdefault(c["case"], {})[k] = c
    return by_case, rows


def retime_case(cfgs, est, rounds, prog=None):
    """The interleaved timing of one case's configurations in this process: every Simulation
    built first, then ``rounds`` rounds each running every configuration once (short ones
    several times, averaged; ``est``: key -> the sequential wall time).  Returns key ->
    [(wall, cpu)] per round."""
    import taichi as ti
    cfgs = order_for_reuse(cfgs)
    runner = Runner(None, repeats=1, stages=False, progress=prog)
    entries = {}
    for c in cfgs:
        ck = compile_key(c)
        if ck in entries:
            continue
        case = CASES[c["case"]]
        if prog is not None:
            prog.update(what=f"{c['case']}: compiling {len(entries) + 1}", force=True)
        e = runner._build(case, case.knobs(c), ck)
        runner._set_runtime(e, case, case.knobs(c))
        e.compile_first = runner._warm_up(e, 1)
        entries[ck] = e
    samples = {config_key(c): [] for c in cfgs}
    for rnd in range(rounds):
        for c in cfgs:
            key = config_key(c)
            case = CASES[c["case"]]
            e = entries[compile_key(c)]
            scene = runner._set_runtime(e, case, case.knobs(c))
            n = max(1, min(10, int(0.3 / max(est.get(key, 1e-3), 1e-3))))
            runs = [runner._run_frames(e, scene.time.frames, what=f"round {rnd + 1}/{rounds} {key}")
                    for _ in range(n)]
            samples[key].append((sum(x["wall"] for x in runs) / n, sum(x["cpu"] for x in runs) / n))
            if rnd == rounds - 1 and prog is not None:
                prog.step(key)
    del entries
    ti.sync()
    return samples


def apply_retime(path, samples, rounds):
    """Write re-timed medians into results.csv (atomically); the sequential ones move to
    seq_wall_s / seq_cpu_s, ``timing`` records the method."""
    tag = f"interleaved x{rounds}"
    all_rows = read_results(path)
    for r in all_rows:
        sm = samples.get(r["key"])
        if not sm:
            continue
        walls = sorted(w for w, _ in sm)
        cpus = sorted(c for _, c in sm)
        if r.get("timing", "") == "":
            r["seq_wall_s"], r["seq_cpu_s"] = r.get("wall_s", ""), r.get("cpu_s", "")
        med = _median(walls)
        steps = max(num(r, "steps"), 1.0)
        r.update(wall_s=_csv_text(med), wall_min_s=_csv_text(walls[0]), wall_max_s=_csv_text(walls[-1]),
                 cpu_s=_csv_text(_median(cpus)), repeats=str(rounds), timing=tag,
                 us_per_step=_csv_text(1e6 * med / steps))
    write_rows_atomic(path, all_rows)
