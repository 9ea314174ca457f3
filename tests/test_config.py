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
    ("[align]\nicp_max_iterations = 9\n", ["icp_max_iterations", "now called 'icp_max_steps'"]),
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


# Parameters whose defaults are not method constants: sizes of work units, seeds, labels,
# output formats, picture layout, and index offsets.
NOT_METHOD = {"chunk", "block", "batch", "seed", "eps", "axis", "name", "what", "where", "title",
              "digits", "dpi", "xlabel", "suffix", "fmt", "precision", "view", "size", "zoom",
              "supersample", "out_dir", "progress", "n", "whose", "option", "baudrate",
              "order", "fixed", "anchor", "offset", "scale_a", "scale_b", "max_reallocations",
              "units_per_mm", "description"}
# Checks on the data (validation tolerances), not steps of the method.
DATA_CHECKS = {"check_pose.tol", "mesh_from_arrays.area_tolerance", "fit_pinhole.tol_px",
               "fit_pinhole.min_points"}
# Defaults that switch an effect off (the operation as stated, no extra term).
NEUTRAL = {"render_range.noise_std", "render_range.grazing_deg",
           "scan_mesh.turntable_error_deg", "multilevel_basis.growth", "surface_mosaic.scale",
           "pca.normalization", "pca.solver"}
# Tools that measure or display a result and no stage calls.
EVALUATION = {"fit_coverage.n_samples", "pair_residuals.source_step",
              "pair_residuals.target_step", "range_triangles.edge_factor"}
# Parameters named otherwise than their key; the rest match a key's name in some section.
KEY_OF = {"curve_features.dense": "section.feature_dense_samples",
          "jacobi_eigh.tol": "section.jacobi_tolerance",
          "jacobi_eigh.max_steps": "section.jacobi_max_steps",
          "pca.tol": "section.jacobi_tolerance", "pca.max_steps": "section.jacobi_max_steps",
          "procrustes_superimpose.tol": "section.procrustes_tolerance",
          "procrustes_superimpose.max_steps": "section.procrustes_max_steps",
          "linkage.method": "section.linkage", "linkage_points.method": "section.linkage",
          "candidate_table.coarse_level": "compare.match_coarse_level",
          "align_to_mean.smoothing": "compare.vector_smoothing",
          "align_to_mean.max_steps": "compare.mean_alignment_steps",
          "align_to_mean.rtol": "compare.mean_alignment_rtol",
          "align_to_mean.refine_steps": "compare.match_refine_steps",
          "align_to_mean.refine_level": "compare.match_refine_level",
          "interpolate.frame": "compare.interpolation_frame",
          "multiview_refine.max_steps": "align.multiview_max_steps",
          "multiview_refine.tolerance": "align.icp_tolerance",
          "multiview_refine.robust_scale": "align.robust_scale_mm",
          "near_sets.rings": "sai.near_rings", "surface_model.rings": "sai.near_rings",
          "stack_models.rings": "sai.near_rings",
          "inverse_map.start_steps": "inverse.max_steps"}


def _signature_defaults():
    import ast
    import pathlib

    import fowljax

    root = pathlib.Path(fowljax.__file__).parent
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.FunctionDef) or node.name.startswith("_"):
                continue
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            for arg, d in pairs:
                try:
                    value = ast.literal_eval(d)
                except ValueError:
                    continue
                if isinstance(value, (int, float, str)) and not isinstance(value, bool):
                    yield f"{path.relative_to(root)}:{node.lineno}", node.name, arg.arg, value


def test_every_method_constant_in_a_signature_is_a_key():
    # Outside the JAX core the default is the key's value, so a call without settings does
    # what the shipped configuration does; a core kernel's default may differ (the stage
    # passes the key), but the key exists.
    table = read_toml(config_path("thesis.toml"))
    wrong = []
    for where, function, param, value in _signature_defaults():
        qualified = f"{function}.{param}"
        if param in NOT_METHOD or qualified in DATA_CHECKS | NEUTRAL | EVALUATION:
            continue
        keys = ([KEY_OF[qualified]] if qualified in KEY_OF else
                [f"{s}.{param}" for s in table if param in table[s]])
        values = [table[k.split(".")[0]][k.split(".")[1]] for k in keys]
        same = where.startswith("core/") or all(v == value for v in values)
        if not values or not same:
            wrong.append(f"{where} {function}({param}={value!r}) keys {dict(zip(keys, values))}")
    assert not wrong, "\n".join(wrong)
