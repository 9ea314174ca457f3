"""The fowljax command: exit codes, one-line errors, and the outputs of each command."""

import csv
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from fowljax.cli import main
from fowljax.config import config_path
from fowljax.io import load_mesh


def _fowljax(*args, env=None):
    return subprocess.run([sys.executable, "-m", "fowljax", *args], capture_output=True,
                          text=True, timeout=300, env=env)


def test_help_of_every_command():
    for args in ([], ["cohort"], ["info"], ["run"]):
        result = _fowljax(*args, "--help")
        assert result.returncode == 0 and "usage: fowljax" in result.stdout


def test_info_reports_real_mesh_facts(data_dir, capsys):
    path = data_dir / "meshes" / "os_skull_low_resolution.obj"
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    ref = trimesh.load(path, process=False, maintain_order=True)
    assert f"triangles            {len(ref.faces)}" in out
    assert f"Euler characteristic {ref.euler_number}" in out
    assert "genus                2" in out and "watertight           yes" in out


def test_main_shows_warnings_its_way_and_restores_the_callers(tmp_path, capsys):
    """A repaired mesh's warning is one ``fowljax: warning:`` line during the command; the
    caller's ``warnings.showwarning`` is back afterwards."""
    import warnings

    box = trimesh.creation.box()
    faces = np.vstack([box.faces, box.faces[:1]])          # a duplicate face: repaired
    path = tmp_path / "dup.ply"
    trimesh.Trimesh(box.vertices, faces, process=False).export(path)
    before = warnings.showwarning
    assert main(["info", str(path)]) == 0
    assert warnings.showwarning is before
    err = capsys.readouterr().err
    assert err.startswith("fowljax: warning:") and "duplicate" in err


def test_bad_file_is_one_line_exit_1_and_the_good_ones_still_print(data_dir, tmp_path):
    good = data_dir / "finch-skulls" / "G.FortisA.stl"
    bad = tmp_path / "cut.stl"
    bad.write_bytes(good.read_bytes()[:1000])
    result = _fowljax("info", str(bad), str(good))
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line]
    assert len(errors) == 1 and "cut.stl" in errors[0] and errors[0].startswith("fowljax: error:")
    assert "G.FortisA.stl" in result.stdout and "genus" in result.stdout


def test_debug_shows_the_traceback(tmp_path):
    result = _fowljax("--debug", "info", str(tmp_path / "missing.ply"))
    assert result.returncode == 1 and "Traceback" in result.stderr


def test_usage_errors_exit_2(tmp_path):
    assert _fowljax("cohort").returncode == 2  # -o is required
    assert _fowljax("frobnicate").returncode == 2
    assert _fowljax("run", "--specimens", str(tmp_path)).returncode == 2  # needs groups
    assert _fowljax("run", "--group-by", "species").returncode == 2  # needs --specimens


@pytest.mark.slow
def test_a_second_run_compiles_from_the_cache_and_gives_the_same_sai(data_dir, tmp_path):
    from fowljax.io.saifile import load_sai

    mesh = data_dir / "finch-skulls" / "G.FortisA.stl"
    env = {**os.environ, "FOWLJAX_CACHE_DIR": str(tmp_path / "cache")}
    runs = []
    for k in range(2):
        out = tmp_path / f"sai{k}"
        result = _fowljax("sai", str(mesh), "-o", str(out), "--level", "3", "--no-pictures",
                          env=env)
        assert result.returncode == 0, result.stderr
        runs.append(load_sai(out / "G.FortisA.sai.npz"))
        if k == 0:
            stored = list((tmp_path / "cache").iterdir())
            assert stored, "the first run stores its compiled programs"
    np.testing.assert_array_equal(runs[0]["phi"], runs[1]["phi"])
    assert sorted((tmp_path / "cache").iterdir()) == sorted(stored)  # all from the cache


def test_bad_config_is_a_data_error(tmp_path, capsys):
    config = tmp_path / "my.toml"
    config.write_text("[sai]\nalpha = 2.0\n")
    assert main(["run", "--config", str(config), "-o", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "my.toml" in err and "alpha" in err and "out of range" in err


def _small_spec(tmp_path):
    """The shipped cohort spec with one specimen per breed (fast)."""
    text = config_path("cohort.toml").read_text()
    text = "\n".join("count = 1" if line.startswith("count =") else line
                     for line in text.splitlines())
    path = tmp_path / "small.toml"
    path.write_text(text)
    return path


def test_cohort_command_writes_meshes_and_table(tmp_path, capsys):
    out = tmp_path / "cohort"
    assert main(["cohort", "-o", str(out), "--spec", str(_small_spec(tmp_path))]) == 0
    rows = list(csv.DictReader((out / "specimens.csv").open()))
    assert [r["name"] for r in rows] == ["gifu01", "syamo01", "satsuma01", "kosyamo01", "wl01"]
    for r in rows:
        mesh = trimesh.load(out / r["file"])
        assert mesh.is_watertight and mesh.euler_number == -2
        assert float(r["size"]) > 0 and len(r["rotation"].split()) == 9
    assert "wrote 5 specimens" in capsys.readouterr().out


def test_run_on_a_folder_with_a_corrupt_mesh_names_it_and_exits_1(data_dir, tmp_path, capsys):
    folder = tmp_path / "finch"
    folder.mkdir()
    for name in ("G.FortisA", "G.FortisB", "T.BicolorA"):
        shutil.copy(data_dir / "finch-skulls" / f"{name}.stl", folder)
    (folder / "T.BicolorB.stl").write_bytes(b"solid broken\nfacet normal 0 0 1\n")
    config = tmp_path / "quick.toml"
    config.write_text("[section]\nbootstrap_replicates = 20\n"
                      "[sai]\ndome_level = 2\nmax_steps = 100\nregularise_steps = 50\n"
                      "[inverse]\nmax_steps = 200\n")
    code = main(["run", "--specimens", str(folder), "--group-by", "species",
                 "-o", str(tmp_path / "out"), "--config", str(config),
                 "--stages", "section,report"])  # the whole chain: test_pipeline
    captured = capsys.readouterr()
    assert code == 1
    assert "T.BicolorB.stl" in captured.out and "FAILED" in captured.out
    assert "3 specimens in 2 groups" in captured.out
    assert "units: millimetres, from the meshes' extent" in captured.out
    rows = list(csv.DictReader((tmp_path / "out" / "meshes.csv").open()))
    assert float(rows[0]["diagonal_mm"]) == pytest.approx(
        np.linalg.norm(np.ptp(load_mesh(folder / "G.FortisA.stl").vertices, axis=0)), abs=1e-4)
    assert [r["name"] for r in rows] == ["G.FortisA", "G.FortisB", "T.BicolorA"]
    assert (tmp_path / "out" / "report.html").is_file(), "the run went on to the end"
