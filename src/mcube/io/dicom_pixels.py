"""DICOM pixels: decoding frames (any transfer syntax pydicom and its plugins read) into one volume.

:func:`fill_volume` decodes the frames a slice plan (:mod:`mcube.io.dicom`)
chose, applies each frame's rescale and interpolates missing slices; it keeps
int16 when every rescaled value fits (a CT stays 2 bytes per voxel) and reads
uncompressed little-endian pixels straight from the file without pydicom.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import GeometryError, InputFormatError, ResourceError
from .dicom_scan import SliceHeader

PIXEL_TAGS = [
    "SamplesPerPixel", "PhotometricInterpretation", "PlanarConfiguration", "Rows",
    "Columns", "BitsAllocated", "BitsStored", "HighBit", "PixelRepresentation",
    "NumberOfFrames", "ExtendedOffsetTable", "ExtendedOffsetTableLengths",
    "FloatPixelData", "DoubleFloatPixelData", "PixelData",
]


IMPLICIT_LE, _EXPLICIT_LE, _EXPLICIT_BE = "1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2"


@dataclass
class Frame:
    """One 2-D image: a single-frame file or one frame of a multi-frame file."""

    header: SliceHeader
    frame: int | None          # 0-based frame index in a multi-frame file
    position: np.ndarray
    orientation: np.ndarray
    pixel_spacing: tuple[float, float]
    slope: float
    intercept: float
    depth: float = 0.0


class CorruptFile(Exception):
    def __init__(self, path: Path):
        super().__init__(str(path))
        self.path = path


# ---------------------------------------------------------------------------
# Pixels
# ---------------------------------------------------------------------------
class Decoder:
    """Decode frames on demand, reading each multi-frame file's pixels once."""

    def __init__(self):
        self._multi: dict[Path, object] = {}

    def raw(self, fr: Frame) -> np.ndarray:
        h = fr.header
        if fr.frame is None:
            try:
                arr = _read_native(h)
            except MemoryError:
                raise ResourceError(f"not enough memory to decode {h.path}") from None
            except Exception:  # noqa: BLE001 - cut short or unreadable
                raise CorruptFile(h.path) from None
            if arr is not None:  # the common case, without importing pydicom (0.12 s)
                if arr.shape != (h.rows, h.cols):
                    raise CorruptFile(h.path)
                return arr
        import pydicom
        from pydicom.pixels import pixel_array
        from pydicom.uid import UID

        try:
            arr = None
            if fr.frame is None and h.transfer_syntax and not UID(h.transfer_syntax).is_deflated:
                try:
                    # Reads only the pixel module and Pixel Data: the fastest path.
                    arr = pixel_array(h.path)
                except MemoryError:
                    raise
                except Exception:  # noqa: BLE001 - e.g. a mislabelled VR: parse fully below
                    arr = None
            if fr.frame is None and arr is None:
                # Deflated, preamble-less or odd files: a dataset parse copes with more.
                ds = pydicom.dcmread(h.path, force=True, specific_tags=PIXEL_TAGS)
                _ensure_transfer_syntax(ds)
                arr = ds.pixel_array
            elif fr.frame is not None:
                ds = self._multi.get(h.path)
                if ds is None:
                    ds = pydicom.dcmread(h.path, force=True, specific_tags=PIXEL_TAGS)
                    _ensure_transfer_syntax(ds)
                    self._multi = {h.path: ds}  # one multi-frame file in memory at a time
                arr = pixel_array(ds, index=fr.frame)
        except MemoryError:
            raise ResourceError(f"not enough memory to decode {h.path}") from None
        except Exception:  # noqa: BLE001 - any decoder failure means a corrupt file
            raise CorruptFile(h.path) from None
        if arr.shape != (h.rows, h.cols):
            raise CorruptFile(h.path)
        return arr


_NATIVE_LE = ("1.2.840.10008.1.2", "1.2.840.10008.1.2.1")


def _read_native(h: SliceHeader) -> np.ndarray | None:
    """Uncompressed little-endian greyscale pixels read straight from the file.

    Five to ten times faster than pydicom's decoder because the header is not
    parsed a second time; masks unused high bits and sign-extends exactly as
    pydicom does. None when the file is not that simple case.
    """
    ba, bs = h.bits_allocated, h.bits_stored or h.bits_allocated
    if (h.transfer_syntax not in _NATIVE_LE or h.pixel_offset is None or h.samples_per_pixel != 1
            or ba not in (8, 16, 32) or not h.rows or not h.cols or not 0 < bs <= ba):
        return None
    count = h.rows * h.cols
    if h.pixel_length is None or h.pixel_length < count * ba // 8:
        return None
    dt = np.dtype(f"<{'i' if h.pixel_representation else 'u'}{ba // 8}")
    arr = np.fromfile(h.path, dtype=dt, count=count, offset=h.pixel_offset)
    if arr.size < count:
        raise ValueError("pixel data cut short")
    arr = arr.reshape(h.rows, h.cols).astype(dt.newbyteorder("="), copy=False)
    if bs < ba:
        if h.pixel_representation:
            shift = ba - bs
            arr = (arr << shift) >> shift  # arithmetic shift: sign-extends bit bs-1
        else:
            arr &= (1 << bs) - 1
    return arr


def _ensure_transfer_syntax(ds) -> None:
    """Preamble-less files have no file meta: record what pydicom detected."""
    from pydicom.dataset import FileMetaDataset

    meta = getattr(ds, "file_meta", None)
    if meta is not None and meta.get("TransferSyntaxUID"):
        return
    implicit, little = getattr(ds, "original_encoding", (True, True))
    if meta is None:
        ds.file_meta = meta = FileMetaDataset()
    meta.TransferSyntaxUID = IMPLICIT_LE if implicit else (_EXPLICIT_LE if little else _EXPLICIT_BE)


def check_pixels(header: SliceHeader) -> None:
    if header.samples_per_pixel != 1:
        raise InputFormatError(
            f"{header.path} is a colour image ({header.samples_per_pixel} samples per pixel); "
            "only greyscale series can be meshed"
        )
    if header.has_modality_lut and header.slope == 1.0 and header.intercept == 0.0:
        raise InputFormatError(
            f"{header.path} maps values with a Modality LUT table, which is not supported"
        )


#: The native little-endian syntaxes plus explicit VR big endian: no pydicom needed to know.
_UNCOMPRESSED = frozenset(_NATIVE_LE) | {"1.2.840.10008.1.2.2"}


def is_truncated(h: SliceHeader) -> bool:
    """Uncompressed pixel data longer than the whole file: certainly cut short."""
    if h.transfer_syntax and h.transfer_syntax not in _UNCOMPRESSED:
        from pydicom.uid import UID

        ts = UID(h.transfer_syntax)
        if not ts.is_transfer_syntax or ts.is_compressed or ts.is_deflated:
            return False  # unknown syntax: the decoder decides (and skips the file if it fails)
    if not (h.rows and h.cols and h.bits_allocated):
        return True
    need = h.rows * h.cols * h.n_frames * h.samples_per_pixel * h.bits_allocated // 8
    start = h.pixel_offset if h.pixel_offset is not None else 0
    return h.file_size < start + need


def integer_rescale(frames: list[Frame]) -> bool:
    return all(float(f.slope).is_integer() and float(f.intercept).is_integer() for f in frames)


def fill_volume(plan, decoder: Decoder, shape_rc: tuple[int, int], as_int: bool):
    """Allocate the output once and fill it slice by slice (streaming)."""
    rows, cols = shape_rc
    dtype = np.int16 if as_int else np.float32
    # Fortran order: slice k is one contiguous block, so writing a transposed
    # (rows, cols) image is a plain copy (2x faster than C order), as nibabel.
    try:
        out = np.empty((cols, rows, len(plan.targets)), dtype=dtype, order="F")
    except MemoryError:
        gb = cols * rows * len(plan.targets) * np.dtype(dtype).itemsize / 1e9
        raise ResourceError(
            f"not enough memory for a {cols}x{rows}x{len(plan.targets)} volume ({gb:.1f} GB)"
        ) from None
    cache: dict[int, np.ndarray] = {}
    dup_ignored: list[str] = []
    lo, hi = np.inf, -np.inf

    def real(fr: Frame) -> np.ndarray:
        raw = decoder.raw(fr)
        if as_int:
            return raw.astype(np.int32) * int(fr.slope) + int(fr.intercept)
        return (raw.astype(np.float64) * fr.slope + fr.intercept).astype(np.float32)

    def slot(s: int) -> np.ndarray:
        if s not in cache:
            frames = plan.slots[s]
            img = real(frames[0])
            for other in frames[1:]:
                if not np.array_equal(real(other), img):
                    raise GeometryError(
                        f"two different images at the same position {fmt_xyz(frames[0].position)}; "
                        "the series may hold several echoes, phases or acquisitions - "
                        "split it or pick one series"
                    )
                dup_ignored.append(fmt_xyz(frames[0].position))
            for old in [k for k in cache if k < s - 1]:
                del cache[old]
            cache[s] = img
        return cache[s]

    for t, (a, b, w) in enumerate(plan.targets):
        fr = plan.slots[a][0]
        if as_int and w == 0 and len(plan.slots[a]) == 1 and int(fr.slope) == 1:
            raw = decoder.raw(fr)
            got = _direct_int16(raw, fr, out[:, :, t])
            if got is not None:
                lo, hi = min(lo, got[0]), max(hi, got[1])
                continue
            img = raw.astype(np.int32) + int(fr.intercept)  # as real() does, without decoding again
        else:
            img = slot(a)
        if w > 0:
            img = (1.0 - w) * img.astype(np.float32) + w * slot(b).astype(np.float32)
            if as_int:
                img = np.rint(img)
        lo, hi = min(lo, float(img.min())), max(hi, float(img.max()))
        if as_int and (lo < -32768 or hi > 32767):
            # The stored bit range did not promise int16: switch to float32 once.
            out = out.astype(np.float32, order="F")
            as_int, dtype = False, np.float32
        out[:, :, t] = img.T
    if dup_ignored:
        shown = ", ".join(dup_ignored[:3]) + (f" and {len(dup_ignored) - 3} more" if len(dup_ignored) > 3 else "")
        plan.warnings.append(f"ignored {len(dup_ignored)} duplicate slice(s) with identical pixels at {shown}")
    return out, (lo, hi)


def _direct_int16(raw: np.ndarray, fr: Frame, dst: np.ndarray):
    """Write ``raw * slope + intercept`` straight into the int16 slice ``dst``.

    The common CT case (integer rescale, slope 1, stored range that lands
    in int16): one pass, computed in int32 by the ufunc's own small buffers,
    instead of a full int32 image plus a copy. Returns the slice's value
    range, or None (nothing written) when the fast case does not apply.
    """
    if raw.dtype.kind not in "iu" or raw.dtype.itemsize > 2 or dst.dtype != np.int16:
        return None
    inter = int(fr.intercept)
    lo, hi = int(raw.min()) + inter, int(raw.max()) + inter
    if lo < -32768 or hi > 32767:
        return None
    np.add(raw, np.int32(inter), out=dst.T, dtype=np.int32, casting="unsafe")
    return float(lo), float(hi)


def fmt_xyz(p) -> str:
    """A position for messages."""
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ") mm"
