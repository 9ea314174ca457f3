"""Cohorts from folders: groups from a CSV or the file name; bad files skipped by name."""

import shutil

import pytest

from fowljax.data.cohort import Cohort, Specimen, group_from_name, load_cohort, read_groups_csv
from fowljax.errors import CohortError, SkippedSpecimenWarning
from fowljax.io import load_mesh, save_mesh


@pytest.fixture()
def finch_subset(data_dir, tmp_path):
    """Six real finch skulls (two species) copied into a folder of their own."""
    names = ["G.FortisA", "G.FortisB", "G.FortisC", "T.BicolorA", "T.BicolorB", "T.BicolorC"]
    folder = tmp_path / "finch"
    folder.mkdir()
    for n in names:
        shutil.copy(data_dir / "finch-skulls" / f"{n}.stl", folder)
    return folder


def test_real_finch_folder_by_species(data_dir):
    cohort = load_cohort(data_dir / "finch-skulls", group_by="species")
    files = sorted(p.stem for p in (data_dir / "finch-skulls").glob("*.stl"))
    assert cohort.names == files and not cohort.failures
    counts = cohort.group_counts()
    # The README's five-species cohort has five specimens each.
    for species in ("C.flaveola", "E.campestris", "G.Fortis", "L.violacea", "T.Bicolor"):
        assert counts[species] == 5
    assert len(counts) == 16
    assert sum(counts.values()) == len(files)


def test_groups_from_csv(finch_subset, tmp_path):
    table = tmp_path / "groups.csv"
    table.write_text("name,group\n" + "".join(
        f"{p.stem},{'ground' if p.stem.startswith('G') else 'tree'}\n"
        for p in sorted(finch_subset.iterdir())))
    cohort = load_cohort(finch_subset, groups_csv=table)
    assert cohort.group_counts() == {"ground": 3, "tree": 3}


def test_bad_files_are_skipped_by_name_and_the_rest_load(finch_subset):
    data = (finch_subset / "G.FortisA.stl").read_bytes()
    (finch_subset / "G.FortisZ.stl").write_bytes(data[: len(data) // 2])
    (finch_subset / "T.BicolorZ.ply").write_bytes(b"")
    save_mesh(load_mesh(finch_subset / "T.BicolorA.stl"), finch_subset / "T.BicolorA.ply")
    with pytest.warns(SkippedSpecimenWarning) as record:
        cohort = load_cohort(finch_subset, group_by="species")
    assert len(cohort) == 6
    failed = {f.path.rsplit("/", 1)[-1]: f.reason for f in cohort.failures}
    assert set(failed) == {"G.FortisZ.stl", "T.BicolorZ.ply", "T.BicolorA.stl"}
    assert "already used" in failed["T.BicolorA.stl"]
    assert cohort["T.BicolorA"].metadata["source"].endswith(".ply")
    assert "truncated" in failed["G.FortisZ.stl"] or "size" in failed["G.FortisZ.stl"]
    assert "empty" in failed["T.BicolorZ.ply"]
    assert any("G.FortisZ.stl" in str(w.message) for w in record)


def test_specimen_missing_from_the_csv_is_a_named_failure(finch_subset, tmp_path):
    table = tmp_path / "groups.csv"
    table.write_text("name,group\nG.FortisA,g\nG.FortisB,g\nG.FortisC,g\n")
    with pytest.warns(SkippedSpecimenWarning):
        cohort = load_cohort(finch_subset, groups_csv=table)
    assert len(cohort) == 3
    assert all("not listed" in f.reason for f in cohort.failures)


@pytest.mark.parametrize("name, pattern, group", [
    ("G.FortisA", "species", "G.Fortis"),
    ("C2.OlivaceaB", "species", "C2.Olivacea"),
    ("gifu03", "breed", "gifu"),
    ("syamo-07-left", r"^(?P<group>[a-z]+)-", "syamo"),
])
def test_group_from_name(name, pattern, group):
    assert group_from_name(name, pattern) == group


@pytest.mark.parametrize("name, pattern, words", [
    ("gifu03", "species", "does not match"),
    ("x", "(", "not a valid regular expression"),
    ("x", "x", "named group"),
])
def test_bad_group_patterns(name, pattern, words):
    with pytest.raises(CohortError, match=words):
        group_from_name(name, pattern)


@pytest.mark.parametrize("text, words", [
    ("name;group\na;b\n", "header"),
    ("name,group\na,b\na,c\n", "listed twice"),
    ("name,group\na,\n", "empty"),
])
def test_bad_group_tables(tmp_path, text, words):
    path = tmp_path / "g.csv"
    path.write_text(text)
    with pytest.raises(CohortError, match=words) as info:
        read_groups_csv(path)
    assert str(path) in str(info.value)


def test_a_group_table_saved_by_a_spreadsheet_reads_like_any_other(tmp_path):
    """Excel's "CSV UTF-8": a byte-order mark, CRLF lines, a quoted non-ASCII group."""
    path = tmp_path / "g.csv"
    path.write_bytes('name,group\r\ngifu01,"Gifu, Jid\u014dri"\r\nwl1,WL\r\n'
                     .encode("utf-8-sig"))
    assert read_groups_csv(path) == {"gifu01": "Gifu, Jid\u014dri", "wl1": "WL"}


def test_folder_errors(tmp_path):
    with pytest.raises(CohortError, match="not found"):
        load_cohort(tmp_path / "nope", group_by="species")
    with pytest.raises(CohortError, match="no loadable mesh"):
        load_cohort(tmp_path, group_by="species")
    with pytest.raises(CohortError, match="exactly one"):
        load_cohort(tmp_path)


def test_names_must_be_unique(data_dir):
    mesh = load_mesh(data_dir / "meshes" / "libigl_bunny.off")
    with pytest.raises(CohortError, match="bunny"):
        Cohort([Specimen("bunny", "a", mesh), Specimen("bunny", "b", mesh)])
