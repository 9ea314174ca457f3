"""Settings: the shipped defaults are the thesis's values, and bad files name the key."""

import dataclasses

import pytest

from fowljax.config import Settings, config_path, load_settings, read_toml
from fowljax.errors import ConfigError


def test_defaults_are_the_thesis_values():
    s = load_settings()
    # SPEC.md 2.3-2.6, 3.2, 3.4 and thesis 2.1.
    assert (s.section.nurbs_degree, s.section.nurbs_control_points) == (5, 50)
    assert s.section.n_heights == 100
    assert (s.section.curvature_samples, s.section.n_curvatures) == (110, 100)
    assert s.section.curvature_offset == 5
    assert s.section.linkage == "centroid"
    assert s.sai.dome_level == 4
    assert s.sai.full_search_every == 100
    assert s.scan.views == 11 and (s.scan.image_width, s.scan.image_height) == (640, 480)


def test_every_default_key_is_used_by_a_setting():
    table = read_toml(config_path("thesis.toml"))
    sections = {f.name: f.type for f in dataclasses.fields(Settings)}
    assert set(table) == set(sections)
    s = load_settings()
    for name in sections:
        assert set(table[name]) == {f.name for f in dataclasses.fields(getattr(s, name))}


def _write(tmp_path, text):
    path = tmp_path / "user.toml"
    path.write_text(text)
    return path


def test_partial_user_file_overrides_only_its_keys(tmp_path):
    s = load_settings(_write(tmp_path, "[sai]\ndome_level = 3\nalpha = 1\n"))
    assert s.sai.dome_level == 3 and s.sai.alpha == 1.0 and isinstance(s.sai.alpha, float)
    assert s.sai.beta == load_settings().sai.beta
    assert s.section.nurbs_control_points == 50


@pytest.mark.parametrize("text, words", [
    ("[sai]\ndome_levle = 3\n", ["dome_levle", "[sai]", "unknown key"]),
    ("[saii]\ndome_level = 3\n", ["saii", "unknown section"]),
    ("[sai]\ndome_level = 9\n", ["dome_level", "out of range", "<= 6"]),
    ("[sai]\nalpha = -0.1\n", ["alpha", "out of range"]),
    ("[sai]\ndome_level = 2.5\n", ["dome_level", "expected int"]),
    ("[sai]\ndome_level = true\n", ["dome_level", "expected int"]),
    ("[sai]\nsearch = \"quick\"\n", ["search", "must be one of", "'fast'"]),
    ("[section]\nnurbs_control_points = 4\nnurbs_degree = 5\n", ["nurbs_control_points"]),
    ("[section]\ncurvature_samples = 100\n", ["curvature_samples", "110"]),
    ("[scan]\nviews = 3\n", ["view_azimuths_deg", "views = 3"]),
    ("[scan]\nworking_distance_mm = [1.0]\n", ["working_distance_mm", "2 items"]),
    ("[scan]\nworking_distance_mm = [2.0, 1.0]\n", ["near < far"]),
    ("[scan]\nview_azimuths_deg = 3.0\n", ["view_azimuths_deg", "list"]),
    ("[sai\ndome_level = 3\n", ["not valid TOML"]),
])
def test_bad_values_name_the_file_and_key(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_settings(path)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word in message


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_settings(tmp_path / "nope.toml")
