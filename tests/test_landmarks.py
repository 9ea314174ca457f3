"""Landmark files: TPS (tpsDig, MorphoJ, geomorph's readland.tps) and 3D Slicer point lists
(.mrk.json): layout, round trip, units and coordinate systems, and the errors that name the
file and line or point."""

import json

import numpy as np
import pytest

from fowljax.io.landmarks import (LandmarkFileError, read_markups, read_markups_folder,
                                  read_tps, write_markups, write_tps)


@pytest.mark.parametrize("dim", [2, 3])
def test_round_trip_and_the_layout(tmp_path, dim):
    x = np.random.default_rng(dim).normal(size=(3, 4, dim)) * 10
    path = write_tps(tmp_path / "a.tps", ["gifu01", "syamo 2", "wl3"], x)
    lines = path.read_text().splitlines()
    assert lines[0] == "LM=4" and lines[5] == "ID=gifu01" and lines[6] == "LM=4"
    assert len(lines[1].split()) == dim
    names, y = read_tps(path)
    assert names == ["gifu01", "syamo 2", "wl3"]
    np.testing.assert_allclose(y, x, rtol=1e-9)


def test_a_digitiser_file_with_other_tags_and_no_ids(tmp_path):
    path = tmp_path / "b.tps"
    path.write_bytes("\ufeffLM=2\r\n1.5 2\r\n3 4\r\nIMAGE=a.jpg\r\nSCALE=0.01\r\n\r\n"
                     "LM=2\r\n5 6\r\n7 8e-1\r\nID=second\r\n".encode())
    names, x = read_tps(path)
    assert names == ["1", "second"]
    np.testing.assert_array_equal(x, [[[1.5, 2], [3, 4]], [[5, 6], [7, 0.8]]])


@pytest.mark.parametrize("text, words", [
    ("", "no LM= block"),
    ("ID=a\nLM=1\n1 2\n", ":1: ID= without an LM="),
    ("LM=x\n", ":1: LM= needs a count"),
    ("LM=3\n1 2\n3 4\n", ":4: the file ends inside a block of 3"),
    ("LM=2\n1 2\n3 four\n", ":3: not a row of numbers"),
    ("LM=2\n1 2\n3\n", ":1: each landmark needs 2 or 3"),
    ("LM=1\n1 2\nID=a\nLM=2\n1 2\n3 4\nID=b\n", "blocks of different sizes"),
    ("LM=1\n1 2\nhello\n", ":3: expected LM=, ID="),
    ("LM=1\nnan 2\n", "not finite"),
])
def test_malformed_files_name_the_file_and_line(tmp_path, text, words):
    path = tmp_path / "bad.tps"
    path.write_text(text)
    with pytest.raises(LandmarkFileError, match=words) as info:
        read_tps(path)
    assert str(path) in str(info.value)
    with pytest.raises(LandmarkFileError, match="not found"):
        read_tps(tmp_path / "none.tps")


def test_nothing_non_finite_is_written(tmp_path):
    with pytest.raises(ValueError, match="not finite"):
        write_tps(tmp_path / "c.tps", ["a"], [[[np.nan, 1.0]]])
    assert not (tmp_path / "c.tps").exists()


def test_markups_round_trip_units_and_systems(tmp_path):
    x = np.random.default_rng(3).normal(size=(5, 3))
    path = write_markups(tmp_path / "a.mrk.json", "a", x * 1e-3, units_per_mm=1e-3)  # metres
    name, y = read_markups(path)
    assert name == "a"
    np.testing.assert_allclose(y, x, rtol=1e-9)  # written and read in millimetres
    doc = json.loads(path.read_text())
    doc["markups"][0].update(coordinateSystem="RAS", coordinateUnits="um")
    for cp in doc["markups"][0]["controlPoints"]:
        cp["position"] = [1e3 * -cp["position"][0], 1e3 * -cp["position"][1],
                          1e3 * cp["position"][2]]
    (tmp_path / "b.mrk.json").write_text(json.dumps(doc))
    np.testing.assert_allclose(read_markups(tmp_path / "b.mrk.json")[1], x, rtol=1e-9)
    names, both = read_markups_folder(tmp_path)
    assert names == ["a", "b"] and both.shape == (2, 5, 3)


@pytest.mark.parametrize("edit,words", [
    (lambda d: d.update(markups=[]), "no point list"),
    (lambda d: d["markups"][0].update(coordinateUnits="m"), "coordinateUnits"),
    (lambda d: d["markups"][0].update(coordinateSystem="XYZ"), "coordinateSystem"),
    (lambda d: d["markups"][0]["controlPoints"][1].update(positionStatus="undefined"),
     "control point 2"),
    (lambda d: d["markups"][0]["controlPoints"][0].update(position=[1, "x"]), "3 numbers"),
    (lambda d: d["markups"][0]["controlPoints"].append(7), "control point 4 is not an object"),
])
def test_bad_markups_name_the_file_and_point(tmp_path, edit, words):
    path = write_markups(tmp_path / "a.mrk.json", "a", np.eye(3))
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(LandmarkFileError, match=words):
        read_markups(path)
    path.write_text("{not json")
    with pytest.raises(LandmarkFileError, match="not a JSON"):
        read_markups(path)
