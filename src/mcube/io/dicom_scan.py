"""Find DICOM files and group them into series, reading headers only.

:func:`scan_dicom` is the discovery half of the DICOM loader (batch discovery
and ``mcube info`` use it on its own); :mod:`mcube.io.dicom` turns one series
into a :class:`~mcube.model.Volume`.

Only the tags needed for grouping, geometry and pixel layout are parsed
(``specific_tags``), so patient identifiers are never even read here.
"""
from __future__ import annotations

import contextlib
import logging
import os
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from ..errors import InputFormatError, InputNotFoundError
from .dicom_header import read_header_lean

#: Modalities that never hold an image volume.
NON_IMAGE_MODALITIES = {
    "RTSTRUCT": "an RT structure set (contours)",
    "RTPLAN": "an RT plan (no image data)",
    "RTDOSE": "an RT dose grid",
    "RTRECORD": "an RT treatment record (no image data)",
    "SEG": "a DICOM SEG segmentation",
    "SR": "a structured report (no image data)",
    "KO": "a key object selection (no image data)",
    "PR": "a presentation state (no image data)",
    "REG": "a spatial registration (no image data)",
    "DOC": "an encapsulated document (no image data)",
    "PLAN": "a plan (no image data)",
    "DICOMDIR": "a DICOMDIR index (it only lists files)",
}

#: SOP class UID prefixes of non-image objects (for files with odd Modality).
_NON_IMAGE_SOP_PREFIXES = {
    "1.2.840.10008.5.1.4.1.1.481.3": "RTSTRUCT",
    "1.2.840.10008.5.1.4.1.1.481.5": "RTPLAN",
    "1.2.840.10008.5.1.4.1.1.481.8": "RTPLAN",  # RT Ion Plan
    "1.2.840.10008.5.1.4.1.1.481.2": "RTDOSE",
    "1.2.840.10008.5.1.4.1.1.66.4": "SEG",
    "1.2.840.10008.5.1.4.1.1.66": "REG",
    "1.2.840.10008.5.1.4.1.1.88": "SR",
    "1.2.840.10008.5.1.4.1.1.11": "PR",
    "1.2.840.10008.5.1.4.1.1.104": "DOC",
    "1.2.840.10008.1.3.10": "DICOMDIR",
}

#: Header tags parsed by the scan (geometry + pixel layout, no identifiers).
SCAN_TAGS = [
    "SOPClassUID", "SOPInstanceUID", "Modality", "StudyInstanceUID",
    "SeriesInstanceUID", "FrameOfReferenceUID", "SeriesDescription",
    "SeriesNumber", "ImageType", "InstanceNumber", "Rows", "Columns",
    "NumberOfFrames", "ImagePositionPatient", "ImageOrientationPatient",
    "PixelSpacing", "RescaleSlope", "RescaleIntercept", "RescaleType",
    "BitsAllocated", "BitsStored", "PixelRepresentation", "SamplesPerPixel",
    "PhotometricInterpretation", "ModalityLUTSequence", "GridFrameOffsetVector",
    "SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence",
]


def import_pydicom():
    """``import pydicom`` (one place, so readers that only may need it import it lazily)."""
    import pydicom

    return pydicom


@contextlib.contextmanager
def quiet_pydicom() -> Iterator[None]:
    """Silence pydicom's warnings and log records while reading.

    pydicom's validation warnings can quote element values (a malformed
    birth date, say); mcube reports problems in its own words instead.
    """
    logger = logging.getLogger("pydicom")
    level = logger.level
    logger.setLevel(logging.ERROR + 10)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def is_dicom(path: str | os.PathLike) -> bool:
    """True if ``path`` is a DICOM file.

    Cheap: looks for "DICM" at offset 128; for preamble-less files (bare
    datasets some old PACS exports write) the first tag must be in group
    0002 or 0008 and a header parse must find a SOP or series UID.
    """
    path = Path(path)
    try:
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    if len(head) >= 132 and head[128:132] == b"DICM":
        return True
    if len(head) < 8 or head[0:2] not in (b"\x02\x00", b"\x08\x00", b"\x00\x08"):
        return False
    try:
        pydicom = import_pydicom()

        with quiet_pydicom():
            ds = pydicom.dcmread(
                path, force=True, stop_before_pixels=True,
                specific_tags=["SOPClassUID", "SOPInstanceUID", "SeriesInstanceUID"],
            )
        return any(k in ds for k in ("SOPClassUID", "SOPInstanceUID", "SeriesInstanceUID"))
    except Exception:  # noqa: BLE001 - anything unparsable is simply not DICOM
        return False


@dataclass
class SliceHeader:
    """Per-file header values the loader needs (no identifiers)."""

    path: Path
    sop_instance_uid: str
    rows: int | None
    cols: int | None
    n_frames: int
    position: tuple[float, float, float] | None
    orientation: tuple[float, ...] | None
    pixel_spacing: tuple[float, float] | None
    slope: float
    intercept: float
    rescale_type: str | None
    image_type: tuple[str, ...]
    instance_number: int | None
    bits_allocated: int | None
    bits_stored: int | None
    pixel_representation: int
    samples_per_pixel: int
    transfer_syntax: str
    has_modality_lut: bool
    file_size: int
    pixel_offset: int | None = None   # file offset of the Pixel Data value
    pixel_length: int | None = None   # its length (0xFFFFFFFF: encapsulated)
    dataset: object = field(default=None, repr=False)  # headers of multi-frame files


@dataclass
class SeriesInfo:
    """One image series found by :func:`scan_dicom` (no patient identifiers).

    ``series_uid`` is the SeriesInstanceUID, or, for files that carry none
    (some anonymisers blank it), a stand-in ``"no-uid:<SeriesNumber>:<Modality>"``
    (plus ``":<StudyInstanceUID>"`` when known) that selects the group the
    same way; ``has_uid`` is then False.
    """

    series_uid: str
    modality: str
    n_files: int
    rows: int | None
    cols: int | None
    files: list[Path]
    study_uid: str | None = None
    frame_of_reference_uid: str | None = None
    series_description: str = ""
    n_slices: int = 0
    headers: list[SliceHeader] = field(default_factory=list, repr=False, compare=False)
    has_uid: bool = True


@dataclass
class DicomObject:
    """A non-image DICOM object (RTSTRUCT, SEG, RTPLAN, SR, ...)."""

    path: Path
    modality: str
    sop_class_uid: str
    series_uid: str | None = None
    study_uid: str | None = None
    frame_of_reference_uid: str | None = None

    @property
    def description(self) -> str:
        return NON_IMAGE_MODALITIES.get(self.modality, f"a {self.modality} object")


@dataclass
class DicomScan:
    """What a folder holds: image series (most slices first) and the rest."""

    root: Path
    series: list[SeriesInfo]
    non_image: list[DicomObject]
    n_skipped: int = 0
    unreadable: list[Path] = field(default_factory=list)
    n_files: int = 0

    def get(self, series_uid: str) -> SeriesInfo | None:
        return next((s for s in self.series if s.series_uid == series_uid), None)


def parse_all(ds) -> None:
    """Convert every raw element of ``ds`` now (recursing into sequences).

    pydicom decodes element values lazily, on first access, so a corrupt
    value (an unknown VR, a sequence item cut short) raises wherever the
    value is first read - far from the ``dcmread`` call and its error
    handling. Calling this right after ``dcmread`` moves those errors to
    where the file is read. Pixel data (group 7FE0) is left alone: it may be
    deferred and large, and its decoders report their own errors.
    """
    for tag in list(ds.keys()):
        if tag.group == 0x7FE0:
            continue
        elem = ds[tag]
        if elem.VR == "SQ":
            for item in elem.value:
                parse_all(item)


def _num(ds, key, default=None, cast=float):
    value = ds.get(key)
    if value is None or value == "":
        return default
    try:
        return cast(value)
    except (TypeError, ValueError):
        return default


def _vec(ds, key, n):
    value = ds.get(key)
    try:
        vals = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    return vals if len(vals) == n else None


def _header(path: Path, ds, size: int) -> SliceHeader:
    meta = getattr(ds, "file_meta", None)
    ts = str(meta.get("TransferSyntaxUID", "")) if meta is not None else ""
    image_type = ds.get("ImageType") or ()
    if isinstance(image_type, str):
        image_type = (image_type,)
    n_frames = _num(ds, "NumberOfFrames", 1, int) or 1
    raw = ds.get_item(0x7FE00010, keep_deferred=True)
    return SliceHeader(
        path=path,
        sop_instance_uid=str(ds.get("SOPInstanceUID", "")),
        rows=_num(ds, "Rows", None, int),
        cols=_num(ds, "Columns", None, int),
        n_frames=n_frames,
        position=_vec(ds, "ImagePositionPatient", 3),
        orientation=_vec(ds, "ImageOrientationPatient", 6),
        pixel_spacing=_vec(ds, "PixelSpacing", 2),
        slope=_num(ds, "RescaleSlope", 1.0),
        intercept=_num(ds, "RescaleIntercept", 0.0),
        rescale_type=str(ds.get("RescaleType")) if ds.get("RescaleType") else None,
        image_type=tuple(str(t).upper() for t in image_type),
        instance_number=_num(ds, "InstanceNumber", None, int),
        bits_allocated=_num(ds, "BitsAllocated", None, int),
        bits_stored=_num(ds, "BitsStored", None, int),
        pixel_representation=_num(ds, "PixelRepresentation", 0, int),
        samples_per_pixel=_num(ds, "SamplesPerPixel", 1, int),
        transfer_syntax=ts,
        has_modality_lut="ModalityLUTSequence" in ds,
        file_size=size,
        pixel_offset=getattr(raw, "value_tell", None),
        pixel_length=getattr(raw, "length", None),
        dataset=ds if n_frames > 1 else None,
    )


def _non_image_modality(ds) -> str | None:
    modality = str(ds.get("Modality", "")).upper()
    if modality in NON_IMAGE_MODALITIES:
        return modality
    sop = str(ds.get("SOPClassUID", ""))
    for prefix, mod in _NON_IMAGE_SOP_PREFIXES.items():
        if sop.startswith(prefix):
            return mod
    if "Rows" not in ds or "Columns" not in ds:
        if not sop or "Image Storage" in pydicom_uid_name(sop) or "SeriesInstanceUID" not in ds:
            # An image class (or nothing at all) without an image size: a
            # header cut short, not some other kind of object.
            raise ValueError("truncated header")
        return modality or "OT"
    return None


def pydicom_uid_name(value: str) -> str:
    from pydicom.uid import UID

    return UID(value).name


def _iter_files(folder: Path, recursive: bool) -> Iterator[Path]:
    if recursive:
        for dirpath, dirnames, filenames in os.walk(folder):
            dirnames.sort()
            for name in sorted(filenames):
                yield Path(dirpath) / name
    else:
        for entry in sorted(folder.iterdir()):
            if entry.is_file():
                yield entry


def scan_dicom(path: str | os.PathLike, *, recursive: bool = True) -> DicomScan:
    """Group the DICOM files under ``path`` into series, headers only.

    Parameters
    ----------
    path : path
        A folder (walked, into subfolders when ``recursive``) or one file.
        One file stands for the series it belongs to: its folder is scanned
        (not recursively) and only that series is kept in ``series``.
    recursive : bool
        Descend into subfolders.

    Returns
    -------
    DicomScan
        ``series`` sorted most slices first; ``non_image`` lists RTSTRUCT,
        SEG, RTPLAN, SR... objects; ``n_skipped`` counts non-DICOM files;
        ``unreadable`` lists files that look like DICOM but whose header
        could not be parsed.

    Raises
    ------
    InputNotFoundError
        ``path`` does not exist or cannot be listed.
    InputFormatError
        ``path`` is a single file that is not DICOM.
    """
    path = Path(path)
    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    only_file = None
    if path.is_file():
        if not is_dicom(path):
            raise InputFormatError(f"{path} is not a DICOM file")
        only_file = path
        folder, recursive = path.parent, False
    else:
        folder = path
    try:
        files = list(_iter_files(folder, recursive))
    except OSError as exc:
        raise InputNotFoundError(f"cannot read folder {folder}: {exc.strerror or exc}") from None

    groups: dict[str, list[SliceHeader]] = {}
    info: dict[str, tuple] = {}
    non_image: list[DicomObject] = []
    unreadable: list[Path] = []
    n_skipped = 0
    with quiet_pydicom():
        for f in files:
            if not is_dicom(f):
                n_skipped += 1
                continue
            try:
                size = f.stat().st_size
                # The lean reader takes 0.1 ms a file where pydicom takes ~2
                # (it parses every element); pydicom reads what it declines.
                ds = read_header_lean(f)
                if ds is None:
                    # Pixel Data is parsed but deferred (not read): its offset
                    # lets the loader read native pixels straight into numpy.
                    # (imported only then: 0.12 s of a 0.3 s series load)
                    ds = import_pydicom().dcmread(f, force=True, defer_size=1024,
                                                  specific_tags=SCAN_TAGS + ["PixelData"])
                    parse_all(ds)
                modality = _non_image_modality(ds)
                uid = str(ds.get("SeriesInstanceUID", ""))
                if modality is not None:
                    non_image.append(DicomObject(
                        path=f, modality=modality, sop_class_uid=str(ds.get("SOPClassUID", "")),
                        series_uid=uid or None, study_uid=_str_or_none(ds, "StudyInstanceUID"),
                        frame_of_reference_uid=_str_or_none(ds, "FrameOfReferenceUID"),
                    ))
                    continue
                header = _header(f, ds, size)
            except Exception:  # noqa: BLE001 - a broken header is reported, not raised
                unreadable.append(f)
                continue
            if not uid:
                # No SeriesInstanceUID: group by what else tells series apart.
                number = _num(ds, "SeriesNumber", "", int)
                study = _str_or_none(ds, "StudyInstanceUID")
                uid = f"no-uid:{number}:{ds.get('Modality', 'OT') or 'OT'}" + (f":{study}" if study else "")
            groups.setdefault(uid, []).append(header)
            if uid not in info:
                info[uid] = (
                    str(ds.get("Modality", "OT")) or "OT",
                    _str_or_none(ds, "StudyInstanceUID"),
                    _str_or_none(ds, "FrameOfReferenceUID"),
                    str(ds.get("SeriesDescription", "")),
                )

    series = []
    for uid, headers in groups.items():
        modality, study, frame, desc = info[uid]
        shapes = Counter((h.rows, h.cols) for h in headers)
        rows, cols = shapes.most_common(1)[0][0]
        series.append(SeriesInfo(
            series_uid=uid, modality=modality, n_files=len(headers), rows=rows, cols=cols,
            files=[h.path for h in headers], study_uid=study, frame_of_reference_uid=frame,
            series_description=desc, n_slices=sum(h.n_frames for h in headers), headers=headers,
            has_uid=not uid.startswith("no-uid:"),
        ))
    series.sort(key=lambda s: (-s.n_slices, s.series_uid))
    if only_file is not None:
        series = [s for s in series if only_file in s.files]
    return DicomScan(
        root=folder, series=series, non_image=non_image, n_skipped=n_skipped,
        unreadable=unreadable, n_files=len(files),
    )


def _str_or_none(ds, key) -> str | None:
    value = ds.get(key)
    return str(value) if value else None
