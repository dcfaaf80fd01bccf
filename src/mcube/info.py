"""`mcube info`: what an input holds, without patient identifiers.

A folder lists every DICOM series and non-image object found and describes
the largest series (or ``--series``); one DICOM file means that file's series
(the other series beside it are counted, not described); an RTSTRUCT lists
its ROIs and a SEG its segments; a label map lists its labels with names,
voxel counts and where the names came from. Errors are raised like any
other command's (the CLI prints them on stderr with their exit code).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputNotFoundError


def describe(path: str | Path, *, show_phi: bool = False, reference: str | Path | None = None,
             series_uid: str | None = None) -> dict:
    """A JSON-friendly description of ``path`` (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    from .io.dicom_scan import is_dicom

    out: dict = {"input": path.name}
    if path.is_file() and is_dicom(path):
        from .io.load import dicom_modality

        modality = dicom_modality(path)
        if modality in ("RTSTRUCT", "SEG"):
            out.update(_rtstruct(path, reference) if modality == "RTSTRUCT" else _structures(path, None, "segments"))
            if show_phi:
                from .io.dicom import file_identifiers

                out["patient"] = file_identifiers(path)
            return out
    if path.is_dir() or is_dicom(path):
        from .io.dicom import describe_series

        out.update(describe_series(path, show_phi=show_phi, series_uid=series_uid))
        if path.is_file():
            out["other_series_beside"] = _other_series(path)
        return out
    from .io.load import load_volume

    vol = load_volume(path, frame=0) if _is_4d(path) else load_volume(path)
    out.update(volume_summary(vol))
    if vol.kind == "labels":
        out.update(label_listing(vol))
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
        "warnings": vol.meta.get("warnings", []),
    }


def label_listing(vol) -> dict:
    """Every label of a label map: id, name, voxel count, volume; and where the names came from."""
    from .labels import names_for, present_labels

    table = names_for(vol)
    ids = present_labels(vol.data)
    counts = _voxel_counts(vol.data, ids)
    voxel = vol.voxel_volume_mm3
    return {
        "label_names_from": table.source or "nowhere: the input carries no names (label_<id>)",
        "labels": [{"label": i, "name": table.name(i), "voxels": counts[i], "volume_mm3": round(counts[i] * voxel, 3)}
                   for i in ids],
    }


def _voxel_counts(data: np.ndarray, ids: list[int]) -> dict[int, int]:
    if data.dtype.kind in "ub" and data.dtype.itemsize <= 2:
        counts = np.zeros(int(data.max()) + 1, dtype=np.int64)
        for k in range(data.shape[-1]):
            counts += np.bincount(data[..., k].ravel(), minlength=counts.size)
        return {i: int(counts[i]) for i in ids}
    return {i: int(np.count_nonzero(data == i)) for i in ids}


def _structures(path: Path, reference, what: str) -> dict:
    """Segments of a SEG, or ROIs of an RTSTRUCT on its reference: names and voxel counts."""
    from .io.load import load_volume

    loaded = load_volume(path, reference=reference)
    parts = loaded if isinstance(loaded, list) else [loaded]
    first = parts[0]
    out = {"source": first.meta.get("source"), "shape": list(first.meta.get("grid_shape") or first.shape),
           "spacing_mm": [round(float(s), 6) for s in first.spacing]}
    rows = []
    if isinstance(loaded, list):  # overlapping structures: one cropped mask each
        for v in parts:
            n = int(np.count_nonzero(v.data >= 0.5 if v.data.dtype.kind == "f" else v.data))
            rows.append({"label": v.meta.get("label"), "name": v.meta.get("name"), "voxels": n,
                         "volume_mm3": round(n * v.voxel_volume_mm3, 3)})
    else:
        listing = label_listing(loaded) if loaded.kind == "labels" else {"labels": []}
        rows = listing["labels"]
    out[what] = rows
    out["warnings"] = first.meta.get("warnings", [])
    return out


def _rtstruct(path: Path, reference) -> dict:
    from .io.rtstruct import rtstruct_rois

    rois = rtstruct_rois(path)
    if reference is None:
        return {"source": "rtstruct", "rois": [{"number": r["number"], "name": r["name"], "contours": r["n_contours"]}
                                               for r in rois],
                "note": "voxel counts need the image series the contours were drawn on: --reference FOLDER"}
    out = _structures(path, reference, "rois")
    contours = {r["number"]: r["n_contours"] for r in rois}
    for row in out["rois"]:
        row["contours"] = contours.get(row["label"])
    return out


def _other_series(path: Path) -> int:
    from .io.dicom_scan import scan_dicom

    return max(0, len(scan_dicom(path.parent, recursive=False).series) - 1)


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
