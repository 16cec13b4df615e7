"""`taichi-apic sweep`: the product of --set values over any scene key, checked before anything
runs; per-variant files, summary.csv / summary.md / pareto.png written by the client, resume,
a blow-up recorded with the guard's diagnosis, and the same rows serially and on Dask workers."""
import csv
import os
import re
import subprocess
import sys

import pytest

from taichi_apic.cli import main
from taichi_apic.scene.loader import tomllib
from taichi_apic.scene_sweep import TIMING, build_variants, parse_sets

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DISK = os.path.join(ROOT, "scenes", "rotating_disk_2d.toml")


def _base():
    with open(DISK, "rb") as f:
        return tomllib.load(f)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_the_product_of_the_values_and_the_variant_names():
    sets = parse_sets(["transfer=pic,flip0.95", "domain.resolution=24,32", "bodies[0].ppc=4",
                       "materials.rubber.color=\"#ff0000\",#00ff00"])
    vs = build_variants(_base(), sets, frames=3)
    assert [n for n, _v, _d in vs] == [
        "transfer=pic__domain.resolution=24__bodies_0_.ppc=4__materials.rubber.color=_ff0000",
        "transfer=pic__domain.resolution=24__bodies_0_.ppc=4__materials.rubber.color=_00ff00",
        "transfer=pic__domain.resolution=32__bodies_0_.ppc=4__materials.rubber.color=_ff0000",
        "transfer=pic__domain.resolution=32__bodies_0_.ppc=4__materials.rubber.color=_00ff00",
        "transfer=flip0.95__domain.resolution=24__bodies_0_.ppc=4__materials.rubber.color=_ff0000",
        "transfer=flip0.95__domain.resolution=24__bodies_0_.ppc=4__materials.rubber.color=_00ff00",
        "transfer=flip0.95__domain.resolution=32__bodies_0_.ppc=4__materials.rubber.color=_ff0000",
        "transfer=flip0.95__domain.resolution=32__bodies_0_.ppc=4__materials.rubber.color=_00ff00"]
    name, values, d = vs[6]
    assert values == {"transfer": "flip0.95", "domain.resolution": "32", "bodies[0].ppc": "4",
                      "materials.rubber.color": "\"#ff0000\""}
    assert d["transfer"] == {"scheme": "flip", "flip_alpha": 0.95} and d["domain"]["resolution"] == 32
    assert d["bodies"][0]["ppc"] == 4 and d["materials"]["rubber"]["color"] == "#ff0000"
    assert vs[1][2]["materials"]["rubber"]["color"] == "#00ff00"          # a bare word is a string
    assert d["time"]["frames"] == 3 and d["output"] == {"video": "none"}
    assert "flip_alpha" not in vs[0][2]["transfer"]
    # a missing table is created; TOML values keep their type
    (_n, _v, d), = build_variants(_base(), parse_sets(["pressure.tol=1e-6", "time.clamp_dt=true"]))
    assert d["pressure"] == {"tol": 1e-6} and d["time"]["clamp_dt"] is True
    assert build_variants(_base(), [])[0][0] == "base"


def test_a_bad_value_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", DISK, "--set", "time.cfl=0.5,-1", "--set", "domain.resolution=24",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"variant time.cfl=-1 domain.resolution=24: {DISK}: time.cfl: "), err
    assert not out.exists()


def test_a_bad_path_is_refused(tmp_path, capsys):
    out = tmp_path / "sw"
    for opt, says in [("bodies[3].ppc=4", "--set bodies[3].ppc=4: bodies[3] does not exist: the scene's bodies "
                                          "has 1 entry; allowed: indices 0..0"),
                      ("domain.resolution.x=1", "--set domain.resolution.x=1: domain.resolution is a number, "
                                                "not a table"),
                      ("colliders[0].radius=1", "--set colliders[0].radius=1: colliders does not exist"),
                      ("time.cfl", "--set: 'time.cfl' is not KEY=V1,V2,..."),
                      ("transfer=pic,flop", "--set transfer=pic,flop: 'flop' is not a transfer")]:
        assert main(["sweep", DISK, "--set", opt, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(says), (opt, err)
    assert main(["sweep", DISK, "--metric", "speed", "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith("--metric: 'speed' is not a metric; allowed: energy_kept,")
    assert not out.exists()


def test_summary_blowup_and_resume(tmp_path, capsys):
    """FLIP with CFL 1 on a nearly incompressible disk: wave_cfl 1 blows up in the first frame
    (the guard's energy check), wave_cfl 0.3 runs; the blow-up is a row, not the end of the sweep."""
    out = tmp_path / "sw"
    argv = ["sweep", DISK, "--set", "time.wave_cfl=0.3,1.0", "--set", "transfer=flip",
            "--set", "materials.rubber.nu=0.49", "--set", "time.cfl=1.0", "--set", "domain.resolution=24",
            "--frames", "3", "--out", str(out)]
    assert main(argv) == 0
    cap = capsys.readouterr()
    names = ["time.wave_cfl=0.3__transfer=flip__materials.rubber.nu=0.49__time.cfl=1.0__domain.resolution=24",
             "time.wave_cfl=1.0__transfer=flip__materials.rubber.nu=0.49__time.cfl=1.0__domain.resolution=24"]
    progress = [ln for ln in cap.err.splitlines() if ln.startswith("sweep [")]
    assert len(progress) == 2 and progress[1].startswith("sweep [2/2]") and "(1 failed," in progress[1]
    assert re.search(r" s, about \d+:\d\d left\)$", progress[0]) and "left" not in progress[1]   # the ETA
    rows = _rows(out / "summary.csv")
    assert [r["variant"] for r in rows] == names
    ok, bad = rows
    assert ok["status"] == "ok" and ok["time.wave_cfl"] == "0.3" and ok["transfer"] == "flip"
    assert ok["frames"] == "3" and ok["particles"] == "448" and float(ok["wall_s"]) > 0 and float(ok["cpu_s"]) > 0
    assert abs(float(ok["mass_drift"])) < 1e-6 and 0 < float(ok["KE_end_over_max"]) <= 1
    assert bad["status"].startswith(f"{DISK}: frame 1 (t = 0.04167 s): guard check 'energy' failed: ")
    assert "\n" not in bad["status"] and bad["frames"] == "0"
    v_ok, v_bad = out / "variants" / names[0], out / "variants" / names[1]
    assert [r["frame"] for r in _rows(v_ok / "diagnostics.csv")] == ["0", "1", "2", "3"]
    assert [r["frame"] for r in _rows(v_bad / "diagnostics.csv")] == ["0"]       # the failed frame is not kept
    assert (v_ok / "scene.toml").exists() and not (v_ok / "frames").exists()
    md = (out / "summary.md").read_text()
    lines = md.splitlines()
    assert lines[0] == ("| time.wave_cfl | transfer | materials.rubber.nu | time.cfl | domain.resolution | status | "
                        "particles | wall s | CPU s | wall s / sim s | energy_kept | angular_momentum_kept | "
                        "volume_drift (%) | Pareto |")
    assert lines[2].startswith("| 0.3 | flip | 0.49 | 1.0 | 24 | ok | 448 |") and lines[2].endswith("| ◆ |")
    assert lines[3].startswith("| 1.0 | flip | 0.49 | 1.0 | 24 | failed [1] |")
    assert f"[1] {bad['status']}" in lines
    assert (out / "pareto.png").stat().st_size > 0
    assert not [p for p in os.listdir(out) if ".tmp" in p]
    # a rerun skips both; deleting a row reruns only that variant
    before = (out / "summary.csv").read_bytes()
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert "2 of 2 variants already in" in cap.err and "sweep [" not in cap.err
    assert (out / "summary.csv").read_bytes() == before
    with open(out / "summary.csv", newline="") as f:
        text = f.read().splitlines(keepends=True)
    (out / "summary.csv").write_text("".join(l for l in text if not l.startswith(names[0])))
    assert main(argv) == 0
    cap = capsys.readouterr()
    progress = [ln for ln in cap.err.splitlines() if ln.startswith("sweep [")]
    assert len(progress) == 1 and progress[0].startswith("sweep [2/2] time.wave_cfl=0.3 "), progress
    again = _rows(out / "summary.csv")
    assert [r["variant"] for r in again] == names and again[1] == bad
    assert {k: v for k, v in again[0].items() if k not in TIMING} == {k: v for k, v in ok.items() if k not in TIMING}


def _sweep(out, *extra):
    argv = ["sweep", DISK, "--set", "transfer=pic,apic", "--set", "materials.rubber.E=2e4,4e4",
            "--set", "domain.resolution=24", "--frames", "3",
            "--threads", "1", "--out", str(out), "--quiet", *extra]
    code = f"import sys; from taichi_apic.cli import main; sys.exit(main({argv!r}))"
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return _rows(os.path.join(out, "summary.csv"))


def test_serial_and_dask_workers_give_the_same_rows(tmp_path):
    """Each transfer's two E values run on one Simulation, serially and as one task on a worker
    (two groups for two workers); every row is the same apart from the timings."""
    serial = _sweep(tmp_path / "serial")
    dask = _sweep(tmp_path / "dask", "--workers", "2", "--images")
    assert [r["variant"] for r in dask] == [f"transfer={t}__materials.rubber.E={e}__domain.resolution=24"
                                           for t in ("pic", "apic") for e in ("2e4", "4e4")]

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]
    assert strip(dask) == strip(serial)
    assert all(r["status"] == "ok" for r in dask)
    assert len({r["KE_end_over_max"] for r in dask}) == 4
    name = "transfer=apic__materials.rubber.E=4e4__domain.resolution=24"
    frames = tmp_path / "dask" / "variants" / name / "frames"
    assert sorted(os.listdir(frames)) == [f"{i:05d}.png" for i in range(4)]      # written by the client
    assert (tmp_path / "serial" / "variants" / name / "diagnostics.csv").read_text().splitlines()[1:] != []


def test_a_dask_task_returns_a_failed_variant_as_text_and_runs_the_rest(tmp_path):
    """``run_batch`` (a group's task) records a variant that raises as ``{"error": text}``: an
    exception object inside the result list would have to unpickle on the client, and the
    project's SceneError does not; the next variant is built anew and runs."""
    import pickle

    from taichi_apic.scene_sweep import run_batch
    variants = build_variants(_base(), parse_sets(["materials.rubber.E=2e4,-1,4e4", "domain.resolution=24"]),
                              frames=1)
    res = run_batch([(data, DISK, name, False) for name, _v, data in variants])
    res = pickle.loads(pickle.dumps(res))
    assert [set(r) for r in res] == [{"summary", "files"}, {"error"}, {"summary", "files"}]
    assert res[1]["error"].startswith(f"SceneError: {DISK}: materials.rubber.E: -1 is out of range")
    assert res[0]["summary"]["status"] == res[2]["summary"]["status"] == "ok"
    assert res[0]["summary"]["KE_end_over_max"] != res[2]["summary"]["KE_end_over_max"]


def test_reuse_groups_become_a_task_each_the_largest_halved_for_idle_workers():
    from taichi_apic.scene_sweep import split_for_workers
    assert split_for_workers([[0, 2], [1, 3]], 2) == [[0, 2], [1, 3]]
    assert split_for_workers([[0, 1, 2, 3, 4]], 2) == [[0, 1, 2], [3, 4]]
    assert split_for_workers([[0, 1, 2, 3, 4], [5]], 4) == [[0, 1], [2], [3, 4], [5]]
    assert split_for_workers([[0], [1]], 8) == [[0], [1]]


def _sweep_log(tmp_path, tag, *extra):
    """A sweep of two E values on one compiled configuration, in a subprocess on an empty cache
    with Taichi's debug log: (Taichi keys compiled, keys loaded from the cache, compile log lines,
    summary rows)."""
    from taichi_apic import runtime
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path / f"cache_{tag}"), TI_LOG_LEVEL="debug")
    argv = ["sweep", DISK, "--set", "materials.rubber.E=2e4,4e4", "--set", "transfer=flip0.9",
            "--set", "domain.resolution=24", "--frames", "2", "--out", str(tmp_path / f"sw_{tag}"), *extra]
    p = subprocess.run([sys.executable, "-m", "taichi_apic"] + argv, cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    log = p.stdout + p.stderr
    assert p.returncode == 0, log[-2000:]
    lines = [ln for ln in log.splitlines() if "compile_and_cache_kernel" in ln]
    compiled, loaded = runtime.cache_log_keys(log)
    rows = _rows(tmp_path / f"sw_{tag}" / "summary.csv")
    assert [r["status"] for r in rows] == ["ok"] * 2
    assert len({r["KE_end_over_max"] + r["L_end_over_start"] for r in rows}) == 2     # E took effect
    return compiled, loaded, lines, rows, p.stdout


def test_variants_that_differ_in_run_time_numbers_compile_their_kernels_once(tmp_path):
    """Serially, two values of E run on one Simulation: every kernel is compiled once, by the
    first variant, and the later ones neither compile nor load any (Taichi's debug log).  With
    --no-reuse each variant is built on a fresh Taichi program, as a Dask task is, so its fields
    get the ids a new process gives them: the later variants load every kernel the first
    compiled from the cache."""
    compiled, loaded, lines, rows, out = _sweep_log(tmp_path, "reuse")
    assert len(compiled) > 10 and len(lines) == len(compiled), (len(lines), len(compiled))
    assert not loaded, sorted(loaded)[:5]
    assert "(2 variants, 0 failed, 1 Simulation built)" in out
    compiled2, loaded2, lines2, rows2, out2 = _sweep_log(tmp_path, "fresh", "--no-reuse")
    assert len(compiled2) > 10 and len(lines2) == len(compiled2), (len(lines2), len(compiled2))
    assert compiled2 <= loaded2, sorted(compiled2 - loaded2)[:5]
    assert "(2 variants, 0 failed, 2 Simulations built)" in out2
    assert [{k: v for k, v in r.items() if k not in TIMING} for r in rows] == \
        [{k: v for k, v in r.items() if k not in TIMING} for r in rows2]


def _diagnostics_less_timing(path):
    rows = _rows(path)
    return [{k: v for k, v in r.items() if k not in ("wall_s", "pressure_seconds")} for r in rows]


@pytest.mark.parametrize("case", ["mpm", "fluid"])
def test_variants_run_on_one_simulation_equal_variants_built_alone(tmp_path, capsys, case):
    """The variants a serial sweep runs on one Simulation (updated, reset to the seeded state)
    give every diagnostics value, every summary value but the timings and every frame (fluid:
    with --images) that each built alone on a fresh program gives, bit for bit.  MPM: two E values
    times two transfers, whose variants interleave in the product's order (two Simulations, each
    running its transfer's variants); fluid: two gravities (one Simulation),
    the fountain with one wall moving, its sinks and its nozzle in the pool (a reset that left the
    nozzle on made its cells solid at frame 0: another volume, another volume drift)."""
    if case == "mpm":
        scene = DISK
        sets = ["--set", "materials.rubber.E=2e4,4e4", "--set", "transfer=apic,pic", "--set", "domain.resolution=24"]
        builds, images = 2, []
    else:
        scene = os.path.join(ROOT, "scenes", "fountain_2d.toml")       # its nozzle lies in the pool
        sets = ["--set", "gravity=[0,-9.81],[0,-5]", "--set", "domain.resolution=40",
                "--set", "colliders[0].amplitude=[0.0,0.03]", "--set", "colliders[0].period=0.4"]
        builds, images = 1, ["--images"]
    outs = {}
    for tag, extra in (("shared", []), ("alone", ["--no-reuse"])):
        out = tmp_path / tag
        assert main(["sweep", scene, *sets, "--frames", "3", "--out", str(out), *images, *extra]) == 0
        outs[tag] = (out, capsys.readouterr().out)
    (shared, said), (alone, said_alone) = outs["shared"], outs["alone"]
    n = 4 if case == "mpm" else 2
    assert f"({n} variants, 0 failed, {builds} Simulation{'s' if builds > 1 else ''} built)" in said
    assert f"({n} variants, 0 failed, {n} Simulations built)" in said_alone
    rows, rows_alone = _rows(shared / "summary.csv"), _rows(alone / "summary.csv")
    assert [{k: v for k, v in r.items() if k not in TIMING} for r in rows] == \
        [{k: v for k, v in r.items() if k not in TIMING} for r in rows_alone]
    assert all(r["status"] == "ok" for r in rows) and len(rows) == n
    last_ke = {_rows(shared / "variants" / r["variant"] / "diagnostics.csv")[-1]["kinetic_energy"] for r in rows}
    assert len(last_ke) == n                # every variant's numbers took effect
    for r in rows:
        v = r["variant"]
        d = _diagnostics_less_timing(shared / "variants" / v / "diagnostics.csv")
        assert d == _diagnostics_less_timing(alone / "variants" / v / "diagnostics.csv") and len(d) == 4
        if images:
            frames = sorted(os.listdir(shared / "variants" / v / "frames"))
            assert frames == [f"{i:05d}.png" for i in range(4)]
            for f in frames:
                assert (shared / "variants" / v / "frames" / f).read_bytes() == \
                    (alone / "variants" / v / "frames" / f).read_bytes()
    if case == "fluid":     # a reset reports no projection at frame 0, as a new solver does
        assert all(_rows(shared / "variants" / r["variant"] / "diagnostics.csv")[0]["pressure_iters"] == "0"
                   for r in rows)
