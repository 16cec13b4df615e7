"""How long a study would take on N Dask workers, from the task times one run measured.

    .venv/bin/python tools/project_cluster.py out/accuracy_quick [--workers 1,2,16,64]

Reads ``DIR/tasks.csv`` (one line per task of a distributed study: its seconds and its
configurations, written by ``study accuracy --workers``) and schedules the tasks longest
first onto the least loaded worker (``studies.distributed.projection``; such a schedule is
within 4/3 of the best one).  Prints, per worker count, the projected wall time and the
speed-up over one worker; the longest task is the floor no cluster size goes below.
The tasks' seconds were measured on the machine that ran them, each worker on one thread.
"""
import argparse
import csv
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from taichi_apic.studies.distributed import projection  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir", help="the study's output folder (holds tasks.csv)")
    p.add_argument("--workers", default="1,2,4,16,64", help="comma list of worker counts")
    a = p.parse_args(argv)
    path = os.path.join(a.dir, "tasks.csv")
    if not os.path.exists(path):
        print(f"{path}: file not found; allowed: the folder of a study run with --workers", file=sys.stderr)
        return 2
    with open(path, newline="") as f:
        seconds = [float(r["seconds"]) for r in csv.DictReader(f) if r["seconds"] not in ("", "nan")]
    if not seconds:
        print(f"{path}: no finished task", file=sys.stderr)
        return 2
    one = projection(seconds, 1)
    print(f"{len(seconds)} tasks, {one:.1f} s in all, the longest {max(seconds):.1f} s")
    print("| workers | projected wall s | speed-up |")
    print("|---|---|---|")
    for n in (int(x) for x in a.workers.split(",")):
        t = projection(seconds, n)
        print(f"| {n} | {t:.1f} | {one / t:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
