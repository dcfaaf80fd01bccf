"""RTSTRUCT export (issue 8): contours on the reference slices, UIDs, IOD validity, round trips.

Round trips go through mcube's own reader (even-odd rasterisation at voxel
centres): a mask on the CT grid must come back voxel for voxel; a mesh within
2 % of the analytic volume. Hole conventions (issue 18): keyholes and separate
holes, read by mcube, plastimatch (skipped when not installed) and a small
even-odd reader written here.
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
from mcube.io.load import load_reference
from mcube.io.rtstruct import load_rtstruct_rois as _load_rois
from mcube.contours import on_reference_grid, write_rtstruct
from mcube.mesh.sections import mesh_plane_contours
from mcube.model import Mesh, Volume
from mcube.stages.extract import extract_surface

def load_rtstruct_rois(path, reference, **kw):
    """mcube's reader, given the reference as a folder or as a loaded Volume."""
    return _load_rois(path, load_reference(path, reference), **kw)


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
    res = write_rtstruct(mesh, folder, tmp_path / "torus.dcm", holes="separate")
    ds = pydicom.dcmread(tmp_path / "torus.dcm")
    n = len(ds.ROIContourSequence[0].ContourSequence)
    assert n == 2 * res.rois[0]["n_slices"]  # outer + hole on every slice
    assert res.rois[0]["n_holes"] == res.rois[0]["n_slices"]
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
    # The default, keyholes: one contour per slice, the same voxels.
    res = write_rtstruct(mesh, folder, tmp_path / "keyhole.dcm")
    assert res.holes == "keyhole" and res.rois[0]["n_contours"] == res.rois[0]["n_slices"] == 5
    again = load_rtstruct_rois(tmp_path / "keyhole.dcm", folder)
    assert again[0].meta["crop_offset"] == back[0].meta["crop_offset"]
    assert np.array_equal(again[0].data, back[0].data)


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


# ----------------------------------------------------------------- hole conventions (issue 18)
# Readers disagree on a hole written as its own contour: even-odd (XOR) readers cut it out, union
# readers (plastimatch) fill it. Keyholes (one polygon per region, the hole joined to its outline by
# a zero-width channel) read alike everywhere. Three independent readers are compared: mcube's,
# plastimatch's (union of per-contour fills) and a small even-odd reader written here (skimage's
# point-in-polygon per contour, XOR-ed).
from mcube.io.rtstruct import _fill_even_odd  # noqa: E402
from mcube.mesh.polygons import signed_area, slice_polygons  # noqa: E402

PLASTIMATCH = shutil.which("plastimatch")
needs_plastimatch = pytest.mark.skipif(PLASTIMATCH is None, reason="plastimatch not installed")
#: The hole shapes are 2-D shapes centred on the CT, extruded between these z (LPS mm).
HOLE_Z = (CENTER[2] - 8.0, CENTER[2] + 8.0)


def _disc(xy, c, r):
    return np.hypot(xy[..., 0] - c[0], xy[..., 1] - c[1]) - r


def _shape_2d(name, xy):
    c = CENTER[:2]
    if name == "ring":  # an annulus: one region, one hole
        return np.maximum(_disc(xy, c, 18.0), -_disc(xy, c, 9.0))
    if name == "nested":  # ring, an island in its hole, a hole in that island: two regions, two holes
        outer = np.maximum(_disc(xy, c, 20.0), -_disc(xy, c, 13.0))
        island = np.maximum(_disc(xy, c, 8.5), -_disc(xy, c, 4.0))
        return np.minimum(outer, island)
    if name == "two_holes":  # one outline, two holes
        return np.maximum.reduce([_disc(xy, c, 20.0), -_disc(xy, c + [-9.5, 0.0], 6.0),
                                  -_disc(xy, c + [9.0, 1.5], 5.0)])
    raise ValueError(name)


SHAPES = {"ring": (1, 1), "nested": (2, 2), "two_holes": (1, 2)}  # regions, holes per slice


def _shape_field(name, xyz):
    """Signed distance-like field of the shape extruded between HOLE_Z (negative inside)."""
    zc, half = 0.5 * (HOLE_Z[0] + HOLE_Z[1]), 0.5 * (HOLE_Z[1] - HOLE_Z[0])
    return np.maximum(_shape_2d(name, xyz[..., :2]), np.abs(xyz[..., 2] - zc) - half)


def _shape_mask(name, a, shape=(64, 56, 30)):
    return Volume((_shape_field(name, P.world_grid(shape, a)) < 0).astype(np.uint8), a, "mask",
                  {1: f"{name}_mask"})


def _shape_mesh(name, spacing=0.45) -> Mesh:
    shape = (96, 96, 44)
    a = P.centered_affine(shape, (spacing,) * 3, (CENTER[0], CENTER[1], 0.5 * (HOLE_Z[0] + HOLE_Z[1])))
    f = _shape_field(name, P.world_grid(shape, a)).astype(np.float32)
    return extract_surface(Volume(f, a, kind="distance")).copy_with(name=f"{name}_mesh")


def _full(v: Volume, shape) -> np.ndarray:
    out = np.zeros(shape, bool)
    out[tuple(slice(o, o + n) for o, n in zip(v.meta["crop_offset"], v.shape))] = v.data > 0
    return out


def _read_mcube(rt, ref: Volume) -> dict[str, np.ndarray]:
    return {v.meta["name"]: _full(v, ref.shape) for v in load_rtstruct_rois(rt, ref)}


def _read_xor(rt, ref: Volume) -> dict[str, np.ndarray]:
    """An independent even-odd reader: skimage.draw.polygon per contour, XOR-ed per slice."""
    from skimage.draw import polygon

    ds = pydicom.dcmread(rt)
    inv = np.linalg.inv(ref.affine)
    names = {int(r.ROINumber): str(r.ROIName) for r in ds.StructureSetROISequence}
    out = {}
    for rc in ds.ROIContourSequence:
        m = np.zeros(ref.shape, bool)
        for c in rc.get("ContourSequence", []):
            ijk = np.asarray(c.ContourData, float).reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]
            one = np.zeros(ref.shape[:2], bool)
            one[polygon(ijk[:, 0], ijk[:, 1], ref.shape[:2])] = True
            m[:, :, int(np.rint(ijk[:, 2].mean()))] ^= one
        out[names[int(rc.ReferencedROINumber)]] = m
    return out


def _read_plastimatch(rt, ct_folder, ref: Volume, out_dir) -> dict[str, np.ndarray]:
    """plastimatch's reading: one .mha mask per ROI on the CT grid (checked to be the reference's)."""
    import SimpleITK as sitk

    res = subprocess.run([PLASTIMATCH, "convert", "--input", str(rt), "--referenced-ct", str(ct_folder),
                          "--output-prefix", str(out_dir)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    out = {}
    for f in sorted(out_dir.glob("*.mha")):
        img = sitk.ReadImage(str(f))
        assert np.allclose(img.GetOrigin(), ref.affine[:3, 3], atol=1e-3)
        assert np.allclose(img.GetSpacing(), ref.spacing, atol=1e-4)
        out[f.stem] = np.transpose(sitk.GetArrayFromImage(img) > 0, (2, 1, 0))  # (k, j, i) -> (i, j, k)
    return out


def _volumes_ml(masks: dict[str, np.ndarray], ref: Volume) -> dict[str, float]:
    return {n: float(m.sum()) * ref.voxel_volume_mm3 / 1000 for n, m in masks.items()}


def _spread(*vols: float) -> float:
    """Largest relative difference among readers' volumes of one ROI."""
    return (max(vols) - min(vols)) / min(vols)


def _fill(polys, n=40):
    """mcube's even-odd raster of (i, j) polygons on an n x n grid at integer centres."""
    return _fill_even_odd([np.asarray(p, float) for p in polys], 0, n, 0, n)


def _sk_fill(polys, n=40, union=False):
    from skimage.draw import polygon

    out = np.zeros((n, n), bool)
    for p in polys:
        one = np.zeros((n, n), bool)
        one[polygon(p[:, 0], p[:, 1], (n, n))] = True
        out = out | one if union else out ^ one
    return out


def _proper_crossings(p: np.ndarray) -> int:
    """Pairs of edges of one polygon that cross at an interior point of both (not touching)."""
    a, d = p, np.roll(p, -1, axis=0) - p
    n = 0
    for i in range(len(p)):
        den = d[i, 0] * d[:, 1] - d[i, 1] * d[:, 0]
        am = a - a[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (am[:, 0] * d[:, 1] - am[:, 1] * d[:, 0]) / den
            u = (am[:, 0] * d[i, 1] - am[:, 1] * d[i, 0]) / den
        n += int(np.sum((den != 0) & (s > 1e-9) & (s < 1 - 1e-9) & (u > 1e-9) & (u < 1 - 1e-9)))
    return n


def _circle(c, r, n, phase=0.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.column_stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)])


def test_reader_cancels_an_edge_walked_both_ways():
    """A polygon that retraces a segment (a keyhole's channel) fills like the polygon without it,
    even when the segment passes exactly through pixel centres; before the rasteriser ordered
    each edge's ends, 576 of 20000 such spikes toggled a line of pixels."""
    rng = np.random.default_rng(0)
    sq = np.array([[0, 0], [20, 0], [20, 20], [0, 20]], float) - 0.3
    plain = _fill([sq], 23)
    n = 0
    for _ in range(3000):
        q = rng.uniform(-0.3, 19.7, 2)
        c = rng.integers(1, 18, 2).astype(float)  # a pixel centre the spike passes through
        m = q + rng.uniform(1.05, 3.0) * (c - q)
        if np.any(m < -0.2) or np.any(m > 19.6):
            continue
        spike = np.array([sq[0], sq[1], sq[2], q, m, q, sq[2], sq[3]])
        assert np.array_equal(_fill([spike], 23), plain), (q, m)
        n += 1
    assert n > 500
    # Spikes along a row and a column of centres (horizontal edges never toggle; vertical ones cancel).
    for m in ([10.0, 5.0], [5.0, 10.0]):
        spike = np.array([sq[0], sq[1], sq[2], [10.0, 10.0], m, [10.0, 10.0], sq[2], sq[3]])
        assert np.array_equal(_fill([spike], 23), plain)


@pytest.mark.slow
def test_keyholes_fill_like_separate_contours():
    """Random outlines with holes and islands in holes: every reader's fill of the keyholed
    polygons is the XOR of the separate contours; channels cross nothing."""
    rng = np.random.default_rng(18)
    for trial in range(60):
        polys, holes = [_circle((20, 20), 18.3, 160, rng.uniform())], []
        for _ in range(int(rng.integers(1, 7))):
            for _ in range(60):
                c, r = rng.uniform(5, 35, 2), rng.uniform(1.2, 5.0)
                if np.hypot(*(c - 20)) + r < 17.5 and all(np.hypot(*(c - h[0])) > r + h[1] + 0.4 for h in holes):
                    holes.append((c, r))
                    break
        islands = []
        for c, r in holes:
            polys.append(_circle(c, r, int(rng.integers(6, 40)), rng.uniform()))
            if r > 3 and rng.uniform() < 0.5:
                islands.append(_circle(c, r / 2, 10, rng.uniform()))  # an island in the hole
        polys += islands
        truth = _sk_fill(polys)
        assert np.array_equal(_fill(polys), truth)
        kh, n_holes, n_left = slice_polygons(polys, "keyhole")
        sep, n_holes_sep, _ = slice_polygons(polys, "separate")
        n_islands = len(islands)
        assert n_holes == n_holes_sep == len(holes) and n_left == 0
        assert len(kh) == 1 + n_islands and len(sep) == len(polys)
        assert np.array_equal(_fill(kh), truth)  # mcube's reader
        assert np.array_equal(_sk_fill(kh), truth)  # an even-odd reader
        assert np.array_equal(_sk_fill(kh, union=True), truth)  # a union reader, like plastimatch
        assert not np.array_equal(_sk_fill(sep, union=True), truth)  # ... which misreads separate holes
        for p in kh:
            assert _proper_crossings(p) == 0
            assert signed_area(p) > 0  # outline counter-clockwise, holes inside it clockwise
        # Zero-width channels: the keyholed area is the outline's minus its holes'.
        areas = [abs(signed_area(p)) for p in polys]
        assert sum(signed_area(p) for p in kh) == pytest.approx(
            areas[0] - sum(areas[1:1 + len(holes)]) + sum(areas[1 + len(holes):]), rel=1e-9)


def test_keyhole_channels_clear_pixel_centres():
    """The shortest channel here, from the hole's vertex (10.5, 10) to the tip of a notch in the
    outline at (8.5, 6), would pass exactly through the pixel centre (10, 9); the channel is moved
    along the notch's edge until it clears every centre."""
    outer = np.array([[0.5, 0.5], [7.5, 0.5], [8.5, 6.0], [9.5, 0.5], [30.5, 0.5], [30.5, 30.5], [0.5, 30.5]])
    hole = np.array([[11.0, 10.5], [10.5, 10.0], [10.0, 10.5], [10.5, 11.0]])  # clockwise
    (kh,), n_holes, n_left = slice_polygons([outer, hole])
    assert n_holes == 1 and n_left == 0 and len(kh) == 7 + 1 + 4 + 2  # outline, new point, hole, joints again
    pts, counts = np.unique(kh, axis=0, return_counts=True)
    m, q = sorted(pts[counts == 2].tolist(), key=lambda p: -p[1])  # the channel's two ends
    assert m == [10.5, 10.0] and q != [8.5, 6.0]
    assert np.linalg.norm(np.subtract(q, [8.5, 6.0])) <= 0.31  # moved along the notch's edge
    m, q = np.array(m), np.array(q)
    ij = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0), indexing="ij"), -1).reshape(-1, 2)
    t = np.clip((ij - m) @ (q - m) / ((q - m) @ (q - m)), 0, 1)
    assert np.min(np.linalg.norm(ij - (m + t[:, None] * (q - m)), axis=1)) >= 1e-3
    truth = _sk_fill([outer, hole])
    assert np.array_equal(_fill([kh]), truth) and np.array_equal(_sk_fill([kh]), truth)


@pytest.fixture(scope="module")
def hole_rts(ct, tmp_path_factory):
    """Ring, nested and two-hole structures as masks on the CT grid and as meshes, both conventions."""
    folder, mask, a = ct
    items = [_shape_mask(n, a) for n in SHAPES] + [_shape_mesh(n) for n in ("nested", "two_holes")]
    out = tmp_path_factory.mktemp("holes")
    res = {mode: write_rtstruct(items, folder, out / f"{mode}.dcm", holes=mode) for mode in ("keyhole", "separate")}
    return folder, load_reference(out / "keyhole.dcm", folder), items, out, res


def test_hole_shapes_keyhole_and_separate_read_by_mcube(hole_rts):
    folder, ref, items, out, res = hole_rts
    for mode in ("keyhole", "separate"):
        assert res[mode].holes == mode and res[mode].warnings == []
        back = _read_mcube(out / f"{mode}.dcm", ref)
        for item in items[:3]:  # masks on the CT grid come back voxel for voxel, either way
            name = item.label_names[1]
            assert np.array_equal(back[name], item.data > 0), (mode, name)
    for name, (regions, holes) in SHAPES.items():
        for mode in ("keyhole", "separate"):
            for kind in ("mask", "mesh"):
                roi = next((r for r in res[mode].rois if r["name"] == f"{name}_{kind}"), None)
                if roi is None:
                    continue
                assert roi["n_holes"] == holes * roi["n_slices"] > 0
                per_slice = regions if mode == "keyhole" else regions + holes
                assert roi["n_contours"] == per_slice * roi["n_slices"], (mode, name, kind)
    kh, sep = _read_mcube(out / "keyhole.dcm", ref), _read_mcube(out / "separate.dcm", ref)
    for name in kh:
        assert np.array_equal(kh[name], sep[name])


@pytest.mark.slow
@needs_plastimatch
def test_hole_shapes_agree_across_readers(hole_rts, tmp_path):
    """Keyholes: mcube, plastimatch and an even-odd reader within 0.5 % on every ROI; separate
    contours: plastimatch fills the holes.

    Measured (voxels; mcube / even-odd / plastimatch, keyholes): ring_mask 6580 / 6580 / 6580,
    nested_mask 7770 x 3, two_holes_mask 9170 x 3, nested_mesh 9758 / 9752 / 9756, two_holes_mesh
    11644 / 11640 / 11644. The mesh sections' few differences are voxel centres lying exactly on a
    contour (the mesh's 0.45 mm grid puts vertices on the CT's 0.9 mm centre lines), where each
    reader breaks the tie its own way, with or without keyholes. Separate holes: plastimatch reads
    8806, 10815, 10815, 13823, 13823 voxels (+34 %, +39 %, +18 %, +42 %, +19 %).
    """
    folder, ref, items, out, res = hole_rts
    got, masks = {}, {}
    for mode in ("keyhole", "separate"):
        (tmp_path / mode).mkdir()
        readers = (_read_mcube(out / f"{mode}.dcm", ref), _read_xor(out / f"{mode}.dcm", ref),
                   _read_plastimatch(out / f"{mode}.dcm", folder, ref, tmp_path / mode))
        assert set(readers[0]) == set(readers[1]) == set(readers[2]) == {n for r in res[mode].rois
                                                                        for n in [r["name"]]}
        got[mode], masks[mode] = [_volumes_ml(r, ref) for r in readers], readers
        for item in items[:3]:  # contours of masks pass between voxel centres: no ties, same voxels
            name = item.label_names[1]
            assert all(np.array_equal(r[name], item.data > 0) for r in readers[:2]), (mode, name)
    for name in got["keyhole"][0]:
        vols = [g[name] for g in got["keyhole"]]
        assert _spread(*vols) < 0.005, (name, vols)
        for reader in (0, 1):  # the even-odd readers: keyholes change no voxel
            assert np.array_equal(masks["keyhole"][reader][name], masks["separate"][reader][name]), name
    for item in items[:3]:
        name = item.label_names[1]
        assert np.array_equal(masks["keyhole"][2][name], item.data > 0), name
    mc, _, pl = got["separate"]
    for name in mc:
        assert pl[name] > mc[name] * 1.1, (name, pl[name], mc[name])  # a union reader fills the holes


@pytest.mark.skipif(shutil.which("dciodvfy") is None, reason="dicom3tools' dciodvfy not installed")
def test_dciodvfy_keyholes_and_warnings(hole_rts):
    """No errors; the only warnings are about attributes copied from the reference series.

    On this synthetic CT they are the Study Time and Study ID a DICOMDIR would need: the factory's
    CT has neither (dciodvfy warns on its slices alike), and the structure set copies its study's
    empty values rather than invent them. The Series Number warning dciodvfy gave before is fixed
    (1000 + the CT's Series Number).
    """
    folder, ref, items, out, res = hole_rts
    for mode in ("keyhole", "separate"):
        run = subprocess.run(["dciodvfy", str(out / f"{mode}.dcm")], capture_output=True, text=True, timeout=60)
        lines = (run.stdout + run.stderr).splitlines()
        assert [x for x in lines if x.startswith("Error")] == []
        warnings = [x for x in lines if x.startswith("Warning")]
        assert not any("Series Number" in w for w in warnings), warnings
        ct = subprocess.run(["dciodvfy", str(sorted(folder.iterdir())[0])], capture_output=True, text=True,
                            timeout=60)
        ct_warnings = {x for x in (ct.stdout + ct.stderr).splitlines() if x.startswith("Warning")}
        assert warnings and set(warnings) <= ct_warnings, warnings


def test_cli_holes_option(ct, tmp_path, capsys):
    import nibabel as nib

    from mcube.cli import main

    folder, mask, a = ct
    ring = _shape_mask("ring", a)
    nib.save(nib.Nifti1Image(ring.data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ a), tmp_path / "ring.nii.gz")

    def run(*args):
        with pytest.raises(SystemExit) as e:
            main(list(map(str, args)))
        return e.value.code

    counts = {}
    for mode in ("keyhole", "separate", None):
        out = tmp_path / f"{mode}.dcm"
        extra = ["--holes", mode] if mode else []
        assert run("contours", tmp_path / "ring.nii.gz", "--reference", folder, "-o", out, *extra) == 0
        counts[mode] = len(pydicom.dcmread(out).ROIContourSequence[0].ContourSequence)
        assert np.array_equal(_read_mcube(out, load_reference(out, folder))["ring"], ring.data > 0)
    assert counts["keyhole"] == counts[None] == counts["separate"] // 2
    capsys.readouterr()
    assert run("contours", tmp_path / "ring.nii.gz", "--reference", folder, "-o", tmp_path / "x.dcm",
               "--holes", "xor") == 2
    assert "--holes" in capsys.readouterr().err


@pytest.mark.shared
@pytest.mark.slow
@needs_plastimatch
def test_ct_pancreas_hole_conventions_across_readers(shared, tmp_path, capsys):
    """The pancreas structure set read by mcube, written back with `mcube contours` (keyholes, and
    separate holes), and read by mcube, an even-odd reader and plastimatch, each ROI compared with
    plastimatch's reading of the original file.

    Measured: with keyholes all three readers give the original's voxels on every ROI (Bowel_sm_planCT
    422.79 mL, LUNG_L 1381.51, LUNG_R 1393.16, ROI 645.01, Stomach_duo_planCT 273.71; 0 voxels differ),
    and the keyholed file has the original's contour counts (LUNG_L 66, LUNG_R 58). With separate
    holes plastimatch reads LUNG_R +2.7 %, Bowel_sm_planCT +1.2 %, LUNG_L +0.6 %.
    """
    import nibabel as nib

    from mcube.cli import main
    from mcube.io.dicom import load_dicom

    base = shared("ct-pancreas")
    ref = load_dicom(base / "series")
    rois = load_rtstruct_rois(base / "rtstruct.dcm", ref)
    names = [v.meta["name"] for v in rois]
    original = {n: _full(v, ref.shape) for n, v in zip(names, rois)}
    (tmp_path / "orig").mkdir()
    orig_pl = _read_plastimatch(base / "rtstruct.dcm", base / "series", ref, tmp_path / "orig")
    for n in names:  # plastimatch and mcube agree on the original (its holes are keyholes already)
        assert (orig_pl[n] ^ original[n]).sum() == 0, n
    files = []
    for v in rois:
        f = tmp_path / f"{v.meta['name']}.nii.gz"
        nib.save(nib.Nifti1Image(v.data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ v.affine), f)
        files.append(f)
    report = {}
    for mode in ("keyhole", "separate"):
        rt = tmp_path / f"{mode}.dcm"
        args = ["contours", *files, "--reference", base / "series", "-o", rt, "--holes", mode]
        for n in names:
            args += ["--name", n]
        with pytest.raises(SystemExit) as e:
            main(list(map(str, args)))
        assert e.value.code == 0
        (tmp_path / mode).mkdir()
        readers = {"mcube": _read_mcube(rt, ref), "xor": _read_xor(rt, ref),
                   "plastimatch": _read_plastimatch(rt, base / "series", ref, tmp_path / mode)}
        ml = {k: _volumes_ml(r, ref) for k, r in readers.items()}
        orig_ml = _volumes_ml(orig_pl, ref)
        report[mode] = {n: {**{k: round(ml[k][n], 2) for k in ml}, "original": round(orig_ml[n], 2)} for n in names}
        for n in names:
            assert np.array_equal(readers["mcube"][n], original[n]), (mode, n)  # exact round trip
            assert np.array_equal(readers["xor"][n], original[n]), (mode, n)
            if mode == "keyhole":
                assert _spread(ml["mcube"][n], ml["xor"][n], ml["plastimatch"][n], orig_ml[n]) < 0.005, report
                assert (readers["plastimatch"][n] ^ original[n]).sum() == 0, n
        if mode == "keyhole":
            counts = {str(r.ROIName): len(c.ContourSequence) for r, c in
                      zip(pydicom.dcmread(rt).StructureSetROISequence, pydicom.dcmread(rt).ROIContourSequence)}
            assert counts["LUNG_L"] == 66 and counts["LUNG_R"] == 58
    sep = report["separate"]
    over = {n: sep[n]["plastimatch"] / sep[n]["original"] - 1 for n in names}
    assert over["LUNG_R"] == pytest.approx(0.027, abs=0.002)
    assert over["Bowel_sm_planCT"] == pytest.approx(0.012, abs=0.002)
    assert over["LUNG_L"] == pytest.approx(0.006, abs=0.002)
    with capsys.disabled():
        print("\nper-ROI volumes (mL) by reader:", report)


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.skipif(shutil.which("dciodvfy") is None, reason="dicom3tools' dciodvfy not installed")
def test_dciodvfy_on_the_pancreas_structure_set(shared, tmp_path):
    """No errors. The two warnings left are the CT's own (dciodvfy gives them for its slices too):
    an empty Study ID and a Patient's Name without ^ separators (the retired PN form), both copied
    verbatim so that the structure set agrees with its images (see mcube.io.rtstruct_write)."""
    from mcube.io.dicom import load_dicom

    base = shared("ct-pancreas")
    ref = load_dicom(base / "series")
    rois = load_rtstruct_rois(base / "rtstruct.dcm", ref, rois=["LUNG_R", "Bowel_sm_planCT"])
    write_rtstruct(rois, base / "series", tmp_path / "rs.dcm")
    run = subprocess.run(["dciodvfy", str(tmp_path / "rs.dcm")], capture_output=True, text=True, timeout=60)
    lines = (run.stdout + run.stderr).splitlines()
    assert "RTStructureSet" in lines and [x for x in lines if x.startswith("Error")] == []
    warnings = [x for x in lines if x.startswith("Warning")]
    assert len(warnings) == 2, warnings
    assert any("DICOMDIR - Study ID" in w for w in warnings)
    assert any("Retired Person Name form" in w for w in warnings)
    ct = subprocess.run(["dciodvfy", str(base / "series" / "1-001.dcm")], capture_output=True, text=True, timeout=60)
    assert set(warnings) <= set((ct.stdout + ct.stderr).splitlines())
