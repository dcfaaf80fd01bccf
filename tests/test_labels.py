"""Label tables, label selection, file names, mask combination."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mcube.errors import EmptyResultError, InputFormatError, InputNotFoundError, UsageError
from mcube.io.common import combine_masks, crop_to_mask, present_labels
from mcube.io.label_table import LabelTable, builtin_table, default_color, load_label_table
from mcube.labels import resolve_labels, safe_filename
from mcube.model import Volume

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TOTALSEG = SHARED / "totalsegmentator"
requires_totalseg = pytest.mark.skipif(not TOTALSEG.exists(), reason="shared TotalSegmentator data absent")


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ------------------------------------------------------------------ file formats
def test_toml_tables_both_layouts(tmp_path):
    t = load_label_table(write(tmp_path, "a.toml", '[labels]\n1 = "liver"\n2 = { name = "spleen", color = [10, 20, 30] }\n'))
    assert t.names == {1: "liver", 2: "spleen"}
    assert t.colors == {2: (10, 20, 30)}
    t = load_label_table(
        write(tmp_path, "b.toml", '[[labels]]\nid = 7\nname = "aorta"\ncolor = "#ff8000"\n[[labels]]\nid = 0\nname = "bg"\n')
    )
    assert t.names == {7: "aorta"}  # background dropped
    assert t.colors == {7: (255, 128, 0)}


def test_json_tables_mapping_list_and_name_to_id(tmp_path):
    t = load_label_table(write(tmp_path, "a.json", json.dumps({"1": "spleen", "5": {"name": "liver", "color": [0.5, 0.25, 1.0]}})))
    assert t.names == {1: "spleen", 5: "liver"}
    assert t.colors[5] == (128, 64, 255)  # 0-1 floats scaled
    t = load_label_table(write(tmp_path, "b.json", json.dumps([{"value": 3, "label": "kidney_left"}, {"id": 4, "name": "gb"}])))
    assert t.names == {3: "kidney_left", 4: "gb"}
    t = load_label_table(write(tmp_path, "c.json", json.dumps({"labels": {"liver": 5, "spleen": 1}})))
    assert t.names == {5: "liver", 1: "spleen"}


def test_csv_with_and_without_header(tmp_path):
    t = load_label_table(write(tmp_path, "a.csv", "# comment\n1,liver,255,0,0\n2,spleen\n"))
    assert t.names == {1: "liver", 2: "spleen"} and t.colors == {1: (255, 0, 0)}
    # 3D Slicer's CSV colour table layout.
    slicer = "LabelValue,Name,Color_R,Color_G,Color_B,Color_A\n0,background,0,0,0,0\n12,left lung,128,174,128,255\n"
    t = load_label_table(write(tmp_path, "b.csv", slicer))
    assert t.names == {12: "left lung"} and t.colors == {12: (128, 174, 128)}
    t = load_label_table(write(tmp_path, "c.tsv", "id\tname\tcolor\n3\theart\t#102030\n"))
    assert t.names == {3: "heart"} and t.colors == {3: (16, 32, 48)}
    assert load_label_table(write(tmp_path, "d.csv", "value,label\n4,kidney\n")).names == {4: "kidney"}
    assert load_label_table(write(tmp_path, "e.csv", "label;name\n6;lung\n")).names == {6: "lung"}
    with pytest.raises(InputFormatError, match="lacks an id and a name"):
        load_label_table(write(tmp_path, "f.csv", "foo,bar\n1,x\n"))


def test_itksnap_label_description(tmp_path):
    text = (
        "################################################\n"
        "# ITK-SnAP Label Description File\n"
        "#    IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL\n"
        '    0     0    0    0        0  0  0    "Clear Label"\n'
        '    1   255    0    0        1  1  1    "Left ventricle"\n'
        '   17     0  255   10      0.5  1  1    "Bone # cortical"\n'
    )
    t = load_label_table(write(tmp_path, "snap.txt", text))
    assert t.names == {1: "Left ventricle", 17: "Bone # cortical"}
    assert t.colors == {1: (255, 0, 0), 17: (0, 255, 10)}


def test_slicer_color_table(tmp_path):
    text = "# Color table file x.ctbl\n# 3 values\n0 Background 0 0 0 0\n1 tissue 128 174 128 255\n5 liver 221 130 101 255\n9 nerve 244 214 49\n"
    t = load_label_table(write(tmp_path, "x.ctbl", text))
    assert t.names == {1: "tissue", 5: "liver", 9: "nerve"}
    assert t.colors == {1: (128, 174, 128), 5: (221, 130, 101), 9: (244, 214, 49)}
    assert load_label_table(write(tmp_path, "plain.txt", "1,left kidney\n2,x\n")).names == {
        1: "left kidney", 2: "x"}
    assert load_label_table(write(tmp_path, "names.txt", "3 left kidney\n")).names == {3: "left kidney"}


def test_bad_files_give_one_line_errors(tmp_path):
    with pytest.raises(InputNotFoundError):
        load_label_table(tmp_path / "nope.csv")
    with pytest.raises(InputFormatError, match="row 2"):
        load_label_table(write(tmp_path, "bad.csv", "1,liver\nx,spleen\n"))
    with pytest.raises(InputFormatError, match="line 2"):
        load_label_table(write(tmp_path, "bad.ctbl", "1 a 1 2 3 255\n2 b 300 0 0 255\n"))
    with pytest.raises(InputFormatError, match="invalid JSON"):
        load_label_table(write(tmp_path, "bad.json", "{"))
    with pytest.raises(InputFormatError, match="no labels"):
        load_label_table(write(tmp_path, "empty.csv", "# nothing\n"))
    with pytest.raises(InputFormatError) as info:
        load_label_table(write(tmp_path, "bad.toml", "[labels\n"))
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------ built-in table
def test_totalsegmentator_ids_exact():
    t = builtin_table("TotalSegmentator")
    assert t.ids == list(range(1, 118))
    expected = {1: "spleen", 2: "kidney_right", 3: "kidney_left", 4: "gallbladder", 5: "liver", 6: "stomach",
                7: "pancreas", 10: "lung_upper_lobe_left", 14: "lung_lower_lobe_right", 21: "urinary_bladder",
                25: "sacrum", 26: "vertebrae_S1", 31: "vertebrae_L1", 50: "vertebrae_C1", 51: "heart", 52: "aorta",
                63: "inferior_vena_cava", 79: "spinal_cord", 90: "brain", 91: "skull", 92: "rib_left_1",
                104: "rib_right_1", 116: "sternum", 117: "costal_cartilages"}
    for k, v in expected.items():
        assert t.names[k] == v
    assert len(set(t.names.values())) == 117
    with pytest.raises(UsageError, match="totalsegmentator"):
        builtin_table("nonesuch")


@pytest.mark.shared
@requires_totalseg
def test_totalsegmentator_table_matches_published_statistics():
    """Every class volume TotalSegmentator published equals our id's voxel count x 27 mm3."""
    import nibabel as nib

    stats = json.loads((TOTALSEG / "example_seg_fast" / "statistics.json").read_text())
    t = builtin_table("totalsegmentator")
    assert list(stats) == [t.names[k] for k in t.ids]  # same names, same order
    seg = np.asarray(nib.load(str(TOTALSEG / "example_seg_fast.nii.gz")).dataobj)
    counts = np.bincount(seg.ravel(), minlength=118)
    for name, entry in stats.items():
        assert counts[t.id_for(name)] * 27.0 == pytest.approx(entry["volume"], abs=0.01), name
    assert stats["liver"]["volume"] == pytest.approx(1062450, abs=1)
    liver = np.asarray(nib.load(str(TOTALSEG / "example_seg_fast" / "liver.nii.gz")).dataobj)
    assert np.array_equal(liver != 0, seg == t.id_for("liver"))


# ------------------------------------------------------------------ selection
def table() -> LabelTable:
    return LabelTable({1: "spleen", 2: "kidney_right", 5: "liver", 6: "Lt Lung", 9: "aorta"}, {1: (1, 2, 3)})


def test_resolve_all_ids_names_ranges():
    present = [0, 1, 2, 5, 6]
    assert resolve_labels("all", present, table()) == [1, 2, 5, 6]
    assert resolve_labels(None, present) == [1, 2, 5, 6]
    assert resolve_labels("5,1,5", present, table()) == [5, 1]
    assert resolve_labels("LIVER, Spleen", present, table()) == [5, 1]
    assert resolve_labels("lt_lung", present, table()) == [6]  # space/underscore forgiving
    assert resolve_labels("1-5", present, table()) == [1, 2, 5]  # a range takes what is present
    assert resolve_labels(["liver", 2], present, table()) == [5, 2]


def test_resolve_errors_name_the_problem():
    present = [1, 2, 5]
    with pytest.raises(UsageError, match=r"'livr'.*did you mean 'liver'.*valid names: spleen, kidney_right, liver"):
        resolve_labels("livr", present, table())
    with pytest.raises(EmptyResultError, match=r"9 \(aorta\), 7 not present.*present labels: 1, 2, 5"):
        resolve_labels("aorta,7", present, table())
    with pytest.raises(UsageError, match="background"):
        resolve_labels("0", present, table())
    with pytest.raises(EmptyResultError, match="no non-zero labels"):
        resolve_labels("all", [0], table())
    with pytest.raises(UsageError, match="no label names"):
        resolve_labels("liver", present, LabelTable())
    with pytest.raises(UsageError, match="backwards"):
        resolve_labels("5-1", present, table())
    with pytest.raises(EmptyResultError):
        resolve_labels("20-30", present, table())


def test_unknown_name_listing_is_trimmed():
    t = builtin_table("totalsegmentator")
    with pytest.raises(UsageError) as info:
        resolve_labels("nonexistent_organ", [1, 5], t)
    msg = str(info.value)
    assert "spleen, kidney_right" in msg and "(92 more)" in msg and len(msg) < 800 and "\n" not in msg


def test_present_labels_matches_unique_for_each_dtype():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 40, size=(30, 20, 7))
    base[base > 30] = 0
    expected = sorted(set(np.unique(base).tolist()) - {0})
    for dt in (np.uint8, np.uint16, np.int16, np.int32, np.uint32):
        assert present_labels(base.astype(dt)) == expected
        assert present_labels(np.asfortranarray(base.astype(dt))) == expected
    assert present_labels(base > 10) == [1]
    with pytest.raises(UsageError):
        present_labels(base.astype(np.float32))


# ------------------------------------------------------------------ names and colours
def test_safe_filename_rules():
    assert safe_filename("Lt Lung") == "Lt_Lung"
    assert safe_filename("../../etc/passwd") == "etc_passwd"
    assert safe_filename("a/b\\c:d*e?f\"g<h>i|j") == "a_b_c_d_e_f_g_h_i_j"
    assert safe_filename("CON") == "CON_" and safe_filename("lpt1.stl") == "lpt1_.stl"
    assert safe_filename("  ...  ") == "label" and safe_filename("") == "label"
    assert safe_filename("-rf") == "rf"
    assert safe_filename("Leber (größer)") == "Leber_(größer)"
    assert safe_filename("tab\tnew\nline\x00") == "tab_new_line"
    assert len(safe_filename("x" * 500)) == 100
    taken: set[str] = set()
    got = [safe_filename(n, taken) for n in ("Liver", "liver", "LIVER", "liver_2", "x" * 200, "x" * 200)]
    assert got[:4] == ["Liver", "liver_2", "LIVER_3", "liver_2_2"]
    assert len(got[5]) == 100 and got[5].endswith("_2") and got[4] != got[5]
    assert len({g.casefold() for g in got}) == len(got)


def test_default_palette_is_deterministic_and_distinct():
    colors = [default_color(i) for i in range(1, 118)]
    assert colors == [default_color(i) for i in range(1, 118)]
    assert len(set(colors)) == 117
    assert all(0 <= c <= 255 for rgb in colors for c in rgb)
    # Neighbouring ids must be visibly different (sum of channel differences).
    assert min(sum(abs(a - b) for a, b in zip(colors[i], colors[i + 1])) for i in range(116)) > 60
    t = LabelTable({1: "a", 30: "b"}, {1: (9, 9, 9)})
    assert t.color(1) == (9, 9, 9) and t.color(30) == default_color(30)
    assert t.name(4) == "label_4"


def test_table_from_volume_and_merge():
    v = Volume(np.zeros((2, 2, 2), np.uint8), np.eye(4), "labels", {1: "GREEN"}, {1: (128, 174, 128)})
    t = LabelTable.from_volume(v).merged(LabelTable({1: "tissue", 2: "bone"}))
    assert t.names == {1: "tissue", 2: "bone"} and t.colors == {1: (128, 174, 128)}


# ------------------------------------------------------------------ masks -> labels
def test_crop_and_combine_masks_counts_overlaps():
    aff = np.diag([0.5, 0.7, 2.0, 1.0])
    aff[:3, 3] = (10, 20, 30)
    a = np.zeros((10, 8, 6), np.uint8)
    a[2:5, 1:4, 0:2] = 1  # 18 voxels
    b = np.zeros_like(a)
    b[4:7, 3:6, 1:3] = 1  # overlaps a in [4, 3, 1]: 1 voxel
    ca, affa, offa = crop_to_mask(a, aff)
    cb, affb, offb = crop_to_mask(b, aff)
    assert offa == (2, 1, 0) and ca.shape == (3, 3, 2)
    assert np.allclose(affa[:3, 3], aff[:3, :3] @ [2, 1, 0] + aff[:3, 3])
    assert crop_to_mask(np.zeros_like(a), aff) is None
    labels, overlaps = combine_masks([(3, ca, offa), (300, cb, offb)], a.shape)
    assert labels.dtype == np.uint16
    assert overlaps == {(3, 300): 1}
    assert (labels == 3).sum() == 17 and (labels == 300).sum() == 18
    _, none = combine_masks([(1, ca, offa)], a.shape)
    assert none == {}
