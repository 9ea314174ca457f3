"""The main job's machinery: content keys and resumable stores, progress, the run record and
the report (checked in a real browser), and a small cohort end to end, interrupted and
resumed."""

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from fowljax.config import config_path, load_settings  # noqa: E402
from fowljax.run.progress import Progress  # noqa: E402
from fowljax.run.report import Section, write_report  # noqa: E402
from fowljax.run.store import Store, content_key  # noqa: E402
from helpers import render_in_chromium  # noqa: E402


def test_content_key_follows_every_input():
    settings = load_settings().sai
    a = np.arange(12.0).reshape(4, 3)
    key = content_key("sai", a, settings)
    assert key == content_key("sai", a.copy(), load_settings().sai)
    b = a.copy()
    b[2, 1] += 1e-12
    import dataclasses

    others = {content_key("sai", b, settings),
              content_key("sai", a.astype(np.float32), settings),
              content_key("sai", a, dataclasses.replace(settings, alpha=0.31)),
              content_key("fit", a, settings)}
    assert key not in others and len(others) == 4


def test_keys_change_with_the_code_not_with_where_it_is_installed(tmp_path):
    """A copy of the package elsewhere has the same fingerprint; one changed line of its
    source gives another, so a run after an upgrade redoes what the old code made."""
    import shutil

    import fowljax
    from fowljax.versions import code_fingerprint

    def fingerprint(root):
        out = subprocess.run([sys.executable, "-c", "from fowljax.versions import "
                              "code_fingerprint; print(code_fingerprint())"],
                             env={**os.environ, "PYTHONPATH": str(root)}, cwd=root,
                             capture_output=True, text=True, check=True)
        return out.stdout.strip()

    package = Path(fowljax.__file__).parent
    shutil.copytree(package, tmp_path / "fowljax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    assert fingerprint(tmp_path) == code_fingerprint()
    with open(tmp_path / "fowljax" / "core" / "deform.py", "a") as f:
        f.write("\n# a changed line\n")
    assert fingerprint(tmp_path) != code_fingerprint()


def test_store_commits_only_finished_units(tmp_path):
    store = Store(tmp_path / "stage")
    f = store.path("a.txt")
    f.write_text("x")
    assert not store.done("a", "k1")
    store.commit("a", "k1", [f], {"steps": 3})
    assert store.done("a", "k1") and store.load("a", "k1")["info"] == {"steps": 3}
    assert not store.done("a", "k2"), "another key is not finished"
    f.unlink()
    assert not store.done("a", "k1"), "a deleted artefact is not finished"
    (tmp_path / "stage" / ".done" / "b.json").write_text("{trunc")
    assert not store.done("b", "k1"), "a torn manifest is not finished"


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_modes():
    lines = io.StringIO()
    with Progress("sai", 3, stream=lines) as p:
        p.update("a", reused=True)
        p.update("b")
        p.update("c", failed=True)
    text = lines.getvalue()
    assert text.count("\n") == 1 and text.startswith("sai: 3/3 done, 1 reused, 1 failed in ")
    tty = _Tty()
    with Progress("sai", 2, stream=tty) as p:
        p.update("gifu01")
    assert "\r" in tty.getvalue() and "1/2 gifu01" in tty.getvalue()
    quiet = io.StringIO()
    with Progress("sai", 2, stream=quiet, mode="quiet") as p:
        p.update("x")
    assert quiet.getvalue() == ""


def test_report_is_self_contained_and_every_figure_loads_in_chromium(tmp_path):
    out = tmp_path / "results"
    (out / "figs").mkdir(parents=True)
    for k in range(2):
        fig, ax = plt.subplots(figsize=(2, 2))
        ax.plot([0, 1], [k, 1 - k])
        fig.savefig(out / "figs" / f"f{k}.png")
        plt.close(fig)
    (out / "table.csv").write_text("name,value\na,1.5\nb,2\n")
    (out / "run.json").write_text(json.dumps({"fowljax": "0", "timings_s": {"sai": 1.0},
                                              "failures": [{"specimen": "bad.ply",
                                                            "reason": "truncated"}]}))
    sections = (Section("T", "text", tables=("table.csv",), figures=("figs/*.png",)),
                Section("Absent", "nothing", figures=("none/*.png",)))
    page = write_report(out, sections)
    text = page.read_text()
    assert "src=\"http" not in text and "src=\"file" not in text, "figures are embedded"
    assert "Absent" not in text and "bad.ply" in text and "<td>1.5</td>" in text
    assert render_in_chromium(page, tmp_path) == {"errors": "0", "figures": "2/2"}

    # The check itself can fail: a corrupt figure and a script error are both seen.
    (out / "figs" / "f1.png").write_bytes(b"\x89PNG not really")
    page = write_report(out, sections)
    page.write_text(page.read_text().replace("</body>", "<script>undefined_fn()</script></body>"))
    assert render_in_chromium(page, tmp_path) == {"errors": "1", "figures": "1/2"}


def _mini_configs(tmp_path, count=2):
    """A cohort of ``count`` specimens a breed (5 breeds) at a coarse voxel, small range
    images, quick SAI settings."""
    import re

    spec = re.sub(r"(?m)^count = \d+", f"count = {count}", config_path("cohort.toml").read_text())
    spec = spec.replace("voxel_size_mm = 0.45", "voxel_size_mm = 0.9")
    (tmp_path / "cohort.toml").write_text(spec)
    (tmp_path / "mini.toml").write_text(
        "[scan]\nimage_width = 320\nimage_height = 240\n"
        "[section]\nbootstrap_replicates = 50\n"
        "[sai]\ndome_level = 2\nmax_steps = 300\nregularise_steps = 100\n"
        "[run]\nsai_batch_size = 2\n")
    return tmp_path / "cohort.toml", tmp_path / "mini.toml"


def _phi(out):
    from fowljax.io.saifile import load_sai

    return {p.name: load_sai(p)["phi"] for p in sorted((out / "sai").glob("*.sai.npz"))}


@pytest.fixture
def float32():
    """JAX's default precision, as the ``fowljax`` command runs (the suite enables x64)."""
    import jax

    jax.config.update("jax_enable_x64", False)
    yield
    jax.config.update("jax_enable_x64", True)


@pytest.mark.slow
def test_killed_run_resumes_without_redoing_finished_specimens(tmp_path, float32):
    from fowljax.run.pipeline import CohortInput, run

    spec, config = _mini_configs(tmp_path, count=1)  # 5 specimens, fitted 2 at a time
    settings = load_settings(config)
    cohort = CohortInput(cohort_spec=spec)
    reference = run(settings, tmp_path / "whole", cohort=cohort, scan=False, stages=("sai",),
                    progress="quiet", log=lambda *a: None)
    assert not reference.failures
    assert not jax.config.jax_enable_x64  # the run worked in float64 for its duration only

    out = tmp_path / "killed"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-m", "fowljax", "run", "-o", str(out),
                             "--config", str(config), "--cohort-spec", str(spec),
                             "--no-scan", "--stages", "sai"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done = out / "sai" / ".done"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list(done.glob("*.json"))) < 2:
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = len(list(done.glob("*.json")))
    assert 2 <= finished < 5, f"killed with {finished} of 5 SAI fits finished"

    logged = []
    t0 = time.perf_counter()
    resumed = run(settings, out, cohort=cohort, scan=False, stages=("sai",), progress="quiet",
                  log=logged.append)
    seconds = time.perf_counter() - t0
    assert not resumed.failures
    line = next(s for s in logged if s.startswith("sai:"))
    assert f"{5 - finished} fitted, {finished} reused" in line, line
    record = json.loads((out / "run.json").read_text())
    assert record["stages"]["sai"] == {"computed": 5 - finished, "reused": finished, "failed": 0}
    print(f"resumed in {seconds:.1f} s: {line}")

    whole, again = _phi(tmp_path / "whole"), _phi(out)
    assert whole.keys() == again.keys() and len(whole) == 5
    for name in whole:
        np.testing.assert_allclose(again[name], whole[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.slow
def test_main_job_end_to_end_writes_every_stage_and_a_report_that_loads(tmp_path):
    from fowljax.cli import main

    # One specimen a breed: every stage runs, in half the time of two (the suite's longest).
    spec, config = _mini_configs(tmp_path, count=1)
    out = tmp_path / "results"
    code = main(["run", "-o", str(out), "--config", str(config), "--cohort-spec", str(spec),
                 "--progress", "lines"])
    # The short mini config can leave fits short of their stop rule: then the outputs are
    # written and flagged (exit code 3), each flag in run.json; nothing failed.
    record = json.loads((out / "run.json").read_text())
    assert not record["failures"]
    assert code == (3 if record["flagged"] else 0)
    assert all("did not converge" in f["reason"] for f in record["flagged"])
    assert len(list((out / "cohort").glob("*.ply"))) == 5
    # The built-in cohort runs the whole thesis pipeline: virtual scans, alignment, merging.
    assert len(list((out / "scan" / "gifu01").glob("view*.ply"))) == 11
    assert len(list((out / "merge").glob("*.ply"))) == 5
    with open(out / "scan.csv") as f:  # the alignment audited against the rig's true poses
        scan = list(csv.DictReader(f))
    assert len(scan) == 5
    for row in scan:
        assert float(row["align_nominal_error_max_deg"]) > 1.0, row  # the turntable error
        assert float(row["align_pose_error_max_deg"]) < 0.5, row
        assert int(row["merge_triangles"]) > 1000 and row["scan_views"] == "11", row
        assert 0 < float(row["merge_voxel_mm"]) <= 1.0, row  # the config's 0.5 mm
    assert (out / "sai" / "convergence.png").is_file()
    for feature in ("heights", "curvatures"):
        for name in ("pca.csv", "variance.csv", "tree.nwk", "dendrogram.png"):
            assert (out / "section" / feature / name).is_file(), (feature, name)
    assert len(list((out / "sai").glob("*.sai.npz"))) == 5
    record = json.loads((out / "run.json").read_text())
    assert set(record["timings_s"]) >= {"cohort", "scan", "align", "merge", "section", "sai"}
    assert record["seeds"]["cohort"] == 2004 and record["versions"]["jax"]
    assert record["specimens"]["gifu01"]["sai"]["result"] in ("successful", "max_steps_reached")
    view = render_in_chromium(out / "report.html", tmp_path)
    loaded, total = map(int, view["figures"].split("/"))
    assert view["errors"] == "0" and loaded == total and total >= 5 + 5 + 12


def test_a_later_run_of_some_stages_keeps_the_record_of_the_others(data_dir, tmp_path):
    import shutil

    from fowljax.run.pipeline import CohortInput, run

    folder = tmp_path / "meshes"
    folder.mkdir()
    for name in ("G.FortisA", "G.FortisB", "T.BicolorA"):
        shutil.copy(data_dir / "finch-skulls" / f"{name}.stl", folder)
    out = tmp_path / "out"
    out.mkdir()
    earlier = {"timings_s": {"sai": 12.5, "report": 0.1}, "stages": {"sai": {"computed": 3}},
               "specimens": {"G.FortisA": {"sai": {"steps": 7}, "report": {}}}}
    (out / "run.json").write_text(json.dumps(earlier))
    run(load_settings(), out, cohort=CohortInput(folder, group_by="species"),
        stages=("report",), progress="quiet", log=lambda *a: None)
    assert jax.config.jax_enable_x64  # the caller's 64-bit mode is left on
    record = json.loads((out / "run.json").read_text())
    assert record["timings_s"]["sai"] == 12.5 and record["timings_s"]["report"] != 0.1
    assert record["stages"]["sai"] == {"computed": 3}
    assert record["specimens"]["G.FortisA"]["sai"] == {"steps": 7}
    assert (out / "report.html").is_file()


@pytest.mark.slow
def test_a_specimen_added_to_a_finished_run_is_fitted_and_matched_alone(data_dir, tmp_path):
    """Four real finch skulls through the SAI fits and their comparison, then a fifth added
    to the folder and the run repeated: only the new skull is fitted and only its four
    pairs are matched (the run record), and the outputs are those of a fresh run on all
    five."""
    import shutil

    from fowljax.run.pipeline import CohortInput, run

    _, config = _mini_configs(tmp_path)
    settings = load_settings(config)
    folder, everything = tmp_path / "meshes", tmp_path / "all"
    folder.mkdir()
    everything.mkdir()
    names = ["G.FortisA", "G.FortisB", "T.BicolorA", "T.BicolorB", "C.flaveolaA"]
    for name in names:
        shutil.copy(data_dir / "finch-skulls" / f"{name}.stl", everything)
    for name in names[:-1]:
        shutil.copy(data_dir / "finch-skulls" / f"{name}.stl", folder)

    def compare(meshes, out):
        run(settings, out, cohort=CohortInput(meshes, group_by="species"),
            stages=("sai", "compare"), progress="quiet", log=lambda *a: None)
        return json.loads((out / "run.json").read_text())["stages"]

    first = compare(folder, tmp_path / "grown")
    assert first["compare"]["pairs"] == {"computed": 6, "reused": 0}
    shutil.copy(data_dir / "finch-skulls" / f"{names[-1]}.stl", folder)
    grown = compare(folder, tmp_path / "grown")
    assert (grown["sai"]["computed"], grown["sai"]["reused"]) == (1, 4)
    assert grown["compare"]["pairs"] == {"computed": 4, "reused": 6}
    fresh = compare(everything, tmp_path / "fresh")
    assert fresh["compare"]["pairs"] == {"computed": 10, "reused": 0}
    with np.load(tmp_path / "grown" / "compare" / "pairs.npz") as kept:
        assert len(kept["keys"]) == 10 and kept["transforms"].shape == (10, 3, 3)
    for table in ("distances.csv", "node_distances.csv", "distances/tree.nwk",
                  "nodes/tree.nwk", "vectors/tree.nwk"):
        assert ((tmp_path / "grown" / "compare" / table).read_text()
                == (tmp_path / "fresh" / "compare" / table).read_text()), table
