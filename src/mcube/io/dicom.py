"""Load a DICOM image series (CT, MR, PET...) as a :class:`~mcube.model.Volume`.

Geometry
--------
Slices are ordered by their position along the slice normal
``n = row_dir x col_dir`` (from ImageOrientationPatient), never by file name
or InstanceNumber. The affine maps ``(i, j, k)`` = (column, row, slice) to
LPS millimetres::

    column 0 = IOP[0:3] * PixelSpacing[1]     (along a row)
    column 1 = IOP[3:6] * PixelSpacing[0]     (down a column)
    column 2 = (last position - first position) / (n - 1)
    column 3 = first position

so spacing comes from positions (SliceThickness is ignored) and the
determinant is positive (slices run along +n).

Irregular series: the policy
----------------------------
* **Duplicate positions** (two images within 0.01 mm): kept once when their
  pixels are identical (warning); otherwise :class:`GeometryError` naming the
  position - usually several echoes, phases or acquisitions share one series.
* **Gaps and uneven spacing** (a step deviating more than 1 % from the median):
  ``irregular="resample"`` (default) interpolates linearly onto a regular
  grid at the median spacing between the first and last slice, keeping both
  ends, with a warning naming the positions; ``irregular="error"`` raises
  :class:`GeometryError` naming the gap. A gap wider than 5 median spacings
  is refused in either mode: interpolating across it would invent anatomy
  (it usually means two separate stacks share a series).
* **Gantry tilt** (positions not along the normal): represented exactly by a
  sheared affine - column 2 is the real step vector - with a warning; no
  resampling is needed because marching cubes maps through the full affine.
  Positions must still lie on a line (within 0.1 pixel).
* **Localizer (scout) images** in the series are dropped with a warning.
* **Mixed sizes, orientations or pixel spacings** in one series:
  :class:`GeometryError` naming them.
* **Truncated or corrupt files** among good slices are skipped with a warning
  giving their count. One in the middle of the stack leaves a gap, and then
  the gap policy applies.
* Non-image objects (RTSTRUCT, SEG, RTPLAN, SR) given as the volume, empty
  folders and single 2-D slices are refused with a one-line error.

Values: RescaleSlope/Intercept are applied per slice. The result is int16
when every slope and intercept is an integer and the values fit int16, else
float32 (never float64).

Multi-frame (enhanced) CT/MR files are read frame by frame from their
PerFrameFunctionalGroupsSequence positions (or an RT-dose style
GridFrameOffsetVector), then go through the same policy.

``volume.meta`` carries provenance only, never patient names, IDs, birth
dates, accession numbers, institution or physician names: source, modality,
series_uid (None when the files have none), series_key (what ``series_uid=``
selects), study_uid, frame_of_reference_uid, series_description,
sop_instance_uids and slice_positions (one per output slice; None UID for an
interpolated slice), frame_numbers (multi-frame), rescale, transfer_syntax,
dtype, value_range, resampled, gantry_tilt_deg, n_skipped_files (non-DICOM),
n_corrupt_files, other_series as (uid, n_slices, modality), non_image_objects
(modalities) and warnings (one-line strings). pydicom's own warnings are
silenced while reading, as they can quote header values.
"""
from __future__ import annotations

import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import GeometryError, InputFormatError, InputNotFoundError, UsageError
from ..model import Volume
from .common import check_memory
from .dicom_pixels import (IMPLICIT_LE, CorruptFile, Decoder, Frame, check_pixels, fill_volume, fmt_xyz,
                           integer_rescale, is_truncated)
from .dicom_scan import (
    DicomScan,
    SeriesInfo,
    SliceHeader,
    is_dicom,
    quiet_pydicom,
    scan_dicom,
)

__all__ = ["is_dicom", "scan_dicom", "load_dicom", "describe_series", "DicomScan", "SeriesInfo"]

DUPLICATE_TOL_MM = 0.01   # two slices closer than this along the normal are "the same"
SPACING_REL_TOL = 0.01    # step deviating > 1 % of the median is irregular
ORIENTATION_TOL = 1e-3    # IOP component difference treated as another orientation
TILT_WARN_DEG = 0.01      # tilt below this is rounding in the positions
LINE_TOL_PIXELS = 0.1     # slice origins must lie on a line to this fraction of a pixel
MAX_GAP_STEPS = 5.0       # wider gaps are not interpolated: that would invent anatomy


@dataclass
class _Plan:
    slots: list[list[Frame]]               # unique positions in order, duplicates grouped
    targets: list[tuple[int, int, float]]   # per output slice: slot a, slot b, weight of b
    affine: np.ndarray
    positions: np.ndarray                   # (n_out, 3) LPS of each output slice origin
    warnings: list[str] = field(default_factory=list)
    tilt_deg: float = 0.0
    resampled: bool = False


def _fmt_iop(o) -> str:
    return "(" + ",".join(f"{v:.3g}" for v in o) + ")"


# ---------------------------------------------------------------------------
# Frames and their geometry
# ---------------------------------------------------------------------------
def _fg_item(fg, seq: str):
    if fg is not None and seq in fg and len(fg[seq].value):
        return fg[seq].value[0]
    return None


def _frames_of(header: SliceHeader) -> list[Frame]:
    """Every 2-D frame of one file with its own position and rescale."""
    if header.n_frames <= 1:
        if header.position is None or header.orientation is None:
            return []
        if header.pixel_spacing is None:
            raise GeometryError(f"{header.path} has no PixelSpacing; it cannot be placed in patient space")
        return [Frame(header, None, np.array(header.position), np.array(header.orientation),
                       header.pixel_spacing, header.slope, header.intercept)]
    ds = header.dataset
    shared = _fg_item(ds, "SharedFunctionalGroupsSequence")
    per_frame = ds.get("PerFrameFunctionalGroupsSequence")
    frames = []
    if per_frame is not None and len(per_frame) == header.n_frames:
        for f, fg in enumerate(per_frame):
            def pick(seq, key, n, fg=fg):
                for group in (fg, shared):
                    item = _fg_item(group, seq)
                    if item is not None and key in item:
                        vals = item[key].value
                        try:
                            return tuple(float(v) for v in vals) if n > 1 else float(vals)
                        except (TypeError, ValueError):
                            return None  # malformed: treated as absent
                return None
            pos = pick("PlanePositionSequence", "ImagePositionPatient", 3)
            iop = pick("PlaneOrientationSequence", "ImageOrientationPatient", 6) or header.orientation
            ps = pick("PixelMeasuresSequence", "PixelSpacing", 2) or header.pixel_spacing
            slope = pick("PixelValueTransformationSequence", "RescaleSlope", 1)
            intercept = pick("PixelValueTransformationSequence", "RescaleIntercept", 1)
            if pos is None or iop is None or ps is None:
                raise InputFormatError(
                    f"{header.path}: multi-frame image without per-frame position, orientation "
                    "or pixel spacing; it cannot be placed in patient space"
                )
            frames.append(Frame(header, f, np.array(pos), np.array(iop), ps,
                                 header.slope if slope is None else slope,
                                 header.intercept if intercept is None else intercept))
        return frames
    offsets = ds.get("GridFrameOffsetVector")
    if (offsets is not None and len(offsets) == header.n_frames and header.position
            and header.orientation and header.pixel_spacing):
        # RT-dose style: frame planes at offsets along the normal from the first.
        iop = np.array(header.orientation)
        normal = np.cross(iop[:3], iop[3:])
        normal /= np.linalg.norm(normal)
        return [Frame(header, f, np.array(header.position) + float(o) * normal, iop,
                       header.pixel_spacing, header.slope, header.intercept)
                for f, o in enumerate(offsets)]
    raise InputFormatError(
        f"{header.path}: multi-frame image without per-frame positions "
        "(PerFrameFunctionalGroupsSequence); this kind of file is not supported"
    )


def _consistent_frames(frames: list[Frame], warnings: list[str]) -> list[Frame]:
    """Keep frames of one size/orientation/spacing; refuse real mixtures."""
    # Scout/localizer images sometimes share the series: never part of the stack.
    localizers = [fr for fr in frames if "LOCALIZER" in fr.header.image_type]
    if localizers and len(localizers) < len(frames):
        frames = [fr for fr in frames if "LOCALIZER" not in fr.header.image_type]
        warnings.append(f"ignored {len(localizers)} localizer image(s) in the series")

    groups: dict[tuple, list[Frame]] = {}
    for fr in frames:
        key = (fr.header.rows, fr.header.cols)
        # Orientation: compare with a tolerance, not exact equality of strings.
        for (size, iop), members in groups.items():
            if size == key and np.max(np.abs(np.array(iop) - fr.orientation)) <= ORIENTATION_TOL:
                members.append(fr)
                break
        else:
            groups[(key, tuple(fr.orientation))] = [fr]
    if len(groups) > 1:
        ordered = sorted(groups.items(), key=lambda kv: -len(kv[1]))
        main_key, main = ordered[0]
        (size_a, iop_a), (size_b, iop_b) = main_key, ordered[1][0]
        if size_a != size_b:
            what = (f"image sizes {size_a[1]}x{size_a[0]} ({len(main)} slices) and "
                    f"{size_b[1]}x{size_b[0]} ({len(ordered[1][1])} slices)")
        else:
            what = (f"orientations {_fmt_iop(iop_a)} ({len(main)} slices) and "
                    f"{_fmt_iop(iop_b)} ({len(ordered[1][1])} slices)")
        raise GeometryError(f"series mixes {what}; split the folder so each series is one stack")
    ps0 = np.array(frames[0].pixel_spacing)
    for fr in frames:
        if np.max(np.abs(np.array(fr.pixel_spacing) - ps0)) > 1e-4 * ps0.max():
            raise GeometryError(
                f"series mixes pixel spacings {ps0[0]:.6g}x{ps0[1]:.6g} and "
                f"{fr.pixel_spacing[0]:.6g}x{fr.pixel_spacing[1]:.6g} mm; it is not one volume"
            )
    return frames


def _plan(frames: list[Frame], irregular: str, n_corrupt: int) -> _Plan:
    """Order frames, group duplicates and decide the output grid."""
    warnings: list[str] = []
    iop = frames[0].orientation
    normal = np.cross(iop[:3], iop[3:])
    normal /= np.linalg.norm(normal)
    for fr in frames:
        fr.depth = float(fr.position @ normal)
    frames = sorted(frames, key=lambda fr: fr.depth)

    slots: list[list[Frame]] = []
    for fr in frames:
        if slots and fr.depth - slots[-1][0].depth < DUPLICATE_TOL_MM:
            if np.linalg.norm(fr.position - slots[-1][0].position) > 10 * DUPLICATE_TOL_MM:
                raise GeometryError(
                    f"two slices lie in the same plane at {fmt_xyz(fr.position)} and "
                    f"{fmt_xyz(slots[-1][0].position)} but are shifted in-plane; not one volume"
                )
            slots[-1].append(fr)
        else:
            slots.append([fr])
    if len(slots) < 2:
        raise InputFormatError(
            "series holds a single 2-D slice; a volume needs at least 2 slices"
            + (" (all images share one position)" if len(frames) > 1 else "")
        )

    first = slots[0][0]
    iop, ps = first.orientation, first.pixel_spacing
    depths = np.array([s[0].depth for s in slots])
    pos = np.array([s[0].position for s in slots])
    steps = np.diff(depths)
    median = float(statistics.median(steps.tolist()))  # np.median imports numpy.ma (10 ms)
    bad = np.flatnonzero(np.abs(steps - median) > SPACING_REL_TOL * median)

    # Origins must lie on a line (tilted or not): residual from the end-to-end chord.
    chord = pos[-1] - pos[0]
    frac = (depths - depths[0]) / (depths[-1] - depths[0])
    residual = np.linalg.norm(pos - (pos[0] + frac[:, None] * chord), axis=1)
    worst = int(np.argmax(residual))
    if residual[worst] > LINE_TOL_PIXELS * min(ps):
        raise GeometryError(
            f"slice positions do not lie on a line: the slice at {fmt_xyz(pos[worst])} is "
            f"{residual[worst]:.3g} mm off; the series cannot be one regular volume"
        )

    resampled = False
    if len(bad):
        pieces = []
        for b in bad[:3]:
            kind = "gap" if steps[b] > median else "short step"
            pieces.append(f"{kind} of {steps[b]:.4g} mm between slices at "
                          f"{fmt_xyz(pos[b])} and {fmt_xyz(pos[b + 1])}")
        if len(bad) > 3:
            pieces.append(f"and {len(bad) - 3} more")
        desc = "; ".join(pieces)
        corrupt = f" ({n_corrupt} corrupt file(s) were skipped)" if n_corrupt else ""
        widest = float(steps.max() / median)
        if widest > MAX_GAP_STEPS and irregular != "error":
            raise GeometryError(
                f"a gap of {steps.max():.4g} mm ({widest:.3g} slice spacings) is too wide to "
                f"interpolate: {desc}{corrupt}; the folder may hold separate stacks"
            )
        if irregular == "error":
            raise GeometryError(
                f"uneven slice spacing (median {median:.4g} mm): {desc}{corrupt}; "
                "load with irregular='resample' (the default) to interpolate onto a regular grid"
            )
        n_out = int(round((depths[-1] - depths[0]) / median)) + 1
        targets_depth = np.linspace(depths[0], depths[-1], n_out)
        targets = []
        for t in targets_depth:
            b = int(np.clip(np.searchsorted(depths, t), 1, len(depths) - 1))
            a = b - 1
            w = (t - depths[a]) / (depths[b] - depths[a])
            if w < 1e-6:
                targets.append((a, a, 0.0))
            elif w > 1 - 1e-6:
                targets.append((b, b, 0.0))
            else:
                targets.append((a, b, float(w)))
        n_interp = sum(1 for _, _, w in targets if w > 0)
        warnings.append(
            f"uneven slice spacing (median {median:.4g} mm): {desc}{corrupt}; resampled linearly "
            f"to {n_out} slices at {(depths[-1] - depths[0]) / (n_out - 1):.4g} mm "
            f"({n_interp} interpolated)"
        )
        resampled = True
    else:
        n_out = len(slots)
        targets = [(s, s, 0.0) for s in range(n_out)]

    step = chord / (n_out - 1)
    tilt = float(np.degrees(np.arccos(np.clip(abs(step @ normal) / np.linalg.norm(step), 0, 1))))
    if tilt > TILT_WARN_DEG:
        warnings.append(
            f"gantry tilt of {tilt:.3g} degrees: kept exactly with a sheared affine (no resampling)"
        )
    affine = np.eye(4)
    affine[:3, 0] = iop[:3] * ps[1]
    affine[:3, 1] = iop[3:] * ps[0]
    affine[:3, 2] = step
    affine[:3, 3] = pos[0]
    positions = pos[0] + np.arange(n_out)[:, None] * step
    return _Plan(slots, targets, affine, positions, warnings, tilt, resampled)


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------
def _non_image_error(obj, where: Path) -> InputFormatError:
    if obj.modality == "RTSTRUCT":
        hint = "read it with `mcube extract FILE --reference CT_FOLDER` (the CT series it was drawn on)"
    elif obj.modality == "SEG":
        hint = "pass the SEG file itself to `mcube extract` (it is read directly)"
    else:
        hint = "point mcube at the image series folder instead"
    return InputFormatError(f"{where} holds {obj.description} ({obj.modality}), not an image series; {hint}")


def _select_series(scan: DicomScan, path: Path, series_uid: str | None) -> tuple[SeriesInfo, list[str]]:
    warnings: list[str] = []
    if not scan.series:
        if scan.non_image:
            modalities = sorted({o.modality for o in scan.non_image})
            target = next((o for o in scan.non_image if o.path == path), None) or scan.non_image[0]
            err = _non_image_error(target, path)
            if len(modalities) > 1:
                err = InputFormatError(f"{err} (found only {', '.join(modalities)} objects)")
            raise err
        extra = f" ({scan.n_skipped} non-DICOM file(s) skipped)" if scan.n_skipped else ""
        if scan.unreadable:
            raise InputFormatError(
                f"no readable DICOM image in {path}: {len(scan.unreadable)} file(s) look like DICOM "
                f"but are corrupt or truncated{extra}"
            )
        raise InputNotFoundError(f"no DICOM image files found in {path}{extra}")
    if series_uid is not None:
        chosen = scan.get(series_uid)
        if chosen is None:
            listing = ", ".join(f"{s.series_uid} ({s.n_slices} slices, {s.modality})" for s in scan.series[:10])
            raise UsageError(f"series {series_uid} is not in {path}; available: {listing}")
    else:
        chosen = scan.series[0]
        if len(scan.series) > 1:
            others = ", ".join(f"{s.series_uid} ({s.n_slices} slices, {s.modality})" for s in scan.series[1:6])
            more = f" and {len(scan.series) - 6} more" if len(scan.series) > 6 else ""
            warnings.append(
                f"{len(scan.series)} image series found; using the largest ({chosen.n_slices} slices, "
                f"{chosen.modality}, {chosen.series_uid}); others: {others}{more}; pick another with --series UID"
            )
    return chosen, warnings


def load_dicom(
    path: str | os.PathLike,
    *,
    series_uid: str | None = None,
    irregular: str = "resample",
    scan: DicomScan | None = None,
) -> Volume:
    """Load one DICOM image series as an LPS :class:`Volume`.

    Parameters
    ----------
    path : path
        A folder (searched recursively) or one file of the series.
    series_uid : str, optional
        SeriesInstanceUID to load (or the ``no-uid:...`` key :func:`scan_dicom`
        gives series without one); by default the series with most slices.
    irregular : {"resample", "error"}
        What to do with gaps and uneven spacing (see the module docstring).
    scan : DicomScan, optional
        A scan of ``path`` already made by :func:`scan_dicom` (saves a pass).

    Returns
    -------
    Volume
        ``data`` int16 or float32 indexed [column, row, slice], Fortran-ordered
        (each slice contiguous, as nibabel returns NIfTI data); ``kind`` is
        "intensity"; ``meta`` holds non-identifying provenance.

    Raises
    ------
    InputNotFoundError
        Nothing DICOM at ``path``.
    InputFormatError
        Only non-image objects, a single slice, colour or unsupported images,
        every file corrupt.
    GeometryError
        Slices that cannot form one volume (see the module docstring).
    UsageError
        Unknown ``series_uid`` (the message lists those available) or a bad
        ``irregular``.
    ResourceError
        Not enough memory for the volume.
    """
    if irregular not in ("resample", "error"):
        raise UsageError(f"irregular must be 'resample' or 'error', got {irregular!r}")
    path = Path(path)
    with quiet_pydicom():
        if scan is None:
            scan = scan_dicom(path)
        chosen, warnings = _select_series(scan, path, series_uid)
        headers = chosen.headers
        for h in headers:
            check_pixels(h)

        frames: list[Frame] = []
        n_no_geometry = 0
        for h in headers:
            got = _frames_of(h)
            n_no_geometry += 0 if got else 1
            frames.extend(got)
        if n_no_geometry:
            if len(frames) == 0:
                raise InputFormatError(
                    f"the images in {path} have no ImagePositionPatient/ImageOrientationPatient; "
                    "they cannot be placed in patient space"
                )
            warnings.append(f"ignored {n_no_geometry} image(s) without position/orientation")
        frames = _consistent_frames(frames, warnings)

        bad = {h.path for h in headers if is_truncated(h)}
        decoder = Decoder()
        as_int = integer_rescale(frames)
        while True:
            usable = [fr for fr in frames if fr.header.path not in bad]
            if not usable:
                raise InputFormatError(f"every image file of the series in {path} is corrupt or truncated")
            n_corrupt = len(bad) + len(scan.unreadable)
            plan = _plan(usable, irregular, n_corrupt)
            check_memory((usable[0].header.cols, usable[0].header.rows, len(plan.targets)),
                         2 if as_int else 4, "the DICOM series")
            try:
                data, (lo, hi) = fill_volume(plan, decoder, (usable[0].header.rows, usable[0].header.cols), as_int)
                break
            except CorruptFile as exc:
                bad.add(exc.path)  # re-plan without it: an end slice drops, a middle one is a gap

    if not chosen.has_uid:
        warnings.append("the images carry no SeriesInstanceUID; grouped by SeriesNumber and modality")
    if bad or scan.unreadable:
        warnings.append(
            f"skipped {len(bad) + len(scan.unreadable)} truncated or corrupt DICOM file(s)"
        )
    warnings.extend(plan.warnings)
    meta = _meta(chosen, scan, plan, usable, data, warnings, len(bad) + len(scan.unreadable))
    meta["value_range"] = (lo, hi)
    return Volume(data=data, affine=plan.affine, kind="intensity", meta=meta)


def _meta(chosen, scan, plan, frames, data, warnings, n_corrupt) -> dict:
    slopes = [s[0].slope for s in plan.slots]
    intercepts = [s[0].intercept for s in plan.slots]
    uniform = len(set(slopes)) == 1 and len(set(intercepts)) == 1
    sop, frame_numbers = [], []
    for a, b, w in plan.targets:
        src = plan.slots[a][0]
        sop.append(src.header.sop_instance_uid if w == 0 else None)
        frame_numbers.append(None if (w or src.frame is None) else src.frame + 1)
    syntaxes = sorted({f.header.transfer_syntax or IMPLICIT_LE for f in frames})
    meta = {
        "source": "dicom",
        "modality": chosen.modality,
        "series_uid": chosen.series_uid if chosen.has_uid else None,
        "series_key": chosen.series_uid,  # what series_uid= / --series selects it by
        "study_uid": chosen.study_uid,
        "frame_of_reference_uid": chosen.frame_of_reference_uid,
        "series_description": chosen.series_description,
        "sop_instance_uids": sop,
        "slice_positions": [tuple(float(v) for v in p) for p in plan.positions],
        "n_skipped_files": scan.n_skipped,
        "n_corrupt_files": n_corrupt,
        "rescale": {
            "slope": slopes[0] if uniform else slopes,
            "intercept": intercepts[0] if uniform else intercepts,
            "type": frames[0].header.rescale_type or ("HU" if chosen.modality == "CT" else None),
        },
        "transfer_syntax": syntaxes[0] if len(syntaxes) == 1 else syntaxes,
        "dtype": str(data.dtype),
        "resampled": plan.resampled,
        "gantry_tilt_deg": plan.tilt_deg,
        "other_series": [(s.series_uid, s.n_slices, s.modality) for s in scan.series if s is not chosen],
        "non_image_objects": sorted(o.modality for o in scan.non_image),
        "warnings": warnings,
    }
    if any(n is not None for n in frame_numbers):
        meta["frame_numbers"] = frame_numbers
    return meta


_PHI_TAGS = ["PatientName", "PatientID", "PatientBirthDate", "PatientSex", "AccessionNumber",
             "InstitutionName", "ReferringPhysicianName", "StudyDate", "StudyDescription",
             # Also identifying (DICOM PS3.15 basic profile), shown so users can check an anonymiser:
             "OtherPatientIDs", "StudyID", "OperatorsName", "PerformingPhysicianName", "InstitutionAddress",
             "InstitutionalDepartmentName", "StationName", "PatientAddress"]


def _orientation_label(affine: np.ndarray) -> str:
    normal = np.cross(affine[:3, 0], affine[:3, 1])
    normal /= np.linalg.norm(normal)
    axis = int(np.argmax(np.abs(normal)))
    name = ("sagittal", "coronal", "axial")[axis]
    return name if abs(normal[axis]) > np.cos(np.radians(1.0)) else f"oblique (closest to {name})"


def describe_series(path: str | os.PathLike, show_phi: bool = False, *, series_uid: str | None = None) -> dict:
    """Summarise a DICOM folder or file for ``mcube info``.

    Parameters
    ----------
    path : path
        Folder or file.
    show_phi : bool
        Include patient identifiers (name, IDs, birth date, accession,
        study ID and date, institution and its address, department, station,
        referring/performing physician and operator names) under "patient".
    series_uid : str, optional
        Series to load for geometry and value range (default: the largest).

    Returns
    -------
    dict
        JSON-friendly: "series" (all found), "non_image_objects", the loaded
        series' "shape", "spacing_mm", "origin_mm", "direction", "affine",
        "orientation", "value_range" (decoded, after rescale), "dtype",
        "warnings" (none of these when the folder holds only non-image
        objects).

    Raises
    ------
    McubeError
        The series cannot be loaded (the loader's own error).
    """
    path = Path(path)
    scan = scan_dicom(path)
    out: dict = {
        "source": "dicom",
        "series": [
            {"series_uid": s.series_uid, "modality": s.modality, "n_slices": s.n_slices,
             "n_files": s.n_files, "rows": s.rows, "cols": s.cols,
             "description": s.series_description}
            for s in scan.series
        ],
        "non_image_objects": [
            {"modality": o.modality, "sop_class_uid": o.sop_class_uid, "description": o.description}
            for o in scan.non_image
        ],
        "n_skipped_files": scan.n_skipped,
        "n_unreadable_files": len(scan.unreadable),
    }
    vol = load_dicom(path, series_uid=series_uid, scan=scan) if scan.series or not scan.non_image else None
    if vol is not None:
        m = vol.meta
        out.update({
            "selected_series_uid": m["series_key"],
            "modality": m["modality"],
            "shape": list(vol.shape),
            "spacing_mm": [float(v) for v in vol.spacing],
            "origin_mm": [float(v) for v in vol.affine[:3, 3]],
            "direction": vol.direction.tolist(),
            "affine": vol.affine.tolist(),
            "orientation": _orientation_label(vol.affine),
            "gantry_tilt_deg": m["gantry_tilt_deg"],
            "dtype": m["dtype"],
            "value_range": [float(v) for v in m["value_range"]],
            "rescale": m["rescale"],
            "transfer_syntax": m["transfer_syntax"],
            "warnings": list(m["warnings"]),
        })
    if show_phi:
        out["patient"] = _identifiers(scan, out.get("selected_series_uid"))
    return out


def _identifiers(scan: DicomScan, series_uid: str | None) -> dict:
    series = scan.get(series_uid) if series_uid else (scan.series[0] if scan.series else None)
    first = series.files[0] if series else (scan.non_image[0].path if scan.non_image else None)
    return {} if first is None else file_identifiers(first)


def file_identifiers(path: str | os.PathLike) -> dict:
    """The patient identifiers one DICOM file holds (``mcube info --show-phi`` only)."""
    import pydicom

    with quiet_pydicom():
        ds = pydicom.dcmread(path, force=True, stop_before_pixels=True, specific_tags=_PHI_TAGS)
    return {k: str(ds.get(k, "")) for k in _PHI_TAGS if k in ds}
