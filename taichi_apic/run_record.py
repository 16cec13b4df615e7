"""``DIR/run.json``: how a run ended, for batch drivers.

Written atomically when the run starts (``status = "running"``, with the process id: a
file still saying so after the process is gone means it was killed) and again at every
exit of ``taichi-apic run`` once its output folder exists:

========================  =========  ================================================
status                    exit code  when
========================  =========  ================================================
``done``                  0          every frame written
``guard_stop``            3          the run guard stopped a blow-up
``output_error``          4          an output file could not be written (a full disk)
``interrupted``           130        Ctrl-C or SIGTERM
``bad_input``             2          a bad option or checkpoint found after the folder was made
========================  =========  ================================================

with ``message`` (the one line the run printed on stderr, if any), the frames (asked for,
the newest frame whose image, particle file and CSV row exist, frames computed by this
process), the simulated time, wall seconds (this process, and in total across resumes),
``setup_s`` (building the solver), ``first_frame_s`` and ``compile_s`` (the first frame's
time less a typical frame's: what compiling the step's kernels cost), and the outputs
present (paths relative to DIR, with counts).  If ``run.json`` itself cannot be written
(the disk that stopped the run is full), the run's own exit code and message stand: this
file is never a reason for a traceback.
"""
import datetime
import json
import os
import statistics
import time
from typing import List, Optional

from taichi_apic import atomic

STATUS = {0: "done", 2: "bad_input", 3: "guard_stop", 4: "output_error", 130: "interrupted"}


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class RunRecord:
    """Collects what run.json says; ``frame_times`` is filled as an observer of ``Simulation.run``."""

    def __init__(self):
        self.out: Optional[str] = None
        self.scene = None
        self.started = _now()
        self.t_start = time.perf_counter()
        self.setup_s: Optional[float] = None
        self.message: Optional[str] = None
        self.resumed_from: Optional[str] = None
        self.sets: Optional[list] = None   # the run's --set KEY=VALUE texts (a resumed run: its first command's)
        self.wall_before = 0.0            # a resumed run's earlier wall seconds
        self.last_written: Optional[int] = None
        self.sim = None
        self.video: Optional[str] = None
        self.frame_times: List[float] = []
        self._t = None
        self.extra_paths: List[str] = []

    # the observer part: time each computed frame
    def before_frame(self, sim):
        self._t = time.perf_counter()

    def computed(self, sim):
        if self._t is not None:
            self.frame_times.append(time.perf_counter() - self._t)

    def started_run(self, out: str, scene):
        """The output folder exists: say the run is under way."""
        self.out, self.scene = out, scene
        self.write("running", None)

    def compile_estimate(self):
        if not self.frame_times:
            return None
        first = self.frame_times[0]
        if len(self.frame_times) < 2:
            return first
        return max(0.0, first - statistics.median(self.frame_times[1:]))

    def outputs(self) -> dict:
        out = self.out
        res = {}

        def count(sub, pat):
            d = os.path.join(out, sub)
            if not os.path.isdir(d):
                return None
            n = sum(1 for f in os.listdir(d) if f.endswith(pat) and not f.startswith("."))
            return {"dir": sub, "count": n}
        res["frames"] = count("frames", ".png")
        if self.video:
            res["video"] = os.path.relpath(self.video, out)
        if os.path.exists(os.path.join(out, "diagnostics.csv")):
            res["diagnostics"] = "diagnostics.csv"
        for fmt in ("vtu", "ply"):
            c = count("particles", "." + fmt)
            if c and c["count"]:
                c["series"] = [f"particles/{n}" for n in (f"particles.{fmt}.series", "particles.pvd")
                               if os.path.exists(os.path.join(out, "particles", n))]
                res["particles"] = c
        if os.path.exists(os.path.join(out, "particles.usdc")):
            res["usd"] = "particles.usdc"
        sdir = os.path.join(out, "surface")
        if os.path.isdir(sdir):
            res["surface"] = {m: len([f for f in os.listdir(os.path.join(sdir, m)) if not f.startswith(".")])
                              for m in sorted(os.listdir(sdir)) if os.path.isdir(os.path.join(sdir, m))}
        ck = os.path.join(out, "checkpoints")
        if os.path.isdir(ck):
            res["checkpoints"] = sorted(f"checkpoints/{f}" for f in os.listdir(ck) if f.endswith(".npz")
                                        and not f.startswith("."))
        if os.path.exists(os.path.join(out, "failure.json")):
            res["failure"] = "failure.json"
        return res

    def document(self, status: str, code: Optional[int]) -> dict:
        sc = self.scene
        wall = time.perf_counter() - self.t_start
        sim = self.sim
        doc = {
            "status": status, "exit_code": code, "message": self.message,
            "scene": getattr(sc, "source", None), "name": getattr(sc, "name", None),
            "solver": getattr(sc, "solver", None), "dim": getattr(sc, "dim", None),
            "frames": {"asked": sc.time.frames if sc is not None else None,
                       "last_written": self.last_written,
                       "computed_here": len(self.frame_times)},
            "simulated_time_s": (sim.t if sim is not None else None),
            "fps": sc.time.fps if sc is not None else None,
            "wall_s": round(wall, 3), "wall_total_s": round(wall + self.wall_before, 3),
            "setup_s": None if self.setup_s is None else round(self.setup_s, 3),
            "first_frame_s": round(self.frame_times[0], 3) if self.frame_times else None,
            "compile_s": None if self.compile_estimate() is None else round(self.compile_estimate(), 3),
            "resumed_from": self.resumed_from,
            "set": self.sets,
            "started": self.started, "updated": _now(),
        }
        if status == "running":
            doc["pid"] = os.getpid()
        if self.out is not None and os.path.isdir(self.out):
            doc["outputs"] = self.outputs()
        from taichi_apic import __version__
        doc["version"] = __version__
        return doc

    def write(self, status: str, code: Optional[int]) -> bool:
        """Write DIR/run.json atomically; False (and nothing raised) if it cannot be written."""
        if self.out is None:
            return False
        from taichi_apic.checkpoint import DeferInterrupts
        try:
            data = (json.dumps(self.document(status, code), indent=1) + "\n").encode()
            with DeferInterrupts():
                atomic.write_atomic(os.path.join(self.out, "run.json"), lambda f: f.write(data))
        except (OSError, ValueError, TypeError):
            return False
        except KeyboardInterrupt:       # a second Ctrl-C while the file was written: it is written
            pass
        return True

    def close(self, code: int) -> bool:
        return self.write(STATUS.get(code, "failed"), code)


def read(out: str) -> dict:
    with open(os.path.join(out, "run.json")) as f:
        return json.load(f)
