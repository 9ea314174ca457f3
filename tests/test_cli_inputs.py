"""Bad input through the real ``fowljax`` console entry (a subprocess): every case exits 1
(2 for a usage error) with one line on stderr that names the file and what is wrong, no
traceback, and no output left that could pass for a result."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fowljax.io.saifile import SAI_ARRAYS, load_sai, save_sai


def _fowljax(*args, cwd):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", "fowljax", *map(os.fsdecode, args)],
                          capture_output=True, text=True, errors="backslashreplace",
                          timeout=300, cwd=cwd, env=env)


def _one_line_error(result, code, *fragments):
    assert result.returncode == code, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines and all(f in lines[-1] for f in fragments), lines
    if code == 1:
        assert len(lines) == 1 and lines[0].startswith("fowljax: error:"), lines


@pytest.fixture(scope="module")
def skull(tmp_path_factory, data_dir):
    """A small real mesh (a finch skull) and a real SAI file, in a folder of their own."""
    import shutil

    folder = tmp_path_factory.mktemp("inputs")
    shutil.copy(data_dir / "finch-skulls" / "G.FortisA.stl", folder / "skull.stl")
    result = _fowljax("sai", "skull.stl", "-o", "sai", "--level", "2", "--no-pictures",
                      cwd=folder)
    assert result.returncode == 0, result.stderr
    return folder


def test_a_file_name_that_is_not_utf8(skull, tmp_path):
    name = b"sk\xffull.stl"
    (tmp_path / os.fsdecode(name)).write_bytes((skull / "skull.stl").read_bytes())
    for command in ("sai", "profile"):
        result = _fowljax(command, name, "-o", "out", cwd=tmp_path)
        _one_line_error(result, 1, "sk\\xffull.stl", "not UTF-8")
        assert not (tmp_path / "out").exists()
    assert _fowljax("info", name, cwd=tmp_path).returncode == 0  # nothing to write


def test_two_inputs_with_one_name(skull, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "skull.stl").write_bytes((skull / "skull.stl").read_bytes())
    for command in ("sai", "profile"):
        result = _fowljax(command, skull / "skull.stl", "a/skull.stl", "-o", "out",
                          cwd=tmp_path)
        _one_line_error(result, 1, "a/skull.stl", "the same name 'skull'")
        assert not (tmp_path / "out").exists()


def test_an_output_below_a_file_is_refused_before_the_work(skull, tmp_path):
    (tmp_path / "taken").write_text("a file")
    result = _fowljax("sai", skull / "skull.stl", "-o", "taken/out", cwd=tmp_path)
    _one_line_error(result, 1, "taken/out", "is a file, not a folder")


def test_a_config_that_is_not_utf8(skull, tmp_path):
    (tmp_path / "my.toml").write_bytes(b"[sai]\n# caf\xe9\nalpha = 0.3\n")
    result = _fowljax("sai", skull / "skull.stl", "-o", "out", "--config", "my.toml",
                      cwd=tmp_path)
    _one_line_error(result, 1, "my.toml", "not UTF-8")
    assert not (tmp_path / "out").exists()


def _bad_sai_files(folder, good):
    """SAI files broken in the ways files get broken: each (name, expected fragment)."""
    arrays = load_sai(good)
    params = arrays.pop("params")
    base = {k: arrays[k] for k in SAI_ARRAYS}
    cases = []

    def write(name, fragment, **changes):
        data = {"format_version": 2, "params": "{}", **base, **changes}
        np.savez(folder / name, **data)
        cases.append((name, fragment))

    write("params.sai.npz", "params is not JSON", params="not json {")
    write("params_list.sai.npz", "params is not a JSON object", params="[1, 2]")
    write("level.sai.npz", "level must be an integer", level="four")
    write("version.sai.npz", "format_version must be an integer", format_version="two")
    write("future.sai.npz", "format version 9", format_version=9)
    write("short.sai.npz", "phi has shape (10,)", phi=base["phi"][:10])
    np.save(folder / "renamed.npy", base["phi"])
    os.replace(folder / "renamed.npy", folder / "renamed.sai.npz")
    cases.append(("renamed.sai.npz", "not an npz archive"))
    (folder / "text.sai.npz").write_text("hello")
    cases.append(("text.sai.npz", "not a readable SAI file"))
    save_sai(folder / "nan_scale.sai.npz", {**base, "scale": np.nan}, params)
    cases.append(("nan_scale.sai.npz", "scale"))
    return cases


@pytest.mark.slow
def test_broken_sai_files_in_match_reconstruct_and_interpolate(skull, tmp_path, monkeypatch,
                                                              capsys):
    # The first and the last case through the console entry, in all three commands; the
    # others through the same ``main`` in this process (the reading is shared).
    from fowljax.cli import main

    good = skull / "sai" / "skull.sai.npz"
    cases = _bad_sai_files(tmp_path, good)
    monkeypatch.chdir(tmp_path)
    for k, (name, fragment) in enumerate(cases):
        if k in (0, len(cases) - 1):
            for args in (["match", name, good], ["reconstruct", name, "-o", "r.ply"],
                         ["interpolate", good, name, "-o", "i.ply"]):
                _one_line_error(_fowljax(*args, cwd=tmp_path), 1, name, fragment)
        else:
            code = main(["match", name, str(good)])
            _one_line_error(subprocess.CompletedProcess([], code, "", capsys.readouterr().err),
                            1, name, fragment)
        assert not (tmp_path / "r.ply").exists() and not (tmp_path / "i.ply").exists()


def test_an_extra_array_in_an_sai_file_is_not_read(skull, tmp_path):
    good = skull / "sai" / "skull.sai.npz"
    arrays = load_sai(good)
    params = arrays.pop("params")
    np.savez(tmp_path / "big.sai.npz", format_version=2, params=json.dumps(params),
             extra=np.zeros((3000, 3000)), **{k: arrays[k] for k in SAI_ARRAYS})
    loaded = load_sai(tmp_path / "big.sai.npz")
    assert "extra" not in loaded and np.array_equal(loaded["phi"], arrays["phi"])


def test_usage_errors_exit_2_and_version_and_debug_anywhere(skull, tmp_path):
    good = skull / "sai" / "skull.sai.npz"
    result = _fowljax("interpolate", good, good, "--s", "2", "-o", "i.ply", cwd=tmp_path)
    _one_line_error(result, 2, "--s", "must be in [0, 1]")
    assert not (tmp_path / "i.ply").exists()
    result = _fowljax("--version", cwd=tmp_path)
    assert result.returncode == 0 and result.stdout.startswith("fowljax ")
    result = _fowljax("info", "missing.ply", "--debug", cwd=tmp_path)
    assert result.returncode == 1 and "Traceback" in result.stderr
    result = _fowljax("sai", "--help", cwd=tmp_path)
    assert "the output folder" in result.stdout


def test_a_conf_with_one_view(data_dir, tmp_path):
    lines = (data_dir / "stanford-bunny" / "bun.conf").read_text().splitlines()
    (tmp_path / "one.conf").write_text("\n".join(lines[:2]) + "\n")
    result = _fowljax("align", data_dir / "stanford-bunny", "--conf", "one.conf", "-o",
                      "out.conf", cwd=tmp_path)
    _one_line_error(result, 1, "one.conf", "lists 1 view; alignment needs 2 or more")
    assert not (tmp_path / "out.conf").exists()


def test_an_off_file_with_more_faces_than_its_header_says(tmp_path):
    text = "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n"
    (tmp_path / "extra.off").write_text(text)
    result = _fowljax("info", "extra.off", cwd=tmp_path)
    _one_line_error(result, 1, "extra.off", "2 faces but 8 data lines follow")


def test_cluster_of_fewer_specimens_than_its_pcs_names_the_option(tmp_path):
    rows = ["name,a,b,c,d,e,f,g"] + [f"x{i},{i},{2 * i % 5},{i * i % 7},1,{i % 2},3,{i}"
                                      for i in range(1, 4)]
    (tmp_path / "small.csv").write_text("\n".join(rows) + "\n")
    result = _fowljax("cluster", "small.csv", "-o", "out", cwd=tmp_path)
    _one_line_error(result, 1, "small.csv", "n_components = 5 must be in 1..3", "--pcs")
    assert _fowljax("cluster", "small.csv", "-o", "out", "--pcs", "2",
                    cwd=tmp_path).returncode == 0


def test_a_folder_output_that_is_a_file_and_a_file_output_that_is_a_folder(skull, tmp_path):
    (tmp_path / "taken.txt").write_text("a file")
    result = _fowljax("profile", skull / "skull.stl", "-o", "taken.txt", cwd=tmp_path)
    _one_line_error(result, 1, "taken.txt", "the output is a folder", "is a file")
    assert (tmp_path / "taken.txt").read_text() == "a file"
    (tmp_path / "r.ply").mkdir()
    result = _fowljax("reconstruct", skull / "sai" / "skull.sai.npz", "-o", "r.ply",
                      cwd=tmp_path)
    _one_line_error(result, 1, "r.ply", "the output is a file", "is a folder")


def test_outputs_written_again_say_what_they_replaced(skull, tmp_path, monkeypatch, capsys):
    from fowljax.cli import main

    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.txt").write_text("the user's own file")
    monkeypatch.chdir(tmp_path)
    args = ["profile", str(skull / "skull.stl"), "-o", "out"]
    assert main(args) == 0
    assert "replaced" not in capsys.readouterr().err
    written = sorted(p.name for p in (tmp_path / "out").rglob("*") if p.is_file())
    assert main(args) == 0
    assert f"replaced {len(written) - 1} existing file(s) in out" in capsys.readouterr().err
    assert (tmp_path / "out" / "mine.txt").read_text() == "the user's own file"
    assert not list(tmp_path.glob(".fowljax-staging-*"))


def _interrupted_while_writing(args, cwd, target, first_file):
    """Run ``fowljax ARGS`` and send SIGINT once its staging folder holds ``first_file``
    (a glob): the outputs are being written. Returns (exit code, stderr)."""
    import signal
    import time

    from fowljax.io.files import staging_folders

    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-m", "fowljax", *map(os.fsdecode, args)],
                            cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not any(next(s.glob(first_file), None) for s in staging_folders(cwd / target)):
        assert proc.poll() is None, "finished before any output was staged"
        assert time.monotonic() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


@pytest.mark.slow
def test_ctrl_c_while_the_outputs_are_written_leaves_none_of_them(skull, tmp_path):
    from fowljax.io.files import staging_folders

    meshes = [tmp_path / f"skull{k}.stl" for k in range(8)]
    for path in meshes:
        path.write_bytes((skull / "skull.stl").read_bytes())
    code, err = _interrupted_while_writing(["sai", *meshes, "-o", "out", "--level", "2"],
                                           tmp_path, "out", "*.sai.png")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 130 and "Traceback" not in err, err
    assert lines[-1].startswith("fowljax: interrupted"), lines
    if "after the outputs were written" in lines[-1]:  # the signal came during the moves
        assert (tmp_path / "out" / "sai.csv").exists()
        assert len(list((tmp_path / "out").glob("*.sai.npz"))) == len(meshes)
    else:
        assert not (tmp_path / "out").exists()
    assert not staging_folders(tmp_path / "out")
