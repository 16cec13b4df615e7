"""Checkpoints: the whole state of a run at a frame boundary, one file, written atomically.

Layout (``DIR`` is the run's output folder)::

    DIR/checkpoints/frame_00000.npz     at the start,
    DIR/checkpoints/frame_00010.npz     every N frames (``--checkpoint-every``, default 10),
    ...                                 at the end, on Ctrl-C / SIGTERM, and (the last
                                        good frame) when the guard stops a run;
                                        the newest K are kept (``--keep-checkpoints``, 2)

Each file is a NumPy ``.npz`` (uncompressed) holding

* ``state/<name>``: every field of ``solver.state_fields()``, bit for bit, in storage
  order: particles (x, v, C, m, material, F, J, Jp as the scene has them; with emitters or
  sinks the whole allocated fields plus ``n_active``, the emitted / removed tallies, the
  emitted energy and rate emitters' carried fraction), the max speed
  the next dt comes from, the grid velocity, and for the binned CPU P2G the rows the
  particles were sorted into and the slab bounds;
* ``meta``: JSON text: format version, frame, time, substep counter, last dt, the
  Taichi arch, precision, CPU threads, P2G mode, particle count, the scene's source
  file, the renderer's colour scale, the guard's running state, the wall clock, and
  the RNG state (none evolves: particles are seeded once with NumPy
  ``default_rng(body.seed + 7919 i)`` and no kernel draws random numbers; Taichi
  starts with ``random_seed = 0``);
* ``scene``: the scene as run (command-line overrides applied), as TOML.

A file is written under a temporary name in the same folder, flushed, fsync'ed and
then renamed into place, so ``checkpoints/`` only ever holds complete checkpoints.

Which fields: the solver contract's ``state_fields()`` (``solvers/base.py``), by
reflection: the ``ParticleState``'s fields under their names (x, v, C, m, material, F, J,
Jp, grad_v, n_active as the scene has them), the sources' counters, the solver's own
fields and the binning state.  No list of names is kept per solver.
"""
import json
import os
import re
import signal
import threading
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
import taichi as ti

from taichi_apic.atomic import write_atomic
from taichi_apic.hostio import FieldPack
from taichi_apic.solvers.binning import clone_field

FORMAT = 2          # 2: particle fields named by ParticleState (material, not mat)
CKPT_DIR = "checkpoints"
_NAME = re.compile(r"frame_(\d{5,})\.npz")


class CheckpointError(Exception):
    """A checkpoint that cannot be read or does not fit the simulation (one line)."""


class Snapshot:
    """A copy of the state on the device, taken at each frame boundary (``take``).

    The last good frame is always at hand: when the guard stops a run, or Ctrl-C lands
    in the middle of a frame, the checkpoint is written from here.  One ``FieldPack``
    kernel writes every field's bits into one buffer on the device, and one copy brings the
    buffer to the host: Taichi's ndarray copy, whose compiled kernel names no field, so every
    scene and run shares it (a copy kernel of the state's fields, then a pack kernel of the
    copies, compiled anew for each scene, did this before).  A state of more than 2^31 words
    (8 GiB) is copied into fields of its own, field by field.
    """

    def __init__(self, sim):
        self.sim = sim
        self.fields = sim.solver.state_fields()
        self.names = list(self.fields)
        self.pack = FieldPack(self.fields)
        if self.pack.one_kernel:
            self.buf = ti.ndarray(ti.u32, self.pack.words)
            self.copies = None
        else:
            self.buf = None
            self.copies = {k: clone_field(f) for k, f in self.fields.items()}
        self.clock = None
        self.extra = {}

    def _copy(self):
        if self.buf is not None:
            self.pack.pack_into(self.buf)
        else:
            for k, f in self.fields.items():
                self.copies[k].copy_from(f)

    def take(self, **extra):
        self._copy()
        self.clock = self.sim.clock_state()
        self.extra = dict(extra)

    @property
    def frame(self) -> Optional[int]:
        return None if self.clock is None else self.clock["frame"]

    def arrays(self) -> Dict[str, np.ndarray]:
        if self.buf is not None:
            return self.pack.views(self.buf.to_numpy())
        return {k: f.to_numpy() for k, f in self.copies.items()}


# --------------------------------------------------------------------------- files
def ckpt_dir(out: str) -> str:
    return os.path.join(out, CKPT_DIR)


def path_for(out: str, frame: int) -> str:
    return os.path.join(ckpt_dir(out), f"frame_{frame:05d}.npz")


def list_checkpoints(out: str) -> List[Tuple[int, str]]:
    d = ckpt_dir(out)
    if not os.path.isdir(d):
        return []
    found = []
    for name in os.listdir(d):
        m = _NAME.fullmatch(name)
        if m:
            found.append((int(m.group(1)), os.path.join(d, name)))
    return sorted(found)


def latest(out: str) -> Optional[str]:
    found = list_checkpoints(out)
    return found[-1][1] if found else None


def save(path: str, arrays: Dict[str, np.ndarray], meta: dict, scene_toml: str) -> str:
    payload = {f"state/{k}": v for k, v in arrays.items()}
    payload["meta"] = np.array(json.dumps(meta, sort_keys=True))
    payload["scene"] = np.array(scene_toml)
    return write_atomic(path, lambda f: np.savez(f, **payload))


@dataclass
class Checkpoint:
    path: str
    meta: dict
    arrays: Dict[str, np.ndarray]
    scene_toml: str

    @property
    def frame(self) -> int:
        return int(self.meta["clock"]["frame"])


def load(path: str) -> Checkpoint:
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"][()]))
            scene = str(z["scene"][()])
            arrays = {k[len("state/"):]: z[k] for k in z.files if k.startswith("state/")}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: file not found") from None
    except Exception as e:  # a damaged or foreign file: one line, no traceback
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format')!r}; allowed: format {FORMAT} "
                              f"(written by this version of taichi-apic)")
    return Checkpoint(path, meta, arrays, scene)


def restore(sim, ckpt: Checkpoint) -> List[str]:
    """Put a checkpoint's state into a freshly built simulation of the same scene.

    Returns notes (empty when the restore is exact).  The binning state is only used
    when its shape fits (the same CPU thread count); otherwise particles are re-sorted,
    which is correct but changes P2G's summation order (not bit-identical)."""
    fields = sim.solver.state_fields()
    notes = []
    missing = sorted(set(fields) - set(ckpt.arrays))
    extra = sorted(set(ckpt.arrays) - set(fields))
    if any(not k.startswith("bin_") for k in missing + extra):
        raise CheckpointError(f"{ckpt.path}: holds state {sorted(ckpt.arrays)} but this simulation has "
                              f"{sorted(fields)}; allowed: a checkpoint of the same scene and solver")
    rebin = bool(missing or extra)
    pack = FieldPack(fields)
    for k in fields:
        if k.startswith("bin_"):
            rebin = rebin or tuple(ckpt.arrays[k].shape) != pack.shape(k)
        elif tuple(ckpt.arrays[k].shape) != pack.shape(k):
            raise CheckpointError(f"{ckpt.path}: state/{k} has shape {ckpt.arrays[k].shape}, the simulation "
                                  f"{pack.shape(k)}; allowed: a checkpoint of the same scene")
    # with a re-sort ahead the binning fields keep what they hold (a partial set)
    pack.from_numpy({k: ckpt.arrays[k] for k in fields if not (rebin and k.startswith("bin_"))})
    if rebin and sim.solver.binning is not None:
        sim.solver.binning.sort()
        notes.append("the CPU thread count differs from the interrupted run's: particles were "
                     "re-sorted, so the continuation is not bit-identical")
    sim.load_clock_state(ckpt.meta["clock"])
    return notes


# --------------------------------------------------------------------------- the run's observer
class DeferInterrupts:
    """SIGINT / SIGTERM wait until the block ends, so a snapshot is never half taken."""

    def __enter__(self):
        self.pending = None
        self.old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._hold)
        return self

    def _hold(self, signum, frame):
        self.pending = signum

    def __exit__(self, exc_type, exc, tb):
        for sig, h in self.old.items():
            signal.signal(sig, h)
        if self.pending is not None and exc_type is None:
            raise KeyboardInterrupt
        return False


class Keeper:
    """The observer (``Simulation.run``) that snapshots every frame written and checkpoints it
    when due (every N frames and the last).  ``extra(row)``: what else the checkpoint's meta
    keeps (the guard's state, the renderer's colour scale, the wall clock)."""

    def __init__(self, snap: "Snapshot", ckpts: "Checkpointer", last_frame: int, extra):
        self.snap, self.ckpts, self.last_frame, self.extra = snap, ckpts, int(last_frame), extra

    def frame(self, sim, row):
        with DeferInterrupts():
            self.snap.take(**self.extra(row))
        if self.ckpts.due(sim.frame, last=sim.frame >= self.last_frame):
            self.ckpts.save(sim, self.snap)


# --------------------------------------------------------------------------- writer
def rng_state() -> dict:
    """No random state evolves: particles are seeded once, emitters jitter by a hash of the
    (checkpointed) emission tally."""
    return {"taichi_random_seed": 0, "draws_after_setup": 0,
            "seeding": "numpy default_rng(body.seed + 7919 * body_index), once at set-up"}


class Checkpointer:
    """Writes ``DIR/checkpoints/frame_NNNNN.npz`` from a :class:`Snapshot`; keeps the newest ``keep``."""

    def __init__(self, out: str, scene, every: int = 10, keep: int = 2, threads: int = 0, sets=None):
        from taichi_apic.scene.loader import scene_to_toml
        self.out = out
        self.every = int(every)
        self.keep = max(1, int(keep))
        self.scene = scene
        self.scene_toml = scene_to_toml(scene)
        self.threads = int(threads)
        self.sets = list(sets) if sets else None      # the run's --set texts (run.json of a resume shows them)
        self.saved: Optional[str] = None

    def due(self, frame: int, last: bool) -> bool:
        return last or frame == 0 or (self.every > 0 and frame % self.every == 0)

    def meta(self, sim, snap: Snapshot, arrays: Dict[str, np.ndarray]) -> dict:
        s = sim.solver
        meta = {"format": FORMAT, "clock": snap.clock, "scene_source": self.scene.source,
                "scene_name": self.scene.name, "arch": self.scene.output.arch, "precision": sim.precision,
                "threads": self.threads, "p2g_mode": s.p2g_mode,
                "n_particles": int(s.n), "rng": rng_state(), "set": self.sets, **snap.extra}
        if s.state.dynamic:
            # the snapshot's live count (the solver's may have moved on since)
            meta["n_active"] = int(arrays["n_active"])
        return meta

    def save(self, sim, snap: Snapshot) -> str:
        """Write the snapshot (unless that frame's checkpoint exists already); prune old ones."""
        path = path_for(self.out, snap.frame)
        if not os.path.exists(path):
            arrays = snap.arrays()
            save(path, arrays, self.meta(sim, snap, arrays), self.scene_toml)
        self.saved = path
        found = list_checkpoints(self.out)
        for _, old in found[:-self.keep]:
            try:
                os.remove(old)
            except OSError:
                pass
        return path


def clean_after(out: str, frame: int):
    """Remove what a killed run wrote after ``frame`` (it is computed again, identically):
    frames, particle files, surface meshes, checkpoints, and a failure report."""
    for sub, pat in (("frames", re.compile(r"(\d{5,})\.png")),
                     ("particles", re.compile(r"(\d{5,})\.(ply|vtu)"))):
        d = os.path.join(out, sub)
        if os.path.isdir(d):
            for name in os.listdir(d):
                m = pat.fullmatch(name)
                if m and int(m.group(1)) > frame:
                    os.remove(os.path.join(d, name))
    sdir = os.path.join(out, "surface")           # surface/<material>/NNNNN.ply|obj
    surface_dirs = [os.path.join(sdir, m) for m in os.listdir(sdir)] if os.path.isdir(sdir) else []
    pat = re.compile(r"(\d{5,})\.(ply|obj)")
    for d in surface_dirs:
        if os.path.isdir(d):
            for name in os.listdir(d):
                m = pat.fullmatch(name)
                if m and int(m.group(1)) > frame:
                    os.remove(os.path.join(d, name))
    for k, p in list_checkpoints(out):
        if k > frame:
            os.remove(p)
    fail = os.path.join(out, "failure.json")
    if os.path.exists(fail):
        os.remove(fail)
    # hidden temporaries a kill left behind (never under a final name)
    for d in [out, os.path.join(out, "frames"), os.path.join(out, "particles"), ckpt_dir(out)] + surface_dirs:
        if os.path.isdir(d):
            for name in os.listdir(d):
                if name.startswith(".") and ".tmp" in name:
                    try:
                        os.remove(os.path.join(d, name))
                    except OSError:
                        pass
