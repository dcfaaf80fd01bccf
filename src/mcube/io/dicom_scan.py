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
import struct
import sys
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from ..errors import InputFormatError, InputNotFoundError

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


# ---------------------------------------------------------------------------
# A lean header reader for the common case
# ---------------------------------------------------------------------------
class _NotSimple(Exception):
    """The file needs pydicom's full reader (odd syntax, sequences we need...)."""


#: The scan's tags: number -> (keyword, VR). Sequences among them send the
#: file to pydicom (they only occur in multi-frame and Modality-LUT images).
_FAST_TAGS = {
    0x00080016: ("SOPClassUID", "UI"), 0x00080018: ("SOPInstanceUID", "UI"), 0x00080060: ("Modality", "CS"),
    0x0020000D: ("StudyInstanceUID", "UI"), 0x0020000E: ("SeriesInstanceUID", "UI"),
    0x00200052: ("FrameOfReferenceUID", "UI"), 0x0008103E: ("SeriesDescription", "LO"),
    0x00200011: ("SeriesNumber", "IS"), 0x00080008: ("ImageType", "CS"), 0x00200013: ("InstanceNumber", "IS"),
    0x00280010: ("Rows", "US"), 0x00280011: ("Columns", "US"), 0x00280008: ("NumberOfFrames", "IS"),
    0x00200032: ("ImagePositionPatient", "DS"), 0x00200037: ("ImageOrientationPatient", "DS"),
    0x00280030: ("PixelSpacing", "DS"), 0x00281053: ("RescaleSlope", "DS"), 0x00281052: ("RescaleIntercept", "DS"),
    0x00281054: ("RescaleType", "LO"), 0x00280100: ("BitsAllocated", "US"), 0x00280101: ("BitsStored", "US"),
    0x00280103: ("PixelRepresentation", "US"), 0x00280002: ("SamplesPerPixel", "US"),
    0x00280004: ("PhotometricInterpretation", "CS"), 0x00283000: ("ModalityLUTSequence", "SQ"),
    0x3004000C: ("GridFrameOffsetVector", "DS"), 0x52009229: ("SharedFunctionalGroupsSequence", "SQ"),
    0x52009230: ("PerFrameFunctionalGroupsSequence", "SQ"), 0x00080005: ("SpecificCharacterSet", "CS"),
}  # fmt: skip
_PIXEL_DATA = 0x7FE00010
_LONG_VRS = {b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"UC", b"UN", b"UR", b"UT", b"SV", b"UV"}
_SIMPLE_SYNTAX_EXPLICIT = {
    "1.2.840.10008.1.2": False,  # implicit VR little endian
    "1.2.840.10008.1.2.1": True,  # explicit VR little endian
}
#: Character sets whose text the lean reader decodes exactly as pydicom does.
_SIMPLE_CHARSETS = {"": "latin-1", "ISO_IR 6": "latin-1", "ISO_IR 100": "latin-1", "ISO_IR 192": "utf-8"}
_HEAD_BYTES = 1 << 16


class _Element:
    """Stands for pydicom's deferred Pixel Data element: where its value is."""

    def __init__(self, value_tell: int, length: int):
        self.value_tell = value_tell
        self.length = length


class _LeanHeader(dict):
    """The scan's tags of one file, keyword -> value, read without pydicom.

    Offers the few parts of pydicom's ``Dataset`` interface the scan uses
    (``get``, ``in``, ``file_meta``, ``get_item`` of Pixel Data); values are
    what pydicom gives after conversion (str, float, int or lists of them).
    """

    file_meta: dict
    pixel: _Element | None = None

    def get_item(self, tag, keep_deferred=True):  # noqa: ARG002 - pydicom's signature
        return self.pixel if tag == _PIXEL_DATA else None


def read_header_lean(path: Path) -> _LeanHeader | None:
    """The scan's tags of ``path`` read straight from the bytes, or None.

    Handles the common case only: "DICM" preamble, implicit or explicit VR
    little-endian data set (also when the pixels are compressed, as the data
    set itself is then explicit VR), a character set of ASCII, Latin-1 or
    UTF-8, single-frame images. Everything else (big-endian, deflated,
    preamble-less, multi-frame, Modality LUT sequences, undecodable values)
    returns None, and the caller reads the file with pydicom. Only the
    scan's tags are ever decoded, so no patient identifier is read.
    """
    try:
        with open(path, "rb") as fh:
            buf = fh.read(_HEAD_BYTES)
            if len(buf) < 132 or buf[128:132] != b"DICM":
                return None
            return _parse_lean(fh, buf)
    except _NotSimple:
        return None
    except (OSError, struct.error, ValueError, UnicodeDecodeError, IndexError):
        return None


def _parse_lean(fh, buf: bytes) -> _LeanHeader:
    out = _LeanHeader()
    meta: dict = {}
    pos = 132
    # File meta group: always explicit VR little endian.
    while True:
        if pos + 8 > len(buf):
            raise _NotSimple
        group, = struct.unpack_from("<H", buf, pos)
        if group != 0x0002:
            break
        tag, vr, length, pos = _element_header(buf, pos, True)
        if length == 0xFFFFFFFF:
            raise _NotSimple
        if tag == 0x00020010:
            meta["TransferSyntaxUID"] = buf[pos:pos + length].decode("ascii").rstrip("\0 ")
        pos += length
    ts = meta.get("TransferSyntaxUID", "")
    explicit = _SIMPLE_SYNTAX_EXPLICIT.get(ts)
    if explicit is None:
        from pydicom.uid import UID

        uid = UID(ts)
        if not uid.is_transfer_syntax or not uid.is_little_endian or uid.is_deflated or uid.is_implicit_VR:
            raise _NotSimple
        explicit = True  # compressed pixels: the data set is explicit VR LE
    out.file_meta = meta
    raw: dict[int, bytes] = {}
    while True:
        if pos + 8 > len(buf):
            more = fh.read(max(_HEAD_BYTES, pos + 8 - len(buf)))
            if not more:
                break  # a data set without Pixel Data (SR, RTSTRUCT...): done
            buf += more
            continue
        tag, vr, length, start = _element_header(buf, pos, explicit)
        if tag == _PIXEL_DATA:
            out.pixel = _Element(start, length)
            if length == 0xFFFFFFFF:
                _check_fragments(fh, start)
            break
        if length == 0xFFFFFFFF:
            if tag in _FAST_TAGS or (explicit and vr not in (b"SQ", b"UN")):
                raise _NotSimple  # a sequence we would have to read, or odd encoding
            if explicit and vr == b"UN":
                raise _NotSimple  # undefined-length UN holds implicit VR: leave it to pydicom
            buf, pos = _skip_undefined(fh, buf, start, explicit)
            continue
        end = start + length
        if tag in _FAST_TAGS:
            while end > len(buf):
                more = fh.read(max(_HEAD_BYTES, end - len(buf)))
                if not more:
                    raise _NotSimple  # cut short: pydicom reports it its way
                buf += more
            if explicit and vr != _FAST_TAGS[tag][1].encode() and vr not in (b"UN",):
                raise _NotSimple
            raw[tag] = buf[start:end]
        pos = end
    charset = raw.get(0x00080005, b"").decode("ascii").strip(" \0")
    encoding = _SIMPLE_CHARSETS.get(charset)
    if encoding is None:
        raise _NotSimple
    for tag, value in raw.items():
        keyword, vr = _FAST_TAGS[tag]
        if vr == "SQ":
            raise _NotSimple
        out[keyword] = _convert(value, vr, encoding)
    n_frames = out.get("NumberOfFrames")
    if n_frames not in (None, "") and int(n_frames) > 1:
        raise _NotSimple  # multi-frame headers need pydicom's data set
    return out


def _check_fragments(fh, pos: int) -> None:
    """Walk encapsulated Pixel Data's items to the delimiter (as pydicom does
    when it defers them), so a file cut inside them is refused here too."""
    size = os.fstat(fh.fileno()).st_size
    while True:
        fh.seek(pos)
        head = fh.read(8)
        if len(head) < 8:
            raise ValueError("encapsulated pixel data cut short")
        group, elem, length = struct.unpack("<HHI", head)
        if (group, elem) == (0xFFFE, 0xE0DD):
            return
        if (group, elem) != (0xFFFE, 0xE000) or length == 0xFFFFFFFF or pos + 8 + length > size:
            raise ValueError("malformed or truncated encapsulated pixel data")
        pos += 8 + length


def _element_header(buf: bytes, pos: int, explicit: bool):
    """(tag, VR or None, value length, value start) of the element at ``pos``."""
    group, elem = struct.unpack_from("<HH", buf, pos)
    tag = (group << 16) | elem
    if group == 0xFFFE:  # item / delimiters: no VR in either syntax
        length, = struct.unpack_from("<I", buf, pos + 4)
        return tag, None, length, pos + 8
    if not explicit:
        length, = struct.unpack_from("<I", buf, pos + 4)
        return tag, None, length, pos + 8
    vr = buf[pos + 4:pos + 6]
    if vr in _LONG_VRS:
        if pos + 12 > len(buf):
            raise IndexError("element header cut short")
        length, = struct.unpack_from("<I", buf, pos + 8)
        return tag, vr, length, pos + 12
    if not (65 <= vr[0] <= 90 and 65 <= vr[1] <= 90):
        raise _NotSimple  # not an explicit VR after all
    length, = struct.unpack_from("<H", buf, pos + 6)
    return tag, vr, length, pos + 8


def _skip_undefined(fh, buf: bytes, pos: int, explicit: bool):
    """Skip an undefined-length sequence's items up to its delimiter.

    Returns the (possibly extended) buffer and the position after it.
    """
    depth = 1  # open sequences and undefined-length items
    while depth:
        while pos + 12 > len(buf):
            more = fh.read(_HEAD_BYTES)
            if not more:
                raise _NotSimple
            buf += more
        tag, vr, length, start = _element_header(buf, pos, explicit)
        if tag in (0xFFFEE0DD, 0xFFFEE00D):  # sequence / item delimiter
            depth -= 1
            pos = start
        elif length == 0xFFFFFFFF:
            if explicit and vr == b"UN":
                raise _NotSimple
            depth += 1  # an undefined-length item or nested sequence
            pos = start
        elif tag == 0xFFFEE000:  # defined-length item: skip it whole
            pos = start + length
        else:
            pos = start + length
    return buf, pos


def _convert(value: bytes, vr: str, encoding: str):
    """A value as pydicom converts it (str, float, int or a list of them)."""
    if vr == "US":
        n = len(value) // 2
        vals = list(struct.unpack_from(f"<{n}H", value)) if n else []
        return vals[0] if n == 1 else vals if n else ""
    text = value.decode(encoding if vr in ("LO", "SH", "ST", "LT", "UT", "PN") else "ascii")
    text = text.rstrip("\0 ")
    parts = text.split("\\") if text else []
    if vr in ("CS", "DS", "IS"):
        parts = [p.strip() for p in parts]
    if vr == "DS":
        vals = [float(p) if p else "" for p in parts]
    elif vr == "IS":
        vals = [_int_string(p) if p else "" for p in parts]
    else:
        vals = parts
    if not vals:
        return ""
    return vals[0] if len(vals) == 1 else vals


def _int_string(text: str) -> int:
    value = float(text)
    if not value.is_integer():
        raise _NotSimple  # pydicom's IS handling of "1.5" is its own
    return int(value)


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
