"""RT Structure Sets (RTSTRUCT): planar contours rasterised onto their image grid.

An RTSTRUCT holds polygons in patient millimetres, one per slice, but no grid:
it must be read together with the image series it was drawn on (the
*reference*). Each ROI becomes a voxel mask on that series' grid.

Matching the reference
----------------------
* The contour image references (ContourImageSequence) must all be images of
  the reference: a missing one raises :class:`InputFormatError` (wrong or
  incomplete series).
* The structure set's Frame of Reference must be the reference's; a
  different one raises :class:`GeometryError`, unless every referenced image
  is present in the reference (the structures were demonstrably drawn on
  those images and only the UID is inconsistent): then a warning.
* Contours without image references are placed by position alone.

Rasterisation
-------------
Contour points go to index space through the inverse of the reference affine
(so oblique and tilted series work). A contour must lie in one slice plane:
its slice is the nearest ``k``; contours more than 0.25 slice from a slice
plane, or not parallel to the slices, are skipped with a warning (putting them
on the nearest slice could cancel a neighbour under the XOR rule). Each slice
is filled with the even-odd rule applied to all edges of all that ROI's
contours on the slice, which is the XOR of the individual polygons: nested
contours become holes, disjoint ones islands. A voxel is inside when its
centre is (edges use a half-open rule, so shared edges are not counted
twice). Both hole conventions read alike: a hole as its own contour, or a
keyhole (one polygon per region, the hole joined to its outline by a
zero-width channel walked out and back): every edge is taken from its lower
to its upper end before its crossings are computed, so the channel's two
copies cross each row at bit-identical points and cancel, even where the
channel runs through a pixel centre. Contours with fewer than 3 points, and non-closed contour types
(POINT, OPEN_PLANAR...) are skipped with a warning; ROIs without contours are
reported in the warnings, not raised.

API
---
* :func:`load_rtstruct_rois`: one ``kind="mask"`` volume per ROI, cropped to
  the ROI's bounding box (affine shifted to the crop origin; ``meta`` has
  ``crop_offset``, ``grid_shape``, ``grid_affine``). Value 1 is the ROI:
  ``label_names``/``label_colors`` are keyed by 1; ``meta["label"]`` is the
  ROI Number, ``meta["name"]`` the ROI Name, ``meta["color"]`` its
  ROIDisplayColor.
* :func:`load_rtstruct`: a ``kind="labels"`` volume on the full reference grid
  (voxel value = ROI Number, names/colours keyed by ROI Number) when no two
  ROIs overlap; otherwise (BODY containing the organs is the usual case) the
  list of :func:`load_rtstruct_rois`, since a label map cannot hold overlaps.
* :func:`rtstruct_rois` / :func:`rtstruct_label_table`: the ROIs of a file,
  header only, no reference needed.

Per-file warnings go into ``meta["warnings"]`` of the returned volume or of
the first volume of a list. No patient or operator attribute is copied.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import EmptyResultError, GeometryError, InputFormatError, InputNotFoundError, UsageError
from .common import combine_masks
from .label_table import LabelTable, default_color
from ..model import Volume

RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
#: A contour plane farther than this (in slices) from every slice is skipped.
PLANE_TOL = 0.25
CLOSED_TYPES = ("CLOSED_PLANAR", "CLOSED_PLANAR_XOR")


# ----------------------------------------------------------------- reading
def _read(path: str | Path):
    import pydicom
    from pydicom.errors import InvalidDicomError

    path = Path(path)
    if not path.exists():
        raise InputNotFoundError(f"{path} not found")
    if path.is_dir():
        found = []
        for f in sorted(p for p in path.iterdir() if p.is_file()):
            try:
                ds = pydicom.dcmread(f, stop_before_pixels=True, specific_tags=["SOPClassUID", "Modality"])
            except (InvalidDicomError, OSError, ValueError, EOFError):
                continue
            if str(ds.get("SOPClassUID", "")) == RTSTRUCT_SOP_CLASS or ds.get("Modality") == "RTSTRUCT":
                found.append(f)
        if len(found) != 1:
            what = "no RTSTRUCT" if not found else f"{len(found)} RTSTRUCT files"
            raise InputFormatError(f"{path} holds {what}; give the RTSTRUCT file itself")
        path = found[0]
    from .dicom_scan import parse_all

    try:
        ds = pydicom.dcmread(path)
        parse_all(ds)  # pydicom decodes lazily: corrupt values must fail here, not mid-rasterisation
    except Exception as exc:  # noqa: BLE001 - pydicom raises a dozen types on corrupt files
        raise InputFormatError(f"{path} is not a readable DICOM file ({type(exc).__name__})") from None
    if str(ds.get("SOPClassUID", "")) != RTSTRUCT_SOP_CLASS and ds.get("Modality") != "RTSTRUCT":
        raise InputFormatError(f"{path} is not an RTSTRUCT (modality {ds.get('Modality', 'unknown')})")
    return ds, path


def _color(value, number: int) -> tuple[int, int, int]:
    try:
        rgb = [int(round(float(v))) for v in value]
        if len(rgb) == 3 and all(0 <= v <= 255 for v in rgb):
            return tuple(rgb)  # type: ignore[return-value]
    except (TypeError, ValueError):
        pass
    return default_color(number)


def _roi_table(ds) -> list[dict]:
    """ROI number, name, colour, frame of reference and contours, file order."""
    rois: dict[int, dict] = {}
    for item in ds.get("StructureSetROISequence", []):
        try:
            number = int(item.ROINumber)
        except (AttributeError, TypeError, ValueError):
            continue
        rois[number] = {
            "number": number,
            "name": str(item.get("ROIName", "") or f"ROI_{number}"),
            "frame_of_reference_uid": str(item.get("ReferencedFrameOfReferenceUID", "") or ""),
            "color": None,
            "contours": [],
        }
    for item in ds.get("ROIContourSequence", []):
        try:
            number = int(item.ReferencedROINumber)
        except (AttributeError, TypeError, ValueError):
            continue
        roi = rois.setdefault(
            number, {"number": number, "name": f"ROI_{number}", "frame_of_reference_uid": "", "color": None, "contours": []}
        )
        if item.get("ROIDisplayColor") is not None:
            roi["color"] = _color(item.ROIDisplayColor, number)
        roi["contours"] = list(item.get("ContourSequence", []) or [])
    for item in ds.get("RTROIObservationsSequence", []):
        try:
            number = int(item.ReferencedROINumber)
        except (AttributeError, TypeError, ValueError):
            continue
        if number in rois and item.get("RTROIInterpretedType"):
            rois[number]["interpreted_type"] = str(item.RTROIInterpretedType)
    for roi in rois.values():
        if roi["color"] is None:
            roi["color"] = default_color(roi["number"])
    return list(rois.values())


def rtstruct_rois(path: str | Path) -> list[dict]:
    """The ROIs of an RTSTRUCT, without needing its reference series.

    Returns
    -------
    list of dict
        ``number``, ``name``, ``color`` (RGB), ``n_contours``, and
        ``interpreted_type`` when given (ORGAN, PTV, EXTERNAL...), file order.
    """
    ds, _ = _read(path)
    out = []
    for roi in _roi_table(ds):
        entry = {k: roi[k] for k in ("number", "name", "color")}
        entry["n_contours"] = len(roi["contours"])
        if "interpreted_type" in roi:
            entry["interpreted_type"] = roi["interpreted_type"]
        out.append(entry)
    return out


def rtstruct_label_table(path: str | Path) -> LabelTable:
    """ROI Number -> ROI Name / ROIDisplayColor, header only."""
    rois = rtstruct_rois(path)
    return LabelTable({r["number"]: r["name"] for r in rois}, {r["number"]: r["color"] for r in rois}, Path(path).name)


# ----------------------------------------------------------------- reference
def _referenced_series_uids(ds) -> list[str]:
    uids = []
    for fr in ds.get("ReferencedFrameOfReferenceSequence", []):
        for study in fr.get("RTReferencedStudySequence", []):
            for series in study.get("RTReferencedSeriesSequence", []):
                if series.get("SeriesInstanceUID"):
                    uids.append(str(series.SeriesInstanceUID))
    return uids


def _contour_refs(contour) -> list[str]:
    return [str(r.ReferencedSOPInstanceUID) for r in contour.get("ContourImageSequence", []) if r.get("ReferencedSOPInstanceUID")]


def _check_reference(reference, ds, rois: list[dict], refs: set[str], warnings: list[str]) -> Volume:
    """The reference image (a loaded Volume), checked against the RTSTRUCT."""
    if reference is None:
        raise UsageError(
            "an RTSTRUCT holds contours only, not a voxel grid; give the image series it was drawn on "
            "as the reference (--reference FOLDER)"
        )
    if not isinstance(reference, Volume):
        raise TypeError("the reference must be a loaded Volume (mcube.io.load.load_reference loads one)")
    _check_match(ds, rois, _uids(reference.meta.get("sop_instance_uids")),
                 str(reference.meta.get("frame_of_reference_uid") or ""), refs, warnings)
    # Mention what the loader had to repair (gaps, tilt) once, as context.
    warnings.extend(f"reference: {w}" for w in reference.meta.get("warnings", []))
    return reference


def _uids(values) -> set[str]:
    return {str(u) for u in (values or []) if u}


def choose_reference_series(rtstruct_path: str | Path, scan, folder: Path) -> str:
    """SeriesInstanceUID of the image series (of a :func:`~mcube.io.dicom_scan.scan_dicom` result)
    that the RTSTRUCT at ``rtstruct_path`` was drawn on.

    The series' headers are checked against the contours' references here,
    before any pixel is decoded, so a wrong reference fails fast.
    """
    ds, _ = _read(rtstruct_path)
    rois = _roi_table(ds)
    refs = {u for r in rois for c in r["contours"] for u in _contour_refs(c)}
    uid = _choose_series(scan, ds, refs, Path(folder))
    chosen = next(s for s in scan.series if s.series_uid == uid)
    _check_match(ds, rois, _uids(h.sop_instance_uid for h in chosen.headers),
                 str(chosen.frame_of_reference_uid or ""), refs, [])
    return uid


def _choose_series(scan, ds, refs: set[str], path: Path) -> str:
    """The reference series the RTSTRUCT was drawn on, among those found."""
    available = [s.series_uid for s in scan.series]
    for uid in _referenced_series_uids(ds):
        if uid in available:
            return uid
    if refs:
        hits = [(len(refs & {h.sop_instance_uid for h in s.headers}), s.series_uid) for s in scan.series]
        best = max(hits)
        if best[0] > 0:
            return best[1]
    rt_for = _rt_frame_of_reference(ds)
    same_for = [s.series_uid for s in scan.series if rt_for and s.frame_of_reference_uid == rt_for]
    if same_for:
        return same_for[0]
    if len(scan.series) == 1:
        return scan.series[0].series_uid
    raise UsageError(
        f"reference {path} holds {len(scan.series)} image series and none is the one the RTSTRUCT references; "
        "give the folder of the series it was drawn on"
    )


def _rt_frame_of_reference(ds) -> str:
    for fr in ds.get("ReferencedFrameOfReferenceSequence", []):
        if fr.get("FrameOfReferenceUID"):
            return str(fr.FrameOfReferenceUID)
    for roi in ds.get("StructureSetROISequence", []):
        if roi.get("ReferencedFrameOfReferenceUID"):
            return str(roi.ReferencedFrameOfReferenceUID)
    return str(ds.get("FrameOfReferenceUID", "") or "")


def _check_match(ds, rois: list[dict], ref_sops: set[str], ref_for: str, refs: set[str], warnings: list[str]) -> None:
    """Raise when the reference is not the series the contours were drawn on."""
    missing = refs - ref_sops if ref_sops else set()
    if refs and not ref_sops:
        warnings.append("the reference carries no DICOM image UIDs; contours are placed by position only")
    rt_fors = {r["frame_of_reference_uid"] for r in rois if r["frame_of_reference_uid"]} or (
        {_rt_frame_of_reference(ds)} - {""}
    )
    if ref_for and rt_fors and ref_for not in rt_fors:
        if refs and ref_sops and not missing:
            warnings.append(
                "the RTSTRUCT names another Frame of Reference than its reference images, but every image it "
                "references is in the reference series; using that series"
            )
        else:
            raise GeometryError(
                "the RTSTRUCT is in another Frame of Reference than the reference series (different patient "
                "space); give the image series the structures were drawn on"
            )
    if missing:
        raise InputFormatError(
            f"the RTSTRUCT contours reference {len(missing)} image(s) that are not in the reference series "
            f"({len(refs) - len(missing)} of {len(refs)} found); give the complete series they were drawn on"
        )


# ----------------------------------------------------------------- rasterising
def _fill_even_odd(polygons: list[np.ndarray], i0: int, ni: int, j0: int, nj: int) -> np.ndarray:
    """Even-odd fill of polygons (each (M, 2) of (i, j) indices) at pixel centres.

    Returns a bool array (ni, nj) for pixel centres ``i0..i0+ni-1`` x
    ``j0..j0+nj-1``. The parity of crossings over all edges of all polygons
    is the XOR of their individual fills. A centre counts a crossing when the
    edge spans its row half-open (``min_j <= j < max_j``) and crosses strictly
    left of it, so a pixel on an edge shared by two contours is counted once.
    """
    a = np.concatenate(polygons)
    b = np.concatenate([np.roll(p, -1, axis=0) for p in polygons])
    keep = a[:, 1] != b[:, 1]  # horizontal edges never cross a row
    a, b = a[keep], b[keep]
    # Each edge from its lower to its upper end: an edge walked both ways (the channel of a
    # keyhole) then gives bit-identical crossings that cancel, even through a pixel centre.
    flip = a[:, 1] > b[:, 1]
    a, b = np.where(flip[:, None], b, a), np.where(flip[:, None], a, b)
    if a.size == 0:
        return np.zeros((ni, nj), dtype=bool)
    lo_j = np.minimum(a[:, 1], b[:, 1])
    hi_j = np.maximum(a[:, 1], b[:, 1])
    first = np.maximum(np.ceil(lo_j), j0).astype(np.int64)
    last = np.minimum(np.ceil(hi_j) - 1, j0 + nj - 1).astype(np.int64)
    count = np.maximum(last - first + 1, 0)
    edge = np.repeat(np.arange(a.shape[0]), count)
    if edge.size == 0:
        return np.zeros((ni, nj), dtype=bool)
    starts = np.repeat(np.cumsum(count) - count, count)
    rows = first[edge] + (np.arange(edge.size) - starts)
    t = (rows - a[edge, 1]) / (b[edge, 1] - a[edge, 1])
    x = a[edge, 0] + t * (b[edge, 0] - a[edge, 0])
    # First pixel centre strictly right of the crossing, in crop columns.
    col = np.clip(np.floor(x).astype(np.int64) + 1 - i0, 0, ni)
    toggles = np.bincount((rows - j0) * (ni + 1) + col, minlength=nj * (ni + 1)).reshape(nj, ni + 1)
    inside = (np.cumsum(toggles[:, :ni], axis=1) & 1).astype(bool)
    return inside.T


def _contour_points(contour) -> np.ndarray | None:
    """ContourData as a flat float64 array, or None when absent/unparsable.

    Parsed from the raw bytes when pydicom has not converted them yet: its
    per-value DS objects cost ~2 s for a 300-contour structure set.
    """
    elem = contour.get_item("ContourData") if "ContourData" in contour else None
    if elem is None:
        return None
    value = elem.value
    try:
        if isinstance(value, (bytes, bytearray)):
            text = value.decode("ascii", "replace").replace("\\", " ").replace("\0", " ")
            return np.array(text.split(), dtype=np.float64)
        if value is None:
            return None
        if isinstance(value, (str, float, int)):
            value = [value]
        return np.asarray([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _rasterise_roi(roi: dict, inv: np.ndarray, shape: tuple[int, int, int], warnings: list[str]):
    """(mask crop uint8, offset, n_contours used) or None when nothing is left."""
    by_slice: dict[int, list[np.ndarray]] = {}
    n_short = n_open = n_off_plane = n_outside = 0
    name = roi["name"]
    for contour in roi["contours"]:
        ctype = str(contour.get("ContourGeometricType", "CLOSED_PLANAR")).upper()
        if ctype not in CLOSED_TYPES:
            n_open += 1
            continue
        pts = _contour_points(contour)
        if pts is None:
            n_short += 1
            continue
        if pts.size % 3:
            pts = pts[: pts.size - pts.size % 3]
        pts = pts.reshape(-1, 3)
        if pts.shape[0] >= 2 and np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]  # some writers repeat the first point; the polygon closes anyway
        if pts.shape[0] < 3:
            n_short += 1
            continue
        ijk = pts @ inv[:3, :3].T + inv[:3, 3]
        k = ijk[:, 2]
        k_slice = int(np.rint(k.mean()))
        if np.ptp(k) > 2 * PLANE_TOL or abs(k.mean() - k_slice) > PLANE_TOL:
            n_off_plane += 1
            continue
        if not 0 <= k_slice < shape[2]:
            n_outside += 1
            continue
        # Round so coordinates landing on a pixel centre tie-break the same
        # way whatever the floating-point noise of the inverse affine.
        by_slice.setdefault(k_slice, []).append(np.round(ijk[:, :2], 6))
    if n_outside:
        raise GeometryError(
            f"{n_outside} contour(s) of ROI {name!r} lie outside the reference series' slices; "
            "give the complete series the structures were drawn on"
        )
    if n_short:
        warnings.append(f"ROI {name!r}: skipped {n_short} contour(s) with fewer than 3 points")
    if n_open:
        warnings.append(f"ROI {name!r}: skipped {n_open} contour(s) that are not CLOSED_PLANAR")
    if n_off_plane:
        warnings.append(
            f"ROI {name!r}: skipped {n_off_plane} contour(s) not lying in a slice plane of the reference "
            f"(more than {PLANE_TOL} slice off, or tilted)"
        )
    if not by_slice:
        return None
    allpts = np.concatenate([p for polys in by_slice.values() for p in polys])
    i_lo = max(int(np.ceil(allpts[:, 0].min())), 0)
    i_hi = min(int(np.floor(allpts[:, 0].max())), shape[0] - 1)
    j_lo = max(int(np.ceil(allpts[:, 1].min())), 0)
    j_hi = min(int(np.floor(allpts[:, 1].max())), shape[1] - 1)
    k_lo, k_hi = min(by_slice), max(by_slice)
    if i_hi < i_lo or j_hi < j_lo:
        return None
    ni, nj, nk = i_hi - i_lo + 1, j_hi - j_lo + 1, k_hi - k_lo + 1
    mask = np.zeros((ni, nj, nk), dtype=np.uint8)
    for k, polys in by_slice.items():
        mask[:, :, k - k_lo] = _fill_even_odd(polys, i_lo, ni, j_lo, nj)
    n_used = sum(len(p) for p in by_slice.values())
    # Trim to the voxels actually set (holes or slivers can leave empty margins).
    nz = [np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    if any(n.size == 0 for n in nz):
        return None
    lo = [int(n[0]) for n in nz]
    hi = [int(n[-1]) + 1 for n in nz]
    mask = np.ascontiguousarray(mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    return mask, (i_lo + lo[0], j_lo + lo[1], k_lo + lo[2]), n_used


def _select_rois(rois: list[dict], wanted: Sequence[int | str] | None) -> list[dict]:
    if wanted is None:
        return rois
    by_number = {r["number"]: r for r in rois}
    table = LabelTable({r["number"]: r["name"] for r in rois})
    out, unknown = [], []
    for w in wanted:
        number = int(w) if isinstance(w, (int, np.integer)) or str(w).strip().isdigit() else table.id_for(str(w))
        if number is None or number not in by_number:
            unknown.append(str(w))
        elif by_number[number] not in out:
            out.append(by_number[number])
    if unknown:
        listing = ", ".join(f"{r['number']} ({r['name']})" for r in rois[:30])
        raise UsageError(f"ROI(s) {', '.join(unknown)} not in the RTSTRUCT; it has {listing}")
    return out


def load_rtstruct_rois(
    path: str | Path, reference: Volume | None, rois: Sequence[int | str] | None = None
) -> list[Volume]:
    """Rasterise each ROI of an RTSTRUCT onto its reference image grid.

    Parameters
    ----------
    path : path
        The RTSTRUCT file (or a folder holding exactly one).
    reference : Volume
        The image the structures were drawn on, loaded
        (:func:`mcube.io.load.load_reference` picks and loads the series of a
        folder); its ``meta["sop_instance_uids"]`` and
        ``meta["frame_of_reference_uid"]`` are checked when present (a
        NIfTI/NRRD image on the same grid is placed by position only).
    rois : sequence of int or str, optional
        ROI Numbers or ROI Names (case-insensitive) to load; default all.

    Returns
    -------
    list of Volume
        One ``kind="mask"`` uint8 volume per ROI that has voxels, in file
        order, cropped to the ROI (see the module docstring for ``meta``).
        ROIs without contours (or whose contours were all skipped) are named
        in the first volume's ``meta["warnings"]``.

    Raises
    ------
    UsageError
        No reference given, or unknown ROI asked for.
    InputNotFoundError, InputFormatError, GeometryError
        Unreadable file, reference not matching (missing images, other frame
        of reference, contours outside the series).
    EmptyResultError
        No selected ROI has any voxel.
    """
    ds, path = _read(path)
    all_rois = _roi_table(ds)
    if not all_rois:
        raise EmptyResultError(f"{path.name} defines no ROIs")
    selected = _select_rois(all_rois, rois)
    refs = {u for r in selected for c in r["contours"] for u in _contour_refs(c)}
    warnings: list[str] = []
    ref = _check_reference(reference, ds, selected, refs, warnings)
    shape = tuple(int(s) for s in ref.shape)
    inv = np.linalg.inv(ref.affine)
    if ref.meta.get("resampled"):
        warnings.append("the reference series was resampled to a regular grid; contours off its slices are skipped")
    out: list[Volume] = []
    empty: list[str] = []
    for roi in selected:
        roi_warnings: list[str] = []
        got = _rasterise_roi(roi, inv, shape, roi_warnings) if roi["contours"] else None
        if got is None:
            why = "no contours" if not roi["contours"] else "no voxels"
            empty.append(f"{roi['name']!r} ({why})")
            warnings.extend(roi_warnings)
            continue
        mask, offset, n_used = got
        affine = ref.affine.copy()
        affine[:3, 3] = ref.affine[:3, :3] @ np.asarray(offset, float) + ref.affine[:3, 3]
        meta = {
            "source": "rtstruct",
            "modality": "RTSTRUCT",
            "label": roi["number"],
            "name": roi["name"],
            "color": roi["color"],
            "n_contours": n_used,
            "crop_offset": offset,
            "grid_shape": shape,
            "grid_affine": ref.affine.tolist(),
            "series_instance_uid": str(ds.get("SeriesInstanceUID", "")),
            "sop_instance_uid": str(ds.get("SOPInstanceUID", "")),
            "frame_of_reference_uid": str(ref.meta.get("frame_of_reference_uid") or _rt_frame_of_reference(ds)),
            "reference_series_uid": ref.meta.get("series_uid"),
            "warnings": roi_warnings,
        }
        if "interpreted_type" in roi:
            meta["interpreted_type"] = roi["interpreted_type"]
        out.append(Volume(mask, affine, "mask", {1: roi["name"]}, {1: roi["color"]}, meta))
    if empty:
        warnings.append(f"ROI(s) without voxels skipped: {', '.join(empty)}")
    if not out:
        raise EmptyResultError(f"{path.name}: none of the selected ROIs has a contour on the reference grid")
    out[0].meta["warnings"][:0] = warnings
    return out


def load_rtstruct(
    path: str | Path, reference: Volume | None, rois: Sequence[int | str] | None = None
) -> Volume | list[Volume]:
    """Load an RTSTRUCT the way the pipeline meshes it by default.

    Parameters are those of :func:`load_rtstruct_rois`.

    Returns
    -------
    Volume or list of Volume
        A ``kind="labels"`` volume on the full reference grid (value = ROI
        Number; ``label_names`` / ``label_colors`` keyed by ROI Number) when
        no two ROIs overlap; otherwise the per-ROI masks of
        :func:`load_rtstruct_rois`, with the overlaps named in the first
        volume's ``meta["warnings"]``.
    """
    parts = load_rtstruct_rois(path, reference, rois)
    shape = parts[0].meta["grid_shape"]
    labels, overlaps = combine_masks([(v.meta["label"], v.data, v.meta["crop_offset"]) for v in parts], shape)
    if overlaps:
        del labels
        names = {v.meta["label"]: v.meta["name"] for v in parts}
        pairs = ", ".join(f"{names[a]!r}&{names[b]!r}" for (a, b) in sorted(overlaps)[:6])
        more = f" and {len(overlaps) - 6} more" if len(overlaps) > 6 else ""
        parts[0].meta["warnings"].insert(0, f"ROIs overlap ({pairs}{more}): loaded as one mask per ROI")
        return parts
    first = parts[0].meta
    meta = {k: v for k, v in first.items() if k not in ("label", "name", "color", "n_contours", "crop_offset", "interpreted_type")}
    meta["warnings"] = list(first["warnings"])
    for v in parts[1:]:
        meta["warnings"].extend(v.meta["warnings"])
    meta["rois"] = [
        {"number": v.meta["label"], "name": v.meta["name"], "n_contours": v.meta["n_contours"]} for v in parts
    ]
    return Volume(
        labels,
        np.asarray(first["grid_affine"], dtype=np.float64),
        "labels",
        {v.meta["label"]: v.meta["name"] for v in parts},
        {v.meta["label"]: v.meta["color"] for v in parts},
        meta,
    )
