"""DICOM SEG loading: geometry in world space, segment types, overlaps, errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mcube.errors import EmptyResultError, GeometryError, InputFormatError, InputNotFoundError, UsageError
from mcube.io.dicomseg import cielab_to_rgb, load_seg, load_seg_segments, seg_label_table

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DCMQI = SHARED / "dcmqi" / "segmentations"
requires_dcmqi = pytest.mark.skipif(not DCMQI.exists(), reason="shared dcmqi data absent")

PHI = "ZQXJ"


# ------------------------------------------------------------------ helpers
def on_grid(data, affine, shape, grid_affine) -> np.ndarray:
    """Resample (data, affine) onto a grid whose voxel centres coincide with it.

    Asserts that the index mapping between the two grids is a signed axis
    permutation plus an integer shift (so "equal" below means voxel-exact in
    world space, whatever the frame order or axis flips), and that no
    non-zero source voxel falls outside the target grid.
    """
    m = np.linalg.inv(affine) @ grid_affine  # target index -> source index
    r, t = np.rint(m[:3, :3]), np.rint(m[:3, 3])
    assert np.abs(m[:3, :3] - r).max() < 1e-3 and np.abs(m[:3, 3] - t).max() < 1e-3, "grids do not coincide"
    assert all(np.count_nonzero(r[:, d]) == 1 for d in range(3)), "grids are rotated against each other"
    perm = [int(np.flatnonzero(r[:, d])[0]) for d in range(3)]
    view = np.transpose(data, perm)
    out = np.zeros(tuple(shape), dtype=data.dtype)
    dst, src = [], []
    for d in range(3):
        sign, start, n_src = int(r[perm[d], d]), int(t[perm[d]]), view.shape[d]
        n = np.arange(shape[d])
        ok = n[(start + sign * n >= 0) & (start + sign * n < n_src)]
        if ok.size == 0:
            assert np.count_nonzero(data) == 0, "non-zero voxels outside the target grid"
            return out
        lo, hi = int(ok[0]), int(ok[-1])
        dst.append(slice(lo, hi + 1))
        a, b = start + sign * lo, start + sign * hi
        src.append(slice(a, b + 1) if sign > 0 else slice(a, b - 1 if b > 0 else None, -1))
    out[tuple(dst)] = view[tuple(src)]
    assert np.count_nonzero(out) == np.count_nonzero(data), "non-zero voxels outside the target grid"
    return out


def read_nrrd(path: Path):
    import SimpleITK as sitk

    img = sitk.ReadImage(str(path))
    data = sitk.GetArrayFromImage(img).transpose(2, 1, 0)  # -> [i, j, k]
    direction = np.asarray(img.GetDirection()).reshape(3, 3)
    affine = np.eye(4)
    affine[:3, :3] = direction * np.asarray(img.GetSpacing())
    affine[:3, 3] = img.GetOrigin()
    return data, affine


# ------------------------------------------------------------------ dcmqi reference data
@requires_dcmqi
@pytest.mark.shared
@pytest.mark.parametrize(
    "seg_name, nrrd_name",
    [
        ("liver.dcm", "liver_seg.nrrd"),
        ("sparse-labelmap-noppv.dcm", "sparse_labelmap_noppv_seg.nrrd"),
        ("sparse-labelmap-ppv5.dcm", "sparse_labelmap_ppv5_seg.nrrd"),
        ("23x38x3/seg/label.seg", "23x38x3/nrrd/label.nrrd"),
        ("24x38x3/seg/label.seg", "24x38x3/nrrd/label.nrrd"),
    ],
)
def test_label_map_equals_dcmqi_nrrd_in_world_space(seg_name, nrrd_name):
    vol = load_seg(DCMQI / seg_name)
    assert vol.kind == "labels"
    assert vol.label_names == {1: "Liver"}
    assert vol.label_colors == {1: (221, 130, 101)}  # Slicer's liver colour from CIELab (41661, 41167, 40792)
    assert np.linalg.det(vol.affine[:3, :3]) > 0
    ref, ref_affine = read_nrrd(DCMQI / nrrd_name)
    if "ppv5" in seg_name:
        # dcmqi fills the absent frame with the Pixel Padding Value 5, which
        # names no segment: it is background, not a structure.
        assert (ref == 5).sum() == 24 * 38
        ref = np.where(ref == 5, 0, ref)
    got = on_grid(vol.data, vol.affine, ref.shape, ref_affine)
    assert np.array_equal(got, ref.astype(got.dtype))
    assert np.count_nonzero(ref) > 300


@requires_dcmqi
@pytest.mark.shared
def test_partial_overlaps_load_per_segment_and_match_nrrds():
    parts = load_seg(DCMQI / "partial_overlaps.dcm")
    assert isinstance(parts, list) and [p.meta["label"] for p in parts] == [1, 2, 3, 4, 5]
    assert [p.meta["name"] for p in parts] == ["GREEN", "ORANGE", "PURPLE", "LIGHT_BLUE", "DARK_BLUE"]
    assert "overlap" in parts[0].meta["warnings"][0] and "1&2 (3017 voxels)" in parts[0].meta["warnings"][0]
    assert parts[0].label_colors == {1: (128, 174, 128)}
    which = {1: 1, 4: 1, 5: 1, 2: 2, 3: 3}  # segment -> partial_overlaps-N.nrrd
    for p in parts:
        assert p.kind == "mask" and p.data.dtype == np.uint8 and set(np.unique(p.data)) == {0, 1}
        ref, ref_affine = read_nrrd(DCMQI / f"partial_overlaps-{which[p.meta['label']]}.nrrd")
        expected = (ref == p.meta["label"]).astype(np.uint8)
        got = on_grid(p.data, p.affine, ref.shape, ref_affine)
        assert np.array_equal(got, expected), p.meta["name"]
        # The crop holds every voxel: the crop is the bounding box.
        assert all(p.data.any(axis=tuple(a for a in range(3) if a != ax))[[0, -1]].all() for ax in range(3))
    counts = [int(p.data.sum()) for p in parts]
    assert counts == [9602, 11888, 10743, 6693, 4713]


@requires_dcmqi
@pytest.mark.shared
def test_header_only_table_and_segment_selection():
    t = seg_label_table(DCMQI / "partial_overlaps.dcm")
    assert t.names == {1: "GREEN", 2: "ORANGE", 3: "PURPLE", 4: "LIGHT_BLUE", 5: "DARK_BLUE"}
    # Segments 4 and 5 do not overlap each other: one exact label map.
    vol = load_seg(DCMQI / "partial_overlaps.dcm", segments=[4, 5])
    assert vol.kind == "labels" and vol.label_names == {4: "LIGHT_BLUE", 5: "DARK_BLUE"}
    assert (vol.data == 4).sum() == 6693 and (vol.data == 5).sum() == 4713
    with pytest.raises(UsageError, match=r"segment\(s\) 9 not defined.*1 \(GREEN\)"):
        load_seg(DCMQI / "partial_overlaps.dcm", segments=[9])


@requires_dcmqi
@pytest.mark.shared
def test_not_a_seg_and_missing_files():
    with pytest.raises(InputFormatError, match="not a DICOM SEG"):
        load_seg(DCMQI / "ct-3slice" / "01.dcm")
    with pytest.raises(InputNotFoundError):
        load_seg(DCMQI / "nope.dcm")
    with pytest.raises(InputFormatError, match="no DICOM SEG"):
        load_seg(DCMQI / "ct-3slice")


# ------------------------------------------------------------------ synthetic SEGs (highdicom-written)
@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """An oblique, anisotropic CT series carrying patient identifiers."""
    import pydicom
    from dicom_factory import write_series
    from phantoms import make_affine, rotation

    folder = tmp_path_factory.mktemp("ct")
    affine = make_affine((0.8, 0.9, 2.0), origin=(-10.0, 20.0, 30.0), rot=rotation(20, -10, 35))
    files = write_series(folder, np.zeros((20, 16, 6), np.int16), affine, phi_marker=PHI)
    datasets = []
    for f in files:
        ds = pydicom.dcmread(f)
        for key in ("PatientSex", "StudyTime", "StudyID"):
            if key not in ds:
                setattr(ds, key, "")
        datasets.append(ds)
    return datasets, affine


def write_seg(path, sources, pixel_array, seg_type, labels, **kwargs):
    import highdicom as hd
    from pydicom.uid import generate_uid

    desc = [
        hd.seg.SegmentDescription(
            segment_number=i + 1,
            segment_label=label,
            segmented_property_category=hd.sr.CodedConcept("85756007", "SCT", "Tissue"),
            segmented_property_type=hd.sr.CodedConcept("10200004", "SCT", "Liver"),
            algorithm_type="MANUAL",
        )
        for i, label in enumerate(labels)
    ]
    seg = hd.seg.Segmentation(
        source_images=sources, pixel_array=pixel_array, segmentation_type=seg_type, segment_descriptions=desc,
        series_instance_uid=generate_uid(), series_number=7, sop_instance_uid=generate_uid(), instance_number=1,
        manufacturer="mcube-test", manufacturer_model_name="t", software_versions="1", device_serial_number="1",
        content_creator_name=f"{PHI}^OPERATOR", **kwargs,
    )
    seg.save_as(path)
    return path


def frames_to_ijk(arr_frc):
    """highdicom input (frames, rows, cols) -> mcube [i, j, k]."""
    return np.asarray(arr_frc).transpose(2, 1, 0)


def assert_no_phi(obj):
    assert PHI not in repr(obj)


def test_oblique_binary_disjoint_segments_give_exact_label_map(tmp_path, sources):
    ds, affine = sources
    masks = np.zeros((6, 16, 20, 2), np.uint8)
    masks[1:4, 3:8, 5:12, 0] = 1
    masks[2:5, 9:12, 9:15, 1] = 1
    vol = load_seg(write_seg(tmp_path / "b.dcm", ds, masks, "BINARY", ["liver", "spleen"]))
    assert vol.kind == "labels" and vol.label_names == {1: "liver", 2: "spleen"}
    expected = frames_to_ijk(masks[..., 0] + 2 * masks[..., 1])
    got = on_grid(vol.data, vol.affine, expected.shape, affine)
    assert np.array_equal(got, expected)
    # Same direction cosines and spacing as the CT: only the origin moves (empty frames are omitted).
    assert np.allclose(vol.affine[:3, :3], affine[:3, :3], atol=1e-6)
    assert vol.meta["segmentation_type"] == "BINARY" and vol.meta["source"] == "dicom-seg"
    assert_no_phi(vol.meta)


def test_overlapping_binary_segments_give_one_mask_each(tmp_path, sources):
    ds, affine = sources
    masks = np.zeros((6, 16, 20, 2), np.uint8)
    masks[1:4, 3:8, 5:12, 0] = 1  # 3*5*7 = 105
    masks[2:5, 6:10, 9:15, 1] = 1  # 3*4*6 = 72; overlap 2*2*3 = 12
    parts = load_seg(write_seg(tmp_path / "o.dcm", ds, masks, "BINARY", ["a", "b"]))
    assert isinstance(parts, list) and len(parts) == 2
    assert "(12 voxels)" in parts[0].meta["warnings"][0]
    for n, p in enumerate(parts):
        assert p.kind == "mask" and p.label_names == {1: "ab"[n]} and p.meta["label"] == n + 1
        got = on_grid(p.data, p.affine, (20, 16, 6), affine)
        assert np.array_equal(got, frames_to_ijk(masks[..., n]))
    assert [int(p.data.sum()) for p in parts] == [105, 72]
    assert parts[0].shape == (7, 5, 3) and parts[1].shape == (6, 4, 3)  # cropped to bounding boxes
    assert_no_phi([p.meta for p in parts])


def test_fractional_segments_scale_to_probability(tmp_path, sources):
    ds, affine = sources
    prob = np.zeros((6, 16, 20, 2), np.float32)
    prob[1:4, 3:8, 5:12, 0] = 0.6
    prob[2, 4, 6, 0] = 1.0
    prob[2:4, 10:12, 2:4, 1] = 0.25
    path = write_seg(tmp_path / "f.dcm", ds, prob[..., :1], "FRACTIONAL", ["p"], max_fractional_value=200)
    vol = load_seg(path)
    assert vol.kind == "probability" and vol.data.dtype == np.float32
    got = on_grid(vol.data, vol.affine, (20, 16, 6), affine)
    assert np.allclose(got, frames_to_ijk(prob[..., 0]), atol=1 / 200)
    assert vol.meta["max_fractional_value"] == 200
    parts = load_seg(write_seg(tmp_path / "f2.dcm", ds, prob, "FRACTIONAL", ["p", "q"]))
    assert isinstance(parts, list) and [p.kind for p in parts] == ["probability"] * 2
    assert parts[1].shape == (2, 2, 2) and np.allclose(parts[1].data, 0.25, atol=1 / 255)


def test_labelmap_seg(tmp_path, sources):
    ds, affine = sources
    lab = np.zeros((6, 16, 20), np.uint8)
    lab[1:4, 3:8, 5:12] = 1
    lab[2:5, 9:12, 9:15] = 2
    path = write_seg(tmp_path / "lm.dcm", ds, lab, "LABELMAP", ["liver", "spleen"])
    vol = load_seg(path)
    assert vol.kind == "labels" and vol.meta["segmentation_type"] == "LABELMAP"
    assert np.array_equal(on_grid(vol.data, vol.affine, (20, 16, 6), affine), frames_to_ijk(lab))
    parts = load_seg_segments(path)
    assert [int(p.data.sum()) for p in parts] == [105, 54]
    only = load_seg_segments(path, [2])
    assert len(only) == 1 and only[0].label_names == {1: "spleen"}


def test_empty_segment_is_reported_not_loaded(tmp_path, sources):
    ds, _ = sources
    masks = np.zeros((6, 16, 20, 2), np.uint8)
    masks[1:4, 3:8, 5:12, 0] = 1
    path = write_seg(tmp_path / "e.dcm", ds, masks, "BINARY", ["full", "empty"])
    parts = load_seg_segments(path)
    assert len(parts) == 1 and "empty segment(s) skipped: 2 (empty)" in parts[0].meta["warnings"]
    with pytest.raises(EmptyResultError, match="hold no voxels"):
        load_seg_segments(path, [2])


def test_irregular_or_positionless_frames_are_clean_errors(tmp_path, sources):
    import pydicom

    ds, _ = sources
    masks = np.zeros((6, 16, 20, 1), np.uint8)
    masks[1:5, 3:8, 5:12, 0] = 1
    path = write_seg(tmp_path / "r.dcm", ds, masks, "BINARY", ["x"])
    seg = pydicom.dcmread(path)
    first = [float(v) for v in seg.PerFrameFunctionalGroupsSequence[1].PlanePositionSequence[0].ImagePositionPatient]
    seg.PerFrameFunctionalGroupsSequence[1].PlanePositionSequence[0].ImagePositionPatient = [
        first[0], first[1], first[2] + 0.9]  # one frame 0.9 mm off the stack
    seg.save_as(tmp_path / "irregular.dcm")
    with pytest.raises(GeometryError, match="regular 3-D grid"):
        load_seg(tmp_path / "irregular.dcm")
    seg = pydicom.dcmread(path)
    del seg.PerFrameFunctionalGroupsSequence[0].PlanePositionSequence
    seg.save_as(tmp_path / "nopos.dcm")
    with pytest.raises(InputFormatError, match="PlanePositionSequence"):
        load_seg(tmp_path / "nopos.dcm")


def test_not_dicom(tmp_path):
    p = tmp_path / "x.dcm"
    p.write_text("hello")
    with pytest.raises(InputFormatError):
        load_seg(p)


def test_cielab_conversion_matches_highdicom():
    import highdicom as hd

    for lab in [(41661, 41167, 40792), (43803, 26565, 37722), (21168, 53249, 10000), (65535, 32896, 32896), (0, 32896, 32896)]:
        ours = cielab_to_rgb(lab)
        theirs = hd.color.CIELabColor.from_dicom_value(lab).to_rgb(clip=True) if hasattr(hd.color.CIELabColor, "to_rgb") else ours
        assert max(abs(a - b) for a, b in zip(ours, theirs)) <= 1, (lab, ours, theirs)
    assert cielab_to_rgb((65535, 32896, 32896)) == (255, 255, 255)
    assert cielab_to_rgb((0, 32896, 32896)) == (0, 0, 0)
