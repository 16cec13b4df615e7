"""Benchmark: the step of shipped scenes, serial loops against the thread pool, or this
checkout against another.

Each measurement is a fresh process that builds the scene's simulation, runs one frame
(compile and warm-up, not timed), then ``--frames`` frames timed: simulation only, no
rendering or output.  It prints milliseconds per substep and seconds per frame.  The
configurations alternate ``--rounds`` times (so slow minutes of a shared machine hit
both), and the table gives each one's lowest and median time per substep.

    python tools/bench_scene.py [--scenes snow_3d,jelly_3d] [--frames 3] [--rounds 2]
                                [--loops serial,parallel] [--against DIR[,DIR]]

``--loops`` lists the loop modes to compare (``runtime.serial_loops``' choice when left
out: ``auto``); ``--against DIR[,DIR...]`` adds other checkouts (older commits, say:
``git worktree add DIR REV``), each imported from its DIR with this environment's Python.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def worker(root, scene, frames, loops):
    sys.path.insert(0, root)
    from taichi_apic import runtime
    runtime.init("cpu", "f32")
    import taichi as ti
    from taichi_apic.scene.loader import load_scene
    from taichi_apic.simulation import Simulation
    kw = {} if loops == "auto" else {"loops": loops}
    sim = Simulation(load_scene(os.path.join(root, "scenes", scene + ".toml")), **kw)
    sim.advance_frame()
    ti.sync()
    steps = 0
    t = time.perf_counter()
    for _ in range(frames):
        steps += sim.advance_frame()[0]
    ti.sync()
    el = time.perf_counter() - t
    print("RESULT " + json.dumps({"ms_substep": el / steps * 1e3, "s_frame": el / frames,
                                  "loops": sim.solver.loops,
                                  "team": bool(getattr(sim.solver, "teamed", False))}))


def measure(root, scene, frames, loops):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", root, "--scenes", scene,
           "--frames", str(frames), "--loops", loops]
    out = subprocess.run(cmd, capture_output=True, text=True)
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{scene} ({root}, {loops}) failed:\n{out.stderr[-2000:]}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="snow_3d,jelly_3d,mixer_3d")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--loops", default="auto", help="comma-separated: auto, serial, parallel")
    ap.add_argument("--against", help="other checkouts to time beside this one (comma-separated)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.worker, a.scenes, a.frames, a.loops)
        return
    trees = [ROOT] + ([os.path.abspath(d) for d in a.against.split(",")] if a.against else [])
    configs = [(t, m) for t in trees for m in a.loops.split(",")]
    print(f"# step of shipped scenes: {a.frames} frames timed after one, {a.rounds} rounds alternating, "
          f"load average {os.getloadavg()[0]:.2f}")
    print("| scene | tree | loops | ms/substep (lowest / median) | s/frame (median) |")
    print("|---|---|---|---|---|")
    for scene in a.scenes.split(","):
        res = {c: [] for c in configs}
        for r in range(a.rounds):
            for c in (configs if r % 2 == 0 else configs[::-1]):
                res[c].append(measure(c[0], scene, a.frames, c[1]))
        for (tree, mode), rs in res.items():
            ms = [x["ms_substep"] for x in rs]
            how = rs[0]["loops"] + (", one team" if rs[0]["team"] else "")
            name = "this" if tree == ROOT else tree
            print(f"| {scene} | {name} | {how} | {min(ms):.2f} / {statistics.median(ms):.2f} | "
                  f"{statistics.median(x['s_frame'] for x in rs):.3f} |", flush=True)
    print(f"# load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
