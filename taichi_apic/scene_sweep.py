"""``taichi-apic sweep SCENE.toml --set KEY=V1,V2,... [--set KEY2=...] --out DIR``

The accuracy/cost study of any scene: the product of the values given for any scene keys
(``transfer.scheme``, ``transfer.flip_alpha``, ``domain.resolution``, ``time.cfl``,
``pressure.tol``, ``bodies[0].ppc``, ``materials.<name>.E``, ...; ``transfer=pic,flip0.95,apic``
is the shorthand for a transfer name per value), each variant checked by the scene loader
before anything runs, then run with the guard on (a blow-up stops that variant only and is
recorded with the guard's one-line diagnosis).  Writes:

* ``DIR/variants/<name>/``: ``diagnostics.csv`` (every frame's row), ``metrics.csv`` (the
  compare metrics per frame), ``scene.toml`` (the variant as run), ``frames/*.png`` with
  ``--images``; ``<name>`` is the variant's KEY=VALUE pairs joined by ``__``;
* ``DIR/summary.csv``: one row per variant (its values, status, wall and CPU seconds of the
  steps, wall per simulated second, compile seconds, particles, every metric), rewritten
  atomically by this process only, as each variant finishes; a rerun skips the variants
  already in it with the same scene (``--no-resume`` reruns them; rows whose task failed
  with an exception are retried);
* ``DIR/summary.md``: the table with the chosen ``--metric`` columns, the Pareto-front
  variants (best error for their time) marked;
* ``DIR/pareto.png``: the first metric's error against wall time, the front drawn
  (needs matplotlib; skipped with a note without it).

Serially, variants that differ only in numbers a built Simulation takes (``Simulation.update``:
the materials' numbers but density, gravity, the time section, a FLIP fraction, the projection's
tolerance) run one after another on one Simulation, reset to the seeded state
(``compare.Reuse``, ``reuse_groups``): no kernel is compiled or loaded again, and every row and
file is the one the variant gives built alone.  Each Simulation is built on a fresh Taichi
program, as a Dask task's is, so kernels an earlier build compiled load from the cache;
``--no-reuse`` builds every variant so.  ``--workers N`` / ``--scheduler ADDRESS`` run the
variants on Dask workers: a task per reuse group (the largest halved while workers would be
idle; a variant a task with ``--no-reuse``), each in a fresh Taichi runtime; the task runs what
the serial path runs, writes nothing and returns the summary rows and the variants' files, which
this process writes.  Rows are the same as a serial run's apart from the
timing columns.
"""
from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time

from taichi_apic.cli import UsageError, _clock

# --metric name -> compare.summarize's key, and how it becomes an error (smaller is better)
METRICS = {
    "energy_kept": ("KE_end_over_max", lambda v: 1.0 - v),
    "angular_momentum_kept": ("L_end_over_start", lambda v: abs(1.0 - v)),
    "volume_drift": ("volume_drift_pct", abs),
    "mass_drift": ("mass_drift", abs),
    "max_divergence": ("max_divergence", lambda v: v),
    "front_rms": ("front_rms", lambda v: v),
    "height_rms": ("height_rms", lambda v: v),
}
UNITS = {"volume_drift": " (%)", "volume_drift_pct": " (%)", "max_divergence": " (1/s)"}
METRIC_KEYS = ["KE_end_over_max", "L_end_over_start", "volume_drift_pct", "mass_drift", "max_divergence",
               "front_rms", "front_points", "height_rms", "height_points"]
TIMING = ["wall_s", "cpu_s", "wall_per_sim_s", "compile_s"]
HEAD = ["variant", "status", "particles", "frames", "sim_time"] + TIMING
TAIL = METRIC_KEYS + ["scene_hash"]


def add_arguments(p):
    from taichi_apic.studies.accuracy import add_cluster_arguments
    p.add_argument("scene", help="scene file (.toml)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="values of one scene key (e.g. domain.resolution=32,64, bodies[0].ppc=4,9, "
                        "materials.jelly.E=1e4,1e5, transfer=pic,flip0.95,apic); several --set give the product")
    p.add_argument("--frames", type=int, help="frames per variant (default: the scene's)")
    p.add_argument("--metric", dest="metrics", action="append", metavar="NAME",
                   help=f"a metric of the table (repeatable; the first is plotted): {', '.join(METRICS)} "
                        f"(default: energy, angular momentum, volume; max divergence for fluids, front for dam breaks)")
    p.add_argument("--out", help="output folder (default: out/sweep_<scene name>)")
    p.add_argument("--images", action="store_true", help="write each variant's frames as PNG")
    p.add_argument("--threads", type=int, help="CPU threads per process (default: all here, 1 on Dask workers)")
    p.add_argument("--arch", default=None, help="cpu | gpu | cuda | vulkan | metal (default: the scene's)")
    p.add_argument("--quiet", action="store_true", help="no progress lines and no table on the console")
    p.add_argument("--no-resume", action="store_true", help="rerun variants already in summary.csv")
    p.add_argument("--no-reuse", action="store_true",
                   help="serially, build every variant anew on a fresh Taichi program (kernels from the cache) "
                        "instead of running variants that differ only in run-time numbers on one Simulation")
    add_cluster_arguments(p)


# ---------------------------------------------------------------------------- --set
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_-]*)((?:\[\d+\])*)$")


def split_values(text: str):
    """``a,b,[1, 2],"x,y"`` -> ['a', 'b', '[1, 2]', '"x,y"'] (commas inside brackets or quotes kept)."""
    out, cur, depth, quote = [], [], 0, None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
            cur.append(ch)
        elif ch in "[{":
            depth += 1
            cur.append(ch)
        elif ch in "]}":
            depth -= 1
            cur.append(ch)
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_value(text: str):
    """A TOML value (number, boolean, quoted string, array, inline table); a bare word is a string."""
    from taichi_apic.scene.loader import tomllib
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_path(key: str, opt: str):
    """``bodies[0].ppc`` -> ['bodies', 0, 'ppc']."""
    steps = []
    for part in key.split("."):
        m = _STEP.match(part)
        if not m:
            raise UsageError(f"{opt}: {key!r} is not a key path; allowed: names joined by '.', an array entry "
                             f"as name[i], e.g. time.cfl, bodies[0].ppc, materials.jelly.E")
        steps.append(m.group(1))
        steps += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return steps


def _path_text(steps):
    s = ""
    for st in steps:
        s += f"[{st}]" if isinstance(st, int) else (("." if s else "") + st)
    return s


def _kind(v):
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    return "a table"


def set_path(data, steps, value, opt):
    """Set ``data[steps...] = value``; a missing table is created; a missing array entry or a
    step through a non-table is a one-line UsageError naming ``opt``."""
    node = data
    for i, st in enumerate(steps):
        here = _path_text(steps[:i + 1])
        last = i == len(steps) - 1
        if isinstance(st, int):
            if not isinstance(node, list):
                raise UsageError(f"{opt}: {_path_text(steps[:i])} is {_kind(node)}, not an array of tables; "
                                 f"allowed: an index into an array the scene has, e.g. bodies[0]")
            if st >= len(node):
                n = len(node)
                raise UsageError(f"{opt}: {here} does not exist: the scene's {_path_text(steps[:i])} has {n} "
                                 f"entr{'y' if n == 1 else 'ies'}; allowed: "
                                 + (f"indices 0..{n - 1}" if n else "none (declare one in the scene file)"))
        else:
            if not isinstance(node, dict):
                raise UsageError(f"{opt}: {_path_text(steps[:i])} is {_kind(node)}, not a table, so it has no "
                                 f"key {st!r}; allowed: a path through tables, e.g. materials.<name>.E")
        if last:
            node[st] = value
            return
        if isinstance(st, str) and st not in node:
            if isinstance(steps[i + 1], int):
                raise UsageError(f"{opt}: {here} does not exist in the scene, so {here}[{steps[i + 1]}] cannot "
                                 f"be set; allowed: an index into an array the scene has, e.g. bodies[0]")
            node[st] = {}
        node = node[st]


def parse_sets(sets):
    """``--set`` texts -> [(key, [(value_text, [(steps, value), ...]), ...]), ...]."""
    from taichi_apic.effects import transfer_settings
    out, seen = [], set()
    for text in sets:
        opt = f"--set {text}"
        key, eq, rhs = text.partition("=")
        key = key.strip()
        if not eq or not key or not rhs.strip():
            raise UsageError(f"--set: {text!r} is not KEY=V1,V2,...; allowed: e.g. --set time.cfl=0.25,0.5 "
                             f"or --set transfer=pic,flip0.95,apic")
        if key in seen:
            raise UsageError(f"{opt}: {key} is given by another --set too; allowed: each key once, "
                             f"its values in one comma list")
        seen.add(key)
        texts = split_values(rhs)
        if any(t == "" for t in texts):
            raise UsageError(f"{opt}: an empty value in {rhs!r}; allowed: a comma list of values")
        if len(set(texts)) != len(texts):
            raise UsageError(f"{opt}: a value is given twice; allowed: distinct values")
        values = []
        if key == "transfer":
            for t in texts:
                try:
                    settings = transfer_settings(t)
                except ValueError as e:
                    raise UsageError(f"{opt}: {e}") from None
                values.append((t, [(["transfer", k], v) for k, v in settings.items()]))
        else:
            steps = parse_path(key, opt)
            values = [(t, [(steps, parse_value(t))]) for t in texts]
        out.append((key, values, opt))
    return out


def set_values(data, texts):
    """``--set KEY=VALUE`` texts of ``run`` and ``check`` (one value each) applied to a scene's
    TOML data, with the sweep's key paths, values and one-line refusals."""
    for key, values, opt in parse_sets(texts):
        if len(values) != 1:
            raise UsageError(f"{opt}: {len(values)} values; allowed: one value a key here "
                             f"(taichi-apic sweep runs a list of them)")
        for steps, v in values[0][1]:
            set_path(data, steps, v, opt)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", text).strip("_") or "_"


def build_variants(base: dict, sets, frames=None):
    """[(name, {key: value_text}, data)] in product order; the paths are checked here."""
    out, names = [], set()
    combos = itertools.product(*[[(key, t, a, opt) for t, a in values] for key, values, opt in sets])
    for combo in combos:
        data = copy.deepcopy(base)
        values = {}
        for key, t, assigns, opt in combo:
            for steps, v in assigns:
                set_path(data, steps, copy.deepcopy(v), opt)
            values[key] = t
        if frames is not None:
            set_path(data, ["time", "frames"], frames, "--frames")
        set_path(data, ["output", "video"], "none", "output.video")
        name = "__".join(_safe(f"{k}={t}") for k, t in values.items()) or "base"
        name = name[:180]
        if name in names:
            k = 2
            while f"{name}~{k}" in names:
                k += 1
            name = f"{name}~{k}"
        names.add(name)
        out.append((name, values, data))
    return out


def label_of(values: dict) -> str:
    return " ".join(f"{k}={t}" for k, t in values.items()) or "(the scene as written)"


def scene_hash(data) -> str:
    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------- one variant (any process)
def _plain(v):
    if isinstance(v, bool):
        return v
    if isinstance(v, int):
        return int(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return str(v)


def summary_of(r) -> dict:
    """The summary row of one ``compare.run_variant`` result (timings and metrics, plain data)."""
    from taichi_apic.compare import summarize
    nan = float("nan")
    rows = r["rows"]
    if rows:
        s = summarize(r)
        metrics = {k: _plain(s[k]) for k in METRIC_KEYS}
        t_end = float(rows[-1]["time"])
    else:           # the guard stopped it at the initial state
        metrics = {k: (0 if k.endswith("_points") else nan) for k in METRIC_KEYS}
        t_end = 0.0
    for k in ("front_points", "height_points"):
        metrics[k] = int(metrics[k])
    wall = float(r["wall"])
    return dict(status=str(r["status"]), particles=int(r["n"]), frames=int(r["frames"]), sim_time=t_end,
                wall_s=wall, cpu_s=float(r["cpu"]), wall_per_sim_s=wall / t_end if t_end > 0 else nan,
                compile_s=float(r["compile"]), **metrics)


def run_one(data, source, name, images=False, reuse=None):
    """Run one variant (the serial path calls this in-process, a Dask worker in its own runtime):
    the guard on, its files written to a temporary folder and returned with the summary row
    ({'summary': {...}, 'files': {relative path: bytes}}); nothing is written where the client
    writes.  ``reuse``: ``compare.Reuse``, the last variant's Simulation carried over."""
    from taichi_apic.compare import run_variant
    from taichi_apic.scene.loader import scene_from_dict, scene_to_toml
    scene = scene_from_dict(data, source=source)
    with tempfile.TemporaryDirectory(prefix="taichi_apic_sweep_") as tmp:
        r = run_variant(name, name, scene, tmp, True, images=images, guard=True,
                        diagnostics_csv=os.path.join(tmp, "diagnostics.csv"), reuse=reuse)
        summary = summary_of(r)
        files = {"scene.toml": scene_to_toml(scene).encode()}
        for root, _dirs, names in os.walk(tmp):
            for n in names:
                p = os.path.join(root, n)
                with open(p, "rb") as f:
                    files[os.path.relpath(p, tmp).replace(os.sep, "/")] = f.read()
    return {"summary": summary, "files": files}


# ---------------------------------------------------------------------------- client-side files
def _text(v):
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(float(v))
    return "" if v is None else str(v)


def read_summary(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_summary_csv(path, rows, columns):
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in columns})
    data = buf.getvalue().encode()
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_variant_files(out, name, files):
    """``out/variants/<name>/`` from the task's files: built under a temporary name, renamed."""
    vdir = os.path.join(out, "variants")
    os.makedirs(vdir, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{name[:40]}.", dir=vdir)
    for rel, data in files.items():
        p = os.path.join(tmp, *rel.split("/"))
        os.makedirs(os.path.dirname(p), exist_ok=True)
        with open(p, "wb") as f:
            f.write(data)
    final = os.path.join(vdir, name)
    if os.path.exists(final):
        old = tempfile.mkdtemp(prefix=f".{name[:40]}.old.", dir=vdir)
        os.rmdir(old)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def num(row, key):
    try:
        return float(row.get(key, ""))
    except (TypeError, ValueError):
        return float("nan")


def metric_error(row, metric):
    key, err = METRICS[metric] if metric in METRICS else (metric, lambda v: v)
    v = num(row, key)
    return err(v) if math.isfinite(v) else float("nan")


def front_of(rows, metric):
    """Indices (into rows) of the Pareto front of (wall_s, error) over the ok rows."""
    from taichi_apic.studies.report import pareto
    idx = [i for i, r in enumerate(rows) if r.get("status") == "ok"
           and math.isfinite(num(r, "wall_s")) and math.isfinite(metric_error(r, metric))]
    pts = [(num(rows[i], "wall_s"), metric_error(rows[i], metric)) for i in idx]
    return [idx[j] for j in pareto(pts)]


def _g(v, spec=".4g"):
    return format(v, spec) if isinstance(v, float) and math.isfinite(v) else "–"


def write_markdown(path, rows, keys, metrics, front):
    head = (list(keys) + ["status", "particles", "wall s", "CPU s", "wall s / sim s"]
            + [m + UNITS.get(m, "") for m in metrics] + ["Pareto"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    notes = []
    for i, r in enumerate(rows):
        status = r.get("status", "")
        if status != "ok":
            notes.append(status)
            status = f"failed [{len(notes)}]"
        cells = [r.get(k, "") for k in keys] + [status, r.get("particles", ""), _g(num(r, "wall_s"), ".3f"),
                                                _g(num(r, "cpu_s"), ".3f"), _g(num(r, "wall_per_sim_s"), ".3f")]
        for m in metrics:
            key = METRICS[m][0] if m in METRICS else m
            cells.append(_g(num(r, key)))
        cells.append("◆" if i in front else "")
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    if front:
        lines += ["", f"◆: the Pareto front of {metrics[0]} error against wall time (no variant is both faster "
                      f"and more accurate)."]
    if notes:
        lines.append("")
        lines += [f"[{k + 1}] {n}" for k, n in enumerate(notes)]
    text = "\n".join(lines) + "\n"
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)
    return text


def write_plot(path, rows, labels, metric, front, title=None):
    """``pareto.png``: the first metric's error against wall time; None, or why it was skipped."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib is not installed (pip install matplotlib): no pareto.png"
    pts = [(i, num(r, "wall_s"), metric_error(r, metric)) for i, r in enumerate(rows)
           if r.get("status") == "ok"]
    pts = [(i, x, y) for i, x, y in pts if math.isfinite(x) and math.isfinite(y)]
    if not pts:
        return "no finished variant has a finite wall time and error: no pareto.png"
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    ax.scatter([x for _, x, _ in pts], [y for _, _, y in pts], color="#4a78b5", zorder=3)
    for i, x, y in pts:
        ax.annotate(labels[i], (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7,
                    color="#b03030" if i in front else "#333333")
    fx = sorted((num(rows[i], "wall_s"), metric_error(rows[i], metric)) for i in front)
    if fx:
        ax.step([x for x, _ in fx], [y for _, y in fx], where="post", color="#b03030", lw=1.5,
                label="Pareto front", zorder=2)
        ax.scatter([x for x, _ in fx], [y for _, y in fx], facecolors="none", edgecolors="#b03030", s=90, zorder=4)
        ax.legend(loc="best", fontsize=8)
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
    plain = FuncFormatter(lambda v, _pos: f"{v:.3g}")
    for axis, vals in ((ax.xaxis, [x for _, x, _ in pts]), (ax.yaxis, [y for _, _, y in pts])):
        if min(vals) > 0:
            (ax.set_xscale if axis is ax.xaxis else ax.set_yscale)("log")
            narrow = max(vals) < 10 * min(vals)         # within a decade: label 2, 3, 5 x 10^k plainly
            axis.set_minor_locator(LogLocator(subs=(2.0, 3.0, 5.0)))
            axis.set_minor_formatter(plain if narrow else NullFormatter())
            axis.set_major_formatter(plain)
    ax.margins(x=0.25, y=0.15)
    if title:
        ax.set_title(title, fontsize=9)
    ax.set_xlabel("wall time of the steps (s)")
    ax.set_ylabel(f"{metric} error")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    tmp = f"{path}.tmp.{os.getpid()}.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return None


# ---------------------------------------------------------------------------- the command
def default_metrics(scene):
    from taichi_apic.validation import DamBreak
    m = ["energy_kept", "angular_momentum_kept", "volume_drift"]
    if scene.solver == "fluid":
        m.append("max_divergence")
    if DamBreak.of(scene) is not None:
        m.append("front_rms")
    return m


def _error_text(exc) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"


def _error_row(exc):
    return {"status": f"error: {exc['error'] if isinstance(exc, dict) else _error_text(exc)}"}


def run(args) -> int:
    from taichi_apic.scene.loader import SceneError, load_scene, scene_from_dict, tomllib
    base_scene = load_scene(args.scene)
    with open(args.scene, "rb") as f:
        base = tomllib.load(f)
    if args.frames is not None and args.frames < 1:
        raise UsageError(f"--frames: {args.frames} is below 1; allowed: an integer >= 1")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads: {args.threads} is below 1; allowed: an integer >= 1")
    metrics = args.metrics or default_metrics(base_scene)
    for m in metrics:
        if m not in METRICS and m not in METRIC_KEYS:
            raise UsageError(f"--metric: {m!r} is not a metric; allowed: {', '.join(METRICS)}")
    sets = parse_sets(args.sets)
    keys = [k for k, _v, _o in sets]
    variants = build_variants(base, sets, args.frames)
    scenes = []
    for name, values, data in variants:      # every variant checked before anything runs
        try:
            scenes.append(scene_from_dict(copy.deepcopy(data), source=args.scene))
        except SceneError as e:
            raise UsageError(f"variant {label_of(values)}: {e}") from None
    arch = args.arch or scenes[0].output.arch
    out = args.out or os.path.join("out", f"sweep_{base_scene.name}")
    try:
        os.makedirs(os.path.join(out, "variants"), exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".write_test.", delete=True)
        probe.close()
    except OSError as e:
        raise UsageError(f"--out: cannot write to {out} ({e.strerror or e}); allowed: a writable folder") from None
    path = os.path.join(out, "summary.csv")
    columns = ["variant"] + keys + HEAD[1:] + TAIL

    # resume: rows of this sweep's variants with the same scene are kept and skipped
    by_name = {}
    for r in read_summary(path):
        by_name[r.get("variant", "")] = r
        for c in r:
            if c and c not in columns:
                columns.insert(columns.index("status"), c)
    hashes = {name: scene_hash(data) for name, _v, data in variants}
    todo = [k for k, (name, _v, _d) in enumerate(variants)
            if args.no_resume or name not in by_name or by_name[name].get("scene_hash") != hashes[name]
            or by_name[name].get("status", "").startswith("error:")]
    order = [name for name, _v, _d in variants]

    def save(name, values, row):
        by_name[name] = dict(row, variant=name, scene_hash=hashes[name], **values)
        rows = [by_name[n] for n in order if n in by_name] + [r for n, r in by_name.items() if n not in order]
        write_summary_csv(path, [{c: _text(v) for c, v in r.items()} for r in rows], columns)

    total = len(variants)
    done = resumed = total - len(todo)
    failed = sum(by_name[n].get("status") != "ok" for n in order if n in by_name and order.index(n) not in todo)
    quiet = args.quiet
    if not quiet and done:
        print(f"sweep: {done} of {total} variants already in {path} (resumed; --no-resume reruns them)",
              file=sys.stderr, flush=True)
    t0 = time.perf_counter()

    def finished(k, res):
        nonlocal done, failed
        name, values, _data = variants[k]
        if isinstance(res, Exception) or "error" in res:
            row = _error_row(res)
        else:
            write_variant_files(out, name, res["files"])
            row = res["summary"]
        save(name, values, row)
        done += 1
        ok = row["status"] == "ok"
        failed += 0 if ok else 1
        if not quiet:
            what = "ok" if ok else row["status"]
            wall = f"  wall {row['wall_s']:.2f} s, CPU {row['cpu_s']:.2f} s" if ok else ""
            elapsed = time.perf_counter() - t0
            ran, left = done - resumed, total - done
            # the variants left at this process's pace so far (a rough guide: variants differ)
            eta = f", about {_clock(elapsed / ran * left)} left" if left and ran else ""
            print(f"sweep [{done}/{total}] {label_of(values)}: {what}{wall}  ({failed} failed, "
                  f"{elapsed:.0f} s{eta})", file=sys.stderr, flush=True)

    try:
        builds = _run_todo(args, variants, todo, arch, finished, scenes)
    except KeyboardInterrupt:
        print(f"\ninterrupted: {done} of {total} variants are in {path}; the same command continues "
              f"from there", file=sys.stderr)
        return 130

    rows = [by_name[n] for n in order]
    labels = [", ".join(v.values()) or n for n, v, _d in variants]
    front = front_of(rows, metrics[0])
    text = write_markdown(os.path.join(out, "summary.md"), rows, keys, metrics, front)
    note = write_plot(os.path.join(out, "pareto.png"), rows, labels, metrics[0], front,
                      title=f"{base_scene.name}: {metrics[0]} error against cost, {total} variants"
                      + (f"\npoints: {', '.join(keys)}" if keys else ""))
    if not quiet:
        print(text)
        built = "" if builds is None else f", {builds} Simulation{'s' if builds != 1 else ''} built"
        print(f"wrote {out}/summary.csv, summary.md" + ("" if note else ", pareto.png")
              + f", variants/ ({total} variants, {sum(r.get('status') != 'ok' for r in rows)} failed{built})")
        if note:
            print(f"note: {note}")
    return 0


def run_batch(items, arch="cpu", threads=1):
    """Dask task (in a fresh runtime): variants of one reuse group (``items``: ``run_one``'s
    arguments) one after another on one Simulation, as the serial path runs them.  Returns each
    variant's result, or ``{"error": text}`` for one that raised (an exception object inside a
    result would have to unpickle on the client, which this project's errors do not); the
    others go on, the next built anew on a fresh runtime."""
    from taichi_apic.compare import Reuse
    from taichi_apic.studies.distributed import fresh_runtime
    reuse = Reuse(new_program=lambda: fresh_runtime(arch, threads), program_is_fresh=True)
    out = []
    for data, source, name, images in items:
        try:
            out.append(run_one(data, source, name, images, reuse=reuse))
        except Exception as e:
            reuse.drop()
            out.append({"error": _error_text(e)})
    return out


def split_for_workers(groups, workers):
    """``groups`` with the largest halved until there are at least ``workers`` tasks (or every
    group is one variant): fewer Simulations where the workers have a task each anyway."""
    groups = [list(g) for g in groups]
    while len(groups) < workers:
        big = max(range(len(groups)), key=lambda i: len(groups[i]))
        g = groups[big]
        if len(g) < 2:
            break
        half = (len(g) + 1) // 2
        groups[big:big + 1] = [g[:half], g[half:]]
    return groups


def reuse_groups(scenes, todo):
    """``todo`` (variant indices) in groups that can run on one Simulation (``compare.Reuse``):
    the same built part (``Simulation.built_part``) and densities; groups in order of their first
    variant, each in the variants' order."""
    from taichi_apic.simulation import Simulation
    keys, groups = [], []
    for k in todo:
        sc = scenes[k]
        key = (Simulation.built_part(sc), tuple(float(m.density) for m in sc.materials))
        if key in keys:
            groups[keys.index(key)].append(k)
        else:
            keys.append(key)
            groups.append([k])
    return groups


def _run_todo(args, variants, todo, arch, finished, scenes):
    """Run the variants ``todo`` (indices) serially or on the Dask cluster asked for; ``finished(k, result
    or exception)`` as each ends.  Serially, the variants of a group (``reuse_groups``) run one
    after another on one Simulation, unless ``--no-reuse``; on a cluster each group is a task
    (``run_batch``), the largest halved while workers would be idle.  Returns how many
    Simulations the serial path built (None on a cluster)."""
    from taichi_apic.studies.accuracy import cluster_of
    cluster = cluster_of(args) if todo else None
    no_reuse = getattr(args, "no_reuse", False)
    if cluster is not None:
        from taichi_apic.studies.distributed import map_calls
        with cluster:
            # a task per reuse group, halved while workers would be left without one
            tasks = [[k] for k in todo] if no_reuse else split_for_workers(reuse_groups(scenes, todo), cluster.workers)
            threads = args.threads or 1
            arg_list = [([(variants[k][2], args.scene, variants[k][0], args.images) for k in t], arch, threads)
                        for t in tasks]
            for i, res in map_calls(cluster, run_batch, arg_list, arch=arch, threads=threads):
                for k, r in zip(tasks[i], res if isinstance(res, list) else [res] * len(tasks[i])):
                    finished(k, r)
        return None
    if not todo:
        return 0
    from taichi_apic.compare import Reuse
    from taichi_apic.studies.distributed import fresh_runtime
    # a Simulation is built on a fresh Taichi program, as a Dask task's is: its fields get
    # the SNode ids a new process gives them, so kernels another build compiled load from
    # the cache; the variants of a group then run on it, updated and reset, loading nothing
    reuse = Reuse(new_program=lambda: fresh_runtime(arch, args.threads))
    order = [[k] for k in todo] if no_reuse else reuse_groups(scenes, todo)
    for group in order:
        reuse.drop()
        for k in group:
            name, _values, data = variants[k]
            try:
                res = run_one(data, args.scene, name, args.images, reuse=reuse)
            except Exception as e:      # recorded, as a failed task on a worker is; the others go on
                reuse.drop()
                res = e
            finished(k, res)
    return reuse.builds
