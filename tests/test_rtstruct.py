"""RTSTRUCT rasterisation: even-odd filling, oblique grids, reference matching, errors."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from mcube.errors import EmptyResultError, GeometryError, InputFormatError, UsageError
from mcube.io.load import load_reference  # noqa: E402
from mcube.io.rtstruct import (
    _fill_even_odd,
    load_rtstruct,
    load_rtstruct_rois,
    rtstruct_label_table,
    rtstruct_rois,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
requires_shared = pytest.mark.skipif(not SHARED.exists(), reason="shared data absent")
PHI = "QWXZ"


# ------------------------------------------------------------------ writers
def write_rtstruct(path, rois, *, frame_of_reference_uid, series_uid=None, phi=PHI):
    """rois: list of dict(number, name, color, contours=[(xyz (N,3), type, sop_uid or None)])."""
    ds = Dataset()
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.481.3"
    ds.SOPInstanceUID = generate_uid()
    ds.Modality = "RTSTRUCT"
    ds.PatientName = f"{phi}^PATIENT"
    ds.PatientID = f"{phi}ID"
    ds.PatientBirthDate = "19230417"
    ds.StructureSetLabel = f"{phi} plan"
    ds.OperatorsName = f"{phi}^OP"
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    fr = Dataset()
    fr.FrameOfReferenceUID = frame_of_reference_uid
    if series_uid:
        se = Dataset()
        se.SeriesInstanceUID = series_uid
        st = Dataset()
        st.RTReferencedSeriesSequence = DicomSequence([se])
        fr.RTReferencedStudySequence = DicomSequence([st])
    ds.ReferencedFrameOfReferenceSequence = DicomSequence([fr])
    ssroi, roic, obs = [], [], []
    for roi in rois:
        s = Dataset()
        s.ROINumber = roi["number"]
        s.ROIName = roi["name"]
        s.ReferencedFrameOfReferenceUID = frame_of_reference_uid
        ssroi.append(s)
        c = Dataset()
        c.ReferencedROINumber = roi["number"]
        if roi.get("color") is not None:
            c.ROIDisplayColor = list(roi["color"])
        items = []
        for pts, ctype, sop in roi.get("contours", []):
            it = Dataset()
            it.ContourGeometricType = ctype
            pts = np.asarray(pts, float).reshape(-1, 3)
            it.NumberOfContourPoints = len(pts)
            it.ContourData = [f"{v:.6f}" for v in pts.ravel()]
            if sop:
                ref = Dataset()
                ref.ReferencedSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
                ref.ReferencedSOPInstanceUID = sop
                it.ContourImageSequence = DicomSequence([ref])
            items.append(it)
        if items:
            c.ContourSequence = DicomSequence(items)
        roic.append(c)
        o = Dataset()
        o.ReferencedROINumber = roi["number"]
        o.RTROIInterpretedType = roi.get("type", "ORGAN")
        obs.append(o)
    ds.StructureSetROISequence = DicomSequence(ssroi)
    ds.ROIContourSequence = DicomSequence(roic)
    ds.RTROIObservationsSequence = DicomSequence(obs)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta = meta
    ds.save_as(path, enforce_file_format=True)
    return path


def polygon(center, radius, n=24, phase=0.1):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=1)


def to_world(ij, k, affine):
    ijk = np.column_stack([ij, np.full(len(ij), float(k))])
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def expected_fill(polys_ij, shape_ij):
    """Even-odd inside test of every pixel centre with matplotlib (independent of mcube)."""
    from matplotlib.path import Path as MplPath

    ii, jj = np.meshgrid(np.arange(shape_ij[0]), np.arange(shape_ij[1]), indexing="ij")
    centres = np.column_stack([ii.ravel(), jj.ravel()]).astype(float)
    inside = np.zeros(centres.shape[0], dtype=bool)
    for p in polys_ij:
        inside ^= MplPath(p).contains_points(centres)
    return inside.reshape(shape_ij)


# ------------------------------------------------------------------ the filler
def test_even_odd_fill_exact_counts():
    sq = lambda x0, y0, x1, y1: np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    full = lambda polys: _fill_even_odd(polys, 0, 12, 0, 12)
    assert full([sq(1.5, 1.5, 5.5, 4.5)]).sum() == 4 * 3
    # Edges through pixel centres: half-open in both axes, so the count equals the area.
    assert full([sq(2, 2, 6, 5)]).sum() == 12
    assert np.array_equal(np.argwhere(full([sq(2, 2, 6, 5)])).min(0), [3, 2])
    # Nested contour = hole; reversed winding changes nothing.
    hole = full([sq(0.5, 0.5, 9.5, 9.5), sq(3.5, 3.5, 6.5, 6.5)[::-1]])
    assert hole.sum() == 81 - 9 and not hole[4, 4] and hole[1, 1]
    # Two contours sharing an edge: the union, the shared column counted once.
    assert full([sq(1, 1, 4, 4), sq(4, 1, 7, 4)]).sum() == 18
    # Crop window: pixels outside the window are not returned, inside ones unchanged.
    crop = _fill_even_odd([sq(0.5, 0.5, 9.5, 9.5)], 3, 4, 2, 5)
    assert crop.shape == (4, 5) and crop.all()
    assert not _fill_even_odd([sq(1, 1, 1, 5)], 0, 8, 0, 8).any()  # zero-area sliver


def test_even_odd_fill_matches_matplotlib_on_star():
    a = np.linspace(0, 2 * np.pi, 11, endpoint=False) + 0.05
    r = np.where(np.arange(11) % 2 == 0, 20.3, 8.7)
    star = np.stack([25.1 + r * np.cos(a), 24.6 + r * np.sin(a)], 1)
    # A pentagram (self-intersecting): even-odd leaves its centre empty.
    penta = np.stack([25.2 + 18.1 * np.cos(4 * np.pi * np.arange(5) / 5 + 0.3),
                      24.7 + 18.1 * np.sin(4 * np.pi * np.arange(5) / 5 + 0.3)], 1)
    for polys in ([star], [penta], [star, polygon((25.2, 24.9), 4.3)]):
        ours = _fill_even_odd(polys, 0, 50, 0, 50)
        assert np.array_equal(ours, expected_fill(polys, (50, 50)))
    assert not _fill_even_odd([penta], 0, 50, 0, 50)[25, 25]


# ------------------------------------------------------------------ synthetic CT + RTSTRUCT
@pytest.fixture(scope="module")
def ct(tmp_path_factory):
    from dicom_factory import write_series
    from phantoms import make_affine, rotation

    folder = tmp_path_factory.mktemp("ct")
    affine = make_affine((0.8, 0.9, 2.0), origin=(-30.0, 12.0, 40.0), rot=rotation(20, -10, 35))
    for_uid = generate_uid()
    files = write_series(folder, np.zeros((40, 36, 8), np.int16), affine, frame_of_reference_uid=for_uid,
                         phi_marker=PHI)
    heads = [pydicom.dcmread(f, stop_before_pixels=True) for f in files]
    return {"folder": folder, "affine": affine, "for": for_uid, "sops": [str(h.SOPInstanceUID) for h in heads],
            "series": str(heads[0].SeriesInstanceUID), "shape": (40, 36, 8)}


def organ_rois(ct):
    a = ct["affine"]
    outer, inner = polygon((20.2, 18.1), 12.3), polygon((19.6, 17.7), 5.1)
    contours = []
    for k in range(2, 6):
        contours.append((to_world(outer, k, a), "CLOSED_PLANAR", ct["sops"][k]))
        contours.append((to_world(inner[::-1], k, a), "CLOSED_PLANAR", ct["sops"][k]))
    contours.append((to_world(outer[:2], 3, a), "CLOSED_PLANAR", None))           # 2 points: skipped
    contours.append((to_world(outer, 4, a), "OPEN_PLANAR", None))                # not closed: skipped
    contours.append((to_world(polygon((10, 10), 3), 3.5, a), "CLOSED_PLANAR", None))  # between slices
    sq1 = np.array([[2.5, 2.5], [6.5, 2.5], [6.5, 5.5], [2.5, 5.5]])
    island = [(to_world(sq1, 7, a), "CLOSED_PLANAR", ct["sops"][7]),
              (to_world(sq1 + [30, 26], 7, a), "CLOSED_PLANAR", None)]
    return [
        {"number": 3, "name": "ring", "color": (10, 200, 30), "contours": contours},
        {"number": 8, "name": "islands", "color": None, "contours": island},
        {"number": 12, "name": "no contours", "color": (1, 2, 3), "contours": []},
    ], (outer, inner, sq1)


def test_oblique_rasterisation_is_exact_and_in_world_space(tmp_path, ct):
    rois, (outer, inner, sq1) = organ_rois(ct)
    rt = write_rtstruct(tmp_path / "rs.dcm", rois, frame_of_reference_uid=ct["for"], series_uid=ct["series"])
    parts = load_rtstruct_rois(rt, load_reference(rt, ct["folder"]))
    assert [p.meta["label"] for p in parts] == [3, 8]
    ring, islands = parts
    assert ring.kind == "mask" and ring.data.dtype == np.uint8
    assert ring.label_names == {1: "ring"} and ring.label_colors == {1: (10, 200, 30)}
    assert islands.meta["color"] is not None and islands.meta["n_contours"] == 2
    # Expected ring on the full grid, from an independent point-in-polygon test.
    expected = np.zeros(ct["shape"], bool)
    ring_slice = expected_fill([outer, inner], ct["shape"][:2])
    for k in range(2, 6):
        expected[:, :, k] = ring_slice
    full = np.zeros(ct["shape"], np.uint8)
    o = ring.meta["crop_offset"]
    full[o[0] : o[0] + ring.shape[0], o[1] : o[1] + ring.shape[1], o[2] : o[2] + ring.shape[2]] = ring.data
    assert np.array_equal(full.astype(bool), expected)
    assert ring.shape[2] == 4 and ring.meta["grid_shape"] == ct["shape"]
    # The crop's affine puts voxel centres exactly on the CT's voxel centres.
    ijk = np.argwhere(ring.data)
    back = np.linalg.inv(ct["affine"]) @ np.c_[ring.index_to_world(ijk), np.ones(len(ijk))].T
    assert np.allclose(back[:3].T, ijk + np.asarray(o), atol=1e-6)
    assert int(islands.data.sum()) == 2 * 4 * 3
    # Warnings: each skipped thing is named once; no identifiers anywhere.
    warnings = " | ".join(ring.meta["warnings"])
    assert "fewer than 3 points" in warnings and "not CLOSED_PLANAR" in warnings
    assert "not lying in a slice plane" in warnings and "'no contours' (no contours)" in warnings
    assert PHI not in repr([p.meta for p in parts])


def test_disjoint_rois_give_label_map_keyed_by_roi_number(tmp_path, ct):
    rois, _ = organ_rois(ct)
    rt = write_rtstruct(tmp_path / "rs.dcm", rois, frame_of_reference_uid=ct["for"])
    vol = load_rtstruct(rt, load_reference(rt, ct["folder"]))
    assert vol.kind == "labels" and vol.shape == ct["shape"]
    assert np.allclose(vol.affine, ct["affine"], atol=1e-6)
    assert vol.label_names == {3: "ring", 8: "islands"}
    assert vol.label_colors[3] == (10, 200, 30)
    assert (vol.data == 8).sum() == 24 and set(np.unique(vol.data)) == {0, 3, 8}
    assert PHI not in repr(vol.meta)
    table = rtstruct_label_table(rt)
    assert table.names == {3: "ring", 8: "islands", 12: "no contours"}
    info = rtstruct_rois(rt)
    assert [r["n_contours"] for r in info] == [11, 2, 0]


def test_overlapping_rois_and_selection(tmp_path, ct):
    a = ct["affine"]
    body = [(to_world(polygon((20, 18), 16.2), k, a), "CLOSED_PLANAR", None) for k in range(8)]
    organ = [(to_world(polygon((20, 18), 4.2), k, a), "CLOSED_PLANAR", None) for k in (3, 4)]
    rois = [{"number": 1, "name": "BODY", "color": (0, 255, 0), "contours": body},
            {"number": 2, "name": "Heart", "color": (255, 0, 0), "contours": organ}]
    rt = write_rtstruct(tmp_path / "ov.dcm", rois, frame_of_reference_uid=ct["for"])
    parts = load_rtstruct(rt, load_reference(rt, ct["folder"]))
    assert isinstance(parts, list) and "ROIs overlap ('BODY'&'Heart')" in parts[0].meta["warnings"][0]
    heart_area = expected_fill([polygon((20, 18), 4.2)], ct["shape"][:2]).sum()
    assert int(parts[1].data.sum()) == 2 * heart_area
    only = load_rtstruct(rt, load_reference(rt, ct["folder"]), rois=["heart"])
    assert only.kind == "labels" and only.label_names == {2: "Heart"}
    assert int((only.data == 2).sum()) == 2 * heart_area
    with pytest.raises(UsageError, match=r"ROI\(s\) Lung not in the RTSTRUCT; it has 1 \(BODY\), 2 \(Heart\)"):
        load_rtstruct(rt, load_reference(rt, ct["folder"]), rois=["Lung"])
    # A Volume reference (already loaded CT) gives the same result.
    from mcube.io.dicom import load_dicom

    again = load_rtstruct_rois(rt, load_reference(rt, load_dicom(ct["folder"])), rois=[2])
    assert np.array_equal(again[0].data, parts[1].data)


def test_reference_mismatches_are_clean_errors(tmp_path, ct):
    a = ct["affine"]
    ok = [(to_world(polygon((20, 18), 6.2), 3, a), "CLOSED_PLANAR", ct["sops"][3])]
    other_for = write_rtstruct(tmp_path / "a.dcm", [{"number": 1, "name": "x", "color": None,
                                                      "contours": [(ok[0][0], "CLOSED_PLANAR", None)]}],
                               frame_of_reference_uid=generate_uid())
    with pytest.raises(GeometryError, match="another Frame of Reference"):
        load_rtstruct(other_for, load_reference(other_for, ct["folder"]))
    missing = write_rtstruct(tmp_path / "b.dcm", [{"number": 1, "name": "x", "color": None,
                                                    "contours": ok + [(ok[0][0], "CLOSED_PLANAR", generate_uid())]}],
                             frame_of_reference_uid=ct["for"])
    with pytest.raises(InputFormatError, match=r"reference 1 image\(s\) that are not in the reference series \(1 of 2"):
        load_rtstruct(missing, load_reference(missing, ct["folder"]))
    outside = write_rtstruct(tmp_path / "c.dcm", [{"number": 1, "name": "x", "color": None,
                                                    "contours": [(to_world(polygon((20, 18), 6.2), 12, a),
                                                                  "CLOSED_PLANAR", None)]}],
                             frame_of_reference_uid=ct["for"])
    with pytest.raises(GeometryError, match="outside the reference series' slices"):
        load_rtstruct(outside, load_reference(outside, ct["folder"]))
    with pytest.raises(UsageError, match="reference"):
        load_rtstruct(missing, load_reference(missing, None))
    empty = write_rtstruct(tmp_path / "d.dcm", [{"number": 1, "name": "x", "color": None, "contours": []}],
                           frame_of_reference_uid=ct["for"])
    with pytest.raises(EmptyResultError, match="none of the selected ROIs"):
        load_rtstruct(empty, load_reference(empty, ct["folder"]))
    with pytest.raises(InputFormatError, match="not an RTSTRUCT"):
        load_rtstruct(next(Path(ct["folder"]).iterdir()), load_reference(next(Path(ct["folder"]).iterdir()), ct["folder"]))


# ------------------------------------------------------------------ real data
@requires_shared
@pytest.mark.shared
@pytest.mark.slow
def test_pancreas_rtstruct_volumes_within_one_percent():
    ref_ml = {"Bowel_sm_planCT": 423.0, "LUNG_L": 1381.5, "LUNG_R": 1393.4, "ROI": 645.1, "Stomach_duo_planCT": 273.8}
    t0 = time.perf_counter()
    parts = load_rtstruct(SHARED / "ct-pancreas" / "rtstruct.dcm", load_reference(SHARED / "ct-pancreas" / "rtstruct.dcm", SHARED / "ct-pancreas" / "series"))
    elapsed = time.perf_counter() - t0
    assert isinstance(parts, list)  # Bowel, ROI and Stomach overlap
    assert "ROIs overlap" in parts[0].meta["warnings"][0]
    got = {p.meta["name"]: p.data.sum() * p.voxel_volume_mm3 / 1000.0 for p in parts}
    assert set(got) == set(ref_ml)
    for name, ml in ref_ml.items():
        assert got[name] == pytest.approx(ml, rel=0.01), name
    assert [p.meta["n_contours"] for p in parts] == [98, 66, 58, 32, 42]
    assert all(p.voxel_volume_mm3 == pytest.approx(1.07421875**2 * 3.0) for p in parts)
    assert elapsed < 20  # ~1 s here; generous for a loaded machine


@requires_shared
@pytest.mark.shared
def test_rtutils_mock_data(tmp_path):
    mock = SHARED / "rtutils" / "mock_data"
    vol = load_rtstruct(mock / "rt.dcm", load_reference(mock / "rt.dcm", mock))  # its FoR UID is inconsistent but its image refs match
    assert vol.kind == "labels" and vol.label_names == {1: "ROI-1"}
    assert any("every image it references" in w for w in vol.meta["warnings"])
    # Independent expectation: both contours (a square with an octagonal hole) filled
    # even-odd at the pixel centres of ct_1 (origin -125 mm, 0.488281 mm pixels, z = 60).
    ct1 = pydicom.dcmread(mock / "ct_1.dcm", stop_before_pixels=True)
    origin, ps = np.asarray(ct1.ImagePositionPatient, float), np.asarray(ct1.PixelSpacing, float)
    rs = pydicom.dcmread(mock / "rt.dcm")
    polys = [(np.asarray(c.ContourData, float).reshape(-1, 3)[:, :2] - origin[:2]) / ps[::-1]
             for c in rs.ROIContourSequence[0].ContourSequence]
    expected = expected_fill(polys, (int(ct1.Columns), int(ct1.Rows)))
    k = int(np.rint(vol.world_to_index([[origin[0], origin[1], 60.0]])[0, 2]))
    assert np.array_equal(vol.data[:, :, k] == 1, expected)
    assert int(expected.sum()) == int((vol.data == 1).sum()) == 1443
    for name in ("invalid_reference_rt.dcm", "non_existent_reference_rt.dcm"):
        with pytest.raises(InputFormatError, match=r"not in the reference series \(2 of 3 found\)") as info:
            load_rtstruct(mock / name, load_reference(mock / name, mock))
        assert "\n" not in str(info.value)


@pytest.mark.slow
@requires_shared
@pytest.mark.shared
def test_dicompyler_structure_set_needs_its_ct():
    rtss = SHARED / "dicompyler" / "example_data" / "rtss.dcm"
    with pytest.raises(UsageError, match="give the image series it was drawn on"):
        load_rtstruct(rtss, load_reference(rtss, None))
    with pytest.raises(InputFormatError, match=r"97 image\(s\) that are not in the reference series"):
        load_rtstruct(rtss, load_reference(rtss, rtss.parent))  # only one CT slice ships with it
    with pytest.raises(GeometryError, match="another Frame of Reference"):
        load_rtstruct(rtss, load_reference(rtss, SHARED / "ct-pancreas" / "series"))
    rois = rtstruct_rois(rtss)
    assert len(rois) == 10 and rois[0]["name"] == "BODY" and rois[0]["n_contours"] == 141
    assert rois[1]["n_contours"] == 0 and rois[5]["name"] == "Lt Lung"


@requires_shared
@pytest.mark.shared
def test_oblique_real_slices(tmp_path):
    """A rectangle drawn on rtutils' oblique slices lands on the expected voxel centres."""
    folder = SHARED / "rtutils" / "oriented_data"
    heads = [pydicom.dcmread(f, stop_before_pixels=True) for f in sorted(folder.glob("*.dcm"))]
    iop = np.asarray(heads[0].ImageOrientationPatient, float)
    normal = np.cross(iop[:3], iop[3:])
    heads.sort(key=lambda h: float(np.dot(normal, np.asarray(h.ImagePositionPatient, float))))
    ps = np.asarray(heads[0].PixelSpacing, float)
    ipp = np.asarray([h.ImagePositionPatient for h in heads], float)
    affine = np.eye(4)
    affine[:3, 0], affine[:3, 1] = iop[:3] * ps[1], iop[3:] * ps[0]
    affine[:3, 2], affine[:3, 3] = (ipp[-1] - ipp[0]) / (len(heads) - 1), ipp[0]
    rect = np.array([[10.3, 5.2], [60.7, 5.2], [60.7, 30.6], [10.3, 30.6]])
    rt = write_rtstruct(tmp_path / "o.dcm", [{"number": 1, "name": "box", "color": (1, 2, 3),
                                              "contours": [(to_world(rect, 1, affine), "CLOSED_PLANAR",
                                                            str(heads[1].SOPInstanceUID))]}],
                        frame_of_reference_uid=generate_uid())
    vol = load_rtstruct(rt, load_reference(rt, folder))
    assert vol.shape == (int(heads[0].Columns), int(heads[0].Rows), 3)
    assert np.allclose(vol.affine, affine, atol=1e-4)
    ijk = np.argwhere(vol.data == 1)
    assert len(ijk) == 50 * 25  # centres i = 11..60, j = 6..30 on slice 1
    assert ijk[:, 0].min() == 11 and ijk[:, 0].max() == 60 and ijk[:, 1].min() == 6 and ijk[:, 1].max() == 30
    assert set(ijk[:, 2]) == {1}
