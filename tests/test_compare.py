"""`taichi-apic compare`: variants side by side, a contact sheet, per-variant CSVs and a summary table."""
import csv
import math
import os

from taichi_apic.cli import main
from taichi_apic.validation import DamBreak, martin_moyce_front, rms_against
from taichi_apic.effects import TRANSFERS_ALLOWED

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_compare_transfers_on_the_mpm_dam_break(tmp_path, capsys):
    out = tmp_path / "cmp"
    scene = os.path.join(ROOT, "scenes", "mpm_dam_break_2d.toml")
    rc = main(["compare", scene, "--transfers", "pic,flip0.95", "--frames", "3", "--grid", "32",
               "--res", "64x32", "--video", "gif", "--out", str(out), "--quiet"])
    assert rc == 0
    assert (out / "contact_sheet.png").stat().st_size > 0 and (out / "compare.gif").stat().st_size > 0
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["variant"] for r in rows] == ["PIC (MPM)", "FLIP 0.95 (MPM)"]
    for r in rows:
        assert float(r["wall_per_sim_s"]) > 0 and int(r["front_points"]) >= 2
        assert math.isfinite(float(r["front_rms"]))
        assert abs(float(r["mass_drift"])) < 1e-6
    md = (out / "summary.md").read_text().splitlines()
    assert md[0].startswith("| variant |") and len(md) == 4
    assert sorted(os.listdir(out / "mpm_flip0.95" / "frames")) == [f"{i:05d}.png" for i in range(4)]
    # bad transfer names are refused with one line
    capsys.readouterr()
    assert main(["compare", scene, "--transfers", "pic,flop", "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"{scene}: --transfers: 'flop' is not a transfer; allowed: {TRANSFERS_ALLOWED}")


def test_dam_break_metrics_against_reference():
    ref = martin_moyce_front()
    assert ref.shape[1] == 2 and ref[0, 0] == 0.41
    # a run that reproduced the data exactly has zero RMS error; a constant offset shows as that offset
    rms, n = rms_against(ref, ref[:, 0], ref[:, 1])
    assert rms == 0.0 and n == len(ref)
    rms, _ = rms_against(ref, ref[:, 0], ref[:, 1] + 0.1)
    assert abs(rms - 0.1) < 1e-12
    from taichi_apic.scene.loader import load_scene
    dam = DamBreak.of(load_scene(os.path.join(ROOT, "scenes", "mpm_dam_break_2d.toml")))
    assert abs(dam.a - 0.2) < 1e-12 and abs(dam.height - 0.4) < 1e-12


def test_a_fluids_volume_is_the_cells_its_particles_fill_from_frame_0_and_after_a_reset():
    """The fluid's volume (``compare.volume_of``: FLUID cells x dx^2) at frame 0 is the cells the
    seeded particles fill, counted here from the positions with NumPy (a new solver had marked
    no cell yet, so every fluid variant's volume drift was NaN), it changes as the column
    falls, and a reset measures the seeded state's again, not the last step's cells."""
    import numpy as np

    from taichi_apic.compare import volume_of
    from taichi_apic.scene.loader import load_scene
    from taichi_apic.simulation import Simulation
    from dataclasses import replace
    scene = load_scene(os.path.join(ROOT, "scenes", "dam_break_2d.toml"))
    scene = replace(scene, domain=replace(scene.domain, resolution=32))
    sim = Simulation(scene)
    dx = scene.domain.dx

    def filled(x):
        return len({tuple(c) for c in np.floor(x / dx).astype(int)}) * dx * dx
    v0 = volume_of(sim)
    assert v0 == filled(sim.particles()["x"]) and v0 > 0
    for _ in range(6):
        sim.advance_frame()
    assert volume_of(sim) == filled(sim.particles()["x"]) and volume_of(sim) != v0
    sim.reset()
    assert volume_of(sim) == v0
