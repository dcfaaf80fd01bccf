"""Analytic shapes and chirality through real files: NIfTI and DICOM written by the test.

The same LPS-defined object is sampled on anisotropic, oblique (and mirrored)
grids, saved as NIfTI (RAS, as the format defines) and as a DICOM series
(integer storage with rescale, shuffled extension-less file names), loaded by
mcube's loaders, and meshed: volume within 0.5 %, area within 1.5 %, centroid
within 0.5 mm of the analytic values, and the L-shapes from both formats
coincide in LPS (never mirrored).
"""
from __future__ import annotations

import math

import nibabel as nib
import numpy as np
import pytest

import phantoms as P
from dicom_factory import write_series
from mcube.io.load import load_volume
from mcube.stages.extract import extract_surface
from mcube.mesh.measure import centroid, measure

CENTER = np.array([-14.2, 22.9, -61.3])
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _save_nifti(path, data, affine_lps):
    ras = LPS_TO_RAS @ affine_lps
    img = nib.Nifti1Image(data, ras)
    img.set_sform(ras, code=1)
    img.set_qform(ras, code=1)
    nib.save(img, str(path))
    return path


def _grid(rot, spacing, extent_mm):
    shape = tuple(int(math.ceil(extent_mm / s)) for s in spacing)
    return shape, P.centered_affine(shape, spacing, CENTER + 0.31, rot)


SHAPES = {
    "sphere": (lambda xyz: P.sphere_sdf(xyz, CENTER, 15.0), 4 / 3 * math.pi * 15**3, 4 * math.pi * 15**2),
    "ellipsoid": (lambda xyz: P.ellipsoid_field(xyz, CENTER, (19.0, 14.0, 11.0)),
                  P.ellipsoid_volume((19.0, 14.0, 11.0)), P.ellipsoid_area_exact((19.0, 14.0, 11.0), 600)),
    "torus": (lambda xyz: P.torus_sdf(xyz, CENTER, 16.0, 7.0), P.torus_volume(16.0, 7.0), P.torus_area(16.0, 7.0)),
}
# Oblique with a slice axis of 1.25 mm: what a CT reconstruction looks like. A
# DICOM slice stack must be right-handed from IOP, so the mirrored case is NIfTI only.
OBLIQUE = P.rotation(12, -20, 33)
MIRRORED = P.rotation(-8, 15, 60) @ np.diag([1.0, -1.0, 1.0])


@pytest.mark.parametrize("fmt", ["nifti", "dicom"])
@pytest.mark.parametrize("shape", list(SHAPES))
def test_analytic_shapes_through_files(shape, fmt, tmp_path):
    fn, volume, area = SHAPES[shape]
    dims, aff = _grid(OBLIQUE, (0.8, 0.9, 1.25), 50.0)
    field = fn(P.world_grid(dims, aff))
    if fmt == "nifti":
        path = _save_nifti(tmp_path / "f.nii.gz", field.astype(np.float32), aff)
    else:
        # Stored as int16 at 0.01 mm per unit with slope 0.01: a distance map as DICOM carries it.
        path = tmp_path / "dcm"
        write_series(path, np.round(field * 100) / 100, aff, rescale=(0.01, 0.0), stored_dtype="int16",
                     modality="MR")
    vol = load_volume(path)
    assert np.allclose(vol.affine, aff, atol=1e-4)
    mesh = extract_surface(vol, 0.0, inside="below")
    m = measure(mesh)
    assert m["watertight"] and m["manifold"]
    assert m["volume_mm3"] == pytest.approx(volume, rel=0.005)
    assert m["surface_area_mm2"] == pytest.approx(area, rel=0.015)
    assert np.linalg.norm(centroid(mesh.vertices, mesh.faces) - CENTER) < 0.5


def test_nifti_mirrored_grid_keeps_geometry(tmp_path):
    fn, volume, area = SHAPES["ellipsoid"]
    dims, aff = _grid(MIRRORED, (0.9, 0.7, 1.3), 50.0)
    path = _save_nifti(tmp_path / "m.nii.gz", fn(P.world_grid(dims, aff)).astype(np.float32), aff)
    vol = load_volume(path)
    assert np.linalg.det(vol.affine[:3, :3]) < 0
    mesh = extract_surface(vol, 0.0, inside="below")
    m = measure(mesh)
    assert m["volume_mm3"] == pytest.approx(volume, rel=0.005) and m["volume_mm3"] > 0
    assert np.linalg.norm(centroid(mesh.vertices, mesh.faces) - CENTER) < 0.5


def test_l_shape_nifti_and_dicom_coincide_in_lps(tmp_path):
    corner = CENTER - np.array([20.0, 12.0, 9.0])
    # NIfTI on a grid with a flipped axis (RAS file), DICOM on a right-handed oblique stack.
    dims_n, aff_n = _grid(np.diag([1.0, -1.0, 1.0]) @ P.rotation(0, 0, 90), (0.6, 0.7, 0.8), 80.0)
    dims_d, aff_d = _grid(P.rotation(5, -4, 20), (0.7, 0.7, 1.0), 80.0)
    mask_n = P.l_shape_mask(P.world_grid(dims_n, aff_n), corner)
    mask_d = P.l_shape_mask(P.world_grid(dims_d, aff_d), corner)
    nii = load_volume(_save_nifti(tmp_path / "l.nii.gz", mask_n, aff_n))
    write_series(tmp_path / "ldcm", mask_d.astype(np.float64) * 1000, aff_d, rescale=(1.0, 0.0),
                 stored_dtype="int16")
    dcm = load_volume(tmp_path / "ldcm")
    a = extract_surface(nii, 0.5)
    b = extract_surface(dcm, 500)
    ma, mb = measure(a), measure(b)
    assert ma["volume_mm3"] > 0 and mb["volume_mm3"] > 0  # outward in both
    ca, cb = centroid(a.vertices, a.faces), centroid(b.vertices, b.faces)
    parts = [((20, 5, 5), 4000.0), ((5, 17.5, 5), 1500.0), ((35, 5, 14), 800.0)]
    expect = corner + sum(np.array(p) * w for p, w in parts) / sum(w for _, w in parts)
    assert np.linalg.norm(ca - expect) < 0.6 and np.linalg.norm(cb - expect) < 0.6
    # Each mesh follows its own voxels (grids aligned with the box faces count a boundary layer).
    assert ma["volume_mm3"] == pytest.approx(mask_n.sum() * nii.voxel_volume_mm3, rel=0.01)
    assert mb["volume_mm3"] == pytest.approx(mask_d.sum() * dcm.voxel_volume_mm3, rel=0.01)
    assert np.linalg.norm(ca - cb) < 0.6
    # Not mirrored: the foot (+y, posterior) and knob (+z, superior) are where the phantom puts them.
    for mesh in (a, b):
        v = mesh.vertices - corner
        assert v[:, 1].max() == pytest.approx(25.0, abs=1.0) and v[:, 2].max() == pytest.approx(18.0, abs=1.0)
        far = v[v[:, 2] > 12]  # the knob
        assert far[:, 0].min() > 28 and far[:, 1].max() < 12
