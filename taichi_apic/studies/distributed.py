"""Studies and sweeps on Dask: the same configurations, run by worker processes anywhere.

``--workers N`` starts a local Dask cluster (``distributed.LocalCluster``) of N worker
processes, one thread each; ``--scheduler ADDRESS`` connects to a running cluster instead
(``dask scheduler`` plus ``dask worker ADDRESS --nthreads 1`` on any machines, or
dask-jobqueue's ``SLURMCluster``).  The same command runs on a laptop and on a cluster.

Units of work.  A task is one *compile group*: the configurations that share a Simulation
in the serial runner (``sweep.compile_groups``), run in the same order by a ``Runner`` in
the worker, so every row is computed exactly as the serial path computes it; the worker
returns the rows and writes nothing.  Re-timing is one task per case (its interleaving
needs all of the case's Simulations in one process).  Each task starts a fresh Taichi
runtime in its worker (``runtime.finalize`` then ``init``: the fields of earlier tasks are
freed, kernels load from the offline cache) with a fixed CPU thread count (``--threads``,
default 1), so timings are comparable between workers and with a serial ``--threads 1``.

Nothing is lost or counted twice: only the client writes ``results.csv``, one row at a time
and atomically, as tasks finish; a killed client leaves the rows written so far, and a rerun
skips them (resume).  A worker that dies mid-task has its task rerun elsewhere (Dask
reschedules the tasks of a lost worker; ``retries`` covers exceptions); a configuration
whose run fails is recorded with its status, as in the serial runner, and the others go on.
"""
import os
import sys
import time

RETRIES = 2


class ClusterError(Exception):
    """Dask is missing, or the scheduler cannot be reached (one line)."""


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ClusterError("--workers / --scheduler need Dask: pip install 'taichi_apic[cluster]' "
                           "(dask and distributed)") from None
    return distributed


class Cluster:
    """A Dask client: a local cluster of ``workers`` processes, or the scheduler at ``address``.
    Use as a context manager (closes what it started)."""

    def __init__(self, workers=None, scheduler=None):
        distributed = _distributed()
        self.local = None
        if scheduler:
            try:
                self.client = distributed.Client(scheduler, timeout="30s")
            except (OSError, TimeoutError) as e:
                raise ClusterError(f"--scheduler: cannot reach {scheduler} ({e}); allowed: the address a "
                                   f"running 'dask scheduler' prints, e.g. tcp://10.0.0.5:8786") from None
        else:
            import logging
            n = int(workers or os.cpu_count() or 1)
            self.local = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                  dashboard_address=None, silence_logs=logging.ERROR)
            self.client = distributed.Client(self.local)

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def close(self):
        self.client.close()
        if self.local is not None:
            self.local.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# ---------------------------------------------------------------------------- worker side
def fresh_runtime(arch="cpu", threads=1):
    """A fresh Taichi runtime for one task in this worker process."""
    from taichi_apic import runtime
    runtime.finalize()
    runtime.init(arch, "f32", threads=threads)


def run_group(configs, arch, threads, repeats, stages):
    """Worker task: one compile group through a Runner that writes nothing; returns the rows
    and the task's seconds (run-time start included)."""
    t0 = time.perf_counter()
    fresh_runtime(arch, threads)
    from taichi_apic.studies.sweep import Runner
    runner = Runner(None, repeats=repeats, stages=stages)
    rows = [runner.run_config(c) for c in configs]
    return rows, time.perf_counter() - t0


def retime_group(configs, est, rounds, arch, threads):
    """Worker task: the interleaved re-timing of one case (``sweep.retime_case``)."""
    fresh_runtime(arch, threads)
    from taichi_apic.studies.sweep import retime_case
    return retime_case(configs, est, rounds)


def call(fn, args, arch, threads):
    """Worker task: ``fn(*args)`` in a fresh runtime (a stability case, a scene sweep's variant)."""
    fresh_runtime(arch, threads)
    return fn(*args)


# ---------------------------------------------------------------------------- client side
def _failed_rows(group, exc):
    """The rows of a task that failed after its retries: each configuration's knobs, as the
    serial runner writes them, and the error as its status."""
    from taichi_apic.studies.sweep import config_row
    status = f"error: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
    return [dict(config_row(c), status=status, error=float("nan")) for c in group]


def each_finished(cluster, tasks, progress=None):
    """Submit ``tasks`` (a list of (fn, args, weight) with weight = configurations it covers) and
    yield (index, result or exception) as they finish; progress counts running tasks."""
    distributed = _distributed()
    client = cluster.client
    futures = {client.submit(fn, *args, pure=False, retries=RETRIES): i for i, (fn, args, _w) in enumerate(tasks)}
    left = len(futures)
    if progress is not None:
        progress.running = min(left, cluster.workers)
        progress.update(force=True)
    for fut in distributed.as_completed(list(futures)):
        i = futures[fut]
        try:
            res = fut.result()
        except Exception as e:  # a task that failed after its retries is recorded, not fatal
            res = e
        left -= 1
        if progress is not None:
            progress.running = min(left, cluster.workers)
        yield i, res


def run_sweep(cluster, configs, out_dir, resume=True, retry_failed=False, repeats=3, stages=True,
              progress=True, arch="cpu", threads=1, stream=None):
    """``sweep.run_sweep`` on a cluster: same rows, written by this client as tasks finish."""
    from taichi_apic.studies.sweep import Progress, append_row, compile_groups, config_key, pending
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "results.csv")
    todo, skipped, total = pending(configs, path, resume, retry_failed)
    groups = compile_groups(todo)
    prog = Progress(total, done=len(skipped), stream=stream, enabled=progress)
    prog.what = f"{len(groups)} tasks on {cluster.workers} workers"
    tasks = [(run_group, (g, arch, threads, repeats, stages), len(g)) for g in groups]
    ran = []
    for i, res in each_finished(cluster, tasks, prog if progress else None):
        if isinstance(res, Exception):
            rows, seconds = _failed_rows(groups[i], res), float("nan")
        else:
            rows, seconds = res
        _log_task(out_dir, [r["key"] for r in rows], seconds)
        for row in rows:
            append_row(path, row)
            ran.append(row["key"])
            if row.get("status") != "ok":
                prog.failed += 1
            prog.step(f"{row['key']}  error={row.get('error', '')}  {str(row.get('status', ''))[:120]}")
    prog.close()
    return {"ran": ran, "skipped": skipped, "remaining": [], "csv": path,
            "keys": [config_key(c) for c in todo]}


def _log_task(out_dir, keys, seconds):
    """``tasks.csv``: each task's configurations and seconds (what ``projection`` schedules)."""
    import csv
    path = os.path.join(out_dir, "tasks.csv")
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["seconds", "configurations", "keys"])
        w.writerow([f"{seconds:.3f}", len(keys), " ".join(keys)])


def retime(cluster, configs, out_dir, rounds=3, progress=True, arch="cpu", threads=1, stream=None):
    """``sweep.retime`` on a cluster: one task per case; this client writes the timings."""
    from taichi_apic.studies.sweep import Progress, apply_retime, config_key, num, retimable
    path = os.path.join(out_dir, "results.csv")
    by_case, rows = retimable(configs, path, rounds)
    tasks = []
    for name, cfgs in by_case.items():
        cfgs = list(cfgs.values())
        est = {config_key(c): num(rows[config_key(c)], "wall_s") for c in cfgs}
        tasks.append((retime_group, (cfgs, est, rounds, arch, threads), len(cfgs)))
    prog = Progress(sum(w for _f, _a, w in tasks), stream=stream, enabled=progress)
    prog.label = "re-timing"
    for i, res in each_finished(cluster, tasks, prog if progress else None):
        if isinstance(res, Exception):
            prog.failed += tasks[i][2]
            print(f"re-timing {tasks[i][1][0][0]['case']}: {type(res).__name__}: {res}", file=stream or sys.stderr)
            continue
        apply_retime(path, res, rounds)
        for _ in range(tasks[i][2]):
            prog.step()
    prog.close()


def map_calls(cluster, fn, arg_list, arch="cpu", threads=1, progress=None):
    """``fn(*args)`` for each args on the cluster, each in a fresh runtime; yields (index, result
    or exception) as they finish."""
    tasks = [(call, (fn, args, arch, threads), 1) for args in arg_list]
    yield from each_finished(cluster, tasks, progress)


def projection(task_seconds, workers):
    """Wall time of tasks taking ``task_seconds`` on ``workers`` workers, longest first onto the
    least loaded worker (LPT: within 4/3 of the best schedule)."""
    loads = [0.0] * max(1, int(workers))
    for t in sorted(task_seconds, reverse=True):
        k = loads.index(min(loads))
        loads[k] += t
    return max(loads)

