"""Generate mcube's bundled sample data (deterministic; committed outputs).

    python sample_data/make_sample_data.py

* ``ct_phantom.nii.gz`` - a CT-like int16 volume in HU (96 x 80 x 48 voxels,
  1.0 x 1.0 x 2.5 mm, RAS-oriented NIfTI as scanners export it): air -1000,
  an elliptic body of soft tissue (40 HU, noise), a vertebra-like hollow bone
  column (cortex 900 HU, marrow 180 HU) behind the centre, two rib arcs, and a
  bone marker on the patient's LEFT only, so a mirrored mesh is obvious.
  ``mcube extract sample_data/ct_phantom.nii.gz --iso 300`` gives the bones.
* ``mask_ellipsoid.nii.gz`` - a 0/1 uint8 ellipsoid mask (radii 20, 14, 10 mm)
  on a 0.8 x 0.8 x 1.5 mm grid; extract with ``--preset mask``.
"""
from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np

HERE = Path(__file__).resolve().parent


def _lps_grid(shape, affine_lps):
    ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float32) for n in shape], indexing="ij"), -1)
    return ijk @ affine_lps[:3, :3].T.astype(np.float32) + affine_lps[:3, 3].astype(np.float32)


def ct_phantom() -> nib.Nifti1Image:
    shape = (96, 80, 48)
    sp = (1.0, 1.0, 2.5)
    # NIfTI RAS affine: i -> patient left... as most scanners export: x flipped vs LPS.
    ras = np.diag([-sp[0], -sp[1], sp[2], 1.0])
    ras[:3, 3] = [47.5, 39.5, -58.75]  # centre of the grid at the origin
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ras
    xyz = _lps_grid(shape, lps)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    rng = np.random.default_rng(20261214)
    hu = np.full(shape, -1000.0, dtype=np.float32)
    body = (x / 42.0) ** 2 + (y / 32.0) ** 2 <= 1.0
    hu[body] = 40.0 + rng.normal(0, 12, size=int(body.sum())).astype(np.float32)
    # Vertebral column: posterior (+y in LPS), hollow: cortex ring and marrow.
    r = np.hypot(x, y - 16.0)
    hu[(r <= 9.0) & body] = 900.0
    hu[(r <= 6.0) & body] = 180.0
    # Two rib arcs (tori in the axial plane), at two heights.
    for zc in (-25.0, 25.0):
        ring = np.hypot(np.hypot(x / 1.15, y) - 27.0, z - zc)
        hu[(ring <= 3.2) & (y < 10)] = 800.0
    # Left-only marker: a bone sphere at patient left (+x in LPS), anterior.
    hu[np.linalg.norm(xyz - np.array([30.0, -12.0, 0.0], np.float32), axis=-1) <= 5.0] = 1000.0
    data = np.round(hu).astype(np.int16)
    img = nib.Nifti1Image(data, ras)
    img.header.set_xyzt_units("mm")
    img.set_sform(ras, code=1)
    img.set_qform(ras, code=1)
    return img


def mask_ellipsoid() -> nib.Nifti1Image:
    shape = (64, 48, 32)
    sp = (0.8, 0.8, 1.5)
    ras = np.diag([-sp[0], -sp[1], sp[2], 1.0])
    ras[:3, 3] = [25.2, 18.8, -23.25]
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ras
    xyz = _lps_grid(shape, lps)
    d = (xyz[..., 0] / 20.0) ** 2 + (xyz[..., 1] / 14.0) ** 2 + (xyz[..., 2] / 10.0) ** 2
    data = (d <= 1.0).astype(np.uint8)
    img = nib.Nifti1Image(data, ras)
    img.header.set_xyzt_units("mm")
    img.set_sform(ras, code=1)
    img.set_qform(ras, code=1)
    return img


def main() -> None:
    nib.save(ct_phantom(), HERE / "ct_phantom.nii.gz")
    nib.save(mask_ellipsoid(), HERE / "mask_ellipsoid.nii.gz")
    for p in sorted(HERE.glob("*.nii.gz")):
        print(p.name, p.stat().st_size, "bytes")


if __name__ == "__main__":
    main()
