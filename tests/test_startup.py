"""Warm starts: a second process compiles no kernel of a scene the first process ran.

Taichi writes its offline kernel cache when its program is finalized; the runtime
finalizes at exit on every path (done, guard stop, interrupt, bad input after
``ti.init``).  Each test runs real CLI processes against an empty cache folder of
its own and reads Taichi's own debug log: ``compile_and_cache_kernel`` is logged
for every kernel compiled, ``... from cache (key=...)`` for every kernel loaded from disk
(and again at each later launch of it); the tests compare the sets of kernel keys
(``runtime.cache_log_keys``).
"""
import csv
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from taichi_apic import runtime

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# the CLI with Taichi's own front end where the runtime trims it: a parse of every ti.func at each
# call site, the declaring stacks and the per-node dispatch (``runtime._lean_taichi_frontend``
# items 4-6 each stand aside when they find this mark)
TAICHIS_OWN_FRONT_END = ("import taichi.lang.kernel_impl as ki, taichi.lang.util as tu, "
                         "taichi.lang.ast.ast_transformer_utils as atu; ki._get_tree_and_ctx._lean = True; "
                         "tu.get_traceback._lean = True; atu.Builder.__call__._lean = True; ")
TAICHIS_OWN_CLI = TAICHIS_OWN_FRONT_END + "import sys; from taichi_apic.cli import main; sys.exit(main(sys.argv[1:]))"


def cli(args, cache, debug=True, lean_front_end=True):
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(cache))
    if debug:
        env["TI_LOG_LEVEL"] = "debug"
    cmd = [sys.executable, "-m", "taichi_apic"] if lean_front_end else [sys.executable, "-c", TAICHIS_OWN_CLI]
    p = subprocess.run(cmd + args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    log = p.stdout + p.stderr
    compiled, loaded = runtime.cache_log_keys(log)      # kernel keys, as sets
    return p.returncode, log, compiled, loaded


def run_args(scene, out, *extra):
    return ["run", os.path.join(ROOT, "scenes", scene), "--frames", "2", "--grid", "16", "--res", "32x32",
            "--video", "none", "--out", str(out), "--overwrite", *extra]


@pytest.mark.parametrize("scene", ["jelly_drop_2d.toml", "jelly_3d.toml", "dam_break_2d.toml"])
def test_second_process_compiles_no_kernel(scene, tmp_path):
    cache = tmp_path / "cache"
    rc, log, compiled, cached = cli(run_args(scene, tmp_path / "a"), cache)
    assert rc == 0, log[-2000:]
    assert len(compiled) > 10 and not cached, (len(compiled), len(cached))
    assert "kernels: compiling" in log
    rc, log, compiled2, cached2 = cli(run_args(scene, tmp_path / "b"), cache)
    assert rc == 0, log[-2000:]
    assert not compiled2, [ln for ln in log.splitlines() if "compile_and_cache_kernel" in ln][:5]
    assert cached2 == compiled, (len(cached2), len(compiled), sorted(cached2 ^ compiled)[:5])   # every kernel from disk
    assert "kernels: loading from Taichi's cache" in log
    # the kernels' IR (their cache key is its hash) is the same with Taichi's own front end
    # (every ti.func call site parses its source again, full declaring stacks, Taichi's per-node
    # dispatch): a third process using it compiles nothing and loads the same kernels
    rc, log, compiled3, cached3 = cli(run_args(scene, tmp_path / "c"), cache, lean_front_end=False)
    assert rc == 0, log[-2000:]
    assert not compiled3 and cached3 == cached2, \
        (len(compiled3), len(cached3), [ln for ln in log.splitlines() if "compile_and_cache_kernel" in ln][:5])


# a scene's numbers that its kernels read at run time (``constants.py``): materials' numbers,
# gravity and, given as a transfer name, the FLIP fraction; the edited lines of each scene file
RUN_TIME_EDITS = {
    "default.toml": {"E = 3e4": "E = 4.5e4", "bulk_modulus = 1e5": "bulk_modulus = 1.5e5",
                     "density = 400": "density = 350", "gravity = [0.0, -9.81]": "gravity = [0.0, -7.0]",
                     "\ncfl = 0.5": "\ncfl = 0.4"},
    "fountain_2d.toml": {"density = 1000": "density = 900", "gravity = [0.0, -9.81]": "gravity = [0.0, -7.0]",
                         "cfl = 0.5": "cfl = 0.4"},      # the fluid, with emitters (their mass, g) and a sink
}
GRID = {"fountain_2d.toml": ("--grid", "32")}      # at 16 cells its nozzle lies in the wall band
# what the run computed (wall and pressure-solve seconds aside)
_TIMED = ("wall_s", "pressure_seconds")


def _rows(out):
    with open(os.path.join(out, "diagnostics.csv"), newline="") as f:
        return [{k: v for k, v in r.items() if k not in _TIMED} for r in csv.DictReader(f)]


@pytest.mark.parametrize("scene", sorted(RUN_TIME_EDITS))
def test_another_value_of_a_material_number_gravity_or_the_flip_fraction_compiles_no_kernel(scene, tmp_path):
    text = open(os.path.join(ROOT, "scenes", scene)).read()
    for old, new in RUN_TIME_EDITS[scene].items():
        assert text.count(old) >= 1, old
        text = text.replace(old, new)
    variant = tmp_path / scene
    variant.write_text(text)

    def args(path, out, alpha):         # run_args joins an absolute path as itself
        return run_args(str(path), out, "--transfer", f"flip{alpha}", *GRID.get(scene, ()))

    cache = tmp_path / "cache"
    rc, log, compiled, _ = cli(args(scene, tmp_path / "a", 0.9), cache)
    assert rc == 0, log[-2000:]
    rc, log, compiled_b, cached_b = cli(args(variant, tmp_path / "b", 0.8), cache)
    assert rc == 0, log[-2000:]
    assert not compiled_b, [ln for ln in log.splitlines() if "compile_and_cache_kernel" in ln][:5]
    assert cached_b == compiled, (len(cached_b), len(compiled))
    assert "kernels: loading from Taichi's cache" in log
    # the numbers took effect: the variant in an empty cache of its own (its kernels compiled
    # for it) computes the same rows, and they differ from the first scene's
    rc, log, compiled_c, _ = cli(args(variant, tmp_path / "c", 0.8), tmp_path / "cache_c", debug=False)
    assert rc == 0, log[-2000:]
    a, b, c = _rows(tmp_path / "a"), _rows(tmp_path / "b"), _rows(tmp_path / "c")
    assert b == c
    assert len(b) == 3 and b[1:] != a[1:] and b[2]["kinetic_energy"] != a[2]["kinetic_energy"]


def _sigint_as_in_a_terminal():
    """The child's SIGINT as a shell gives it: default action, not blocked.  An ignored SIGINT
    is inherited across exec, and Python then installs no handler, so Ctrl-C does nothing: in
    every full-suite run (two xdist workers) of 24 December the SIGINT sent here was lost while
    the run went on writing frames, never when the test ran alone; run from a process that
    ignores SIGINT, the test without this reset fails the same way, and with it passes."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def _signal_state(pid) -> str:
    """The signal masks (SigBlk, SigIgn, SigCgt) of this process and of ``pid``, from /proc."""
    out = []
    for who, path in (("test", "/proc/self/status"), ("run", f"/proc/{pid}/status")):
        try:
            with open(path) as f:
                out.append(who + " " + " ".join(ln.strip() for ln in f if ln.startswith(("SigBlk", "SigIgn", "SigCgt"))))
        except OSError as e:
            out.append(f"{who}: {e}")
    return "; ".join(out)


def test_interrupted_run_writes_the_cache(tmp_path):
    """Ctrl-C (SIGINT) mid-run: exit 130, and the kernels compiled until then are on disk,
    so the next run loads them instead of compiling them again."""
    cache = tmp_path / "cache"
    out = tmp_path / "run"
    # PYTHONFAULTHANDLER: should the run not end after the signal, SIGABRT makes it print every
    # thread's Python stack, which the failure shows
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(cache), PYTHONFAULTHANDLER="1")
    cmd = [sys.executable, "-m", "taichi_apic"] + run_args("jelly_drop_2d.toml", out)
    cmd[cmd.index("--frames") + 1] = "100000"    # cannot finish before the signal, however fast frames come
    err = tmp_path / "stderr.txt"
    with open(err, "w") as err_f:
        p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err_f,
                             preexec_fn=_sigint_as_in_a_terminal)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and p.poll() is None:
            if (out / "frames" / "00002.png").exists():
                break
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        try:
            rc = p.wait(timeout=120)
        except subprocess.TimeoutExpired:
            state = _signal_state(p.pid)
            p.send_signal(signal.SIGABRT)
            p.wait(timeout=30)
            pytest.fail(f"no exit 120 s after SIGINT ({state}); the run's stacks:\n" + err.read_text()[-6000:])
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 130, err.read_text()[-2000:]
    assert any(files for _, _, files in os.walk(cache)), "the interrupted run wrote no cache"
    rc, log, compiled, cached = cli(run_args("jelly_drop_2d.toml", tmp_path / "b"), cache)
    assert rc == 0, log[-2000:]
    assert len(cached) > 10 and not compiled, (len(compiled), len(cached))


def test_the_kernel_cache_holds_a_gibibyte_unless_the_environment_sets_its_size(tmp_path):
    """Taichi's own cap is 100 MB (about a hundred toy scene configurations), past which each process
    end evicts a quarter of the cache; runtime.init raises it to 1 GiB, and
    TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES still overrides it."""
    code = ("from taichi_apic import runtime; import taichi as ti; runtime.init(); "
            "print('cap', ti.lang.impl.current_cfg().offline_cache_max_size_of_files)")
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path))
    env.pop("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", None)
    for extra, want in (({}, 1 << 30), ({"TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES": "12345678"}, 12345678)):
        p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(env, **extra),
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        assert f"cap {want}" in p.stdout, p.stdout


def test_taichi_runs_a_thread_per_core_the_process_may_use(tmp_path):
    """Taichi starts a thread per online core, ignoring the affinity mask and a container's CPU
    quota (``taskset -c 0``, ``docker --cpus 2``): runtime.init gives it the cores the process may
    use (``runtime.usable_cores``), while ``--threads`` (``threads=``) and Taichi's own
    TI_CPU_MAX_NUM_THREADS still choose."""
    if not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2:
        pytest.skip("no affinity masks here, or one core: every count is one")
    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from taichi_apic import runtime; runtime.init(); print('default', runtime.cpu_threads()); "
            "runtime.finalize(); runtime.init(threads=3); print('asked', runtime.cpu_threads())")
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path))
    env.pop("TI_CPU_MAX_NUM_THREADS", None)
    for extra, want in (({}, "default 1"), ({"TI_CPU_MAX_NUM_THREADS": "3"}, "default 3")):
        p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(env, **extra),
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        assert want in p.stdout and "asked 3" in p.stdout, p.stdout


def test_a_containers_cpu_quota_is_read_from_its_cgroup_files(tmp_path):
    """``docker --cpus 2`` on a 16-core host leaves 16 cores in the affinity mask; the cgroup's
    quota over its period (rounded up) is what Taichi's threads and a team may keep busy
    (``runtime.cpu_quota``: cgroup v2's ``cpu.max``, else v1's quota and period files)."""
    made = []

    def files(*texts):
        for text in texts:
            made.append(tmp_path / f"q{len(made)}")
            made[-1].write_text(text)
        return tuple(str(f) for f in made[-len(texts):])
    assert runtime.cpu_quota((files("200000 100000\n"),)) == 2
    assert runtime.cpu_quota((files("150000 100000\n"),)) == 2          # 1.5 cores: two may run
    assert runtime.cpu_quota((files("50000 100000\n"),)) == 1
    assert runtime.cpu_quota((files("max 100000\n"),)) is None          # no quota
    assert runtime.cpu_quota((files("-1\n", "100000\n"),)) is None      # cgroup v1, no quota
    assert runtime.cpu_quota((files("300000\n", "100000\n"),)) == 3     # cgroup v1
    assert runtime.cpu_quota(((str(tmp_path / "missing"),), files("100000 100000\n"))) == 1   # v2 absent, v1 read
    assert runtime.cpu_quota(((str(tmp_path / "missing"),),)) is None


def test_a_field_records_the_frames_that_declared_it_without_their_source():
    """``runtime._lean_taichi_frontend`` item 5: the declaring stack Taichi keeps with each field
    (for its message about a field never placed) lists the frames ``traceback`` lists, oldest
    first, down to the line that declared the field, then Taichi's own; no source line is read."""
    import traceback

    import taichi as ti

    def declare():
        here = traceback.extract_stack()
        f = ti.field(ti.f32, shape=(3,))        # the line after ``here``
        return f, here

    f, here = declare()
    tb = f.vars[0].declaration_tb
    frames = re.findall(r'  File "(.*)", line (\d+), in (\S+)\n', tb)
    want = [(s.filename, str(s.lineno), s.name) for s in here]
    want[-1] = (here[-1].filename, str(here[-1].lineno + 1), "declare")
    assert frames[:len(want)] == want
    assert frames[len(want):] and all(os.sep + "taichi" + os.sep in fn for fn, _, _ in frames[len(want):])
    assert tb == "".join(f'  File "{fn}", line {ln}, in {name}\n' for fn, ln, name in frames)   # no source lines


BAD_KERNELS = """
from taichi_apic import runtime
runtime.init()
import taichi as ti
x = ti.field(ti.f32, shape=4)

@ti.func
def helper(a):
    return a + undefined_name

@ti.kernel
def unknown_name():
    for i in x:
        x[i] = helper(i)

@ti.kernel
def shapes_differ():
    for i in x:
        x[i] = ti.Vector([1, 2]) @ ti.Vector([1, 2, 3])

for k in (unknown_name, shapes_differ):
    try:
        k()
    except Exception as e:
        print(type(e).__name__, e)
"""


def test_kernel_errors_read_as_taichis_own_front_end_writes_them(tmp_path):
    """Items 5-6 of ``runtime._lean_taichi_frontend`` change how the front end walks a kernel,
    not what it says when a kernel is wrong: an unknown name inside an inlined ti.func and a
    shape mismatch inside Taichi's own matrix functions give the same exception types and
    messages (file, line, code, carets) as with Taichi's own front end."""
    script = tmp_path / "bad_kernels.py"
    script.write_text(BAD_KERNELS)
    out = []
    for prefix in ("", TAICHIS_OWN_FRONT_END):
        p = subprocess.run([sys.executable, "-c", prefix + f"import runpy; runpy.run_path({str(script)!r})"], cwd=ROOT,
                           capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=ROOT))
        assert p.returncode == 0, p.stderr[-2000:]
        out.append(p.stdout)
    assert out[0] == out[1]
    assert out[0].count("TaichiNameError") == 1 and out[0].count("TaichiTypeError") == 1, out[0]
    line = BAD_KERNELS.splitlines().index("    return a + undefined_name") + 1
    assert f'bad_kernels.py", line {line}, in helper' in out[0] and "^^^^^^^^^^^^^^" in out[0], out[0]


def test_setup_leaves_current_bytecode_for_every_module():
    """``tools/setup_env.sh`` byte-compiles the package: where PYTHONDONTWRITEBYTECODE is set (many
    containers and CI images), Python never writes bytecode itself, and every run compiled the
    package's sources again (0.22 s of imports against 0.05 s with bytecode, this machine).  After
    the set-up, each module has a bytecode file whose header names its source's current mtime and
    size, which is what Python checks before it uses one."""
    import glob
    import importlib.util
    import struct
    r = subprocess.run(["bash", os.path.join(ROOT, "tools", "setup_env.sh")], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    sources = glob.glob(os.path.join(ROOT, "taichi_apic", "**", "*.py"), recursive=True)
    assert len(sources) > 30
    for src in sources:
        pyc = importlib.util.cache_from_source(src)
        assert os.path.exists(pyc), pyc
        with open(pyc, "rb") as f:
            magic, flags, mtime, size = struct.unpack("<4sIII", f.read(16))
        st = os.stat(src)
        assert magic == importlib.util.MAGIC_NUMBER and flags == 0, src
        assert (mtime, size) == (int(st.st_mtime) & 0xFFFFFFFF, st.st_size & 0xFFFFFFFF), src


NDARRAYS_ACROSS_PROGRAMS = """
from taichi_apic import runtime
import taichi as ti
damaged = 0
for round_ in range(10):
    runtime.init()
    old = [ti.ndarray(ti.i32, (4, 7)) for _ in range(20)]
    runtime.finalize()                      # a Dask worker between tasks, a test worker between tests
    runtime.init()
    new = [ti.ndarray(ti.i32, (4, 7)) for _ in range(20)]
    del old                                 # collected under the new program
    filler = [ti.ndarray(ti.f32, (2, 3, 5, 6, 7)) for _ in range(40)]
    damaged += sum(tuple(a.arr.shape) != (4, 7) for a in new)
    runtime.finalize()
print("damaged", damaged)
"""


def test_an_ndarray_of_an_earlier_program_collected_later_frees_no_live_ndarray():
    """Taichi 1.7 frees a collected ndarray through the program running then, which frees its own
    ndarray at the same address: a live ndarray's C++ object was freed and reused, its shape read
    as garbage (the suite's one ``argument not found`` failure).  With the runtime's fix the twenty
    live ndarrays of each of ten rounds keep their shape; with Taichi's own ``__del__`` (the fix
    stands aside when it finds its mark) some of them lose it, so this test sees the fault."""
    own = "import taichi.lang._ndarray as nd; nd.ScalarNdarray.__del__._own_program = True\n"
    got = []
    for prefix in ("", own):
        p = subprocess.run([sys.executable, "-c", prefix + NDARRAYS_ACROSS_PROGRAMS], cwd=ROOT, capture_output=True,
                           text=True, timeout=300, env=dict(os.environ, TI_OFFLINE_CACHE="0"))
        assert p.returncode == 0, p.stderr[-2000:]
        got.append(int(re.search(r"damaged (\d+)", p.stdout).group(1)))
    assert got[0] == 0 and got[1] > 0, got
