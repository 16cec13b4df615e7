"""How much memory a run will take, worked out from the scene before anything is seeded or
allocated, and the memory there is to take it from.

Pure Python (no Taichi, no NumPy arrays): ``taichi-apic check`` prints the estimate and
``taichi-apic run`` refuses a scene that does not fit, with one line, before the seeding or a
Taichi field could drive the machine out of memory.

What is counted (bytes; ``r`` = 4 for f32, 8 for f64; ``d`` = dim; N = particles allocated):

* particles, on the device: the state of the plan (x, v: ``d r``; C: ``d^2 r``; m: ``r``;
  material: 4; F: ``d^2 r`` for the solids; J: ``r`` for water; J_p: ``r`` for the plastic models; a
  second velocity gradient ``d^2 r`` for RPIC with viscous water), the checkpoint snapshot's
  copy of it, the binned P2G's sort buffers (one more copy, key / rank / row: 12) and the 3D
  stress pass (``d^2 r``; counted also for a small scene whose serial loops leave it out, which
  the estimate, made before Taichi starts, cannot tell), the renderer's position and colour
  buffers (``4 d + 12``);
* the grid: MPM nodes ``prod(cells + 1)``, per node v, m, P2G's momentum (``(2 d + 1) r``; FLIP
  two more vectors), the snapshot's v, the sort's per-node counters (8); MAC faces per
  channel (v, m, extrapolation layer; FLIP's old velocity, viscosity's scratch, the snapshot's
  v), cells (types, pressure, divergence targets, emitter sources) and the multigrid
  hierarchy of the pressure solver (8 rows of ``r`` plus flags and links per padded cell on
  every level);
* the renderer's images (``W H``: 40 bytes a pixel in 2D, 36 in 3D, plus the shadow maps);
* host copies: the seeded particles (kept by the simulation: ``16 d + 20``), the seeding's
  own temporaries (its candidate lattice points, two or three arrays of them), what each
  frame copies out to draw and export, and what a checkpoint copies out to write; a GIF video
  holds every frame until it is written;
* Taichi's runtime and its compiler (a fixed allowance, measured on a cold start).

The peak is the larger of the seeding phase and the running phase.  Particle counts come
from the shapes: a box or sphere (intersected with the domain) holds ``volume / dx^dim *
ppc`` particles; a box on a regular lattice is counted exactly; a mesh, polygon or image
body its own volume (``geometry.Shape.volume``) x ``ppc / dx^dim``.  A mesh or polygon
collider adds its signed distance and gradient per grid node.

Memory available: ``MemAvailable`` of ``/proc/meminfo`` (``os.sysconf`` elsewhere), and the
address-space limit (``ulimit -v``, ``RLIMIT_AS``) less what the process maps already and
what Taichi's runtime reserves when it starts.  ``--max-memory SIZE`` replaces both.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from taichi_apic.scene.schema import GEOMETRY_SHAPES, GRID_COLLIDER_TYPES

KiB, MiB, GiB, TiB = 1024, 1024 ** 2, 1024 ** 3, 1024 ** 4

# Taichi's runtime and LLVM compiling the kernels: peak RSS of a cold 16-cell run less its
# fields (jelly_drop_2d 177 MB, snow_3d 231 MB on x86-64 Linux, Taichi 1.7.4), with headroom
RUNTIME_BYTES = {2: 256 * MiB, 3: 384 * MiB}
# address space ti.init maps on a CPU arch before any field (thread stacks, allocator arenas,
# the JIT): 1.6-1.74 GB measured for 1-16 threads; counted against ``ulimit -v`` only
TAICHI_VIRTUAL_BYTES = 1800 * MiB
INDEX_MAX = 2 ** 31 - 1          # Taichi fields are indexed with 32-bit integers
SHADOW_RES = 128                 # render/raster.py: floor shadow map cells (3D)


class MemoryRefused(Exception):
    """The scene does not fit the memory available: one line, exit code 2."""


# --------------------------------------------------------------------------- sizes
_SIZE = re.compile(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([kmgtKMGT]?)(i?[bB])?\s*")


def parse_size(text) -> int:
    """'8G', '500M', '1.5GiB', '64k', '123456' (bytes) -> bytes; K/M/G/T are powers of 1024.
    ValueError (saying what is allowed) for anything else."""
    m = _SIZE.fullmatch(str(text))
    if not m:
        raise ValueError(f"{text!r} is not a size; allowed: a number with an optional unit K, M, G or T "
                         f"(powers of 1024), e.g. 8G or 500M")
    value = float(m.group(1)) * {"": 1, "k": KiB, "m": MiB, "g": GiB, "t": TiB}[m.group(2).lower()]
    if not (math.isfinite(value) and value >= 1):
        raise ValueError(f"{text!r} is below one byte; allowed: a positive size, e.g. 8G or 500M")
    return int(value)


def format_bytes(n: float) -> str:
    n = float(n)
    for unit, size in (("TiB", TiB), ("GiB", GiB), ("MiB", MiB), ("KiB", KiB)):
        if n >= size:
            v = n / size
            return f"{v:.3g} {unit}" if v < 1000 else f"{v:,.0f} {unit}"
    return f"{n:.0f} B"


def _count(n: float) -> str:
    return f"{n:.3g}" if n >= 1e6 else f"{int(round(n))}"


# --------------------------------------------------------------------------- available
@dataclass
class Limit:
    bytes: int
    source: str          # what the number is: "MemAvailable", "ulimit -v", "--max-memory"

    def describe(self) -> str:
        return f"{format_bytes(self.bytes)} ({self.source})"


def _proc_kib(path: str, key: str) -> Optional[int]:
    """Bytes of a ``key: N kB`` line of a /proc file, None where it cannot be read."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * KiB
    except (OSError, ValueError, IndexError):
        pass
    return None


def _meminfo_available() -> Optional[int]:
    avail = _proc_kib("/proc/meminfo", "MemAvailable")
    if avail is not None:
        return avail
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _mapped_now() -> int:
    """Address space this process maps now (VmSize), 0 where it cannot be read."""
    return _proc_kib("/proc/self/status", "VmSize") or 0


def _taichi_started() -> bool:
    import sys
    rt = sys.modules.get("taichi_apic.runtime")
    return bool(rt is not None and rt._state.get("arch") is not None)


def available(max_memory: Optional[int] = None) -> Optional[Limit]:
    """The memory a run may take: ``max_memory`` if given, else the smaller of MemAvailable
    and the headroom under ``ulimit -v`` (less what Taichi maps at start, if it has not
    started yet); None if neither can be read."""
    if max_memory is not None:
        return Limit(int(max_memory), "--max-memory")
    found = []
    mem = _meminfo_available()
    if mem is not None:
        found.append(Limit(mem, "MemAvailable"))
    try:
        import resource
        soft, _hard = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY and soft > 0:
            left = soft - _mapped_now() - (0 if _taichi_started() else TAICHI_VIRTUAL_BYTES)
            found.append(Limit(max(0, left), f"ulimit -v {soft // KiB}, less what is mapped"))
    except (ImportError, ValueError, OSError):
        pass
    return min(found, key=lambda l: l.bytes) if found else None


# --------------------------------------------------------------------------- particles
def _clip(lo, hi, size):
    lo = [min(max(a, 0.0), s) for a, s in zip(lo, size)]
    hi = [min(max(b, 0.0), s) for b, s in zip(hi, size)]
    return lo, hi


def _bbox(b) -> Tuple[List[float], List[float]]:
    if b.shape in GEOMETRY_SHAPES:
        from taichi_apic.geometry import shape_of
        lo, hi = shape_of(b).bounds
        return [float(x) for x in lo], [float(x) for x in hi]
    if b.shape == "box":
        return list(b.min), list(b.max)
    return [c - b.radius for c in b.center], [c + b.radius for c in b.center]


def _sphere_volume(center, radius, size, dim) -> float:
    """Volume of a ball intersected with the domain [0, size]: exact when it lies inside
    (what the loader allows), else by the midpoint rule on a 64^dim lattice."""
    inside = all(c - radius >= 0.0 and c + radius <= s for c, s in zip(center, size))
    full = math.pi * radius ** 2 if dim == 2 else 4.0 / 3.0 * math.pi * radius ** 3
    if inside:
        return full
    import numpy as np
    lo, hi = _clip([c - radius for c in center], [c + radius for c in center], size)
    if any(h <= l for l, h in zip(lo, hi)):
        return 0.0
    k = 64
    axes = [l + (np.arange(k) + 0.5) * (h - l) / k for l, h in zip(lo, hi)]
    g = np.meshgrid(*axes, indexing="ij")
    r2 = sum((gi - c) ** 2 for gi, c in zip(g, center))
    cell = 1.0
    for l, h in zip(lo, hi):
        cell *= (h - l) / k
    return float(np.count_nonzero(r2 < radius ** 2)) * cell


def _lattice_points(lo: float, hi: float, h: float) -> int:
    """Sub-lattice points (m + 1/2) h in [lo, hi) (seeding.py's regular lattice, one axis)."""
    return max(0, math.ceil(hi / h - 0.5) - math.ceil(lo / h - 0.5))


def region_particles(shape, lo, hi, center, radius, ppc, sampling, dim, dx, size) -> float:
    """Particles seeded in a box or sphere at ``ppc`` (a box on a regular lattice exactly)."""
    if shape == "box":
        lo, hi = _clip(lo, hi, size)
        k = round(ppc ** (1.0 / dim))
        if sampling == "regular" and k ** dim == ppc:
            n = 1
            for a, b in zip(lo, hi):
                n *= _lattice_points(a, b, dx / k)
            return float(n)
        vol = 1.0
        for a, b in zip(lo, hi):
            vol *= max(0.0, b - a) / dx
        return vol * ppc
    return _sphere_volume(center, radius, size, dim) / dx ** dim * ppc


def body_particles(b, dim: int, dx: float, size) -> float:
    if b.shape in GEOMETRY_SHAPES:      # the shape's volume: a mesh's signed volume (divergence theorem),
        from taichi_apic.geometry import shape_of   # a polygon's area, an image's inside pixels
        return shape_of(b).volume / dx ** dim * b.ppc
    return region_particles(b.shape, b.min, b.max, b.center, b.radius, b.ppc,
                            getattr(b, "sampling", "jitter"), dim, dx, size)


def _candidates(b, dim: int, dx: float) -> float:
    """Lattice points seeding.seed_body makes for a body before it keeps those inside."""
    lo, hi = _bbox(b)
    n = float(b.ppc)
    for a, z in zip(lo, hi):
        n *= math.ceil(z / dx) - math.floor(a / dx)
    return n


# --------------------------------------------------------------------------- estimate
@dataclass
class Estimate:
    dim: int
    particles: float                   # seeded at the start (estimated)
    capacity: float                    # allocated
    body_particles: List[float]
    grid_samples: float                # nodes (MPM) or cells (fluid)
    parts: Dict[str, float] = field(default_factory=dict)   # label -> bytes at the peak
    per_particle: float = 0.0          # device bytes per allocated particle
    peak: float = 0.0
    setup_peak: float = 0.0            # the seeding phase
    run_peak: float = 0.0              # the running phase
    runtime: float = 0.0
    device_only: bool = False          # fields live on a GPU: only the host's part is counted

    def describe(self) -> str:
        """``about X at peak: <the parts of that peak>`` (they add up to it)."""
        p = self.parts
        if self.setup_peak > self.run_peak:
            bits = [f"seeding {format_bytes(self.setup_peak - self.runtime)} "
                    f"(about {_count(self.particles)} particles and their candidate lattice points)"]
        else:
            bits = [f"particles {format_bytes(p['particles'])} ({_count(self.capacity)} x {self.per_particle:.0f} B)",
                    f"grid {format_bytes(p['grid'])}", f"renderer {format_bytes(p['renderer'])}",
                    f"host copies {format_bytes(p['host'])}"]
        bits.append(f"Taichi {format_bytes(self.runtime)}")
        return f"about {format_bytes(self.peak)} at peak: " + ", ".join(bits)


def _binned(scene, order: int, cpu: bool) -> bool:
    """Whether the solver takes the binned (atomic-free) CPU P2G: a grid of at least two
    slabs of the minimum width along axis 0 (solvers/binning.py)."""
    if not cpu:
        return False
    from taichi_apic.solvers.binning import slab_min_width
    # axis-0 sample offsets: the collocated nodes, or the MAC faces (0.5: the other components)
    offsets = (0.0,) if scene.solver == "mpm" else (0.0, 0.5)
    return scene.domain.cells[0] + 1 >= 2 * slab_min_width(offsets, order + 1)


def _pressure_cells(cells) -> Tuple[int, int]:
    """(padded cells over every multigrid level, padded cells of the finest level)."""
    shapes = [tuple(int(c) for c in cells)]
    while max(shapes[-1]) > 8:
        shapes.append(tuple(max(1, (s + 1) // 2) for s in shapes[-1]))
    pad = [math.prod(s + 2 for s in e) for e in shapes]
    return sum(pad), pad[0]


def estimate(scene, cpu: Optional[bool] = None) -> Estimate:
    """The memory a run of ``scene`` will need (see the module docstring).  ``cpu``: whether
    Taichi's fields live in host memory (default: ``output.arch == 'cpu'``)."""
    from taichi_apic import effects
    dim = scene.dim
    d = scene.domain
    dx, cells, size = d.dx, tuple(d.cells), tuple(d.size)
    if cpu is None:
        cpu = scene.output.arch == "cpu"
    r = 8 if scene.output.precision == "f64" else 4
    plan = effects.plan(scene)          # what the solver will be built from
    order = plan.order
    flip = plan.scheme in ("flip", "apic_flip")
    counts = [body_particles(b, dim, dx, size) for b in scene.bodies]
    n0 = sum(counts)
    emitters = plan.emitters
    cap = float(effects.particle_capacity(plan, int(math.ceil(n0)))) if emitters else n0
    binned = _binned(scene, order, cpu)
    mats = [plan.materials[k] for k in plan.used]
    models = {m.model for m in mats}

    # -- per particle, on the device -----------------------------------------------------
    state = r * (2 * dim + dim * dim + 1) + 4                       # x, v, C, m, material
    state += r * dim * plan.poly_extra                              # PolyPIC's higher modes
    if scene.solver == "mpm":
        uses_F = any(m != "water" for m in models)
        if uses_F:
            state += dim * dim * r                                  # F
        if "water" in models:
            state += r                                              # J
        if models & {"snow", "sand", "viscoplastic"}:
            state += r                                              # J_p (plastic models)
        if plan.scheme == "rpic" and any(m.model == "water" and m.viscosity > 0 for m in mats):
            state += dim * dim * r                                  # grad v (RPIC, viscous water)
        stress = dim * dim * r if (binned and dim == 3 and uses_F) else 0
    else:
        stress = 0
    sort = (state + 12) if binned else 0                            # clones + key, rank, row0
    snapshot = state + (4 if binned else 0)                         # + bin_row0
    render_p = 4 * dim + 12
    per_particle = state + stress + sort + snapshot + render_p
    particles = cap * per_particle

    # -- the grid --------------------------------------------------------------------------
    if scene.solver == "mpm":
        nodes = float(math.prod(c + 1 for c in cells))
        per_node = dim * r + r + dim * r                            # v, m, mv
        if flip:
            per_node += 2 * dim * r                                 # mv_old, dv
        per_node += dim * r * (2 if flip else 1)                    # snapshot: grid_v (, grid_dv)
        if binned:
            per_node += 8                                           # cell_count, cell_start
        grid = nodes * per_node
        samples = nodes
        grid_host = nodes * dim * r * (2 if flip else 1)            # a checkpoint's grid arrays
        setup_grid_host = 0.0
    else:
        ncell = float(math.prod(cells))
        faces = sum(float(math.prod(c + (1 if k == a else 0) for k, c in enumerate(cells)))
                    for a in range(dim))
        viscous = any(m.model == "water" and m.viscosity > 0 for m in mats)
        per_face = r + r + 4 + r                                    # v, m, layer, snapshot v
        if flip:
            per_face += r
        if viscous:
            per_face += r
        kappa = plan.pressure.volume_correction
        per_cell = 4 + r + r + 4 + (r if kappa > 0 else 0) + (4 if emitters else 0)
        total_pad, fine_pad = _pressure_cells(cells)
        mg = total_pad * (4 + 8 + 8 * r) + fine_pad * (4 + 40)      # flags, links, 8 rows; labels, sums
        keys = float(math.prod(c + 1 for c in cells)) * 8 if binned else 0.0
        grid = faces * per_face + ncell * per_cell + mg + keys
        samples = ncell
        grid_host = faces * r + ncell * 8                           # a checkpoint's faces; pressure_pa
        # building the multigrid levels in NumPy: flags, links, coordinates and masks per level
        setup_grid_host = total_pad * 12 + fine_pad * (16 * dim + 40)
        if emitters:
            setup_grid_host += ncell * (8 * dim + 4 + 2)            # nozzle cells: centres, masks

    # -- grid colliders (mesh, polygon): the signed distance and its gradient per node on the
    # device; set up in NumPy (f64 node coordinates, distances, winding numbers, gradient)
    n_sdf = sum(1 for c in scene.colliders if c.type in GRID_COLLIDER_TYPES)
    if n_sdf:
        sdf_nodes = float(math.prod(c + 1 for c in cells))
        grid += n_sdf * sdf_nodes * (1 + dim) * r
        setup_grid_host = max(setup_grid_host, sdf_nodes * 8 * (3 * dim + 6))

    # -- the renderer ----------------------------------------------------------------------
    w, h = scene.render.resolution
    pixels = float(w) * float(h)
    renderer = pixels * (40 if dim == 2 else 36)
    if dim == 3:
        renderer += 2 * SHADOW_RES * SHADOW_RES * 4

    # -- host copies -------------------------------------------------------------------------
    seeded = n0 * (16 * dim + 20)                                   # x, v (f64), material, mass, volume
    # seeding: candidate points (f64) of the body being seeded, 2 or 3 arrays of them
    seed_peak, held = 0.0, 0.0
    for b, n in zip(scene.bodies, counts):
        k = round(b.ppc ** (1.0 / dim))
        arrays = 3 if (k ** dim == b.ppc and getattr(b, "sampling", "jitter") == "jitter") else 2
        m = _candidates(b, dim, dx)
        seed_peak = max(seed_peak, held + m * dim * 8 * arrays + m / b.ppc * dim * 16)
        held += n * (16 * dim + 20)
    seed_peak = max(seed_peak, 2 * seeded)                          # the final concatenation
    load = n0 * dim * (8 + 2 * r)                                   # clip, cast, dtype probe
    for e in emitters:                                              # the emitters' fixed lattices
        slots = region_particles(e.shape, e.min, e.max, e.center, e.radius, e.ppc, "jitter",
                                 dim, dx, size)
        particles += slots * dim * r
        load = max(load, slots * dim * 8 * 3)
    frame = cap * (2 * dim * r + 4) + cap * (9 * dim + 40) + pixels * 20
    if scene.output.export != "none":
        frame += cap * 64                                           # meshio's points and point data
    ckpt = cap * (state + (4 if binned else 0)) + grid_host
    video = 0.0
    if scene.output.video == "gif":
        video = 3 * (scene.time.frames + 1) * pixels * 3            # every frame, stacked, encoded
    host_run = seeded + max(frame, ckpt, video)
    host_setup = seeded + max(load, setup_grid_host)

    device = particles + grid + renderer
    runtime = RUNTIME_BYTES.get(dim, RUNTIME_BYTES[3])
    counted_device = device if cpu else 0.0
    setup_peak = seed_peak
    run_peak = counted_device + max(host_run, host_setup)
    est = Estimate(dim=dim, particles=n0, capacity=cap, body_particles=counts, grid_samples=samples,
                   per_particle=per_particle, runtime=runtime, device_only=not cpu)
    est.parts = {"particles": particles if cpu else 0.0, "grid": grid if cpu else 0.0,
                 "renderer": renderer if cpu else 0.0, "host": max(host_run, host_setup)}
    est.setup_peak = setup_peak + runtime
    est.run_peak = run_peak + runtime
    est.peak = max(est.setup_peak, est.run_peak)
    return est


# --------------------------------------------------------------------------- the check
def index_problem(scene, est: Estimate) -> Optional[str]:
    """A count beyond Taichi's 32-bit indices (particles, or grid samples), or None."""
    if est.capacity > INDEX_MAX:
        return f"{_count(est.capacity)} particles, more than Taichi's 32-bit field index allows ({INDEX_MAX})"
    if est.grid_samples > INDEX_MAX:
        return (f"{_count(est.grid_samples)} grid {'nodes' if scene.solver == 'mpm' else 'cells'}, more than "
                f"Taichi's 32-bit field index allows ({INDEX_MAX})")
    return None


def keys_to_change(scene, est: Estimate) -> str:
    """The scene keys that set the size, with their values."""
    keys = [f"domain.resolution ({scene.domain.resolution} now; --grid N overrides it)"]
    if est.body_particles:
        i = max(range(len(est.body_particles)), key=lambda k: est.body_particles[k])
        keys.append(f"bodies[{i}].ppc ({scene.bodies[i].ppc} now)")
    if scene.emitters:
        mp = scene.max_particles
        keys.append(f"max_particles ({mp if mp is not None else 'unset'} now: a capacity of "
                    f"{_count(est.capacity)})")
    if est.parts.get("renderer", 0) > 0.25 * est.peak:
        w, h = scene.render.resolution
        keys.append(f"render.resolution ({w}x{h} now; --res WxH overrides it)")
    return ", ".join(keys)


def check(scene, est: Estimate, limit: Optional[Limit]):
    """MemoryRefused (one line: the estimate, the memory available, the keys to change) if
    the run cannot fit or its counts exceed Taichi's 32-bit indices; nothing otherwise."""
    src = scene.source
    problem = index_problem(scene, est)
    over = limit is not None and est.peak > limit.bytes
    if not (problem or over):
        return
    msg = f"{src}: memory: the run needs {est.describe()}"
    if limit is not None:
        msg += f"; {'more than' if over else 'within'} the {limit.describe()} available"
    if problem:
        msg += f"; and it holds {problem}"
    msg += f"; allowed: a smaller {keys_to_change(scene, est)}"
    if over and not problem:
        msg += ", or --max-memory SIZE (e.g. 8G) to set the limit"
    raise MemoryRefused(msg)
