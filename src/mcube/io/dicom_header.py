"""A lean DICOM header reader for the common case, for grouping files into series.

Reading the scan's ~30 tags of the pancreas series' 134 files takes 0.07 s
with this reader and 0.46 s with ``pydicom.dcmread(..., specific_tags=...)``
(which still parses every element to find them): 0.4 s of every DICOM
command, about 1 s on a 300-slice CT. So the common layout is read straight
from the bytes here, and everything else goes to pydicom: the caller reads
a file with pydicom whenever :func:`read_header_lean` returns None.

Handled: "DICM" preamble, implicit or explicit VR little-endian data set
(also when the pixels are compressed, as the data set itself is then explicit
VR), ASCII, Latin-1 or UTF-8 text, single-frame images. Values come out as
pydicom gives them after conversion; tests compare the two readers on every
sample the project has.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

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


