"""DICOM series loader: geometry, values, irregular series, errors, PHI."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom import uid

import dicom_factory as fac
from mcube.errors import GeometryError, InputFormatError, InputNotFoundError, UsageError
from mcube.io.dicom import describe_series, is_dicom, load_dicom, scan_dicom
from phantoms import make_affine, rotation

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data is absent")

MARKER = "ZQXPHI"


def ramp(shape=(6, 5, 8), k_step=10):
    """Distinct integer HU per voxel, linear in k (so interpolation is exact)."""
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    return (i + 2 * j + k_step * k - 500).astype(np.float64)


OBLIQUE = make_affine((0.7, 0.9, 2.5), (12.5, -40.25, 80.0), rotation(10, 20, 30))


def header(path):
    return pydicom.dcmread(path, stop_before_pixels=True)


def dicom_world(ds, i, j):
    """World position of pixel (column i, row j) straight from the DICOM definition."""
    iop = np.array(ds.ImageOrientationPatient, float)
    ps = np.array(ds.PixelSpacing, float)
    return np.array(ds.ImagePositionPatient, float) + i * ps[1] * iop[:3] + j * ps[0] * iop[3:]


# ---------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------
def test_oblique_anisotropic_shuffled_affine_and_data(tmp_path):
    data = ramp()
    files = fac.write_series(tmp_path, data, OBLIQUE, phi_marker=MARKER)
    assert all(f.suffix == "" for f in files)
    names_order = sorted(range(len(files)), key=lambda k: files[k].name)
    inst_order = sorted(range(len(files)), key=lambda k: int(header(files[k]).InstanceNumber))
    assert names_order != list(range(8)) and inst_order != list(range(8))  # both would mislead

    vol = load_dicom(tmp_path)
    np.testing.assert_allclose(vol.affine, OBLIQUE, atol=1e-9)
    np.testing.assert_allclose(vol.spacing, [0.7, 0.9, 2.5], atol=1e-9)
    assert vol.data.dtype == np.int16 and vol.kind == "intensity"
    np.testing.assert_array_equal(vol.data, data)
    assert vol.meta["sop_instance_uids"] == [header(f).SOPInstanceUID for f in files]
    np.testing.assert_allclose(vol.meta["slice_positions"],
                               [header(f).ImagePositionPatient for f in files], atol=1e-9)
    assert vol.meta["warnings"] == [] and vol.meta["gantry_tilt_deg"] < 1e-6
    assert np.linalg.det(vol.affine[:3, :3]) > 0


def test_reversed_stack_is_reordered_not_mirrored(tmp_path):
    # Slices written with the step opposite to the IOP normal: the loader
    # must reorder them, and every voxel must keep its world position.
    aff = make_affine((0.8, 0.8, 1.5), (0, 0, 50), rotation(0, 15, 0))
    aff[:3, 2] *= -1
    data = ramp((5, 4, 6))
    fac.write_series(tmp_path, data, aff)
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, data[:, :, ::-1])
    ijk = np.array([[1, 2, 0], [4, 3, 5], [0, 0, 2]], float)
    src = ijk.copy()
    src[:, 2] = 5 - ijk[:, 2]
    np.testing.assert_allclose(vol.index_to_world(ijk), src @ aff[:3, :3].T + aff[:3, 3], atol=1e-9)
    assert np.linalg.det(vol.affine[:3, :3]) > 0


def test_gantry_tilt_sheared_affine_reproduces_every_voxel(tmp_path):
    aff = make_affine((0.6, 0.75, 2.0), (-30, 20, 10))
    aff[:3, 2] = [0.0, 0.4, 2.0]  # table steps 2 mm while the plane shifts 0.4 mm in y
    data = ramp((7, 6, 5))
    files = fac.write_series(tmp_path, data, aff)
    vol = load_dicom(tmp_path)
    np.testing.assert_allclose(vol.affine, aff, atol=1e-9)
    assert vol.meta["gantry_tilt_deg"] == pytest.approx(np.degrees(np.arctan(0.4 / 2.0)), abs=1e-6)
    assert any("tilt" in w for w in vol.meta["warnings"])
    worst = 0.0
    for f in files:
        ds = header(f)
        k = vol.meta["sop_instance_uids"].index(ds.SOPInstanceUID)
        for i, j in [(0, 0), (6, 0), (0, 5), (6, 5), (3, 2)]:
            worst = max(worst, np.abs(vol.index_to_world([[i, j, k]])[0] - dicom_world(ds, i, j)).max())
    assert worst < 1e-9


def test_single_file_path_means_its_series(tmp_path):
    a = fac.write_series(tmp_path, ramp((4, 4, 6)), OBLIQUE, name_fmt="A{:03d}")
    b = fac.write_series(tmp_path, ramp((4, 4, 3)), OBLIQUE, name_fmt="B{:03d}", modality="MR")
    vol = load_dicom(b[1])
    assert vol.shape == (4, 4, 3) and vol.meta["modality"] == "MR"
    assert load_dicom(a[0]).shape == (4, 4, 6)


def test_multiframe_enhanced_ct_shuffled_frames(tmp_path):
    data = ramp((6, 5, 5))
    fac.write_multiframe(tmp_path / "mf", data, OBLIQUE, frame_order=[3, 0, 4, 1, 2])
    vol = load_dicom(tmp_path / "mf")
    np.testing.assert_allclose(vol.affine, OBLIQUE, atol=1e-9)
    np.testing.assert_array_equal(vol.data, data)
    assert vol.meta["frame_numbers"] == [2, 4, 5, 1, 3]


# ---------------------------------------------------------------------------
# Values
# ---------------------------------------------------------------------------
def test_unsigned_storage_with_intercept_gives_int16_hu(tmp_path):
    data = ramp((6, 5, 4))
    data[0, 0, 0], data[1, 0, 0] = -1024, 3071  # the whole 12-bit range
    fac.write_series(tmp_path, data, OBLIQUE, rescale=(1, -1024), stored_dtype="uint16", bits_stored=12)
    assert header(next(tmp_path.iterdir())).PixelRepresentation == 0
    vol = load_dicom(tmp_path)
    assert vol.data.dtype == np.int16
    np.testing.assert_array_equal(vol.data, data)
    assert vol.meta["rescale"] == {"slope": 1.0, "intercept": -1024.0, "type": "HU"}
    assert vol.meta["value_range"] == (-1024.0, 3071.0)


def test_per_slice_slope_gives_float32(tmp_path):
    slopes = [1.0, 0.5, 2.0, 0.25, 1.0]
    data = ramp((5, 4, 5))
    for k, s in enumerate(slopes):  # values representable with each slice's slope
        data[:, :, k] = np.round(data[:, :, k] / s) * s
    fac.write_series(tmp_path, data, OBLIQUE, slopes=slopes, intercepts=[-1024.0] * 5)
    vol = load_dicom(tmp_path)
    assert vol.data.dtype == np.float32
    np.testing.assert_array_equal(vol.data, data.astype(np.float32))
    assert vol.meta["rescale"]["slope"] == slopes


def test_values_beyond_int16_become_float32(tmp_path):
    data = ramp((4, 4, 3)) + 500
    data[0, 0, 2] = 60000
    fac.write_series(tmp_path, data, OBLIQUE, rescale=(1, 0), stored_dtype="uint16")
    vol = load_dicom(tmp_path)
    assert vol.data.dtype == np.float32
    np.testing.assert_array_equal(vol.data, data)


@pytest.mark.parametrize("syntax", [
    uid.RLELossless, uid.JPEG2000Lossless, uid.JPEGLSLossless, uid.DeflatedExplicitVRLittleEndian,
])
def test_compressed_series_bit_exact(tmp_path, syntax):
    # JPEG 2000 (OpenJPEG's 6 resolution levels) needs images of at least 32x32.
    data = ramp((32, 33, 3))
    data[5, 7, 1] = 3000
    fac.write_series(tmp_path, data, OBLIQUE, transfer_syntax=syntax, stored_dtype="int16")
    assert header(next(tmp_path.iterdir())).file_meta.TransferSyntaxUID == syntax
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, data)
    assert vol.meta["transfer_syntax"] == syntax


@pytest.mark.parametrize("signed", [False, True])
def test_unused_high_bits_masked_like_pydicom(tmp_path, signed):
    # 12 of 16 bits stored, garbage in the top 4: the fast native reader must
    # mask (unsigned) or sign-extend (signed) exactly as pydicom's decoder.
    rng = np.random.default_rng(3)
    files = fac.write_series(tmp_path, ramp((6, 5, 3)) + 500, OBLIQUE, rescale=(1, 0),
                             stored_dtype="int16" if signed else "uint16", bits_stored=12)
    expected = []
    for f in files:
        ds = pydicom.dcmread(f)
        ds.PixelData = rng.integers(0, 65536, (5, 6), dtype=np.uint16).tobytes()
        ds.save_as(f)
        expected.append(pydicom.pixels.pixel_array(f).T)
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, np.stack(expected, axis=2))
    assert vol.data.min() < 0 if signed else vol.data.max() <= 4095


def test_uint8_storage(tmp_path):
    data = ramp((6, 5, 3)) + 500  # 0..~50
    fac.write_series(tmp_path, data, OBLIQUE, rescale=(2, -100), stored_dtype="uint8")
    vol = load_dicom(tmp_path)
    assert vol.data.dtype == np.int16
    np.testing.assert_array_equal(vol.data, 2 * np.rint((data + 100) / 2) - 100)


def test_preamble_less_files(tmp_path):
    files = fac.write_series(tmp_path, ramp((4, 3, 3)), OBLIQUE, preamble=False)
    assert files[0].read_bytes()[128:132] != b"DICM"
    assert is_dicom(files[0])
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, ramp((4, 3, 3)))
    np.testing.assert_allclose(vol.affine, OBLIQUE, atol=1e-9)


def test_body_encoding_contradicting_file_meta(tmp_path):
    data = ramp((4, 3, 3))
    files = fac.write_series(tmp_path, data, OBLIQUE, transfer_syntax=uid.ImplicitVRLittleEndian)
    for f in files:
        fac.mislabel_as_explicit(f)
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, data)
    assert vol.meta["n_corrupt_files"] == 0


def test_series_without_series_uid_grouped_by_number(tmp_path):
    # Anonymisers sometimes blank SeriesInstanceUID (the TotalSegmentator example does).
    fac.write_series(tmp_path, ramp((4, 3, 4)), OBLIQUE, series_uid="", name_fmt="A{}")
    fac.write_series(tmp_path, ramp((5, 3, 2)), OBLIQUE, series_uid="", name_fmt="B{}", modality="MR")
    scan = scan_dicom(tmp_path)
    keys = [s.series_uid for s in scan.series]
    assert [k.split(":")[:3] for k in keys] == [["no-uid", "1", "CT"], ["no-uid", "1", "MR"]]
    vol = load_dicom(tmp_path, series_uid=keys[1])
    assert vol.shape == (5, 3, 2) and vol.meta["series_uid"] is None
    assert vol.meta["series_key"] == keys[1]
    assert any("no SeriesInstanceUID" in w for w in vol.meta["warnings"])


# ---------------------------------------------------------------------------
# Discovery
# ---------------------------------------------------------------------------
def test_multiple_series_largest_picked_others_listed(tmp_path):
    big = fac.write_series(tmp_path / "s1", ramp((4, 4, 7)), OBLIQUE, name_fmt="A{:03d}")
    small = fac.write_series(tmp_path / "s2", ramp((5, 3, 3)), OBLIQUE, name_fmt="B{:03d}", modality="MR")
    fac.write_non_image(tmp_path / "rs", "RTSTRUCT")
    uid_big, uid_small = header(big[0]).SeriesInstanceUID, header(small[0]).SeriesInstanceUID

    scan = scan_dicom(tmp_path)
    assert [(s.series_uid, s.n_files, s.modality, s.rows, s.cols) for s in scan.series] == [
        (uid_big, 7, "CT", 4, 4), (uid_small, 3, "MR", 3, 5)]
    assert [o.modality for o in scan.non_image] == ["RTSTRUCT"]

    vol = load_dicom(tmp_path)
    assert vol.shape == (4, 4, 7)
    assert vol.meta["other_series"] == [(uid_small, 3, "MR")]
    assert any("2 image series" in w for w in vol.meta["warnings"])
    assert vol.meta["non_image_objects"] == ["RTSTRUCT"]

    assert load_dicom(tmp_path, series_uid=uid_small).shape == (5, 3, 3)
    with pytest.raises(UsageError) as exc:
        load_dicom(tmp_path, series_uid="1.2.3.999")
    assert uid_big in str(exc.value) and uid_small in str(exc.value)


def test_non_dicom_files_skipped_and_counted(tmp_path):
    fac.write_series(tmp_path, ramp((4, 4, 3)), OBLIQUE)
    (tmp_path / "README.txt").write_text("scan notes")
    (tmp_path / ".DS_Store").write_bytes(b"\0\0\0\1Bud1" + bytes(200))
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "thumb.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(300))
    vol = load_dicom(tmp_path)
    assert vol.meta["n_skipped_files"] == 3
    assert vol.shape == (4, 4, 3)


def test_is_dicom(tmp_path):
    files = fac.write_series(tmp_path / "d", ramp((3, 3, 2)), OBLIQUE)
    (tmp_path / "empty").write_bytes(b"")
    (tmp_path / "text").write_text("not a DICOM file\n" * 40)
    (tmp_path / "fake").write_bytes(b"\x08\x00" + bytes(300))  # right group, nothing inside
    assert is_dicom(files[0])
    assert not any(is_dicom(tmp_path / n) for n in ("empty", "text", "fake", "d", "missing"))


# ---------------------------------------------------------------------------
# Irregular series
# ---------------------------------------------------------------------------
def test_gap_resampled_or_refused(tmp_path):
    data = ramp((5, 4, 8))
    files = fac.write_series(tmp_path, data, OBLIQUE, omit=[3])
    vol = load_dicom(tmp_path)
    assert vol.shape == (5, 4, 8)
    np.testing.assert_allclose(vol.affine, OBLIQUE, atol=1e-9)
    np.testing.assert_array_equal(vol.data, data)  # linear in k: the missing slice is recovered
    assert vol.meta["sop_instance_uids"][3] is None and vol.meta["resampled"]
    p2, p4 = (np.array(header(files[k]).ImagePositionPatient, float) for k in (2, 3))
    text = " ".join(vol.meta["warnings"])
    assert "gap of 5 mm" in text and f"{p2[2]:.2f}" in text and f"{p4[2]:.2f}" in text

    with pytest.raises(GeometryError) as exc:
        load_dicom(tmp_path, irregular="error")
    assert "gap of 5 mm" in str(exc.value) and f"{p2[0]:.2f}" in str(exc.value)
    with pytest.raises(UsageError):
        load_dicom(tmp_path, irregular="ignore")


def test_uneven_spacing_resampled_at_median(tmp_path):
    depths = np.array([0, 2, 4, 6, 8, 11, 13, 15], float)
    aff = make_affine((1.0, 1.0, 1.0), (0, 0, 0))
    data = np.zeros((4, 3, 8))
    data[:] = 10 * depths  # value 10 HU per mm along z
    fac.write_series(tmp_path, data, aff, positions=[(0, 0, d) for d in depths])
    vol = load_dicom(tmp_path)
    # 15 mm at a median of 2 mm: 8 intervals (round(7.5)), ends kept -> 1.875 mm.
    assert vol.shape[2] == 9
    np.testing.assert_allclose(vol.affine[:3, 2], [0, 0, 1.875], atol=1e-9)
    z = np.arange(9) * 1.875
    np.testing.assert_allclose(vol.data[2, 1, :], 10 * z, atol=0.5)  # int16 rounding only
    assert "short step" not in " ".join(vol.meta["warnings"])
    assert "gap of 3 mm" in " ".join(vol.meta["warnings"])


def test_duplicate_slice_identical_kept_once_different_refused(tmp_path):
    data = ramp((4, 4, 5))
    files = fac.write_series(tmp_path, data, OBLIQUE)
    ds = pydicom.dcmread(files[2])
    ds.SOPInstanceUID = pydicom.uid.generate_uid()
    ds.save_as(tmp_path / "copy_of_slice2")
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, data)
    assert any("1 duplicate" in w for w in vol.meta["warnings"])

    arr = ds.pixel_array.copy()
    arr[0, 0] += 7
    ds.PixelData = arr.tobytes()
    ds.save_as(tmp_path / "copy_of_slice2")
    with pytest.raises(GeometryError) as exc:
        load_dicom(tmp_path)
    pos = np.array(ds.ImagePositionPatient, float)
    assert "same position" in str(exc.value) and f"{pos[1]:.2f}" in str(exc.value)


def test_truncated_middle_file_is_a_gap_end_file_is_dropped(tmp_path):
    data = ramp((40, 30, 7))
    files = fac.write_series(tmp_path / "a", data, OBLIQUE)
    fac.truncate_file(files[3], 0.8)
    scan = scan_dicom(tmp_path / "a")  # header intact: only the pixel data is short
    assert scan.unreadable == [] and files[3] in scan.series[0].files
    vol = load_dicom(tmp_path / "a")
    np.testing.assert_array_equal(vol.data, data)  # interpolated across the gap
    text = " ".join(vol.meta["warnings"])
    assert "skipped 1 truncated or corrupt" in text and "gap" in text
    assert vol.meta["n_corrupt_files"] == 1
    with pytest.raises(GeometryError, match="1 corrupt"):
        load_dicom(tmp_path / "a", irregular="error")

    files = fac.write_series(tmp_path / "b", data, OBLIQUE)
    fac.truncate_file(files[0], 0.6)
    vol = load_dicom(tmp_path / "b", irregular="error")
    assert vol.shape == (40, 30, 6)
    np.testing.assert_array_equal(vol.data, data[:, :, 1:])
    np.testing.assert_allclose(vol.affine[:3, 3], OBLIQUE[:3, 3] + OBLIQUE[:3, 2], atol=1e-9)


def test_header_cut_short_in_the_middle_is_a_gap(tmp_path):
    data = ramp((4, 3, 6))
    files = fac.write_series(tmp_path, data, OBLIQUE)
    fac.truncate_file(files[2], 0.3)  # inside the header: pydicom cannot even group it
    assert scan_dicom(tmp_path).unreadable == [files[2]]
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, data)
    assert vol.meta["sop_instance_uids"][2] is None and vol.meta["n_corrupt_files"] == 1


def test_gap_too_wide_to_interpolate_is_refused(tmp_path):
    fac.write_series(tmp_path, ramp((4, 3, 12)), OBLIQUE, omit=[3, 4, 5, 6, 7])
    with pytest.raises(GeometryError, match="too wide to interpolate"):
        load_dicom(tmp_path)
    fac.write_series(tmp_path / "ok", ramp((4, 3, 12)), OBLIQUE, omit=[3, 4, 5, 6])  # 5 steps: allowed
    np.testing.assert_array_equal(load_dicom(tmp_path / "ok").data, ramp((4, 3, 12)))


def test_corrupt_compressed_and_broken_header_files(tmp_path):
    data = ramp((32, 32, 6))
    files = fac.write_series(tmp_path, data, OBLIQUE, transfer_syntax=uid.JPEG2000Lossless)
    # A damaged codestream: the header is fine, only the decoder can tell.
    raw = files[5].read_bytes()
    assert raw.count(b"\xff\x4f\xff\x51") == 1  # J2K start-of-codestream + SIZ markers
    files[5].write_bytes(raw.replace(b"\xff\x4f\xff\x51", b"\x00" * 4))
    fac.truncate_file(files[0], 0.9)  # cut inside the encapsulated pixel data
    (tmp_path / "broken").write_bytes(bytes(128) + b"DICM" + b"\x02\x00\x10\x00UI\xff\xff")
    scan = scan_dicom(tmp_path)
    assert sorted(scan.unreadable) == [files[0], tmp_path / "broken"]
    assert files[5] in scan.series[0].files
    vol = load_dicom(tmp_path, irregular="error")
    np.testing.assert_array_equal(vol.data, data[:, :, 1:5])
    assert vol.meta["n_corrupt_files"] == 3
    assert any("skipped 3 truncated or corrupt" in w for w in vol.meta["warnings"])


def test_mixed_sizes_and_orientations_refused_localizer_dropped(tmp_path):
    fac.write_series(tmp_path / "a", ramp((4, 4, 5)), OBLIQUE, name_fmt="A{}", series_uid="1.2.3.4")
    fac.write_series(tmp_path / "a", ramp((6, 4, 2)), OBLIQUE, name_fmt="B{}", series_uid="1.2.3.4")
    with pytest.raises(GeometryError, match="image sizes 4x4 .5 slices. and 6x4"):
        load_dicom(tmp_path / "a")

    fac.write_series(tmp_path / "b", ramp((4, 4, 5)), OBLIQUE, name_fmt="A{}", series_uid="1.2.3.5")
    fac.write_series(tmp_path / "b", ramp((4, 4, 2)), make_affine((0.7, 0.9, 2.5)),
                     name_fmt="B{}", series_uid="1.2.3.5")
    with pytest.raises(GeometryError, match="orientations"):
        load_dicom(tmp_path / "b")

    fac.write_series(tmp_path / "c", ramp((4, 4, 5)), OBLIQUE, name_fmt="A{}", series_uid="1.2.3.6")
    loc = fac.write_slice(tmp_path / "c" / "scout", np.zeros((9, 9)), ipp=(0, 0, 0),
                          iop=(1, 0, 0, 0, 0, -1), pixel_spacing=(1, 1), series_uid="1.2.3.6",
                          image_type=("ORIGINAL", "PRIMARY", "LOCALIZER"))
    assert loc.exists()
    vol = load_dicom(tmp_path / "c")
    assert vol.shape == (4, 4, 5) and any("localizer" in w for w in vol.meta["warnings"])

    # A localizer of the same size and orientation would otherwise make a gap.
    fac.write_series(tmp_path / "d", ramp((4, 4, 5)), OBLIQUE, name_fmt="A{}", series_uid="1.2.3.7")
    fac.write_slice(tmp_path / "d" / "scout", np.zeros((4, 4)), ipp=OBLIQUE[:3, 3] + 40 * OBLIQUE[:3, 2],
                    iop=fac.geometry_from_affine(OBLIQUE)[0], pixel_spacing=(0.9, 0.7),
                    series_uid="1.2.3.7", image_type=("ORIGINAL", "PRIMARY", "LOCALIZER"))
    vol = load_dicom(tmp_path / "d", irregular="error")
    np.testing.assert_array_equal(vol.data, ramp((4, 4, 5)))


# ---------------------------------------------------------------------------
# Refusals
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("modality,needle", [
    ("RTPLAN", "RT plan"), ("RTSTRUCT", "mcube extract FILE --reference CT_FOLDER"),
    ("SEG", "SEG file itself"), ("SR", "structured report"),
])
def test_non_image_only_folder_refused(tmp_path, modality, needle):
    obj = fac.write_non_image(tmp_path / "obj", modality)
    for target in (tmp_path, obj):
        with pytest.raises(InputFormatError) as exc:
            load_dicom(target)
        assert needle in str(exc.value) and modality in str(exc.value)
        assert "\n" not in str(exc.value)


def test_empty_missing_and_single_slice(tmp_path):
    with pytest.raises(InputNotFoundError):
        load_dicom(tmp_path)
    with pytest.raises(InputNotFoundError):
        load_dicom(tmp_path / "nope")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputNotFoundError, match="1 non-DICOM"):
        load_dicom(tmp_path)
    with pytest.raises(InputFormatError, match="not a DICOM file"):
        load_dicom(tmp_path / "notes.txt")
    fac.write_series(tmp_path / "one", ramp((4, 4, 1)), OBLIQUE)
    with pytest.raises(InputFormatError, match="at least 2 slices"):
        load_dicom(tmp_path / "one")


# ---------------------------------------------------------------------------
# Patient identifiers
# ---------------------------------------------------------------------------
def test_no_identifiers_in_meta_warnings_errors_or_logs(tmp_path, caplog, capsys):
    phi = list(fac.phi_values(MARKER).values())
    files = fac.write_series(tmp_path / "s", ramp((4, 4, 6)), OBLIQUE, phi_marker=MARKER, omit=[2])
    fac.write_series(tmp_path / "s", ramp((4, 4, 2)), OBLIQUE, phi_marker=MARKER, name_fmt="X{}")
    fac.write_non_image(tmp_path / "s" / "plan", "RTPLAN", phi_marker=MARKER)
    fac.truncate_file(files[-1], 0.5)
    texts = []
    vol = load_dicom(tmp_path)
    texts.append(repr(vol.meta))
    texts.append(json.dumps(describe_series(tmp_path), default=str))
    for kwargs in ({"irregular": "error"}, {"series_uid": "9.9"}):
        with pytest.raises((GeometryError, UsageError)) as exc:
            load_dicom(tmp_path, **kwargs)
        texts.append(str(exc.value))
    with pytest.raises(InputFormatError) as exc:
        load_dicom(tmp_path / "s" / "plan")
    texts.append(str(exc.value))
    out = capsys.readouterr()
    texts += [out.out, out.err, caplog.text]
    blob = "\n".join(texts)
    assert "gap" in blob  # the texts are real
    for value in phi + [MARKER]:
        assert value not in blob

    shown = json.dumps(describe_series(tmp_path, show_phi=True), default=str)
    assert fac.phi_values(MARKER)["PatientName"] in shown and fac.PHI_BIRTH_DATE in shown


def test_describe_series_geometry_and_range(tmp_path):
    data = ramp((6, 5, 4))
    fac.write_series(tmp_path, data, OBLIQUE)
    d = describe_series(tmp_path)
    assert d["shape"] == [6, 5, 4] and d["dtype"] == "int16"
    np.testing.assert_allclose(d["spacing_mm"], [0.7, 0.9, 2.5], atol=1e-9)
    np.testing.assert_allclose(d["affine"], OBLIQUE, atol=1e-9)
    assert d["value_range"] == [data.min(), data.max()]
    assert d["orientation"].startswith("oblique") and "patient" not in d
    assert d["series"][0]["n_slices"] == 4


# ---------------------------------------------------------------------------
# Real data (skipped without ../shared/data)
# ---------------------------------------------------------------------------
@needs_shared
@pytest.mark.shared
def test_real_ct_pancreas():
    t0 = time.perf_counter()
    vol = load_dicom(SHARED / "ct-pancreas" / "series")
    elapsed = time.perf_counter() - t0
    print(f"load_dicom ct-pancreas: {elapsed:.2f} s")
    assert vol.shape == (512, 512, 134) and vol.data.dtype == np.int16
    np.testing.assert_allclose(vol.spacing, [1.0742, 1.0742, 3.0], atol=1e-4)
    assert vol.meta["value_range"] == (-1000.0, 1988.0)
    assert len(vol.meta["sop_instance_uids"]) == 134 and vol.meta["warnings"] == []
    assert elapsed < 10  # ~0.4 s here; a 10x regression would mean a real problem


@pytest.mark.slow
@needs_shared
@pytest.mark.shared
def test_real_jpeg2000_matches_simpleitk():
    import SimpleITK as sitk

    folder = SHARED / "totalsegmentator" / "example_ct_dicom"
    vol = load_dicom(folder)
    assert vol.shape == (512, 512, 20)
    assert vol.meta["transfer_syntax"] == uid.JPEG2000Lossless
    assert vol.meta["series_uid"] is None  # blanked in this anonymised example
    np.testing.assert_allclose(vol.spacing, [0.9766, 0.9766, 2.0], atol=1e-4)

    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    img = reader.Execute()
    ref = np.eye(4)  # ITK's physical space is LPS already
    ref[:3, :3] = np.array(img.GetDirection()).reshape(3, 3) * np.array(img.GetSpacing())
    ref[:3, 3] = img.GetOrigin()
    np.testing.assert_allclose(vol.affine, ref, atol=1e-4)
    arr = sitk.GetArrayFromImage(img)  # (k, j, i)
    np.testing.assert_array_equal(vol.data, arr.transpose(2, 1, 0))


@needs_shared
@pytest.mark.shared
def test_real_multiframe_ibsi_phantom():
    vol = load_dicom(SHARED / "ibsi-digital-phantom" / "dicom" / "image")
    assert vol.shape == (5, 4, 4) and vol.meta["modality"] == "MR"
    # Frames hold y = 3, 2, 1, 0; rows run along -z: sorted along the normal (+y).
    np.testing.assert_allclose(vol.affine[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-9)
    assert vol.meta["frame_numbers"] == [4, 3, 2, 1]
    import nibabel as nib

    ref = np.asarray(nib.load(SHARED / "ibsi-digital-phantom" / "nifti" / "image" / "phantom.nii.gz").dataobj)
    np.testing.assert_array_equal(vol.data.transpose(0, 2, 1), ref)


@needs_shared
@pytest.mark.shared
def test_real_oblique_rtutils_slices():
    folder = SHARED / "rtutils" / "oriented_data"
    vol = load_dicom(folder)
    assert vol.shape == (100, 50, 3)
    for f in sorted(folder.glob("*.dcm")):
        ds = header(f)
        k = vol.meta["sop_instance_uids"].index(ds.SOPInstanceUID)
        for i, j in [(0, 0), (99, 49), (10, 40)]:
            np.testing.assert_allclose(vol.index_to_world([[i, j, k]])[0], dicom_world(ds, i, j), atol=1e-6)


# ---------------------------------------------------------------------------
# The lean header reader (scan speed) must agree with pydicom's
# ---------------------------------------------------------------------------
def _headers_both_ways(files):
    from mcube.io import dicom_scan as S

    out = []
    with S.quiet_pydicom():
        for f in files:
            lean = S.read_header_lean(f)
            ds = pydicom.dcmread(f, force=True, defer_size=1024, specific_tags=S.SCAN_TAGS + ["PixelData"])
            S.parse_all(ds)
            size = f.stat().st_size
            out.append((lean, S._header(f, ds, size), None if lean is None else S._header(f, lean, size), ds))
    return out


def _same_header(a, b):
    fields = [k for k in a.__dataclass_fields__ if k != "dataset"]
    return {k: (getattr(a, k), getattr(b, k)) for k in fields if getattr(a, k) != getattr(b, k)}


@pytest.mark.parametrize("ts", [None, uid.ImplicitVRLittleEndian, uid.JPEG2000Lossless, uid.RLELossless])
def test_lean_header_reader_agrees_with_pydicom(tmp_path, ts):
    data = 2 * ramp((32, 32, 3))  # even: exact with slope 2; J2K needs 32x32
    files = fac.write_series(tmp_path, data, OBLIQUE, transfer_syntax=ts, rescale=(2.0, -1024.0),
                             series_description="Thorax ä 1.5 mm")
    for lean, ref, got, ds in _headers_both_ways(files):
        assert lean is not None  # the common case is read without pydicom
        assert _same_header(ref, got) == {}
        for key in ("SeriesInstanceUID", "StudyInstanceUID", "FrameOfReferenceUID", "Modality", "SOPClassUID",
                    "SeriesDescription", "ImageType"):
            assert str(lean.get(key, "")) == str(ds.get(key, ""))
    # ... and gives the same volume as before, to the voxel.
    vol = load_dicom(tmp_path)
    np.testing.assert_array_equal(vol.data, data)


def test_lean_header_reader_declines_what_it_does_not_handle(tmp_path):
    from mcube.io.dicom_header import read_header_lean

    data = ramp((6, 5, 4))
    bare = fac.write_series(tmp_path / "bare", data, OBLIQUE, preamble=False)
    multi = fac.write_multiframe(tmp_path / "mf.dcm", data, OBLIQUE)
    assert read_header_lean(bare[0]) is None  # no "DICM": pydicom's forced read
    assert read_header_lean(multi) is None  # multi-frame: pydicom's data set is kept
    # Both still load, through pydicom.
    np.testing.assert_array_equal(load_dicom(tmp_path / "bare").data, data)
    np.testing.assert_array_equal(load_dicom(multi).data, data)


@pytest.mark.shared
@needs_shared
def test_lean_header_reader_agrees_on_real_files():
    files = sorted((SHARED / "ct-pancreas" / "series").glob("*.dcm"))[:20]
    files += sorted(p for p in (SHARED / "totalsegmentator" / "example_ct_dicom").iterdir() if p.is_file())[:5]
    files += [SHARED / "ct-pancreas" / "rtstruct.dcm"]
    both = _headers_both_ways(files)
    assert sum(lean is not None for lean, *_ in both) == len(files)
    for lean, ref, got, ds in both[:-1]:
        assert _same_header(ref, got) == {}
    lean, *_ , ds = both[-1]  # the RTSTRUCT: sequences skipped, identity read
    assert lean["Modality"] == ds.Modality == "RTSTRUCT" and lean.pixel is None
