"""Benchmark: cold and warm start of every shipped scene, as a user runs it.

For each scene, three fresh processes of ``taichi-apic run SCENE --frames 1`` share one
new, empty Taichi offline-cache folder (``TI_OFFLINE_CACHE_FILE_PATH``):

1. cold: nothing cached, every kernel is compiled;
2. warm: the same command again, every kernel should load from the cache;
3. a third run with Taichi's debug log on, which counts the kernels compiled
   (``compile_and_cache_kernel``) and loaded from the cache (distinct keys of the
   ``from cache (key=...)`` lines, which Taichi logs again at every launch of a loaded
   kernel; ``runtime.cache_log_keys``): a warm start compiles none.

"To frame 1" is the time from starting the process to ``frames/00001.png`` (the first
simulated frame) being on disk; "process" is the whole run, exit included.

    python tools/bench_startup.py [--scenes default,jelly_3d] [--threads N]

``--against DIR`` times warm starts of this checkout and of another one side by side
instead (an older commit, say: ``git worktree add DIR REV``): each tree fills a cache of its
own with one run, then ``--rounds`` warm runs of each alternate (which goes first alternates
too), and the table gives each tree's lowest and median time to frame 1.  The other tree's
package is imported from DIR (``PYTHONPATH``), with this environment's Python.

    python tools/bench_startup.py --against /tmp/old --scenes default,jelly_3d --rounds 5

``--numbers`` adds, after the warm runs, runs of the same scene with its run-time numbers
changed (``constants.py``: every material's density, moduli and other numbers and gravity
scaled by 1 / (1 + 0.05 k), a new k each run, so that no variant ever ran before; zeros and
ones kept, as they may choose code): such a run should load every kernel from the cache.
The table gains its time to frame 1 and the kernels it compiled; with ``--against`` each
round times one variant in each tree.
"""
import argparse
import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from taichi_apic.runtime import cache_log_keys  # noqa: E402


def run_once(scene, cache, out, threads, debug=False, root=ROOT):
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=cache)
    if root != ROOT:            # that checkout's package, not the one installed from this one
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    if debug:
        env["TI_LOG_LEVEL"] = "debug"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "taichi_apic", "run", scene, "--frames", "1", "--out", out,
           "--video", "none", "--quiet"]
    if threads:
        cmd += ["--threads", str(threads)]
    t0 = time.time()
    p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    total = time.time() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{scene}: exit {p.returncode}\n{p.stderr[-3000:]}")
    frame1 = os.path.join(out, "frames", "00001.png")
    to_frame = os.stat(frame1).st_mtime - t0
    compiled, cached = cache_log_keys(p.stdout + p.stderr)
    return dict(to_frame=to_frame, total=total, compiled=len(compiled), cached=len(cached))


def variant(scene, k):
    """A copy of ``scene`` beside it (its assets' relative paths hold) with the run-time numbers
    scaled by 1 / (1 + 0.05 k); the caller removes it."""
    from dataclasses import replace

    from taichi_apic.constants import RUN_TIME_MATERIAL
    from taichi_apic.scene.loader import load_scene, scene_to_toml
    f = 1.0 / (1.0 + 0.05 * k)

    def scaled(v):
        return v if v in (0.0, 1.0) else v * f
    sc = load_scene(os.path.join(ROOT, scene))
    mats = tuple(replace(m, **{n: scaled(float(getattr(m, n))) for n in RUN_TIME_MATERIAL}) for m in sc.materials)
    sc = replace(sc, materials=mats, gravity=tuple(scaled(float(g)) for g in sc.gravity))
    path = os.path.join(ROOT, os.path.dirname(scene), f".bench_numbers_{os.getpid()}_{k}_{os.path.basename(scene)}")
    with open(path, "w") as fh:
        fh.write(scene_to_toml(sc))
    return path


def run_variant(scene, k, cache, out, threads, root=ROOT, debug=False):
    path = variant(scene, k)
    try:
        return run_once(path, cache, out, threads, debug=debug, root=root)
    finally:
        os.remove(path)


def compare(scenes, other, rounds, threads, numbers=False):
    """Warm starts of this checkout and ``other``, alternating (see the module docstring)."""
    import statistics
    trees = {"this": ROOT, "other": os.path.abspath(other)}
    print(f"# warm start, side by side: this checkout ({ROOT}) and {trees['other']}; {rounds} warm runs "
          f"of each, alternating; {os.cpu_count()} CPU threads, load average {os.getloadavg()[0]:.2f} at start")
    print("| scene | this: lowest / median to frame 1 (s) | other: lowest / median (s) | other / this (medians) |")
    print("|---|---|---|---|")
    for scene in scenes:
        tmp = tempfile.mkdtemp(prefix="ta_startup_")
        try:
            times = {t: [] for t in trees}
            for t, root in trees.items():
                run_once(scene, os.path.join(tmp, "cache_" + t), os.path.join(tmp, "out"), threads, root=root)
            varied = {t: [] for t in trees}
            for i in range(rounds):
                for t in (list(trees) if i % 2 == 0 else list(trees)[::-1]):
                    cache = os.path.join(tmp, "cache_" + t)
                    times[t].append(run_once(scene, cache, os.path.join(tmp, "out"), threads,
                                             root=trees[t])["to_frame"])
                    if numbers:
                        varied[t].append(run_variant(scene, i + 1, cache, os.path.join(tmp, "out"), threads,
                                                     root=trees[t])["to_frame"])
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        med = {t: statistics.median(v) for t, v in times.items()}
        name = os.path.splitext(os.path.basename(scene))[0]
        print(f"| {name} | {min(times['this']):.2f} / {med['this']:.2f} | {min(times['other']):.2f} / "
              f"{med['other']:.2f} | {med['other'] / med['this']:.2f}x |", flush=True)
        if numbers:
            vm = {t: statistics.median(v) for t, v in varied.items()}
            print(f"| {name}, other numbers | {min(varied['this']):.2f} / {vm['this']:.2f} | "
                  f"{min(varied['other']):.2f} / {vm['other']:.2f} | {vm['other'] / vm['this']:.2f}x |", flush=True)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", help="comma-separated scene names (default: every scenes/*.toml)")
    ap.add_argument("--threads", type=int, help="CPU threads for the runs (default: all)")
    ap.add_argument("--against", metavar="DIR", help="another checkout: warm starts of both, side by side")
    ap.add_argument("--rounds", type=int, default=5, help="warm runs of each tree with --against (default 5)")
    ap.add_argument("--numbers", action="store_true",
                    help="also run each scene with its run-time numbers changed (see above)")
    a = ap.parse_args()
    if a.scenes:
        scenes = [os.path.join("scenes", s if s.endswith(".toml") else s + ".toml") for s in a.scenes.split(",")]
    else:
        scenes = sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "scenes", "*.toml")))
    if a.against:
        return compare(scenes, a.against, a.rounds, a.threads, a.numbers)
    load = os.getloadavg()[0]
    print(f"# start-up benchmark: {os.cpu_count()} CPU threads, load average {load:.2f} at start; "
          f"`taichi-apic run SCENE --frames 1 --video none`, fresh process each, one empty cache per scene")
    extra = " other numbers: to frame 1 (s) | kernels compiled |" if a.numbers else ""
    print("| scene | cold: to frame 1 (s) | warm: to frame 1 (s) | cold / warm | warm process (s) "
          "| warm run: kernels compiled / from cache |" + extra)
    print("|---|---|---|---|---|---|" + ("---|---|" if a.numbers else ""))
    worst = 0
    for scene in scenes:
        tmp = tempfile.mkdtemp(prefix="ta_startup_")
        try:
            cache, out = os.path.join(tmp, "cache"), os.path.join(tmp, "out")
            cold = run_once(scene, cache, out, a.threads)
            warm = run_once(scene, cache, out, a.threads)
            count = run_once(scene, cache, out, a.threads, debug=True)
            other = None
            if a.numbers:       # one variant timed, another (never run either) with the debug log to count
                other = run_variant(scene, 1, cache, out, a.threads)
                other["compiled"] = run_variant(scene, 2, cache, out, a.threads, debug=True)["compiled"]
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        worst = max(worst, count["compiled"], other["compiled"] if other else 0)
        name = os.path.splitext(os.path.basename(scene))[0]
        cols = f" {other['to_frame']:.1f} | {other['compiled']} |" if other else ""
        print(f"| {name} | {cold['to_frame']:.1f} | {warm['to_frame']:.1f} | {cold['to_frame'] / warm['to_frame']:.1f}x "
              f"| {warm['total']:.1f} | {count['compiled']} / {count['cached']} |" + cols, flush=True)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")
    return 1 if worst else 0


if __name__ == "__main__":
    raise SystemExit(main())
