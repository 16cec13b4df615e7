"""Accuracy/cost study: convergence rates against the expected order, every validation case at
toy size with a finite metric, and the sweep runner's CSV and resume.

Toy sizes throughout: each configuration builds (and compiles) one Simulation, several
seconds on 2 cores, so the tests run as few configurations as the assertions need."""
import csv
import math
import os

import pytest

from taichi_apic.studies import accuracy
from taichi_apic.effects import parse_transfer
from taichi_apic.studies.cases import CASES, crossings, period_from_crossings
from taichi_apic.studies.accuracy import write_outputs
from taichi_apic.studies.report import fit_slope, pareto
from taichi_apic.studies.sweep import COLUMNS, config_key, num, read_results, run_sweep

G, T_FALL = 9.81, 0.3


def _rows(path):
    return {r["key"]: r for r in read_results(os.path.join(path, "results.csv"))}


def test_free_fall_first_order_in_dt_and_sweep_resume(tmp_path):
    """Free fall: error = g T dt / 2 exactly (symplectic Euler), a fitted slope of 1 in dt within 0.05.
    The runner: a two-configuration sweep writes two CSV rows; a rerun with one more configuration
    runs only that one and leaves the two finished rows as they were."""
    out = str(tmp_path / "study")
    two = [{"case": "free_fall", "grid": 32, "dt": dt} for dt in (2e-3, 1e-3)]
    res = run_sweep(two, out, repeats=2, stages=True, progress=False)
    keys = [config_key(c) for c in two]
    assert res["ran"] == keys and res["skipped"] == [] and res["remaining"] == []
    assert sorted(os.listdir(out)) == ["results.csv"]          # no temporary file left behind
    with open(os.path.join(out, "results.csv"), newline="") as f:
        assert next(csv.reader(f)) == COLUMNS
    first = _rows(out)
    assert list(first) == keys
    for r in first.values():
        assert r["status"] == "ok"
        assert num(r, "wall_s") > 0 and num(r, "cpu_s") > 0 and num(r, "compile_s") >= 0
        assert int(r["repeats"]) >= 2 and int(r["steps"]) > 0
        assert {"p2g", "grid_update", "g2p"} <= set(s.split("=")[0] for s in r["stages"].split(";"))
    # the second configuration only changes dt: it reuses the first one's Simulation
    assert first[keys[0]]["sim_reused"] == "0" and first[keys[1]]["sim_reused"] == "1"

    three = two + [{"case": "free_fall", "grid": 32, "dt": 5e-4}]
    res = run_sweep(three, out, repeats=1, stages=False, progress=False)
    assert res["skipped"] == keys and res["ran"] == [config_key(three[2])]
    again = _rows(out)
    assert list(again) == keys + res["ran"]
    for k in keys:
        assert again[k] == first[k]

    dts = [num(r, "dt_mean") for r in again.values()]
    errs = [num(r, "error") for r in again.values()]
    for dt, e in zip(dts, errs):
        assert e == pytest.approx(G * T_FALL * dt / 2, rel=0.02)
    slope, _ = fit_slope(dts, errs)
    assert abs(slope - 1.0) < 0.05

    # interleaved re-timing keeps the sequential medians and marks the method
    from taichi_apic.studies.sweep import retime
    assert retime(three[:2], out, rounds=2, progress=False) == []
    timed = _rows(out)
    for k in keys:
        assert timed[k]["timing"] == "interleaved x2" and timed[k]["seq_wall_s"] == first[k]["wall_s"]
        assert num(timed[k], "wall_s") > 0 and timed[k]["error"] == first[k]["error"]
    assert timed[res["ran"][0]]["timing"] == ""

    # tables and plots from the CSV
    write_outputs(out, [dict(c, sweeps=["dt"]) for c in three])
    md = open(os.path.join(out, "results.md")).read()
    assert md.count("\n| g32") == 3 and "| g32 dt0.0005 |" in md
    pytest.importorskip("matplotlib")
    assert os.path.getsize(os.path.join(out, "plots", "free_fall_cost.png")) > 0
    assert os.path.getsize(os.path.join(out, "plots", "free_fall_convergence.png")) > 0


def test_flip_fractions_share_one_simulation_and_equal_their_own_builds(tmp_path):
    """The kernels read the FLIP fraction at run time (``constants.py``): flip0.9 and flip0.97
    run on one Simulation, and flip0.97's row equals that of a sweep that built it alone;
    flip1 (pure FLIP, compiled in) gets a Simulation of its own."""
    cfgs = [{"case": "rotating_disk_mpm", "grid": 24, "frames": 4, "transfer": t} for t in ("flip0.9", "flip0.97", "flip1")]
    run_sweep(cfgs, str(tmp_path / "both"), repeats=1, stages=False, progress=False)
    run_sweep(cfgs[1:2], str(tmp_path / "alone"), repeats=1, stages=False, progress=False)
    both, alone = _rows(str(tmp_path / "both")), _rows(str(tmp_path / "alone"))
    k09, k097, k1 = (config_key(c) for c in cfgs)
    assert [both[k]["sim_reused"] for k in (k09, k097, k1)] == ["0", "1", "0"]
    computed = ("error", "energy_err", "L_ratio", "KE_ratio", "steps", "dt_mean")
    assert all(both[k097][m] == alone[k097][m] for m in computed), \
        {m: (both[k097][m], alone[k097][m]) for m in computed}
    assert both[k09]["error"] != both[k097]["error"]


def test_hydrostatic_pressure_error_is_first_order_in_dx(tmp_path):
    """The free surface sits at the face between the last fluid and the first air cell, p = 0 is
    imposed at the air cell's centre: p is off by rho g dx / 2 everywhere, first order in dx.
    Fitted slope 1 within 0.1; the tank stays at rest."""
    cfgs = [{"case": "hydrostatic_tank", "grid": g, "frames": 6} for g in (16, 32, 64)]
    run_sweep(cfgs, str(tmp_path), repeats=1, stages=False, progress=False)
    rows = list(_rows(str(tmp_path)).values())
    assert [r["status"] for r in rows] == ["ok"] * 3
    dx = [1.0 / int(r["grid"]) for r in rows]
    err = [num(r, "error") for r in rows]
    slope, _ = fit_slope(dx, err)
    assert abs(slope - 1.0) < 0.1, (dx, err)
    for h, e in zip(dx, err):
        assert e == pytest.approx(h / (2 * 0.5), rel=0.25)
    assert max(num(r, "spurious_speed") for r in rows) < 1e-3
    assert max(num(r, "div_max") for r in rows) < 1e-2


# free fall and the hydrostatic tank run above; the granular collapses at a = 0.5, 1 and 4 are the
# a = 2 case's class and scene with another column height, so a = 2 stands for them
TOY = [n for n in CASES if n not in ("free_fall", "hydrostatic_tank", "granular_collapse_a05", "granular_collapse_a1",
                                     "granular_collapse_a4")]


@pytest.mark.parametrize("name", TOY)
def test_validation_case_runs_at_toy_size(name, tmp_path):
    case = CASES[name]
    cfg = dict(case.toy, case=name)
    run_sweep([cfg], str(tmp_path), repeats=1, stages=False, progress=False)
    (r,) = _rows(str(tmp_path)).values()
    assert r["status"] == "ok", r["status"]
    assert math.isfinite(num(r, "error")) and num(r, "error") >= 0
    for m in case.metrics:
        assert math.isfinite(num(r, m)), (m, r[m])
    if case.solver == "fluid":
        assert num(r, "pressure_iters") > 0 and math.isfinite(num(r, "div_max"))
    assert int(r["particles"]) > 0 and num(r, "wall_s") > 0


def test_every_metric_has_a_report_column():
    """Each case's secondary metrics are columns of results.csv and have a heading in the report."""
    from taichi_apic.studies.cases import METRICS
    from taichi_apic.studies.report import METRIC_TEXT
    for case in CASES.values():
        assert set(case.metrics) <= set(METRICS) <= set(METRIC_TEXT), case.name


def test_plan_and_helpers():
    full, quick = accuracy.plan("full"), accuracy.plan("quick")
    for plan in (full, quick):
        keys = [config_key(c) for c in plan]
        assert len(keys) == len(set(keys))
        assert {c["case"] for c in plan} == set(CASES)
    assert len(quick) < len(full) / 5
    # every case's baseline is in the full plan, and the comparisons the report needs are there
    keys = {config_key(c) for c in full}
    for name in CASES:
        assert config_key({"case": name}) in keys
    assert config_key({"case": "taylor_green", "transfer": "pic", "grid": 128}) in keys
    assert config_key({"case": "taylor_green", "grid": 64, "ppc": 16}) in keys
    assert config_key({"case": "taylor_green", "pressure": "jacobi", "tol": 1e-3}) in keys
    # a key does not depend on how a value is written, nor on knobs that do not apply
    assert config_key({"case": "taylor_green", "grid": 64.0, "tol": "1e-5"}) == config_key({"case": "taylor_green"})
    assert config_key({"case": "free_fall", "pressure": "cg"}) == config_key({"case": "free_fall"})
    assert parse_transfer("flip0.95") == ("flip", 0.95) and parse_transfer("flip") == ("flip", 1.0)
    # Pareto front of (time, error): the points no other point beats on both
    pts = [(1.0, 5.0), (2.0, 3.0), (3.0, 4.0), (4.0, 1.0), (0.5, 9.0)]
    assert sorted(pareto(pts)) == [0, 1, 3, 4]
    # slope fit and period estimate
    assert fit_slope([1, 2, 4], [3, 12, 48])[0] == pytest.approx(2.0)
    t = [i * 0.01 for i in range(400)]
    s = [math.sin(2 * math.pi * x / 1.3) for x in t]
    assert period_from_crossings(crossings(t[1:], s[1:])) == pytest.approx(1.3, rel=1e-3)
    # log-log interpolation: exact on a power law, extended past the ends, and a nearly flat sweep
    # (PIC's error hardly falling with the grid) extrapolates to infinity instead of overflowing
    from taichi_apic.studies.findings import _interp_loglog
    import numpy as np
    xs, ys = np.array([1.0, 2.0, 4.0]), np.array([3.0, 12.0, 48.0])
    assert _interp_loglog(xs, ys, 3.0) == (pytest.approx(27.0), False)
    assert _interp_loglog(xs, ys, 8.0) == (pytest.approx(192.0), True)
    flat_err, times = np.array([0.984, 0.9999]), np.array([1.8, 0.1])
    assert _interp_loglog(flat_err, times, 0.0078) == (math.inf, True)


def test_cli_lists_the_quick_study(capsys):
    from taichi_apic.cli import main
    assert main(["study", "accuracy", "--quick", "--list", "--cases", "free_fall"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == f"{len(accuracy.plan('quick', ['free_fall']))} configurations"
    assert all(line.startswith("free_fall:") for line in out[:-1])
    assert main(["study", "accuracy", "--cases", "nope", "--list"]) == 2


def test_viscous_taylor_green_decay_rate_is_4_nu_k2():
    """scenes/validation/taylor_green_viscous.toml at 24 cells (22 across the vortex), APIC.

    The mode u = U (sin kx cos ky, -cos kx sin ky), k = pi / L over the fluid box L, is an exact
    solution of the Navier-Stokes equations in a free-slip box: the velocity decays as
    exp(-nu |k|^2 t) = exp(-2 nu k^2 t), so the kinetic energy as exp(-4 nu k^2 t)
    (nu = 0.01 m^2/s: 0.47 /s here).  The rate is a least-squares fit of ln KE over the 0.5 s.
    The transfer dissipates a little of the vortex on its own (the same run with nu = 0 decays
    at 0.085 /s, from particles bunching at the hyperbolic points); its rate is subtracted, and
    what viscosity adds must be 4 nu k^2 to 5 % (measured -1.3 %)."""
    import numpy as np
    from dataclasses import replace
    from taichi_apic.seeding import seed_scene
    from taichi_apic.simulation import Simulation
    case = CASES["taylor_green_viscous"]
    k = case.knobs({"grid": 24, "transfer": "apic", "precision": "f32"})
    rates = {}
    for viscous in (True, False):
        sc = case.scene(k)
        if not viscous:
            sc = replace(sc, materials=tuple(replace(m, viscosity=0.0) for m in sc.materials))
        sim = Simulation(sc, seeded=case.seed(sc, seed_scene(sc)))
        assert ("viscosity" in sim.plan.stage_names()) == viscous
        t, ke = [], []
        for _ in range(sc.time.frames):
            sim.advance_frame()
            t.append(sim.t)
            ke.append(sim.diagnostics()["kinetic_energy"])
        assert t[-1] == pytest.approx(0.5)
        rates[viscous] = -np.polyfit(t, np.log(ke), 1)[0]
    lo, hi = case.box(sc)
    m = case.scene(k).materials[0]
    exact = 4.0 * (m.viscosity / m.density) * (math.pi / (hi[0] - lo)) ** 2
    assert 0 < rates[False] < 0.25 * exact, rates          # the grid resolves the vortex
    assert rates[True] - rates[False] == pytest.approx(exact, rel=0.05), (rates, exact)


def test_study_time_reads_serial_and_dask_logs(tmp_path):
    """The report's sentence on how long the study took comes from study.log: the serial
    runner's restarted processes add up, a Dask run names its workers."""
    from taichi_apic.studies.findings import _study_time
    serial = tmp_path / "serial.log"
    serial.write_text("2026-12-13T10:00:00 pid 1 mode full: ran 40, skipped 0, left 259 in 600.0 s\n"
                      "2026-12-13T10:30:00 pid 1 mode full: ran 259, skipped 40, left 0 in 1200.5 s\n"
                      "2026-12-13T11:00:00 pid 1 mode full: re-timed one case, 10 left in 300.0 s\n")
    assert _study_time(str(serial)) == (1800.5, 300.0, "3 processes")
    dask = tmp_path / "dask.log"
    dask.write_text("2026-12-15T07:30:00 pid 2 mode full on 2 Dask workers: ran 299, skipped 0 in 1000.0 s\n"
                    "2026-12-15T07:50:00 pid 2 mode full on 2 Dask workers: re-timed every case in 900.0 s\n")
    assert _study_time(str(dask)) == (1000.0, 900.0, "on 2 Dask worker processes")
