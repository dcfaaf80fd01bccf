"""DICOM Segmentation objects (SEG): BINARY, FRACTIONAL and LABELMAP.

Geometry comes from the SEG's own frames (Plane Position / Plane Orientation /
Pixel Measures in the functional groups), never from the source images, so a
SEG loads without its CT. highdicom (>= 0.23) decodes the frames, handles the
1-bit packing of BINARY SEGs (odd-sized frames such as 23x38 pack across frame
boundaries) and stacks frames into a regular grid, filling positions that have
no frame (sparse SEGs) with background.

Two views of one file:

* :func:`load_seg_segments` always gives one volume per segment, cropped to
  the segment's bounding box (the affine is shifted to the crop origin, so
  world coordinates are unchanged): ``kind="mask"`` (uint8 0/1) or, for
  FRACTIONAL, ``kind="probability"`` (float32 scaled to 0-1 by
  MaximumFractionalValue). Value 1 is the structure: ``label_names`` and
  ``label_colors`` are keyed by 1, and ``meta["label"]`` holds the segment
  number (``meta["name"]``, ``meta["color"]`` repeat name and colour).
* :func:`load_seg` gives what the pipeline meshes by default: one exact label
  map on the SEG's full grid (``kind="labels"``, voxel value = segment number,
  names/colours keyed by segment number) when the segments are disjoint, a
  ``kind="probability"`` volume for a single FRACTIONAL segment, and otherwise
  (overlapping segments, several FRACTIONAL segments) the list of
  :func:`load_seg_segments`, because no single label map can hold them.

Per-file warnings (overlaps, empty segments) go into the ``meta["warnings"]``
of the returned volume, or of the first volume of a list.

Segment labels become ``label_names``, Recommended Display CIELab values
become ``label_colors`` (sRGB, D65, as 3D Slicer and highdicom convert them).
No patient, operator or date attribute is copied into ``meta``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import EmptyResultError, GeometryError, InputFormatError, InputNotFoundError, UsageError
from .common import combine_masks, crop_to_mask
from .label_table import LabelTable
from ..model import Volume

SEG_SOP_CLASSES = {
    "1.2.840.10008.5.1.4.1.1.66.4": "Segmentation Storage",
    "1.2.840.10008.5.1.4.1.1.66.7": "Label Map Segmentation Storage",
}


def cielab_to_rgb(value: Sequence[int]) -> tuple[int, int, int]:
    """Convert a DICOM CIELab triplet (0-65535 scaled) to sRGB 0-255.

    DICOM stores L* in 0..65535 for 0..100 and a*, b* in 0..65535 for
    -128..127. The conversion uses the D65 white point and clips colours
    outside the sRGB gamut, matching 3D Slicer and highdicom.
    """
    l_val, a_val, b_val = (float(v) for v in value)
    lightness = l_val * 100.0 / 65535.0
    a_star = a_val * 255.0 / 65535.0 - 128.0
    b_star = b_val * 255.0 / 65535.0 - 128.0
    fy = (lightness + 16.0) / 116.0
    fx = fy + a_star / 500.0
    fz = fy - b_star / 200.0
    eps, kappa = 216.0 / 24389.0, 24389.0 / 27.0

    def f_inv(t: float) -> float:
        return t**3 if t**3 > eps else (116.0 * t - 16.0) / kappa

    xyz = np.array([f_inv(fx) * 0.95047, f_inv(fy) * 1.0, f_inv(fz) * 1.08883])
    m = np.array(
        [
            [3.2404542, -1.5371385, -0.4985314],
            [-0.9692660, 1.8760108, 0.0415560],
            [0.0556434, -0.2040259, 1.0572252],
        ]
    )
    lin = np.clip(m @ xyz, 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1.0 / 2.4) - 0.055)
    return tuple(int(round(float(c) * 255.0)) for c in np.clip(srgb, 0.0, 1.0))  # type: ignore[return-value]


def _read_dataset(path: Path, stop_before_pixels: bool = False):
    import pydicom
    from pydicom.errors import InvalidDicomError

    if not path.exists():
        raise InputNotFoundError(f"{path} not found")
    if path.is_dir():
        segs = []
        for f in sorted(p for p in path.iterdir() if p.is_file()):
            try:
                ds = pydicom.dcmread(f, stop_before_pixels=True, specific_tags=["SOPClassUID"])
            except (InvalidDicomError, OSError, ValueError):
                continue
            if str(ds.get("SOPClassUID", "")) in SEG_SOP_CLASSES:
                segs.append(f)
        if len(segs) != 1:
            what = "no DICOM SEG" if not segs else f"{len(segs)} DICOM SEG files"
            raise InputFormatError(f"{path} holds {what}; give the SEG file itself")
        path = segs[0]
    from .dicom_scan import parse_all

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=stop_before_pixels)
        parse_all(ds)  # pydicom decodes lazily: corrupt values must fail here, not inside highdicom
    except Exception as exc:  # noqa: BLE001 - pydicom raises a dozen types on corrupt files
        raise InputFormatError(f"{path} is not a readable DICOM file ({type(exc).__name__})") from None
    sop_class = str(ds.get("SOPClassUID", ""))
    if sop_class not in SEG_SOP_CLASSES:
        modality = ds.get("Modality", "unknown")
        raise InputFormatError(f"{path} is not a DICOM SEG (modality {modality}); give a Segmentation object")
    return ds, path


def _segment_info(item) -> dict:
    """Descriptive, non-identifying fields of one SegmentSequence item."""
    info = {"label": str(item.get("SegmentLabel", "") or f"segment_{int(item.SegmentNumber)}")}
    if item.get("SegmentDescription"):
        info["description"] = str(item.SegmentDescription)
    if item.get("SegmentAlgorithmType"):
        info["algorithm_type"] = str(item.SegmentAlgorithmType)
    if item.get("SegmentAlgorithmName"):
        info["algorithm_name"] = str(item.SegmentAlgorithmName)
    for key, seq in (("category", "SegmentedPropertyCategoryCodeSequence"), ("type", "SegmentedPropertyTypeCodeSequence")):
        codes = item.get(seq)
        if codes:
            code = codes[0]
            info[key] = {
                "value": str(code.get("CodeValue", "")),
                "scheme": str(code.get("CodingSchemeDesignator", "")),
                "meaning": str(code.get("CodeMeaning", "")),
            }
    lab = item.get("RecommendedDisplayCIELabValue")
    if lab is not None and len(lab) == 3:
        info["color"] = cielab_to_rgb(lab)
    return info


def _segments(ds) -> dict[int, dict]:
    seq = ds.get("SegmentSequence")
    if not seq:
        raise InputFormatError("the DICOM SEG has no SegmentSequence (no segments defined)")
    out = {}
    for item in seq:
        if "SegmentNumber" not in item:
            raise InputFormatError("a DICOM SEG segment has no SegmentNumber")
        out[int(item.SegmentNumber)] = _segment_info(item)
    return out


def seg_label_table(path: str | Path) -> LabelTable:
    """The segment numbers, labels and colours of a SEG, read from its header only.

    Useful to resolve ``--labels liver`` before decoding any pixels.
    """
    ds, path = _read_dataset(Path(path), stop_before_pixels=True)
    segs = _segments(ds)
    return LabelTable(
        {n: s["label"] for n, s in segs.items() if n != 0},
        {n: s["color"] for n, s in segs.items() if n != 0 and "color" in s},
        source=path.name,
    )


def _open(path: str | Path):
    """(highdicom Segmentation, segment info, segmentation type, base meta)."""
    import highdicom as hd

    ds, path = _read_dataset(Path(path))
    segs = _segments(ds)
    try:
        seg = hd.seg.Segmentation.from_dataset(ds, copy=False)
        # Enumerated values are checked on access: a garbled one raises ValueError here.
        system = getattr(seg, "coordinate_system", None)
        system = None if system is None else str(system.value)
        seg_type = str(seg.segmentation_type.value)
    except Exception as exc:  # noqa: BLE001 - highdicom raises IndexError, ValueError... on malformed objects
        raise InputFormatError(f"{path} is a malformed DICOM SEG: {_first_line(exc)}") from None
    if system is not None and system != "PATIENT":
        raise InputFormatError(f"{path} is a slide-microscopy SEG (no patient coordinates); only volume SEGs are supported")
    meta = {
        "source": "dicom-seg",
        "modality": "SEG",
        "segmentation_type": seg_type,
        "sop_class": SEG_SOP_CLASSES[str(ds.SOPClassUID)],
        "series_instance_uid": str(ds.get("SeriesInstanceUID", "")),
        "sop_instance_uid": str(ds.get("SOPInstanceUID", "")),
        "frame_of_reference_uid": str(ds.get("FrameOfReferenceUID", "")),
        "segments_info": segs,
        "warnings": [],
    }
    if seg_type == "FRACTIONAL":
        meta["fractional_type"] = str(ds.get("SegmentationFractionalType", ""))
        meta["max_fractional_value"] = int(ds.get("MaximumFractionalValue", 255))
    try:
        sources = seg.get_source_image_uids()
        meta["source_series_uids"] = sorted({str(s[1]) for s in sources})
    except (AttributeError, KeyError, ValueError):
        pass
    return seg, segs, seg_type, meta, path


def _first_line(exc: Exception) -> str:
    if isinstance(exc, KeyError) and exc.args:
        # pydicom raises KeyError(tag) for a missing attribute: name it.
        from pydicom.datadict import keyword_for_tag
        from pydicom.tag import Tag

        try:
            tag = Tag(exc.args[0])
            return f"missing attribute {keyword_for_tag(tag) or tag}"
        except (ValueError, TypeError, OverflowError):
            pass
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:200]


def _get_volume(seg, path: Path, **kwargs):
    try:
        return seg.get_volume(**kwargs)
    except RuntimeError as exc:
        if "overlap" in str(exc):
            raise
        raise GeometryError(f"{path}: SEG frames do not form a regular 3-D grid ({_first_line(exc)})") from None
    except (ValueError, KeyError, IndexError, AttributeError, TypeError) as exc:  # missing/garbled attributes
        msg = _first_line(exc)
        if "spacing" in msg or "regular" in msg or "position" in msg or "orientation" in msg or "volume" in msg:
            raise GeometryError(f"{path}: SEG frames do not form a regular 3-D grid ({msg})") from None
        raise InputFormatError(f"{path}: cannot decode the SEG frames ({msg})") from None


def _to_ijk(hvol) -> tuple[np.ndarray, np.ndarray]:
    """highdicom arrays are (slice, row, column[, channel]); mcube is (column, row, slice)."""
    arr = hvol.array
    if arr.ndim == 4:
        arr = arr[..., 0]
    # A transposed view, no copy: data[i, j, k] = arr[k, j, i].
    data = arr.transpose(2, 1, 0)
    affine = np.asarray(hvol.affine, dtype=np.float64)[:, [2, 1, 0, 3]]
    if np.linalg.det(affine[:3, :3]) < 0:
        # highdicom may stack frames against the row x column normal; run k
        # along it instead (still a view) so the grid is right-handed.
        data = data[:, :, ::-1]
        affine[:3, 3] += affine[:3, 2] * (data.shape[2] - 1)
        affine[:3, 2] *= -1.0
    return data, affine


def _select(segs: dict[int, dict], segments: Sequence[int] | None, path: Path) -> list[int]:
    available = sorted(n for n in segs if n != 0)
    if segments is None:
        if not available:
            raise EmptyResultError(f"{path} defines no segments besides background")
        return available
    wanted = [int(s) for s in segments]
    missing = [s for s in wanted if s not in available]
    if missing:
        defined = ", ".join(f"{n} ({segs[n]['label']})" for n in available)
        raise UsageError(f"segment(s) {', '.join(map(str, missing))} not defined in {path.name}; it defines {defined}")
    return wanted


def _describe(n: int, segs: dict[int, dict]) -> str:
    return f"{n} ({segs[n]['label']})"


def _names_colors(segs: dict[int, dict], numbers: Sequence[int]):
    names = {n: segs[n]["label"] for n in numbers}
    colors = {n: segs[n]["color"] for n in numbers if "color" in segs[n]}
    return names, colors


def _structure_meta(meta: dict, n: int, segs: dict[int, dict], offset, grid_shape, grid_affine) -> dict:
    vmeta = {k: v for k, v in meta.items() if k not in ("segments_info", "warnings")}
    vmeta.update(
        label=n,
        name=segs[n]["label"],
        color=segs[n].get("color"),
        segment_info=segs[n],
        crop_offset=tuple(int(o) for o in offset),
        grid_shape=tuple(int(g) for g in grid_shape),
        grid_affine=np.asarray(grid_affine, dtype=float).tolist(),
        warnings=[],
    )
    return vmeta


def load_seg_segments(path: str | Path, segments: Sequence[int] | None = None, *, crop: bool = True) -> list[Volume]:
    """Load each segment of a DICOM SEG as its own volume.

    Parameters
    ----------
    path : path
        The SEG file (or a folder holding exactly one SEG).
    segments : sequence of int, optional
        Segment numbers to load (default: all but a LABELMAP background 0).
    crop : bool
        Crop each segment to its bounding box (affine shifted accordingly;
        ``meta["crop_offset"]`` = index of the first voxel in the SEG grid,
        ``meta["grid_shape"]`` / ``meta["grid_affine"]`` = the full grid).

    Returns
    -------
    list of Volume
        One per non-empty segment, in segment-number order: ``kind="mask"``
        (uint8 0/1) or ``"probability"`` (float32 0-1) for FRACTIONAL.
        Empty segments are left out and named in the first volume's
        ``meta["warnings"]``.

    Raises
    ------
    InputNotFoundError, InputFormatError, GeometryError, UsageError
    EmptyResultError
        Every selected segment is empty.
    """
    seg, segs, seg_type, meta, path = _open(path)
    numbers = _select(segs, segments, path)
    out: list[Volume] = []
    empty: list[str] = []
    for n in numbers:
        if seg_type == "LABELMAP":
            hvol = _get_volume(seg, path, segment_numbers=[n], combine_segments=True, relabel=True)
        else:
            hvol = _get_volume(seg, path, segment_numbers=[n], rescale_fractional=True)
        data, grid_affine = _to_ijk(hvol)
        grid_shape = data.shape
        if seg_type == "FRACTIONAL":
            data, kind = data.astype(np.float32, copy=False), "probability"
        else:
            data, kind = (data if data.dtype == np.uint8 and data.max() <= 1 else (data != 0).astype(np.uint8)), "mask"
        affine, offset = grid_affine, (0, 0, 0)
        if crop:
            cropped = crop_to_mask(data, grid_affine)
            if cropped is None:
                empty.append(_describe(n, segs))
                continue
            data, affine, offset = cropped
        elif not data.any():
            empty.append(_describe(n, segs))
            continue
        color = segs[n].get("color")
        out.append(
            Volume(
                data=data,
                affine=affine,
                kind=kind,
                label_names={1: segs[n]["label"]},
                label_colors={1: color} if color else {},
                meta=_structure_meta(meta, n, segs, offset, grid_shape, grid_affine),
            )
        )
    if not out:
        raise EmptyResultError(f"{path.name}: the selected segment(s) {', '.join(empty)} hold no voxels")
    if empty:
        out[0].meta["warnings"].append(f"empty segment(s) skipped: {', '.join(empty)}")
    return out


def load_seg(path: str | Path, segments: Sequence[int] | None = None) -> Volume | list[Volume]:
    """Load a DICOM SEG the way the pipeline meshes it by default.

    Parameters
    ----------
    path : path
        The SEG file (or a folder holding exactly one SEG).
    segments : sequence of int, optional
        Segment numbers to load (default: all).

    Returns
    -------
    Volume or list of Volume
        * disjoint segments (BINARY, LABELMAP): one ``kind="labels"`` volume on
          the SEG grid, voxel value = segment number, exact;
        * one FRACTIONAL segment: one ``kind="probability"`` volume, 0-1;
        * overlapping segments, or several FRACTIONAL ones: the per-segment
          list of :func:`load_seg_segments` (a label map would lose voxels),
          with the overlap named in the first volume's ``meta["warnings"]``.

    Raises
    ------
    InputNotFoundError, InputFormatError, GeometryError, UsageError, EmptyResultError
    """
    seg, segs, seg_type, meta, path = _open(path)
    numbers = _select(segs, segments, path)
    names, colors = _names_colors(segs, numbers)
    if seg_type == "FRACTIONAL" and len(numbers) == 1:
        hvol = _get_volume(seg, path, segment_numbers=numbers, rescale_fractional=True)
        data, affine = _to_ijk(hvol)
        return Volume(data.astype(np.float32, copy=False), affine, "probability", names, colors, meta)
    if seg_type != "FRACTIONAL":
        try:
            kwargs = {"relabel": False} if seg_type == "LABELMAP" else {}
            hvol = _get_volume(seg, path, segment_numbers=numbers, combine_segments=True, **kwargs)
        except RuntimeError:
            hvol = None  # segments overlap: per-segment volumes below
        if hvol is not None:
            data, affine = _to_ijk(hvol)
            if seg_type == "LABELMAP":
                data = _drop_undefined(data, set(numbers), meta)
            return Volume(data, affine, "labels", names, colors, meta)
    parts = load_seg_segments(path, numbers, crop=True)
    if seg_type == "FRACTIONAL":
        note = "several FRACTIONAL segments: loaded as one probability volume per segment"
    else:
        _, overlaps = combine_masks([(v.meta["label"], v.data, v.meta["crop_offset"]) for v in parts], parts[0].meta["grid_shape"])
        pairs = ", ".join(f"{a}&{b} ({c} voxels)" for (a, b), c in sorted(overlaps.items())[:6])
        note = f"segments overlap ({pairs}): loaded as one mask per segment"
    parts[0].meta["warnings"].insert(0, note)
    return parts


def _drop_undefined(data: np.ndarray, defined: set[int], meta: dict) -> np.ndarray:
    """Zero LABELMAP values that name no selected segment.

    Such values are padding (Pixel Padding Value, e.g. the filler of absent
    frames) or unselected segments; left in, they would become spurious
    structures under ``--labels all``.
    """
    from .common import present_labels

    extra = [v for v in present_labels(data) if v not in defined]
    if not extra:
        return data
    data = np.array(data)  # writable copy: highdicom's array may be shared
    for v in extra:
        data[data == v] = 0
    meta["warnings"].append(f"label map values with no segment were set to background: {', '.join(map(str, extra))}")
    return data
