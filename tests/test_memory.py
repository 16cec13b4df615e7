"""The memory estimate (taichi_apic/memory.py) against what a run really takes: particle
counts against the seeding, the device bytes against every Taichi field a run allocates
(recorded as they are made), the peak against a real run's peak RSS; and a scene too big
for the machine is refused in one line, fast, before anything is seeded or allocated."""
import math
import os
import resource
import subprocess
import sys
import time

import pytest
import taichi as ti

from taichi_apic import memory
from taichi_apic.memory import estimate, format_bytes, parse_size
from taichi_apic.scene.loader import apply_overrides, load_scene, scene_from_dict, tomllib
from taichi_apic.seeding import seed_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = os.path.join(ROOT, "scenes")

BIG_3D = """
name = "big"
dim = 3
[domain]
size = [1.0, 1.0, 1.0]
resolution = 1024
[materials.jelly]
model = "elastic"
[[bodies]]
shape = "box"
material = "jelly"
min = [0.1, 0.1, 0.1]
max = [0.9, 0.5, 0.9]
ppc = 27
"""

# a soft, weightless slab that barely moves: a frame costs one or two substeps at any grid
SLAB_2D = """
name = "slab"
dim = 2
gravity = [0.0, 0.0]
[domain]
size = [1.0, 1.0]
resolution = 16
[time]
fps = 480
frames = 1
[materials.soft]
model = "elastic"
E = 50.0
nu = 0.2
[[bodies]]
shape = "box"
material = "soft"
min = [0.2, 0.2]
max = [0.8, 0.8]
ppc = 4
[render]
resolution = [64, 64]
[output]
video = "none"
"""


def test_parse_and_format_sizes():
    assert parse_size("8G") == 8 * 1024 ** 3
    assert parse_size("500M") == 500 * 1024 ** 2
    assert parse_size("1.5GiB") == int(1.5 * 1024 ** 3)
    assert parse_size("64k") == 64 * 1024 and parse_size("123456") == 123456 and parse_size("2 TB") == 2 * 1024 ** 4
    for bad in ("", "8X", "-1G", "G", "0", "nan", "1e400G"):
        with pytest.raises(ValueError) as info:
            parse_size(bad)
        assert "\n" not in str(info.value) and "allowed" in str(info.value)
    assert format_bytes(512) == "512 B" and format_bytes(3 * 1024 ** 3) == "3 GiB"


@pytest.mark.parametrize("name,grid", [("jelly_drop_2d", 64), ("snow_3d", 32), ("dam_break_2d", 96),
                                       ("rotating_disk_2d", 64), ("dam_break_3d", 32), ("jelly_3d", 32)])
def test_particle_count_from_the_shapes_matches_the_seeding(name, grid):
    """Boxes on a regular lattice are counted exactly, jittered boxes and spheres to the
    lattice's edge effects (a few particles per thousand)."""
    scene = apply_overrides(load_scene(os.path.join(SCENES, name + ".toml")), grid=grid)
    seeded = seed_scene(scene)
    n = len(seeded.x)
    est = estimate(scene)
    assert est.particles == pytest.approx(n, rel=0.02), (est.particles, n)
    # the seeded arrays the simulation keeps: 16 dim + 20 bytes a particle
    held = sum(a.nbytes for a in vars(seeded).values())
    assert held == n * (16 * scene.dim + 20)


def test_regular_box_is_counted_exactly():
    from taichi_apic.scene import schema as S
    for lo, hi, ppc in (((0.1, 0.2), (0.53, 0.71), 4), ((0.0, 0.0), (1.0, 0.5), 9), ((0.33, 0.1), (0.34, 0.9), 16)):
        body = S.Body(shape="box", material="m", min=lo, max=hi, ppc=ppc, sampling="regular")
        mat = S.Material(name="m", model="elastic")
        scene = S.Scene(name="b", solver="mpm", dim=2, domain=S.Domain(size=(1.0, 1.0), resolution=40),
                        gravity=(0.0, 0.0), materials=(mat,), bodies=(body,))
        assert estimate(scene).particles == len(seed_scene(scene).x)


class _FieldRecorder:
    """Counts the bytes of every Taichi field and ndarray created while active."""
    SIZE = {ti.f32: 4, ti.f64: 8, ti.i32: 4, ti.u32: 4, ti.i64: 8, ti.u8: 1, ti.i8: 1, ti.u16: 2}

    def __init__(self, monkeypatch):
        self.bytes = 0
        self.depth = 0
        orig = {"field": ti.field, "vec": ti.Vector.field, "mat": ti.Matrix.field, "nd": ti.ndarray}

        def count(n, dtype, shape):
            if self.depth == 0:     # Vector.field builds on Matrix.field: count the outer call
                cells = 1 if shape in (None, ()) else shape if isinstance(shape, int) else math.prod(shape)
                self.bytes += n * self.SIZE[dtype] * cells

        def wrap(fn, n_of):
            def made(*a, **k):
                n, dtype, shape = n_of(*a, **k)
                count(n, dtype, shape)
                self.depth += 1
                try:
                    return fn(*a, **k)
                finally:
                    self.depth -= 1
            return made

        shape_of = lambda a, k, i: k.get("shape", a[i] if len(a) > i else ())     # noqa: E731
        monkeypatch.setattr(ti, "field", wrap(orig["field"], lambda *a, **k: (1, a[0], shape_of(a, k, 1))))
        monkeypatch.setattr(ti.Vector, "field", wrap(orig["vec"], lambda *a, **k: (a[0], a[1], shape_of(a, k, 2))))
        monkeypatch.setattr(ti.Matrix, "field",
                            wrap(orig["mat"], lambda *a, **k: (a[0] * a[1], a[2], shape_of(a, k, 3))))
        monkeypatch.setattr(ti, "ndarray", wrap(orig["nd"], lambda *a, **k: (1, a[0], shape_of(a, k, 1))))


@pytest.mark.parametrize("name,opts", [
    ("jelly_drop_2d", dict(grid=128)),                                  # MPM 2D, binned P2G
    ("snow_3d", dict(grid=24, precision="f64", transfer="flip")),       # MPM 3D: F, J_p, stress pass, FLIP grid
    ("mpm_dam_break_2d", dict(grid=64, transfer="rpic")),               # MPM water: J
    ("dam_break_2d", dict(grid=96)),                                    # MAC fluid 2D, multigrid
    ("fountain_2d", dict(grid=48)),                                     # fluid with emitters: the capacity
    ("dam_break_3d", dict(grid=24, transfer="flip")),                   # MAC fluid 3D
])
def test_device_estimate_matches_the_fields_a_run_allocates(name, opts, monkeypatch):
    """Every Taichi field of the simulation, the renderer and the checkpoint snapshot (what
    ``taichi-apic run`` builds), recorded as it is created, against the estimate: within 10 %."""
    from taichi_apic import checkpoint as ckpt
    from taichi_apic.simulation import Simulation
    from taichi_apic.outputs import FrameRenderer
    scene = apply_overrides(load_scene(os.path.join(SCENES, name + ".toml")), res=(96, 64), **opts)
    rec = _FieldRecorder(monkeypatch)
    sim = Simulation(scene)
    FrameRenderer(scene, sim.capacity)
    ckpt.Snapshot(sim)
    est = estimate(scene)
    device = est.parts["particles"] + est.parts["grid"] + est.parts["renderer"]
    assert device == pytest.approx(rec.bytes, rel=0.10), (format_bytes(device), format_bytes(rec.bytes))
    assert est.capacity == sim.capacity or est.capacity == pytest.approx(sim.capacity, rel=0.02)


def _peak_rss_of_run(scene_path, out, grid):
    """Peak RSS (bytes) of a CLI run of one frame in a fresh process: its VmHWM (getrusage's
    ru_maxrss would carry the forking pytest worker's peak across the exec)."""
    code = ("from taichi_apic.cli import main\n"
            f"rc = main(['run', {scene_path!r}, '--grid', '{grid}', '--out', {out!r}, '--quiet'])\n"
            "hwm = [ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM:')][0]\n"
            "print('PEAK', rc, hwm)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=ROOT), timeout=300)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("PEAK")]
    assert line, p.stdout + p.stderr
    _, rc, kib = line[0].split()
    assert rc == "0", p.stderr
    return int(kib) * 1024


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads VmHWM from /proc")
def test_peak_estimate_matches_a_real_runs_peak_rss(tmp_path):
    """A 2D slab of 1.5 million particles: the peak RSS it adds over the same scene at 16
    cells (Taichi's runtime, the compiler, Python) against what the estimate adds: 30 %."""
    path = tmp_path / "slab.toml"
    path.write_text(SLAB_2D)
    small = _peak_rss_of_run(str(path), str(tmp_path / "small"), 16)
    big = _peak_rss_of_run(str(path), str(tmp_path / "big"), 1024)
    scene = load_scene(str(path))
    e_small, e_big = estimate(scene), estimate(apply_overrides(scene, grid=1024))
    measured, estimated = big - small, e_big.peak - e_small.peak
    assert estimated > 200 * 1024 ** 2          # the run is big enough to measure
    assert estimated == pytest.approx(measured, rel=0.30), (format_bytes(estimated), format_bytes(measured))
    # the fixed allowance for Taichi and its compiler covers the small run's whole peak
    assert e_small.peak >= small


def test_limit_reads_memavailable_and_ulimit(monkeypatch):
    lim = memory.available()
    assert lim is not None and lim.bytes > 0
    assert memory.available(12345).bytes == 12345 and memory.available(12345).source == "--max-memory"
    # under an address-space limit the headroom is the limit less what is mapped (and Taichi's
    # start-up reservation, once the runtime is up it is already mapped)
    soft = 3 * 1024 ** 3
    monkeypatch.setattr(resource, "getrlimit", lambda what: (soft, resource.RLIM_INFINITY))
    lim = memory.available()
    assert lim.bytes < soft and "ulimit -v" in lim.source


def test_big_scene_is_refused_with_the_estimate_the_limit_and_the_keys():
    scene = scene_from_dict(tomllib.loads(BIG_3D), source="big.toml")
    est = estimate(scene)
    assert est.particles == pytest.approx(0.8 * 0.4 * 0.8 * 1024 ** 3 * 27, rel=1e-3)
    with pytest.raises(memory.MemoryRefused) as info:
        memory.check(scene, est, memory.Limit(8 * 1024 ** 3, "MemAvailable"))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("big.toml: memory: the run needs about ")
    assert "8 GiB (MemAvailable)" in msg and "domain.resolution (1024 now" in msg and "bodies[0].ppc (27 now)" in msg
    assert "32-bit" in msg        # 7.4e9 particles: beyond Taichi's field index as well
    # a scene that fits passes; --max-memory below its need refuses it
    small = apply_overrides(scene, grid=32)
    memory.check(small, estimate(small), memory.Limit(8 * 1024 ** 3, "MemAvailable"))
    with pytest.raises(memory.MemoryRefused) as info:
        memory.check(small, estimate(small), memory.Limit(1024 ** 2, "--max-memory"))
    assert "more than the 1 MiB (--max-memory) available" in str(info.value)


def _capped(argv, tmp_path):
    """A CLI process under ``ulimit -v 6000000`` (RLIMIT_AS = 6000000 KiB)."""
    cap = 6000000 * 1024

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "taichi_apic"] + argv, capture_output=True, text=True,
                       cwd=str(tmp_path), env=dict(os.environ, PYTHONPATH=ROOT), preexec_fn=limit,
                       timeout=120)
    return p, time.perf_counter() - t0


@pytest.mark.parametrize("command", ["check", "run"])
def test_1024_cubed_scene_is_refused_fast_under_ulimit(command, tmp_path):
    """The scene that drove ``check`` to 23 GB: refused with one line and exit 2, in seconds,
    in a process capped at 6 GB of address space; nothing is written."""
    (tmp_path / "big.toml").write_text(BIG_3D)
    argv = [command, "big.toml"] + (["--out", "out"] if command == "run" else [])
    p, seconds = _capped(argv, tmp_path)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert p.stderr.startswith("big.toml: memory: the run needs about ")
    # the limit is the smaller of MemAvailable and the headroom under the cap
    assert ("ulimit -v" in p.stderr or "MemAvailable" in p.stderr) and "bodies[0].ppc (27 now)" in p.stderr
    assert seconds < 30
    if command == "run":
        assert not (tmp_path / "out").exists()       # refused before the output folder is made
    # the same scene at 64 cells fits: check prints the estimate and the limit
    if command == "check":
        p, _ = _capped(["check", "big.toml", "--grid", "64"], tmp_path)
        assert p.returncode == 0, p.stderr
        mem = [ln for ln in p.stdout.splitlines() if ln.startswith("memory")]
        assert len(mem) == 1 and "at peak" in mem[0] and ("ulimit -v" in mem[0] or "MemAvailable" in mem[0])


def test_check_prints_the_estimate_of_a_big_scene_without_seeding_it(tmp_path, capsys):
    """116 million particles allowed by --max-memory: check names them from the shapes,
    seeds nothing (the seeding alone would take 16 GiB) and returns at once."""
    from taichi_apic.cli import main
    (tmp_path / "big.toml").write_text(BIG_3D)
    t0 = time.perf_counter()
    assert main(["check", str(tmp_path / "big.toml"), "--grid", "256", "--max-memory", "100T"]) == 0
    assert time.perf_counter() - t0 < 5
    text = capsys.readouterr().out
    assert "(about 1.16e+08 particles, estimated from the shapes (not seeded))" in text
    mem = [ln for ln in text.splitlines() if ln.startswith("memory")][0]
    assert "100 TiB (--max-memory) available" in mem and "x 388 B" in mem
