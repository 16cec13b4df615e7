"""Benchmark: a playground slider's change, taken by the built solver against a rebuilt one.

For each scene, one process builds the playground's Simulation, runs a frame, then alternates
``--rounds`` times: another E for the scene's first solid (or another gravity, for a scene
without one) taken in place (``Simulation.update``: the kernels read it from the solver's
table) and the same kind of change by a new solver keeping the particles
(``Simulation.rebuild``, what every material and gravity slider did before: Taichi names a
kernel's fields by their ids, so a new solver compiles its kernels again).  Each time is the
change plus the next frame, as the user waits for it; the table gives medians and their ratio.

    python tools/bench_playground.py [--scenes jelly_drop_2d,jelly_3d,dam_break_2d] [--rounds 3]
"""
import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="jelly_drop_2d,jelly_3d,dam_break_2d")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    from taichi_apic import runtime
    runtime.init("cpu", "f32")
    from taichi_apic.playground import with_values
    from taichi_apic.scene.loader import load_scene
    from taichi_apic.simulation import Simulation
    print(f"# playground slider: change + next frame, {a.rounds} rounds alternating, one process, "
          f"load average {os.getloadavg()[0]:.2f}")
    print("| scene | slider | in place (s, median) | rebuilt (s, median) | rebuilt / in place |")
    print("|---|---|---|---|---|")
    for name in a.scenes.split(","):
        scene = load_scene(os.path.join(ROOT, "scenes", name + ".toml"))
        sim = Simulation(scene)
        sim.advance_frame()
        solids = [m.name for m in scene.materials if m.model != "water"]
        key = f"materials.{solids[0]}.E" if solids else f"gravity[{scene.dim - 1}]"
        base = scene.material(solids[0]).E if solids else scene.gravity[-1]
        times = {"update": [], "rebuild": []}
        for r in range(2 * a.rounds):
            how = ("update", "rebuild")[r % 2]
            changed = with_values(sim.scene, {key: base * (1.0 + 0.05 * (r + 1))})
            t = time.perf_counter()
            getattr(sim, how)(changed)
            sim.advance_frame()
            times[how].append(time.perf_counter() - t)
        u, b = (statistics.median(times[h]) for h in ("update", "rebuild"))
        print(f"| {name} | {key} | {u:.2f} | {b:.2f} | {b / u:.1f}x |", flush=True)
    print(f"# load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
