"""Nothing lost: checkpoints, --resume after Ctrl-C or SIGKILL (same frames and CSV as an
uninterrupted run, bit for bit on CPU), atomic CSV rows, one-line errors for bad resumes."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from taichi_apic import checkpoint as ckpt
from taichi_apic.cli import main
from taichi_apic.outputs import DiagnosticsCSV, read_diagnostics

MODULE_FIXTURES_HOLD_TAICHI = False   # its module fixtures hold output folders and rows: each test gets a fresh program (conftest.py)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "scenes", "jelly_drop_2d.toml")
# 32 cells: the binned (atomic-free) P2G is used, and its stable sort makes CPU runs reproducible
RUN = ["--grid", "32", "--res", "48x48", "--video", "none", "--quiet"]


def frames_of(out):
    import imageio.v3 as iio
    d = os.path.join(out, "frames")
    return {f: iio.imread(os.path.join(d, f)) for f in sorted(os.listdir(d))}


def assert_same_run(a, b):
    """The same state bit for bit: every array of the last frame's checkpoint (particles, the
    binning, the grid velocity, the guard's and the clock's records) equal with np.array_equal
    (a PNG or a CSV row, printed to 9 digits, would hide a last-bit difference); and the
    same PNG frames pixel for pixel and CSV in every column but the wall clock."""
    ca, cb = ckpt.load(ckpt.latest(a)), ckpt.load(ckpt.latest(b))
    assert ca.frame == cb.frame == int(read_diagnostics(os.path.join(a, "diagnostics.csv"))[-1]["frame"])
    assert set(ca.arrays) == set(cb.arrays) and {"x", "v", "C", "F"} <= set(ca.arrays)
    for k in ca.arrays:
        assert np.array_equal(ca.arrays[k], cb.arrays[k]), k
    assert ca.meta["clock"] == cb.meta["clock"]
    fa, fb = frames_of(a), frames_of(b)
    assert list(fa) == list(fb)
    for k in fa:
        assert np.array_equal(fa[k], fb[k]), k
    ra, rb = read_diagnostics(os.path.join(a, "diagnostics.csv")), read_diagnostics(os.path.join(b, "diagnostics.csv"))
    assert [r["frame"] for r in ra] == [r["frame"] for r in rb]
    for x, y in zip(ra, rb):
        x.pop("wall_s"), y.pop("wall_s")
        assert x == y


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 10-frame run."""
    out = str(tmp_path_factory.mktemp("ref") / "run")
    assert main(["run", SCENE, "--frames", "10", "--out", out] + RUN) == 0
    return out


@pytest.mark.kernel_profiler
def test_a_snapshot_keeps_the_frame_it_took_bit_for_bit_in_one_launch(monkeypatch):
    """take() copies the whole state (particles, binning, grid velocity) in one kernel launch;
    after the run has moved on, arrays() gives the state of the frame it took, bit for bit
    against Taichi's own per-field copies made at that frame; so does a state too large for one
    buffer (here: the limit lowered to 10 words), copied field by field."""
    import re
    import taichi as ti
    from taichi.lang import impl
    from taichi_apic import hostio
    from taichi_apic.scene.loader import apply_overrides, load_scene
    from taichi_apic.simulation import Simulation
    sim = Simulation(apply_overrides(load_scene(SCENE), grid=32))
    snap = ckpt.Snapshot(sim)
    with monkeypatch.context() as m:
        m.setattr(hostio, "_WORDS_MAX", 10)
        big = ckpt.Snapshot(sim)
    assert snap.buf is not None and big.buf is None
    sim.advance_frame()
    fields = sim.solver.state_fields()
    want = {k: f.to_numpy() for k, f in fields.items()}
    assert {"x", "v", "C", "F", "grid_v", "bin_row0"} <= set(want)
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    snap.take()
    ti.sync()
    assert {re.sub(r"_c\d+_\d+_kernel_\d+_.*$", "", r.name)
            for r in impl.get_runtime().prog.get_kernel_profiler_records()} == {"_pack"}
    big.take()
    sim.advance_frame()
    assert not np.array_equal(fields["x"].to_numpy(), want["x"])      # the state moved on
    for s in (snap, big):
        got = s.arrays()
        assert set(got) == set(want) and s.frame == 1
        for k in want:
            assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
            assert got[k].tobytes() == want[k].tobytes(), k


def test_checkpoints_are_written_and_round_trip(reference):
    found = ckpt.list_checkpoints(reference)
    assert [k for k, _ in found] == [0, 10]        # every 10 frames (and frame 0), the newest 2 kept
    c = ckpt.load(found[-1][1])
    assert c.frame == 10 and c.meta["format"] == ckpt.FORMAT
    assert c.meta["clock"]["steps"] > 0 and c.meta["rng"]["draws_after_setup"] == 0
    # every particle field of the solver is in it, plus the binning state
    assert {"x", "v", "C", "m", "material", "F", "vmax2", "grid_v", "bin_row0", "bin_slab_p"} <= set(c.arrays)
    assert c.arrays["x"].dtype == np.float32 and c.arrays["material"].dtype == np.int32
    assert "[materials.jelly]" in c.scene_toml
    # no temporary file is left next to the checkpoints
    assert not [f for f in os.listdir(ckpt.ckpt_dir(reference)) if f.startswith(".")]


def test_resume_after_ctrl_c_matches_uninterrupted_run(reference, tmp_path, monkeypatch, capsys):
    """Ctrl-C in the middle of frame 7 of an 8-frame run: the state of frame 6 is saved;
    --resume --frames 10 finishes (and extends) it exactly as the uninterrupted 10-frame run."""
    from taichi_apic.simulation import Simulation
    out = str(tmp_path / "run")
    real = Simulation.advance_frame

    def interrupted(self):
        if self.frame == 6:
            for _ in range(3):          # a few substeps of frame 7, then the interrupt
                self.substep(1e-4)
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(Simulation, "advance_frame", interrupted)
    assert main(["run", SCENE, "--frames", "8", "--out", out, "--checkpoint-every", "4"] + RUN) == 130
    err = capsys.readouterr().err
    assert "interrupted: frames and diagnostics written so far are kept" in err
    assert f"continue with: taichi-apic run --resume {out}" in err
    assert [k for k, _ in ckpt.list_checkpoints(out)] == [4, 6]
    monkeypatch.setattr(Simulation, "advance_frame", real)
    assert main(["run", "--resume", out, "--frames", "10", "--quiet"]) == 0
    assert_same_run(reference, out)
    # --overwrite starts afresh: no checkpoint of the old run is left for a later --resume
    assert main(["run", SCENE, "--frames", "1", "--out", out, "--overwrite"] + RUN) == 0
    assert [k for k, _ in ckpt.list_checkpoints(out)] == [0, 1]


def test_resume_after_sigkill_matches_uninterrupted_run(reference, tmp_path):
    """A real CLI process killed with SIGKILL mid-run; --resume continues from its last checkpoint."""
    out = str(tmp_path / "run")
    env = dict(os.environ, PYTHONPATH=ROOT)
    cmd = [sys.executable, "-m", "taichi_apic", "run", SCENE, "--frames", "10", "--out", out,
           "--checkpoint-every", "3"] + RUN
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    csv_path = os.path.join(out, "diagnostics.csv")
    deadline = time.time() + 120
    try:
        while time.time() < deadline and p.poll() is None:
            if os.path.exists(csv_path) and len(read_diagnostics(csv_path)) >= 5:   # frames 0..4 written
                break
            time.sleep(0.02)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    rows = read_diagnostics(csv_path)
    assert 5 <= len(rows) <= 11
    if len(rows) == 11:
        pytest.skip("the run finished before it could be killed")
    # whatever the kill left is complete: CSV rows end with a newline, frames have final names only
    with open(csv_path, "rb") as f:
        assert f.read().endswith(b"\r\n")
    assert main(["run", "--resume", out, "--quiet"]) == 0
    assert_same_run(reference, out)
    assert not [f for f in os.listdir(os.path.join(out, "frames")) if f.startswith(".")]


def test_bad_resumes_get_one_line_and_exit_2(tmp_path, capsys, reference):
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["run", "--resume", str(empty)],
         f"--resume: {empty} holds no checkpoint ({empty}/checkpoints/frame_*.npz); allowed: the output folder "
         f"of a run started by this version of taichi-apic run"),
        (["run", "--resume", str(tmp_path / "missing")],
         f"--resume: {tmp_path / 'missing'} is not a folder; allowed: the output folder of an earlier run"),
        (["run", "--resume", reference, "--transfer", "pic"],
         "--resume: --transfer cannot change a resumed run (it continues with the settings stored in its "
         "checkpoint); allowed: --frames, --threads, --quiet, --checkpoint-every, --keep-checkpoints, "
         "--max-memory"),
        (["run", "--resume", reference, "--frames", "3"],
         "--frames: 3 is below the checkpoint's frame 10; allowed: --frames >= 10 with --resume"),
        (["run"], "run: no scene file given; allowed: taichi-apic run SCENE.toml [options], "
                  "or taichi-apic run --resume DIR"),
        (["run", SCENE, "--checkpoint-every", "-1", "--out", str(tmp_path / "o")],
         "--checkpoint-every: -1 is negative; allowed: an integer >= 0 (0: checkpoints only at the start, "
         "the end and on a stop)"),
    ]
    for argv, want in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.strip() == want
    # a damaged checkpoint (truncated by hand: atomic writes never leave one)
    bad = tmp_path / "bad"
    (bad / "checkpoints").mkdir(parents=True)
    (bad / "checkpoints" / "frame_00004.npz").write_bytes(b"PK\x03\x04 not really")
    capsys.readouterr()
    assert main(["run", "--resume", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"--resume: {bad}/checkpoints/frame_00004.npz: not a readable checkpoint")


def test_csv_rows_are_whole_lines_and_a_torn_line_is_not_a_row(tmp_path):
    path = str(tmp_path / "d.csv")
    from taichi_apic.diagnostics import COLUMNS
    row = {k: 0 for k in COLUMNS}
    w = DiagnosticsCSV(path)
    for i in range(3):
        w.write(dict(row, frame=i, time=0.5 * i))
    w.close()
    assert [r["frame"] for r in read_diagnostics(path)] == ["0", "1", "2"]
    with open(path, "ab") as f:          # what a power cut in the middle of a write could leave
        f.write(b"3,1.5,0,0")
    assert [r["frame"] for r in read_diagnostics(path)] == ["0", "1", "2"]
    # a resume keeps the rows up to its checkpoint and drops the rest, torn line included
    w = DiagnosticsCSV(path, keep_through=1)
    w.write(dict(row, frame=2, time=1.0))
    w.close()
    assert [(r["frame"], r["time"]) for r in read_diagnostics(path)] == [("0", "0"), ("1", "0.5"), ("2", "1")]
    with open(path, "rb") as f:
        assert f.read().endswith(b"\r\n")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = str(tmp_path / "x.npz")

    def boom(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ckpt.write_atomic(target, boom)
    assert os.listdir(tmp_path) == []
