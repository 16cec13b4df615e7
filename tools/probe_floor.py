"""This machine's floor, measured with Taichi kernels on all threads: memory bandwidth and f32 flop rate.

* bandwidth: a STREAM triad ``a[i] = b[i] + s * c[i]`` on three f32 arrays of
  ``--mb`` MiB each (far larger than the caches), counted as STREAM counts it:
  12 bytes per element (two reads, one write; the write-allocate read is not
  counted).  Best of ``--repeats`` runs, GB/s = 1e9 bytes/s.
* flop rate: each of ``--lanes-total`` work items keeps a vector of W
  independent f32 values and applies ``x = x * a + b`` (one fused multiply-add,
  2 flops, per lane; Taichi's fast math lets LLVM contract it) ``--iters`` times;
  W = 8 ... 128 are tried (independent chains hide the FMA latency and let
  LLVM pack them into SIMD registers), the best is reported.  GFLOP/s = 1e9 flop/s.

* hand-off: what one parallel loop costs beyond its work.  Taichi's CPU back end runs each
  parallel loop of a kernel on its thread pool: the launching thread wakes the workers and
  sleeps until the last one is done.  A kernel of 8 loops of 1024 trivial iterations is timed
  against the same loops serialised (run by the launching thread alone, no hand-off); the
  difference over 8 is the hand-off of one loop, in microseconds: launched back to back
  (best of ``--repeats`` x 200 launches), and after 1 ms idle (median of 200), where a worker
  whose CPU went idle has to be woken first.

What a Taichi kernel can reach here, not the vendor's peak: these are the
denominators of the "% of floor" columns of ``tools/bench_mpm.py``; the hand-off is the cost
of each parallel pass of a substep, whatever its size.

    python tools/probe_floor.py [--arch cpu|cuda] [--mb 256] [--repeats 7] [--json]
"""
import argparse
import json
import os
import time


def probe(arch="cpu", mb=256, repeats=7, iters=4096, lanes_total=1 << 16):
    import taichi as ti
    ti.init(arch=getattr(ti, arch), default_fp=ti.f32, offline_cache=False, log_level=ti.WARN,
            unrolling_limit=0)     # the W = 128 sum unrolls on purpose
    n = mb * (1 << 20) // 4
    a = ti.field(ti.f32, n)
    b = ti.field(ti.f32, n)
    c = ti.field(ti.f32, n)

    @ti.kernel
    def init_bc():
        for i in b:
            b[i] = 1.0 + (i % 7) * 1e-3
            c[i] = 2.0 - (i % 5) * 1e-3

    @ti.kernel
    def triad(s: ti.f32):
        for i in a:
            a[i] = b[i] + s * c[i]

    init_bc()
    triad(3.0)               # compile + first touch of a
    ti.sync()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        triad(3.0)
        ti.sync()
        best = min(best, time.perf_counter() - t)
    bw = 12.0 * n / best / 1e9
    check = float(a[n // 3])

    out = ti.field(ti.f32, lanes_total)
    flops = {}
    for W in (8, 16, 32, 64, 128):
        items = lanes_total // W

        @ti.kernel
        def fma(iters: ti.i32, ka: ti.f32, kb: ti.f32):
            for t in range(items):
                x = ti.Vector([ti.cast(t * W + k, ti.f32) * 1e-6 for k in ti.static(range(W))])
                for _ in range(iters):
                    x = x * ka + kb
                out[t] = x.sum()

        fma(8, 0.999, 1e-3)
        ti.sync()
        bt = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            fma(iters, 0.999, 1e-3)
            ti.sync()
            bt = min(bt, time.perf_counter() - t0)
        flops[W] = 2.0 * items * W * iters / bt / 1e9
    w_best = max(flops, key=flops.get)
    hot, idle = handoff(ti, repeats)
    return {"arch": arch, "threads": os.cpu_count(), "triad_mib": mb, "bandwidth_gbs": bw,
            "gflops": flops[w_best], "gflops_by_width": flops, "fma_width": w_best, "triad_check": check,
            "handoff_us": hot, "handoff_idle_us": idle}


def handoff(ti, repeats, loops=8, launches=200, idle_s=1e-3):
    """(back to back, after ``idle_s`` idle): microseconds one parallel loop costs beyond its work."""
    import statistics
    h = ti.field(ti.f32, 1024)

    @ti.kernel
    def parallel():
        for _ in ti.static(range(loops)):
            for i in range(1024):
                h[i] += 1.0

    @ti.kernel
    def serial():
        for _ in ti.static(range(loops)):
            ti.loop_config(serialize=True)
            for i in range(1024):
                h[i] += 1.0

    def back_to_back(k):
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(launches):
                k()
            ti.sync()
            best = min(best, (time.perf_counter() - t) / launches)
        return best

    def after_idle(k):
        times = []
        for _ in range(launches):
            time.sleep(idle_s)
            t = time.perf_counter()
            k()
            ti.sync()
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    for k in (parallel, serial):
        k()
    ti.sync()
    hot = (back_to_back(parallel) - back_to_back(serial)) / loops * 1e6
    idle = (after_idle(parallel) - after_idle(serial)) / loops * 1e6
    return hot, idle


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--mb", type=int, default=256, help="MiB per triad array")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--iters", type=int, default=4096)
    ap.add_argument("--lanes-total", type=int, default=1 << 16)
    ap.add_argument("--json", action="store_true", help="one JSON line (what bench_mpm.py reads)")
    a = ap.parse_args()
    r = probe(a.arch, a.mb, a.repeats, a.iters, a.lanes_total)
    if a.json:
        print("FLOOR " + json.dumps(r))
        return
    widths = ", ".join(f"W={w}: {g:.1f}" for w, g in r["gflops_by_width"].items())
    print(f"# machine floor, arch={r['arch']}, {r['threads']} CPU threads, best of {a.repeats}")
    print(f"memory bandwidth (STREAM triad, 3 x {a.mb} MiB f32, 12 B/element): {r['bandwidth_gbs']:.1f} GB/s")
    print(f"f32 flop rate (FMA chains, 2 flop each): {r['gflops']:.1f} GFLOP/s  ({widths})")
    print(f"hand-off of one parallel loop: {r['handoff_us']:.0f} us back to back, "
          f"{r['handoff_idle_us']:.0f} us after 1 ms idle")


if __name__ == "__main__":
    main()
