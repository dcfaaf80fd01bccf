"""Volume loaders: NIfTI, NRRD/MetaImage, .npy, kind inference and the dispatcher."""
from __future__ import annotations

import gzip
import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from mcube.errors import InputFormatError, InputNotFoundError, UsageError
from mcube.io.common import infer_kind
from mcube.io.load import load_volume
from mcube.model import Volume

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
def needs_data(test):
    """Real-data tests: marked ``shared`` and skipped cleanly without ../shared/data."""
    return pytest.mark.shared(pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is absent")(test))
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _nib():
    return pytest.importorskip("nibabel")


def _sitk():
    return pytest.importorskip("SimpleITK")


def _itk_affine(image) -> np.ndarray:
    """Index->LPS affine from SimpleITK's own geometry of an image."""
    d = np.asarray(image.GetDirection()).reshape(3, 3)
    a = np.eye(4)
    a[:3, :3] = d * np.asarray(image.GetSpacing())
    a[:3, 3] = image.GetOrigin()
    return a


def _save_nifti(path, data, affine=None, *, sform_code=1, qform_code=1, **hdr):
    nib = _nib()
    img = nib.Nifti1Image(data, affine if affine is not None else np.eye(4))
    if affine is not None:
        img.header.set_sform(affine, code=sform_code)
        img.header.set_qform(affine, code=qform_code)
    for key, value in hdr.items():
        img.header[key] = value
    nib.save(img, str(path))
    return path


# --------------------------------------------------------------------------
# NIfTI geometry
# --------------------------------------------------------------------------
def test_nifti_oblique_flipped_sform_to_lps(tmp_path):
    # RAS sform: rotation of 30 deg about S, j axis flipped, spacing 0.8/1.2/2.5.
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    ras = np.array(
        [
            [0.8 * c, -1.2 * -s, 0.0, 10.0],
            [0.8 * s, -1.2 * c, 0.0, -20.0],
            [0.0, 0.0, 2.5, 30.0],
            [0, 0, 0, 1],
        ]
    )
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    path = _save_nifti(tmp_path / "obl.nii.gz", data, ras)
    vol = load_volume(path)
    # Hand-computed: RAS->LPS negates the first two rows.
    expected = np.array(
        [
            [-0.8 * c, -1.2 * s, 0.0, -10.0],
            [-0.8 * s, 1.2 * c, 0.0, 20.0],
            [0.0, 0.0, 2.5, 30.0],
            [0, 0, 0, 1],
        ]
    )
    np.testing.assert_allclose(vol.affine, expected, atol=1e-5)
    np.testing.assert_allclose(vol.spacing, [0.8, 1.2, 2.5], atol=1e-6)
    assert np.linalg.det(vol.affine[:3, :3]) < 0  # the j flip is kept, not "fixed"
    # Voxel (1, 2, 3) by hand: LPS = origin + 1*col0 + 2*col1 + 3*col2.
    p = vol.index_to_world([[1, 2, 3]])[0]
    np.testing.assert_allclose(p, [-10 - 0.8 * c - 2.4 * s, 20 - 0.8 * s + 2.4 * c, 37.5], atol=1e-5)
    assert vol.data.dtype == np.int16 and vol.data[1, 2, 3] == data[1, 2, 3]
    assert vol.meta["source"] == "nifti" and vol.meta["affine_source"] == "sform"
    # SimpleITK reads the same file to the same LPS geometry.
    sitk = _sitk()
    np.testing.assert_allclose(vol.affine, _itk_affine(sitk.ReadImage(str(path))), atol=1e-4)


def test_nifti_qform_only(tmp_path):
    nib = _nib()
    ras = np.diag([-2.0, 3.0, 4.0, 1.0])  # qfac/flip on x
    ras[:3, 3] = [5, 6, 7]
    img = nib.Nifti1Image(np.zeros((3, 4, 5), np.uint8), None)
    img.header.set_qform(ras, code=1)
    img.header.set_sform(np.eye(4), code=0)
    path = tmp_path / "q.nii"
    nib.save(img, str(path))
    vol = load_volume(path)
    assert vol.meta["affine_source"] == "qform"
    np.testing.assert_allclose(vol.affine, RAS_TO_LPS @ ras, atol=1e-6)
    np.testing.assert_allclose(vol.affine[:3, 3], [-5, -6, 7])


def test_nifti_no_transform_matches_simpleitk(tmp_path):
    nib = _nib()
    img = nib.Nifti1Image(np.zeros((3, 4, 5), np.int16), None)
    img.header.set_zooms((2.0, 3.0, 4.0))
    img.header["sform_code"] = 0
    img.header["qform_code"] = 0
    path = tmp_path / "bare.nii"
    nib.save(img, str(path))
    vol = load_volume(path)
    np.testing.assert_allclose(vol.affine, np.diag([2.0, 3.0, 4.0, 1.0]))
    assert vol.meta["affine_source"] == "none"
    assert any("orientation" in w for w in vol.meta["warnings"])
    np.testing.assert_allclose(vol.affine, _itk_affine(_sitk().ReadImage(str(path))), atol=1e-6)


def test_nifti_sform_preferred_over_qform(tmp_path):
    nib = _nib()
    sform = np.diag([1.5, 1.5, 1.5, 1.0])
    qform = np.diag([3.0, 3.0, 3.0, 1.0])
    img = nib.Nifti1Image(np.zeros((2, 2, 2), np.int16), None)
    img.header.set_qform(qform, code=1)
    img.header.set_sform(sform, code=2)
    path = tmp_path / "both.nii"
    nib.save(img, str(path))
    vol = load_volume(path)
    np.testing.assert_allclose(vol.spacing, [1.5, 1.5, 1.5])


def test_nifti_metre_units_converted(tmp_path):
    nib = _nib()
    ras = np.diag([0.001, 0.002, 0.003, 1.0])
    img = nib.Nifti1Image(np.zeros((2, 3, 4), np.int16), ras)
    img.header.set_xyzt_units("meter")
    path = tmp_path / "m.nii"
    nib.save(img, str(path))
    vol = load_volume(path)
    np.testing.assert_allclose(vol.spacing, [1.0, 2.0, 3.0], rtol=1e-5)
    np.testing.assert_allclose(vol.affine, _itk_affine(_sitk().ReadImage(str(path))), atol=1e-4)


# --------------------------------------------------------------------------
# NIfTI values
# --------------------------------------------------------------------------
def test_nifti_plain_nii_is_memory_mapped_native_dtype(tmp_path):
    data = (np.arange(8 * 9 * 10) % 3000 - 1000).astype(np.int16).reshape(8, 9, 10)
    path = _save_nifti(tmp_path / "ct.nii", data, np.diag([0.7, 0.7, 2.0, 1.0]))
    vol = load_volume(path)
    assert vol.data.dtype == np.int16
    base = vol.data
    while base.base is not None and not isinstance(base, np.memmap):
        base = base.base
    assert isinstance(base, np.memmap)  # not read into memory, never float64
    np.testing.assert_array_equal(vol.data, data)


def test_nifti_integer_rescale_stays_integer(tmp_path):
    nib = _nib()
    raw = np.array([[[0, 1000, 3000, 4095]]], dtype=np.uint16).repeat(2, 0).repeat(2, 1)
    img = nib.Nifti1Image(raw, np.eye(4))
    img.header.set_slope_inter(1.0, -1024.0)
    path = tmp_path / "u16.nii.gz"
    nib.save(img, str(path))
    vol = load_volume(path)
    assert vol.data.dtype == np.int16
    np.testing.assert_array_equal(vol.data[0, 0], [-1024, -24, 1976, 3071])
    assert vol.meta["rescaled"] is True and vol.kind == "intensity"


def test_nifti_fractional_slope_gives_float32(tmp_path):
    nib = _nib()
    raw = np.arange(8, dtype=np.int16).reshape(2, 2, 2)
    img = nib.Nifti1Image(raw, np.eye(4))
    img.header.set_slope_inter(0.25, 1.0)
    path = tmp_path / "f.nii"
    nib.save(img, str(path))
    vol = load_volume(path)
    assert vol.data.dtype == np.float32
    np.testing.assert_allclose(vol.data.ravel(order="F"), raw.ravel(order="F") * 0.25 + 1.0)


def test_nifti_nan_inf_replaced_by_finite_min(tmp_path):
    data = np.linspace(-5, 20, 4 * 4 * 4, dtype=np.float32).reshape(4, 4, 4)
    data[0, 0, 0] = np.nan
    data[1, 2, 3] = np.inf
    data[3, 3, 3] = -np.inf
    path = _save_nifti(tmp_path / "nan.nii.gz", data, np.eye(4))
    vol = load_volume(path)
    finite_min = float(np.nanmin(np.where(np.isfinite(data), data, np.nan)))
    assert np.all(np.isfinite(vol.data))
    assert vol.data[0, 0, 0] == vol.data[1, 2, 3] == vol.data[3, 3, 3] == pytest.approx(finite_min)
    assert any(w.startswith("3 NaN/infinite voxel") for w in vol.meta["warnings"])
    assert vol.data.dtype == np.float32


def test_nifti_all_nan_is_an_error(tmp_path):
    path = _save_nifti(tmp_path / "allnan.nii", np.full((2, 2, 2), np.nan, np.float32), np.eye(4))
    with pytest.raises(InputFormatError, match="NaN"):
        load_volume(path)


def test_nifti_label_intent(tmp_path):
    nib = _nib()
    data = np.random.default_rng(1).integers(0, 1000, (5, 5, 5)).astype(np.int16)  # noisy: inferred intensity
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_intent("label")
    path = tmp_path / "lab.nii"
    nib.save(img, str(path))
    assert load_volume(path).kind == "labels"
    assert infer_kind(data) == "intensity"


def test_nifti_big_endian_becomes_native(tmp_path):
    nib = _nib()
    data = np.arange(24, dtype=">i2").reshape(2, 3, 4)
    hdr = nib.Nifti1Header(endianness=">")
    hdr.set_data_dtype(">i2")
    img = nib.Nifti1Image(data, np.eye(4), header=hdr)
    path = tmp_path / "be.nii"
    nib.save(img, str(path))
    assert nib.load(str(path)).get_data_dtype().byteorder == ">"
    vol = load_volume(path)
    assert vol.data.dtype.isnative and vol.data.dtype == np.int16
    np.testing.assert_array_equal(vol.data, data.astype(np.int16))


# --------------------------------------------------------------------------
# NIfTI dimensions and broken files
# --------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_nifti_4d_frames(tmp_path, suffix):
    data = np.stack([np.full((3, 4, 5), t * 10, np.int16) for t in range(3)], axis=-1)
    data[0, 0, 0, :] = [7, 8, 9]
    path = _save_nifti(tmp_path / f"four{suffix}", data, np.diag([1.0, 2.0, 3.0, 1.0]))
    with pytest.raises(UsageError, match=r"4-D image with 3 frames; pass --frame N .*or --frame all"):
        load_volume(path)
    one = load_volume(path, frame=1)
    assert isinstance(one, Volume) and one.shape == (3, 4, 5)
    assert one.data[0, 0, 0] == 8 and one.data[2, 3, 4] == 10
    assert one.meta["frame"] == 1 and one.meta["n_frames"] == 3
    every = load_volume(path, frame="all")
    assert [v.data[1, 1, 1] for v in every] == [0, 10, 20]
    assert load_volume(path, frame="2").data[0, 0, 0] == 9  # CLI strings accepted
    with pytest.raises(UsageError, match="out of range"):
        load_volume(path, frame=3)
    with pytest.raises(UsageError):
        load_volume(path, frame=-1)


def test_nifti_trailing_singleton_is_3d(tmp_path):
    path = _save_nifti(tmp_path / "s.nii", np.ones((3, 4, 5, 1), np.uint8), np.eye(4))
    vol = load_volume(path)
    assert vol.shape == (3, 4, 5) and vol.kind == "mask"


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
@pytest.mark.parametrize("bad", [0.0, -1.5])
def test_nifti_non_positive_pixdim_is_an_error(tmp_path, suffix, bad):
    # nibabel refuses to write (and on load silently "fixes") such a header,
    # so patch the bytes: pixdim is float32[8] at offset 76 of the header.
    path = _save_nifti(tmp_path / "ok.nii", np.zeros((3, 3, 3), np.int16), np.eye(4))
    raw = bytearray(path.read_bytes())
    raw[76 + 8 : 76 + 12] = np.float32(bad).tobytes()
    broken = tmp_path / f"z{suffix}"
    broken.write_bytes(gzip.compress(bytes(raw)) if suffix == ".nii.gz" else bytes(raw))
    with pytest.raises(InputFormatError, match=r"pixdim.*must be positive"):
        load_volume(broken)


def test_nifti_2d_and_5d_are_errors(tmp_path):
    p2 = _save_nifti(tmp_path / "two.nii", np.zeros((4, 5), np.int16), np.eye(4))
    with pytest.raises(InputFormatError, match="2-D image"):
        load_volume(p2)
    p5 = _save_nifti(tmp_path / "five.nii", np.zeros((2, 2, 2, 2, 3), np.float32), np.eye(4))
    with pytest.raises(InputFormatError, match="5-D image"):
        load_volume(p5)


def test_nifti_broken_files(tmp_path):
    noise = np.random.default_rng(0).integers(-1000, 1000, (20, 20, 20)).astype(np.int16)  # incompressible
    good = _save_nifti(tmp_path / "g.nii", noise, np.eye(4))
    truncated = tmp_path / "t.nii"
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(InputFormatError, match="t.nii"):
        load_volume(truncated)
    gz = tmp_path / "t.nii.gz"
    gz.write_bytes(gzip.compress(good.read_bytes())[:1500])
    with pytest.raises(InputFormatError):
        load_volume(gz)
    junk = tmp_path / "junk.nii"
    junk.write_bytes(b"this is not a nifti header" * 20)
    with pytest.raises(InputFormatError, match="junk.nii"):
        load_volume(junk)


@pytest.mark.slow
def test_nifti_gz_streams_into_the_volume_exactly(tmp_path):
    """.nii.gz is inflated straight into the array: same voxels as nibabel,
    multi-member streams (pigz/bgzip) followed, the peak no bigger than the volume."""
    import tracemalloc

    nib = _nib()
    data = np.random.default_rng(5).integers(-1000, 2000, (160, 160, 160)).astype(np.int16)  # 8 MB
    plain = _save_nifti(tmp_path / "v.nii", data, np.diag([0.7, 0.8, 2.0, 1.0]))
    raw = plain.read_bytes()
    single = tmp_path / "single.nii.gz"
    single.write_bytes(gzip.compress(raw))
    multi = tmp_path / "multi.nii.gz"
    cuts = [0, 200, 3_000_001, 6_500_000, len(raw)]  # members end inside the header and mid-voxel
    multi.write_bytes(b"".join(gzip.compress(raw[a:b]) for a, b in zip(cuts, cuts[1:])))
    for path in (single, multi):
        ref = np.asanyarray(nib.load(str(path)).dataobj.get_unscaled())
        vol = load_volume(path)
        assert vol.data.dtype == np.int16 and vol.data.flags.f_contiguous
        np.testing.assert_array_equal(vol.data, ref)
        np.testing.assert_array_equal(vol.data, data)
    tracemalloc.start()
    try:
        vol = load_volume(single)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # nibabel's gzip path peaked at 2x the volume (bytes + array); streaming: 1x + ~5 MB of buffers.
    assert peak < vol.data.nbytes + 6 * 2**20 < 2 * vol.data.nbytes, (peak, vol.data.nbytes)
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(single.read_bytes()[: len(single.read_bytes()) // 2])
    with pytest.raises(InputFormatError, match="cut.nii.gz.*truncated"):
        load_volume(cut)


# --------------------------------------------------------------------------
# NRRD / MetaImage via SimpleITK
# --------------------------------------------------------------------------
def _oblique_direction():
    a = math.radians(20)
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    return rot @ np.diag([1.0, 1.0, -1.0])  # plus a flipped slice axis


@pytest.mark.parametrize("name", ["vol.nrrd", "vol.mha", "vol.nhdr", "vol.mhd"])
def test_itk_roundtrip_with_direction(tmp_path, name):
    sitk = _sitk()
    zyx = np.arange(6 * 5 * 4, dtype=np.int16).reshape(6, 5, 4)  # SimpleITK arrays are [k, j, i]
    image = sitk.GetImageFromArray(zyx)
    spacing, origin, direction = (0.5, 0.75, 2.0), (-12.0, 40.0, 7.5), _oblique_direction()
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    image.SetDirection(direction.ravel().tolist())
    sitk.WriteImage(image, str(tmp_path / name))
    vol = load_volume(tmp_path / name)
    expected = np.eye(4)
    expected[:3, :3] = direction * np.array(spacing)
    expected[:3, 3] = origin
    np.testing.assert_allclose(vol.affine, expected, atol=1e-9)
    assert vol.shape == (4, 5, 6) and vol.data.dtype == np.int16
    assert vol.data[3, 1, 2] == zyx[2, 1, 3]
    # Index -> world agrees with ITK's own TransformIndexToPhysicalPoint.
    np.testing.assert_allclose(vol.index_to_world([[3, 1, 2]])[0], image.TransformIndexToPhysicalPoint((3, 1, 2)))
    assert vol.meta["source"] == ("metaimage" if name.endswith(("mha", "mhd")) else "nrrd")


def test_itk_view_outlives_reader(tmp_path):
    sitk = _sitk()
    import gc

    arr = np.random.default_rng(0).integers(-1000, 2000, (30, 31, 32)).astype(np.int16)
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(tmp_path / "a.nrrd"))
    vol = load_volume(tmp_path / "a.nrrd")
    gc.collect()
    _ = [np.ones(30 * 31 * 32, np.int16) * 7 for _ in range(5)]  # reuse freed memory if any
    np.testing.assert_array_equal(vol.data, arr.T)
    assert not vol.data.flags.writeable  # a view of ITK's buffer, not a copy


def test_itk_vector_image_frames(tmp_path):
    sitk = _sitk()
    arr = np.zeros((4, 5, 6, 2), np.uint8)
    arr[..., 1] = 1
    image = sitk.GetImageFromArray(arr, isVector=True)
    sitk.WriteImage(image, str(tmp_path / "v.nrrd"))
    with pytest.raises(UsageError, match="2 frames"):
        load_volume(tmp_path / "v.nrrd")
    frames = load_volume(tmp_path / "v.nrrd", frame="all")
    assert [int(f.data.sum()) for f in frames] == [0, 4 * 5 * 6]
    assert frames[1].shape == (6, 5, 4)


def test_itk_slicer_segment_metadata(tmp_path):
    sitk = _sitk()
    arr = np.zeros((4, 5, 6), np.uint8)
    arr[1:3, 1:3, 1:3] = 1
    arr[3, 3, 3] = 2
    image = sitk.GetImageFromArray(arr)
    for key, value in {
        "Segment0_Name": "liver", "Segment0_LabelValue": "1", "Segment0_Color": "0.5 0.25 1.0",
        "Segment1_Name": "tumour", "Segment1_LabelValue": "2", "Segment1_Layer": "0",
    }.items():  # fmt: skip
        image.SetMetaData(key, value)
    sitk.WriteImage(image, str(tmp_path / "s.seg.nrrd"))
    vol = load_volume(tmp_path / "s.seg.nrrd")
    assert vol.kind == "labels"
    assert vol.label_names == {1: "liver", 2: "tumour"}
    assert vol.label_colors == {1: (128, 64, 255)}


def test_itk_broken_and_missing(tmp_path):
    bad = tmp_path / "bad.nrrd"
    bad.write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 10 10 10\nencoding: raw\n\n" + b"\0" * 100)
    with pytest.raises(InputFormatError, match="bad.nrrd"):
        load_volume(bad)
    mhd = tmp_path / "lonely.mhd"
    mhd.write_text("ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\nElementType = MET_SHORT\nElementDataFile = gone.raw\n")
    with pytest.raises(InputFormatError, match="lonely.mhd"):
        load_volume(mhd)
    with pytest.raises(InputNotFoundError, match="does not exist"):
        load_volume(tmp_path / "absent.nrrd")


# --------------------------------------------------------------------------
# .npy
# --------------------------------------------------------------------------
def test_npy_spacing_origin(tmp_path):
    arr = np.zeros((5, 6, 7), np.float32)
    arr[2, 3, 4] = 0.75
    np.save(tmp_path / "a.npy", arr)
    vol = load_volume(tmp_path / "a.npy", spacing=(0.5, 1.0, 2.5), origin=(-10, 20, 5))
    np.testing.assert_allclose(vol.index_to_world([[2, 3, 4]])[0], [-9.0, 23.0, 15.0])
    assert vol.kind == "probability" and vol.meta["source"] == "npy"
    assert isinstance(vol.data, np.memmap) or isinstance(vol.data.base, np.memmap)
    with pytest.raises(UsageError, match="--spacing"):
        load_volume(tmp_path / "a.npy")
    with pytest.raises(UsageError, match="positive"):
        load_volume(tmp_path / "a.npy", spacing=(1, 0, 1))
    with pytest.raises(UsageError):
        load_volume(tmp_path / "a.npy", spacing=(1, 1))


def test_npy_bad_arrays(tmp_path):
    np.save(tmp_path / "two.npy", np.zeros((3, 3)))
    with pytest.raises(InputFormatError, match="2-D array"):
        load_volume(tmp_path / "two.npy", spacing=(1, 1, 1))
    np.save(tmp_path / "obj.npy", np.array([[[None]]], dtype=object), allow_pickle=True)
    with pytest.raises(InputFormatError, match="obj.npy"):
        load_volume(tmp_path / "obj.npy", spacing=(1, 1, 1))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "two.npy").read_bytes()[:100])
    with pytest.raises(InputFormatError):
        load_volume(tmp_path / "cut.npy", spacing=(1, 1, 1))


def test_npy_4d_frames(tmp_path):
    np.save(tmp_path / "f.npy", np.arange(2 * 2 * 2 * 3, dtype=np.int16).reshape(2, 2, 2, 3))
    frames = load_volume(tmp_path / "f.npy", spacing=(1, 1, 1), frame="all")
    assert len(frames) == 3 and frames[2].data[0, 0, 0] == 2


# --------------------------------------------------------------------------
# kind inference
# --------------------------------------------------------------------------
def _blocks_label_map(dtype):
    a = np.zeros((40, 40, 20), dtype)
    a[5:20, 5:20, 2:10] = 1
    a[20:35, 10:30, 5:15] = 7
    a[2:8, 30:38, 12:18] = 300 if np.dtype(dtype).itemsize > 1 else 30
    return a


def test_infer_kind_cases():
    rng = np.random.default_rng(0)
    assert infer_kind(np.zeros((3, 3, 3), bool)) == "mask"
    assert infer_kind((rng.random((10, 10, 10)) > 0.5).astype(np.uint8)) == "mask"
    assert infer_kind((rng.random((10, 10, 10)) > 0.5).astype(np.float32)) == "mask"
    assert infer_kind(_blocks_label_map(np.uint8)) == "labels"
    assert infer_kind(_blocks_label_map(np.int16)) == "labels"
    assert infer_kind(_blocks_label_map(np.float32)) == "labels"  # label map saved as float
    assert infer_kind(rng.random((10, 10, 10)).astype(np.float32)) == "probability"
    ct = rng.normal(40, 300, (20, 20, 20)).astype(np.int16)
    assert infer_kind(ct) == "intensity"
    # A CT stored unsigned (intercept not applied): large max, many values.
    assert infer_kind((ct.astype(np.int32) + 1024).clip(0).astype(np.uint16)) == "intensity"
    # 8-bit MR: < 512 grey levels but noisy, not piecewise constant.
    assert infer_kind(rng.integers(0, 256, (20, 20, 20)).astype(np.uint8)) == "intensity"
    assert infer_kind(np.full((3, 3, 3), 70000, np.int32)) == "intensity"
    many = np.arange(40 * 40 * 20, dtype=np.int32).reshape(40, 40, 20) // 2  # 16000 values, blocky
    assert infer_kind(many) == "intensity"
    assert infer_kind(rng.normal(0, 1, (8, 8, 8)).astype(np.float64)) == "intensity"


def test_infer_kind_is_blockwise(monkeypatch):
    import mcube.io.common as common

    monkeypatch.setattr(common, "_BLOCK", 1000)  # many blocks on a small array
    assert infer_kind(_blocks_label_map(np.uint16)) == "labels"
    assert infer_kind(np.asfortranarray(_blocks_label_map(np.uint8))) == "labels"


# --------------------------------------------------------------------------
# dispatcher
# --------------------------------------------------------------------------
def test_dispatch_errors(tmp_path):
    with pytest.raises(InputNotFoundError, match="does not exist"):
        load_volume(tmp_path / "nope.nii.gz")
    odd = tmp_path / "scan.xyz"
    odd.write_bytes(b"\x00\x01\x02 nothing recognisable here")
    with pytest.raises(InputFormatError, match=r"supported: .nii, .nii.gz, .nrrd"):
        load_volume(odd)
    nii = _save_nifti(tmp_path / "a.nii", np.zeros((2, 2, 2), np.int16), np.eye(4))
    with pytest.raises(UsageError, match="only apply to .npy"):
        load_volume(nii, spacing=(1, 1, 1))
    with pytest.raises(UsageError, match="unknown kind"):
        load_volume(nii, kind="bone")


def test_dispatch_sniffs_extensionless_and_overrides_kind(tmp_path):
    nii = _save_nifti(tmp_path / "a.nii.gz", np.zeros((2, 2, 2), np.float32), np.eye(4))
    bare = tmp_path / "scan_without_suffix"
    bare.write_bytes(nii.read_bytes())
    vol = load_volume(bare, kind="distance")
    assert vol.kind == "distance" and vol.meta["source"] == "nifti"
    sitk = _sitk()
    image = sitk.GetImageFromArray(np.arange(24, dtype=np.int16).reshape(2, 3, 4))
    image.SetSpacing((0.5, 0.6, 0.7))
    sitk.WriteImage(image, str(tmp_path / "n.nrrd"))
    (tmp_path / "nrrd_without_suffix").write_bytes((tmp_path / "n.nrrd").read_bytes())
    vol = load_volume(tmp_path / "nrrd_without_suffix")
    assert vol.shape == (4, 3, 2) and vol.data[3, 2, 1] == 23
    np.testing.assert_allclose(vol.spacing, [0.5, 0.6, 0.7])


def test_dispatch_dicom_routes(tmp_path, monkeypatch):
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import FileDataset, FileMetaDataset

    calls = []
    fake = lambda kind: (lambda *a, **k: calls.append((kind, a, k)) or Volume(np.zeros((2, 2, 2)), np.eye(4)))  # noqa: E731
    for mod, func in (("dicom", "load_dicom"), ("dicomseg", "load_seg"), ("rtstruct", "load_rtstruct")):
        m = types.ModuleType(f"mcube.io.{mod}")
        setattr(m, func, fake(mod))
        monkeypatch.setitem(sys.modules, f"mcube.io.{mod}", m)

    def dcm(path, modality):
        meta = FileMetaDataset()
        meta.TransferSyntaxUID = pydicom.uid.ExplicitVRLittleEndian
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        meta.MediaStorageSOPInstanceUID = pydicom.uid.generate_uid()
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.Modality = modality
        ds.save_as(path, enforce_file_format=True)
        return path

    folder = tmp_path / "series"
    folder.mkdir()
    vol = load_volume(folder, series_uid="1.2.3")
    assert calls[-1][0] == "dicom" and calls[-1][2] == {"series_uid": "1.2.3"}
    assert vol.meta["source"] == "dicom" and vol.meta["warnings"] == []
    load_volume(dcm(tmp_path / "seg.dcm", "SEG"))
    assert calls[-1][0] == "dicomseg"
    ref = Volume(np.zeros((2, 2, 2)), np.eye(4))
    load_volume(dcm(tmp_path / "1.2.826.0.1.3680043.8.498.1", "RTSTRUCT"), reference=ref)  # UID-named
    assert calls[-1][0] == "rtstruct" and calls[-1][1][1] is ref
    load_volume(dcm(tmp_path / "IM0001", "CT"))
    assert calls[-1][0] == "dicom"
    with pytest.raises(UsageError, match="--series"):
        load_volume(_save_nifti(tmp_path / "a.nii", np.zeros((2, 2, 2), np.int16), np.eye(4)), series_uid="1.2")


# --------------------------------------------------------------------------
# real data (skipped when ../shared/data is absent)
# --------------------------------------------------------------------------
@needs_data
def test_real_totalsegmentator_ct_sm_agrees_with_simpleitk():
    path = DATA / "totalsegmentator" / "example_ct_sm.nii.gz"
    vol = load_volume(path)
    assert vol.shape == (122, 101, 30) and vol.data.dtype == np.int16
    np.testing.assert_allclose(vol.spacing, [3, 3, 3], atol=1e-4)
    assert vol.kind == "intensity" and vol.data.min() < -500 and vol.data.max() > 500
    nib = _nib()
    img = nib.load(str(path))
    np.testing.assert_allclose(vol.affine, RAS_TO_LPS @ img.affine, atol=1e-6)
    np.testing.assert_allclose(vol.affine, _itk_affine(_sitk().ReadImage(str(path))), atol=1e-3)


@needs_data
def test_real_totalsegmentator_seg_volumes_match_published_statistics():
    vol = load_volume(DATA / "totalsegmentator" / "example_seg_fast.nii.gz")
    stats = json.loads((DATA / "totalsegmentator" / "example_seg_fast" / "statistics.json").read_text())
    assert vol.kind == "labels" and vol.data.dtype == np.uint8
    counts = np.bincount(vol.data.ravel(), minlength=256)
    for label, organ in ((1, "spleen"), (5, "liver"), (2, "kidney_right"), (3, "kidney_left")):
        assert counts[label] * vol.voxel_volume_mm3 == pytest.approx(stats[organ]["volume"], rel=1e-6)


@needs_data
def test_real_headsq_nrrd():
    vol = load_volume(DATA / "headsq" / "headsq_quarter_64x64x93.nrrd")
    assert vol.shape == (64, 64, 93) and vol.data.dtype == np.int16
    np.testing.assert_allclose(vol.spacing, [3.2, 3.2, 1.5], atol=1e-6)
    assert (int(vol.data.min()), int(vol.data.max())) == (0, 3926)
    assert vol.kind == "intensity"


@needs_data
@pytest.mark.parametrize(
    "name,kind",
    [("brain1_label.nrrd", "mask"), ("breast1_label.nrrd", "mask"), ("prostate_phantom_subvolume-label.nrrd", "labels"),
     ("breast1_image.nrrd", "intensity"), ("brain1_image.nrrd", "intensity")],
)  # fmt: skip
def test_real_pyradiomics_nrrd_geometry_matches_header(name, kind):
    nrrd = pytest.importorskip("nrrd")
    path = DATA / "pyradiomics" / name
    vol = load_volume(path)
    header = nrrd.read_header(str(path))
    assert header["space"] == "left-posterior-superior"
    expected = np.eye(4)
    expected[:3, :3] = np.asarray(header["space directions"], float).T  # rows of the header = axes
    expected[:3, 3] = header["space origin"]
    np.testing.assert_allclose(vol.affine, expected, atol=1e-6)
    assert vol.shape == tuple(int(n) for n in header["sizes"])
    assert vol.kind == kind


@needs_data
def test_real_ibsi_mask_voxel_volume_is_published_value():
    vol = load_volume(DATA / "ibsi-digital-phantom" / "nifti" / "mask" / "mask.nii.gz")
    assert vol.shape == (5, 4, 4) and vol.kind == "mask"
    np.testing.assert_allclose(vol.spacing, [2, 2, 2])
    # IBSI published voxel-count volume: 592 +- 4 mm^3.
    assert float(vol.data.sum()) * vol.voxel_volume_mm3 == pytest.approx(592, abs=4)
    image = load_volume(DATA / "ibsi-digital-phantom" / "nifti" / "image" / "phantom.nii.gz")
    np.testing.assert_allclose(image.affine, vol.affine)
