"""Every scene in scenes/ runs a few frames at toy size through the CLI, headless;
bad input gets one line and exit code 2."""
import csv
import glob
import math
import os

import pytest

from taichi_apic.cli import main
from taichi_apic.diagnostics import FLUID_COLUMNS
from taichi_apic.scene.loader import load_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = sorted(glob.glob(os.path.join(ROOT, "scenes", "**", "*.toml"), recursive=True))


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: os.path.relpath(p, os.path.join(ROOT, "scenes")))
def test_scene_runs_at_toy_size(scene, tmp_path):
    out = tmp_path / "run"
    rc = main(["run", scene, "--frames", "2", "--grid", "24", "--res", "48x48", "--video", "none",
               "--out", str(out), "--quiet"])
    assert rc == 0
    frames = sorted(os.listdir(out / "frames"))
    assert frames == ["00000.png", "00001.png", "00002.png"]
    rows = read_csv(out / "diagnostics.csv")
    assert [int(r["frame"]) for r in rows] == [0, 1, 2]
    for r in rows:
        assert int(r["nonfinite"]) == 0
        for k, v in r.items():
            if v == "" and k in FLUID_COLUMNS and load_scene(scene).solver != "fluid":
                continue                      # pressure columns stay empty for MPM
            assert math.isfinite(float(v)), (k, v)
    m0 = float(rows[0]["mass"])
    n0 = int(rows[0]["n_particles"])
    if all(int(r["emitted"]) == 0 and int(r["removed"]) == 0 for r in rows):
        assert all(abs(float(r["mass"]) - m0) <= 1e-6 * m0 for r in rows)   # particles carry mass: exact
        assert all(int(r["n_particles"]) == n0 for r in rows)
    else:   # emitters / sinks: the live count adds up, and every live particle carries its mass
        for r in rows:
            n = int(r["n_particles"])
            assert n == n0 + int(r["emitted"]) - int(r["removed"])
            assert abs(float(r["mass"]) - m0 * n / n0) <= 1e-5 * m0 * n / n0
    assert float(rows[2]["time"]) == pytest.approx(2 * float(rows[1]["time"]), rel=1e-8)   # substeps fill frames exactly


def test_video_export_and_overwrite_guard(tmp_path, capsys):
    scene = os.path.join(ROOT, "scenes", "rotating_disk_2d.toml")
    out = tmp_path / "disk"
    args = ["run", scene, "--frames", "3", "--grid", "24", "--res", "48x48", "--video", "gif",
            "--export", "ply", "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert (out / "rotating_disk_2d.gif").stat().st_size > 0
    assert sorted(os.listdir(out / "particles")) == [f"{i:05d}.ply" for i in range(4)] + ["particles.ply.series"]
    import meshio
    m = meshio.read(out / "particles" / "00003.ply")
    assert m.points.shape[1] == 3 and {"vx", "vy", "vz", "material"} <= set(m.point_data)
    assert abs(m.points[:, 2]).max() == 0.0 and abs(m.point_data["vx"]).max() > 0
    # a second run into the same folder is refused, and nothing is touched
    before = sorted(os.listdir(out / "frames"))
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"--out: {out} already holds files; allowed: a new or empty folder, or pass --overwrite"
    assert sorted(os.listdir(out / "frames")) == before
    assert main(args + ["--overwrite"]) == 0


def test_bad_scene_gives_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('dim = 2\n[domain]\nsize = [1.0, 1.0]\nresolution = 32\n'
                   '[materials.j]\nmodel = "elastic"\nnu = 0.5\n'
                   '[[bodies]]\nshape = "box"\nmaterial = "j"\nmin = [0.2, 0.2]\nmax = [0.4, 0.4]\n')
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.strip() == f"{bad}: materials.j.nu: 0.5 is out of range; allowed: -1 < nu < 0.5"
    assert not (tmp_path / "o").exists()   # nothing written for a refused scene
    assert main(["check", str(tmp_path / "missing.toml")]) == 2
    assert capsys.readouterr().err.strip() == f"{tmp_path / 'missing.toml'}: file not found"
    scene = os.path.join(ROOT, "scenes", "jelly_drop_2d.toml")
    assert main(["check", scene, "--transfer", "apicc"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"{scene}: --transfer: 'apicc' is not a transfer scheme; allowed: pic, flip, apic, rpic, polypic, apic_flip (did you mean 'apic'?)")


def test_set_runs_the_scene_the_edited_file_would(tmp_path, capsys):
    """``run --set KEY=VALUE`` gives, bit for bit, the diagnostics of the same scene file with those
    keys edited by hand (a material's E, gravity, the transfer); run.json and the
    checkpoints name the --set texts, and a resumed run keeps them."""
    import json
    import re
    scene = os.path.join(ROOT, "scenes", "jelly_drop_2d.toml")
    text = open(scene).read()
    edited = re.sub(r"(\[materials\.jelly\][^\[]*?)\nE = [^\n]+", r"\1\nE = 3.0e4", text, count=1, flags=re.S)
    edited = re.sub(r"\ngravity = [^\n]+", "\ngravity = [0.0, -4.0]", edited, count=1)
    edited = edited.replace('scheme = "apic"', 'scheme = "flip"\nflip_alpha = 0.9', 1)
    assert edited.count("E = 3.0e4") == 1 and "gravity = [0.0, -4.0]" in edited and "flip_alpha = 0.9" in edited
    hand = tmp_path / "jelly_drop_2d.toml"          # beside nothing the scene refers to: only primitives
    hand.write_text(edited)
    common = ["--frames", "2", "--grid", "24", "--res", "48x48", "--video", "none", "--quiet"]
    sets = ["--set", "materials.jelly.E=3e4", "--set", "gravity=[0, -4]", "--set", "transfer=flip0.9"]
    assert main(["run", scene, *sets, "--out", str(tmp_path / "set"), "--checkpoint-every", "1", *common]) == 0
    assert main(["run", str(hand), "--out", str(tmp_path / "hand"), *common]) == 0

    def rows(d):
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(tmp_path / d / "diagnostics.csv")]
    assert rows("set") == rows("hand") and float(rows("set")[2]["kinetic_energy"]) > 0
    rec = json.loads((tmp_path / "set" / "run.json").read_text())
    assert rec["set"] == ["materials.jelly.E=3e4", "gravity=[0, -4]", "transfer=flip0.9"]
    assert json.loads((tmp_path / "hand" / "run.json").read_text())["set"] is None
    os.remove(tmp_path / "set" / "checkpoints" / "frame_00002.npz")
    assert main(["run", "--resume", str(tmp_path / "set"), "--quiet"]) == 0
    assert rows("set") == rows("hand")
    assert json.loads((tmp_path / "set" / "run.json").read_text())["set"] == rec["set"]


def test_a_bad_set_gives_one_line_and_exit_2(tmp_path, capsys):
    scene = os.path.join(ROOT, "scenes", "jelly_drop_2d.toml")
    cases = [
        (["--set", "materials.jelly.E"],
         "--set: 'materials.jelly.E' is not KEY=V1,V2,...; allowed: e.g. --set time.cfl=0.25,0.5 or --set "
         "transfer=pic,flip0.95,apic"),
        (["--set", "materials.jelly.E=-5"],
         f"--set materials.jelly.E=-5: {scene}: materials.jelly.E: -5 is out of range; allowed: E > 0"),
        (["--set", "materials.jelly.E=1e4,2e4"],
         "--set materials.jelly.E=1e4,2e4: 2 values; allowed: one value a key here (taichi-apic sweep runs a list "
         "of them)"),
        (["--set", "bodies[5].ppc=4"],
         "--set bodies[5].ppc=4: bodies[5] does not exist: the scene's bodies has 2 entries; allowed: indices 0..1"),
        (["--set", "materials.jelly.EE=4"], None),
    ]
    for extra, want in cases:
        assert main(["check", scene, *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        if want is not None:
            assert err.strip() == want
        else:
            assert err.startswith(f"--set materials.jelly.EE=4: {scene}: materials.jelly.EE: unknown key; allowed: "
                                  "model, ") and err.strip().endswith("(did you mean 'E'?)")
    assert main(["run", "--resume", str(tmp_path / "o"), "--set", "time.cfl=0.3"]) == 2
    assert capsys.readouterr().err.strip().startswith(
        "--resume: --set cannot change a resumed run (it continues with the settings stored in its checkpoint)")
