"""Benchmark: the MAC fluid solver on the dam break (in a square / cubic tank), per grid size.

For each grid: time per step split by stage (P2G, projection, G2P, the rest, then
every stage on its own with the P2G mode and its re-sorts), steps per second without
the per-stage syncs, and for the pressure solve the iterations and time of Jacobi,
CG and MGPCG at the same tolerance, all in one run.  Each solver configuration
compiles once (excluded: 3 warm-up steps).

    python tools/bench_fluid.py [--grids 64,128,256,512] [--grids3d 32,64,96] [--steps 20] [--tol 1e-5]
                                [--kinds jacobi,cg,mgpcg] [--p2g binned|atomic]
"""
import argparse
import os
import statistics
import sys
import time
from dataclasses import replace

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def load(name, grid, kind, tol):
    """The scene in a square (cubic) domain of its longest side, so --grids N means N^dim cells."""
    from taichi_apic.scene.loader import apply_overrides, load_scene
    sc = load_scene(os.path.join(ROOT, "scenes", name))
    side = max(sc.domain.size)
    sc = replace(sc, domain=replace(sc.domain, size=(side,) * sc.dim))
    sc = apply_overrides(sc, grid=grid)
    return replace(sc, pressure=replace(sc.pressure, kind=kind, tol=tol, max_iters=2000))


def run_steps(sim, n):
    import taichi as ti
    tm = sim.scene.time
    out = []
    for _ in range(n):
        dt = sim.solver.stable_dt(tm.cfl, tm.wave_cfl, tm.max_dt)
        sim.substep(dt)
        out.append(dict(sim.solver.diagnostics()))
    ti.sync()
    return out


def measure(scene, steps, stages=True, p2g_mode=None):
    from taichi_apic.simulation import Simulation
    sim = Simulation(scene, p2g_mode=p2g_mode)
    t0 = time.perf_counter()
    run_steps(sim, 3)                       # compile, and let the column start moving
    compile_s = time.perf_counter() - t0
    sim.stage_timing = stages
    sim.stage_seconds = {k: 0.0 for k in sim.stage_seconds}
    b = getattr(sim.solver, "binning", None)
    sim.sorts0 = b.sorts if b is not None else 0
    t0 = time.perf_counter()
    extra = run_steps(sim, steps)
    wall = time.perf_counter() - t0
    return sim, wall / steps, compile_s, extra


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="64,128,256,512")
    ap.add_argument("--grids3d", default="32,64,96")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--tol", type=float, default=1e-5)
    ap.add_argument("--kinds", default="jacobi,cg,mgpcg")
    ap.add_argument("--p2g", default=None, choices=("binned", "atomic"),
                    help="P2G mode (default: the Simulation's, binned on CPU)")
    a = ap.parse_args()
    from taichi_apic import runtime
    runtime.init("cpu", "f32")
    cases = [("dam_break_2d.toml", int(g)) for g in a.grids.split(",") if g] + \
            [("dam_break_3d.toml", int(g)) for g in a.grids3d.split(",") if g]
    print(f"# MAC fluid benchmark (dam break, f32, CPU, {os.cpu_count()} threads, {a.steps} steps after 3 warm-up, "
          f"pressure tol {a.tol:g})")
    print()
    print("| scene | grid | particles | ms/step (stage sum) | P2G | project | G2P | other | steps/s | compile s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    solver_rows = []
    stage_rows = []
    for name, g in cases:
        sc = load(name, g, "mgpcg", a.tol)
        sim, per_step, comp, _ = measure(sc, a.steps, stages=True, p2g_mode=a.p2g)
        st = {k: 1e3 * v / a.steps for k, v in sim.stage_seconds.items()}
        b = getattr(sim.solver, "binning", None)
        sorts = (b.sorts - sim.sorts0) if b is not None else 0
        stage_rows.append((name[:-5], "x".join(map(str, sc.domain.cells)), sim.solver.p2g_mode, sorts, st))
        total = sum(st.values())
        other = total - st.get("p2g", 0) - st.get("project", 0) - st.get("g2p", 0)
        _, plain, _, _ = measure(sc, a.steps, stages=False, p2g_mode=a.p2g)
        cells = "x".join(map(str, sc.domain.cells))
        print(f"| {name[:-5]} | {cells} | {sim.n_particles} | {total:.1f} | {st.get('p2g', 0):.1f} | "
              f"{st.get('project', 0):.1f} | {st.get('g2p', 0):.1f} | {other:.1f} | {1.0 / plain:.1f} | {comp:.1f} |",
              flush=True)
        for kind in a.kinds.split(","):
            sck = load(name, g, kind, a.tol)
            _, _, _, extra = measure(sck, max(5, a.steps // 2), stages=False, p2g_mode=a.p2g)
            its = [e["pressure_iters"] for e in extra]
            secs = [e["pressure_seconds"] for e in extra]
            res = [e["pressure_residual"] for e in extra]
            n_cells = 1
            for c in sck.domain.cells:
                n_cells *= c
            solver_rows.append((name[:-5], cells, n_cells, kind, statistics.median(its), max(res),
                                1e3 * statistics.median(secs)))
    print()
    names = []
    for *_, st in stage_rows:
        names += [k for k in st if k not in names]
    print(f"ms per stage (P2G includes its re-sorts, counted over the {a.steps} timed steps):")
    print()
    print("| scene | grid | P2G mode | sorts | " + " | ".join(names) + " |")
    print("|---|---|---|---|" + "---|" * len(names))
    for sc, cells, mode, sorts, st in stage_rows:
        print(f"| {sc} | {cells} | {mode} | {sorts} | " + " | ".join(f"{st.get(k, 0):.2f}" for k in names) + " |")
    print()
    print(f"| scene | grid | cells | solver | iterations (median) | worst residual | solve ms (median) | ms per M cells |")
    print("|---|---|---|---|---|---|---|---|")
    for sc, cells, n, kind, it, res, ms in solver_rows:
        print(f"| {sc} | {cells} | {n} | {kind} | {it:.0f} | {res:.1e} | {ms:.2f} | {ms / n * 1e6:.0f} |")


if __name__ == "__main__":
    main()
