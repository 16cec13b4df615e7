"""Where a run's start-up goes, kernel by kernel: Taichi's AST-to-IR pass and each first launch.

Runs a ``taichi-apic`` command in this process (the arguments are the CLI's) and times, for
every kernel, the AST-to-IR pass of Taichi's front end (``Kernel.materialize``, which runs on a
cache hit too: the kernel's cache key is a hash of that IR) and its first launch (a compile, or
a load from the offline cache and its JIT, plus that launch's own work), then prints the totals
and the kernels that cost most, in CPU seconds of this process (``time.process_time``: a
busy or stolen CPU does not inflate them as it does wall time; the command's wall time is
printed too).  Point ``TI_OFFLINE_CACHE_FILE_PATH`` at an empty folder for a
cold start, run the command twice for a warm one.

    python tools/kernel_times.py run scenes/snow_3d.toml --frames 1 --video none --out /tmp/k --overwrite
    python tools/kernel_times.py --top 12 run scenes/dam_break_3d.toml --frames 1 --video none --out /tmp/k --overwrite
"""
import collections
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv):
    top = 8
    if argv[:1] == ["--top"]:
        top, argv = int(argv[1]), argv[2:]
    sys.path.insert(0, ROOT)
    import taichi.lang.kernel_impl as ki
    front, first = collections.Counter(), collections.Counter()
    launched = set()
    materialize, launch = ki.Kernel.materialize, ki.Kernel.launch_kernel

    def timed_materialize(self, *a, **k):
        t = time.process_time()
        try:
            return materialize(self, *a, **k)
        finally:
            front[self.func.__name__] += time.process_time() - t

    def timed_launch(self, t_kernel, *a):
        if id(t_kernel) in launched:
            return launch(self, t_kernel, *a)
        launched.add(id(t_kernel))
        t = time.process_time()
        try:
            return launch(self, t_kernel, *a)
        finally:
            first[self.func.__name__] += time.process_time() - t

    ki.Kernel.materialize, ki.Kernel.launch_kernel = timed_materialize, timed_launch
    from taichi_apic.cli import main as cli
    t0, c0 = time.perf_counter(), time.process_time()
    rc = cli(argv)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"# the command: {wall:.2f} s wall, {cpu:.2f} s CPU (exit {rc}); AST-to-IR {sum(front.values()):.2f} s CPU "
          f"over {len(front)} kernels; first launches {sum(first.values()):.2f} s CPU")
    print("| kernel | AST-to-IR (CPU s) | first launch (CPU s) |")
    print("|---|---|---|")
    names = sorted(set(front) | set(first), key=lambda n: -(front[n] + first[n]))
    for n in names[:top]:
        print(f"| {n} | {front[n]:.3f} | {first[n]:.3f} |")
    return rc


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
