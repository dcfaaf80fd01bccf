"""`mcube info`: what an input holds, without patient identifiers."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputNotFoundError


def describe(path: str | Path, *, show_phi: bool = False) -> dict:
    path = Path(path)
    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    from .io.load import load_volume

    out: dict = {"input": path.name}
    if path.is_dir() or _looks_dicom(path):
        from .io.dicom import describe_series

        out.update(describe_series(path, show_phi=show_phi))
        return out
    vol = load_volume(path, frame=0) if _is_4d(path) else load_volume(path)
    out.update(volume_summary(vol))
    return out


def volume_summary(vol) -> dict:
    data = vol.data
    return {
        "kind": vol.kind,
        "shape": list(vol.shape),
        "dtype": str(data.dtype),
        "spacing_mm": [round(float(s), 6) for s in vol.spacing],
        "origin_lps_mm": [round(float(v), 4) for v in vol.affine[:3, 3]],
        "direction_lps": np.round(vol.direction, 6).tolist(),
        "affine_lps": np.round(vol.affine, 6).tolist(),
        "value_range": [float(data.min()), float(data.max())],
        "labels": len(vol.label_names) or None,
        "warnings": vol.meta.get("warnings", []),
    }


def _looks_dicom(path: Path) -> bool:
    from .io.dicom import is_dicom

    return is_dicom(path)


def _is_4d(path: Path) -> bool:
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        import nibabel as nib

        from .io.nifti import quiet_nibabel

        try:
            with quiet_nibabel():
                return len(nib.load(str(path)).shape) == 4
        except Exception:
            return False
    return False
