"""RTSTRUCT export (issue 8): contours on the reference slices, UIDs, IOD validity, round trips.

Round trips go through mcube's own reader (even-odd rasterisation at voxel
centres): a mask on the CT grid must come back voxel for voxel; a mesh within
2 % of the analytic volume.
"""
from __future__ import annotations

import logging
import shutil
import subprocess

import numpy as np
import pydicom
import pytest

import dicom_factory as F
import phantoms as P
from mcube.errors import EmptyResultError, OutputError, UsageError
from mcube.io.rtstruct import load_rtstruct_rois
from mcube.io.rtstruct_write import mesh_plane_contours, on_reference_grid, write_rtstruct
from mcube.model import Mesh, Volume
from mcube.stages.extract import extract_surface

MARKER = "QQX"  # PHI marker written into the synthetic CT's patient attributes
CENTER = np.array([12.0, -18.0, 36.0])
RADII = (18.0, 14.0, 20.0)


def _ct(folder, rot=None):
    """A 64x56x30 CT (0.9 x 0.9 x 2 mm) with an ellipsoid of 40 HU in air; returns (mask Volume, affine)."""
    shape = (64, 56, 30)
    a = P.centered_affine(shape, (0.9, 0.9, 2.0), (10.0, -20.0, 35.0), rot)
    field = P.ellipsoid_field(P.world_grid(shape, a), CENTER, RADII)
    F.write_series(folder, np.where(field < 0, 40, -1000).astype(np.int16), a, phi_marker=MARKER)
    return Volume((field < 0).astype(np.uint8), a, "mask", {1: "ellipsoid"}), a


def _fine_mesh(center=CENTER, radii=RADII, spacing=0.6) -> Mesh:
    shape = tuple(int(2 * r / spacing) + 8 for r in radii)
    a = P.centered_affine(shape, (spacing,) * 3, center)
    f = P.ellipsoid_field(P.world_grid(shape, a), center, radii).astype(np.float32)
    return extract_surface(Volume(f, a, kind="distance")).copy_with(name="ellipsoid mesh", color=(10, 200, 30))


@pytest.fixture(scope="module")
def ct(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ct")
    mask, a = _ct(folder)
    return folder, mask, a


def test_mask_round_trip_is_exact_and_references_the_ct(ct, tmp_path, caplog):
    folder, mask, a = ct
    out = tmp_path / "rs.dcm"
    with caplog.at_level(logging.DEBUG, logger="mcube"):
        res = write_rtstruct(mask, folder, out)
    assert res.path == out and res.rois[0]["name"] == "ellipsoid" and res.rois[0]["source"] == "mask"
    back = load_rtstruct_rois(out, folder)
    assert len(back) == 1 and back[0].meta["name"] == "ellipsoid"
    assert int(back[0].data.sum()) == int(mask.data.sum())  # voxel for voxel
    off = back[0].meta["crop_offset"]
    full = np.zeros(mask.shape, np.uint8)
    sl = tuple(slice(o, o + n) for o, n in zip(off, back[0].shape))
    full[sl] = back[0].data
    assert np.array_equal(full, mask.data)

    ds = pydicom.dcmread(out)
    cts = [pydicom.dcmread(p, stop_before_pixels=True) for p in sorted(folder.iterdir())]
    by_z = {round(float(c.ImagePositionPatient[2]), 3): c for c in cts}
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.481.3" and ds.Modality == "RTSTRUCT"
    assert ds.StudyInstanceUID == cts[0].StudyInstanceUID
    assert ds.SeriesInstanceUID not in {c.SeriesInstanceUID for c in cts}
    assert ds.SOPInstanceUID not in {c.SOPInstanceUID for c in cts}
    fr = ds.ReferencedFrameOfReferenceSequence[0]
    assert fr.FrameOfReferenceUID == cts[0].FrameOfReferenceUID == ds.FrameOfReferenceUID
    series = fr.RTReferencedStudySequence[0].RTReferencedSeriesSequence[0]
    assert series.SeriesInstanceUID == cts[0].SeriesInstanceUID
    assert {i.ReferencedSOPInstanceUID for i in series.ContourImageSequence} == {c.SOPInstanceUID for c in cts}
    roi = ds.StructureSetROISequence[0]
    assert roi.ROIName == "ellipsoid" and roi.ReferencedFrameOfReferenceUID == fr.FrameOfReferenceUID
    rc = ds.ROIContourSequence[0]
    assert rc.ReferencedROINumber == roi.ROINumber and len(rc.ROIDisplayColor) == 3
    assert ds.RTROIObservationsSequence[0].ReferencedROINumber == roi.ROINumber
    # Every contour lies in the plane of the image it references, and is closed planar.
    for c in rc.ContourSequence:
        pts = np.asarray(c.ContourData, float).reshape(-1, 3)
        assert c.ContourGeometricType == "CLOSED_PLANAR" and c.NumberOfContourPoints == len(pts)
        img = by_z[round(float(pts[0, 2]), 3)]
        assert c.ContourImageSequence[0].ReferencedSOPInstanceUID == img.SOPInstanceUID
        assert np.ptp(pts[:, 2]) < 1e-3
    # Patient module copied into the file (it belongs to that patient) but never logged.
    assert str(ds.PatientName) == f"{MARKER}^JANE" and ds.PatientID == f"{MARKER}PID"
    assert MARKER not in caplog.text and all(MARKER not in w for w in res.warnings)


def test_mesh_round_trip_within_2_percent(ct, tmp_path):
    folder, mask, a = ct
    mesh = _fine_mesh()
    res = write_rtstruct([mesh], folder, tmp_path / "rs.dcm")
    assert res.rois[0]["source"] == "mesh" and res.warnings == []
    back = load_rtstruct_rois(tmp_path / "rs.dcm", folder)
    vol_mm3 = back[0].data.sum() * mask.voxel_volume_mm3
    truth = P.ellipsoid_volume(RADII)
    assert vol_mm3 == pytest.approx(truth, rel=0.02)
    assert vol_mm3 == pytest.approx(mask.data.sum() * mask.voxel_volume_mm3, rel=0.02)
    assert back[0].meta["color"] == (10, 200, 30)
    # One contour per slice plane strictly inside the ellipsoid (z 16..56 mm; planes at 6 + 2k mm:
    # 18..54, the tangent planes at 16 and 56 give none).
    assert res.rois[0]["n_contours"] == res.rois[0]["n_slices"] == 19


def test_mesh_contours_holes_orientation_and_planes():
    """A torus lying in the slice planes: two loops per cut, outer CCW, hole CW, all in-plane."""
    import trimesh

    t = trimesh.creation.torus(major_radius=20.0, minor_radius=6.0, major_sections=96, minor_sections=48)
    mesh = Mesh(np.asarray(t.vertices), np.asarray(t.faces))
    assert mesh.vertices.dtype == np.float64 and np.isclose(trimesh.Trimesh(mesh.vertices, mesh.faces).volume,
                                                            t.volume)
    heights = np.arange(-7.0, 7.5, 1.0)  # includes planes beyond the torus (|z| > 6) and z = 0 through vertices
    loops, n_open = mesh_plane_contours(mesh.vertices, mesh.faces, np.array([0.0, 0.0, 1.0]), heights)
    assert n_open == 0
    for k, h in enumerate(heights):
        got = loops.get(k, [])
        if abs(h) >= 6.0:
            assert got == []
            continue
        assert len(got) == 2, (h, len(got))
        areas = []
        for poly in got:
            assert np.allclose(poly[:, 2], h, atol=1e-9)
            x, y = poly[:, 0], poly[:, 1]
            areas.append(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
        outer, hole = max(areas), min(areas)
        assert outer > 0 > hole  # counter-clockwise outside, clockwise hole (outward faces)
        # Radii of the cut circles, r = 20 +/- sqrt(36 - h^2), within the mesh's faceting.
        w = np.sqrt(36 - h * h)
        assert np.sqrt(outer / np.pi) == pytest.approx(20 + w, rel=0.01)
        assert np.sqrt(-hole / np.pi) == pytest.approx(20 - w, rel=0.02)


def test_torus_mesh_round_trip_with_holes(ct, tmp_path):
    import trimesh

    folder, mask, a = ct
    t = trimesh.creation.torus(major_radius=15.0, minor_radius=6.0, major_sections=96, minor_sections=48)
    mesh = Mesh(np.asarray(t.vertices) + CENTER, np.asarray(t.faces), name="torus")
    res = write_rtstruct(mesh, folder, tmp_path / "torus.dcm")
    ds = pydicom.dcmread(tmp_path / "torus.dcm")
    n = len(ds.ROIContourSequence[0].ContourSequence)
    assert n == 2 * res.rois[0]["n_slices"]  # outer + hole on every slice
    back = load_rtstruct_rois(tmp_path / "torus.dcm", folder)
    vol = back[0].data.sum() * mask.voxel_volume_mm3
    # Even-odd fill keeps the hole empty. A contour stack samples the cross-section every 2 mm,
    # so compare with the analytic annulus areas on those planes (z - 36 = -4..4; +/-6 are tangent):
    # 4 pi R sqrt(r^2 - z^2) x 2 mm. That sampling is 7 % below the torus volume itself.
    z = np.arange(-4.0, 5.0, 2.0)
    sampled = np.sum(4 * np.pi * 15.0 * np.sqrt(36.0 - z**2)) * 2.0
    assert vol == pytest.approx(sampled, rel=0.02)
    mid = back[0].data[:, :, back[0].shape[2] // 2].sum() * 0.81
    assert mid == pytest.approx(np.pi * ((15 + 6) ** 2 - (15 - 6) ** 2), rel=0.02)


def test_oblique_ct_and_label_map(tmp_path):
    """Oblique slices: the mesh is cut on the tilted planes; a label map gives one ROI per label."""
    rot = P.rotation(12, -8, 25)
    mask, a = _ct(tmp_path / "ct", rot)
    labels = mask.data.astype(np.uint8).copy()
    xyz = P.world_grid(mask.shape, a)
    labels[P.sphere_sdf(xyz, (-10, -20, 35), 6) < 0] = 3
    lab_vol = Volume(labels, a, "labels", {1: "body", 3: "ball"}, {3: (255, 0, 255)})
    res = write_rtstruct([lab_vol, _fine_mesh()], tmp_path / "ct", tmp_path / "rs.dcm")
    assert [r["name"] for r in res.rois] == ["body", "ball", "ellipsoid mesh"]
    back = {v.meta["name"]: v for v in load_rtstruct_rois(tmp_path / "rs.dcm", tmp_path / "ct")}
    assert back["body"].data.sum() == (labels == 1).sum() and back["ball"].data.sum() == (labels == 3).sum()
    assert back["ball"].meta["color"] == (255, 0, 255)
    vol = back["ellipsoid mesh"].data.sum() * mask.voxel_volume_mm3
    assert vol == pytest.approx(P.ellipsoid_volume(RADII), rel=0.02)


def test_mask_grid_variants(ct, tmp_path):
    folder, mask, a = ct
    # The same mask with the slice axis reversed (as some NIfTI writers store it): still exact.
    flip = a.copy()
    flip[:3, 2] = -a[:3, 2]
    flip[:3, 3] = a[:3, 3] + (mask.shape[2] - 1) * a[:3, 2]
    flipped = Volume(mask.data[:, :, ::-1].copy(), flip, "mask", {1: "flipped"})
    arr, off = on_reference_grid(flipped.data, flipped, Volume(mask.data, a))
    assert np.array_equal(arr, mask.data) and off.tolist() == [0, 0, 0]
    # A mask on a coarser grid is meshed first, with a warning.
    coarse_a = P.centered_affine((30, 26, 20), (2.0, 2.0, 3.0), CENTER)
    coarse = Volume((P.ellipsoid_field(P.world_grid((30, 26, 20), coarse_a), CENTER, RADII) < 0).astype(np.uint8),
                    coarse_a, "mask", {1: "coarse"})
    res = write_rtstruct([flipped, coarse], folder, tmp_path / "rs.dcm")
    assert any("not on the reference grid" in w for w in res.warnings)
    back = {v.meta["name"]: v for v in load_rtstruct_rois(tmp_path / "rs.dcm", folder)}
    assert back["flipped"].data.sum() == mask.data.sum()
    assert back["coarse"].data.sum() * mask.voxel_volume_mm3 == pytest.approx(P.ellipsoid_volume(RADII), rel=0.05)


def test_errors(ct, tmp_path):
    folder, mask, a = ct
    with pytest.raises(EmptyResultError, match="crosses"):
        write_rtstruct(_fine_mesh(center=CENTER + [0, 0, 500]), folder, tmp_path / "far.dcm")
    assert not (tmp_path / "far.dcm").exists()
    with pytest.raises(UsageError, match="intensity"):
        write_rtstruct(Volume(mask.data.astype(np.float32), a), folder, tmp_path / "x.dcm")
    (tmp_path / "exists.dcm").write_bytes(b"x")
    with pytest.raises(OutputError):
        write_rtstruct(mask, folder, tmp_path / "exists.dcm", overwrite=False)
    with pytest.raises(UsageError, match="16 characters"):
        write_rtstruct(mask, folder, tmp_path / "y.dcm", structure_set_label="a" * 17)


@pytest.mark.skipif(shutil.which("dciodvfy") is None, reason="dicom3tools' dciodvfy not installed")
def test_dciodvfy_accepts_the_iod(ct, tmp_path):
    folder, mask, a = ct
    write_rtstruct([mask, _fine_mesh()], folder, tmp_path / "rs.dcm")
    res = subprocess.run(["dciodvfy", str(tmp_path / "rs.dcm")], capture_output=True, text=True, timeout=60)
    out = res.stdout + res.stderr
    assert "RTStructureSet" in out
    errors = [line for line in out.splitlines() if line.startswith("Error")]
    assert errors == [], errors


def test_cli_contours(ct, tmp_path, capsys):
    import nibabel as nib

    from mcube.cli import main
    from mcube.io.mesh_write import write_mesh

    folder, mask, a = ct
    write_mesh(_fine_mesh(), tmp_path / "ell.stl")
    nib.save(nib.Nifti1Image(mask.data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ a), tmp_path / "seg.nii.gz")

    def run(*args):
        with pytest.raises(SystemExit) as e:
            main(list(map(str, args)))
        return e.value.code

    out = tmp_path / "rs.dcm"
    assert run("contours", tmp_path / "ell.stl", tmp_path / "seg.nii.gz", "--reference", folder, "-o", out,
               "--name", "Ellipsoid", "--name", "Mask") == 0
    assert "2 ROI(s)" in capsys.readouterr().out
    back = {v.meta["name"]: v for v in load_rtstruct_rois(out, folder)}
    assert set(back) == {"Ellipsoid", "Mask"}
    assert back["Mask"].data.sum() == mask.data.sum()
    # A label map: --labels picks which labels become ROIs (unnamed ones are called label_<id>).
    labels = mask.data.copy()
    labels[P.sphere_sdf(P.world_grid(mask.shape, a), (-10, -20, 35), 6) < 0] = 3
    nib.save(nib.Nifti1Image(labels, np.diag([-1.0, -1.0, 1.0, 1.0]) @ a), tmp_path / "labels.nii.gz")
    assert run("contours", tmp_path / "labels.nii.gz", "--labels", "3", "--reference", folder,
               "-o", tmp_path / "l.dcm") == 0
    back = load_rtstruct_rois(tmp_path / "l.dcm", folder)
    assert [v.meta["name"] for v in back] == ["label_3"] and back[0].data.sum() == (labels == 3).sum()
    assert run("contours", tmp_path / "ell.stl", "--reference", folder, "-o", out) == 7  # exists
    assert run("contours", tmp_path / "nope.stl", "--reference", folder, "-o", tmp_path / "n.dcm") == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and MARKER not in err


@pytest.mark.shared
@pytest.mark.slow
def test_ct_pancreas_round_trip(shared, tmp_path):
    """The real structure set, rasterised and written again: same voxels for every ROI."""
    from mcube.io.dicom import load_dicom

    base = shared("ct-pancreas")
    ref = load_dicom(base / "series")
    rois = load_rtstruct_rois(base / "rtstruct.dcm", ref, rois=["Stomach_duo_planCT", "ROI"])
    res = write_rtstruct(rois, base / "series", tmp_path / "rs.dcm")
    assert [r["name"] for r in res.rois] == ["Stomach_duo_planCT", "ROI"]
    back = load_rtstruct_rois(tmp_path / "rs.dcm", ref)
    for src, got in zip(rois, back):
        assert got.meta["name"] == src.meta["name"]
        assert got.meta["crop_offset"] == src.meta["crop_offset"]
        assert np.array_equal(got.data, src.data)
    ml = {v.meta["name"]: v.data.sum() * v.voxel_volume_mm3 / 1000 for v in back}
    # The README's rasterised reference volumes.
    assert ml["Stomach_duo_planCT"] == pytest.approx(273.8, abs=0.5)
    assert ml["ROI"] == pytest.approx(645.1, abs=0.5)
