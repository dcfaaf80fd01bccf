"""NIfTI-1/-2 (``.nii``, ``.nii.gz``) via nibabel.

Geometry (which header transform is used)
    NIfTI's own rule, as nibabel's ``get_best_affine`` applies it: the sform
    when ``sform_code > 0``, else the qform when ``qform_code > 0``. If the
    chosen transform is unusable (NaN, singular) the other one is tried, with
    a warning. With neither, the header holds only voxel sizes: we assume
    identity directions in LPS, ``diag(pixdim)`` with the origin at voxel 0
    (what ITK, and so 3D Slicer, does; nibabel's Analyze-style fallback instead
    flips x and centres the grid), and record a warning - the orientation is
    then unknown and should be checked. NIfTI world space is RAS, so
    ``affine_lps = diag(-1, -1, 1, 1) @ affine_ras``. Spatial units in
    ``xyzt_units`` (metre, micron) are converted to millimetres, as ITK does.

    Note that ITK itself prefers the qform over the sform unless
    ``sform_code`` is 1 (scanner); for files whose two transforms disagree,
    SimpleITK and mcube can then differ. mcube follows the NIfTI standard.

Values
    Read with ``dataobj.get_unscaled()`` (memory-mapped for ``.nii``; never
    ``get_fdata``, which makes float64). ``scl_slope``/``scl_inter`` are
    applied only when set (not 1/0): in an integer type when both are whole
    numbers and the result range fits (a uint16 CT with intercept -1024
    becomes int16 - exact, half the memory of float32), else in float32.

    NaN/Inf voxels are replaced by the finite minimum (so they are outside any
    ``inside="above"`` surface) and the count goes into ``meta["warnings"]``.

Dimensions
    Trailing singleton dimensions are dropped. 4-D images are frame series
    (see :func:`mcube.io.common.select_frames`); 2-D and 5-D+ images are
    refused with :class:`~mcube.errors.InputFormatError`.

Kind
    ``intent_code`` NIFTI_INTENT_LABEL (1002) means labels; otherwise
    :func:`mcube.io.common.infer_kind` decides.
"""
from __future__ import annotations

import contextlib
import gzip
import logging
import math
import zlib
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputFormatError, InputNotFoundError
from ..model import Volume
from .label_table import parse_caret_label_table
from .common import (
    check_affine,
    check_memory,
    infer_kind,
    native_byte_order,
    replace_nonfinite,
    select_frames,
)

RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
NIFTI_INTENT_LABEL = 1002
#: xyzt_units spatial code -> factor to millimetres (0 = unknown: assume mm).
_UNIT_TO_MM = {0: 1.0, 1: 1000.0, 2: 1.0, 3: 0.001}


@contextlib.contextmanager
def quiet_nibabel() -> Iterator[None]:
    """Keep nibabel's header-check chatter off stderr while reading.

    nibabel logs each header problem it fixes ("pixdim[1,2,3] should be
    positive...") through its own stream handler *and* the root logger, so a
    CLI error became three lines; mcube reports problems in its own words.
    Problems nibabel raises for are unaffected (they depend on
    ``imageglobals.error_level``, not on the logger level).
    """
    logger = logging.getLogger("nibabel.global")
    level = logger.level
    logger.setLevel(logging.CRITICAL + 10)
    try:
        yield
    finally:
        logger.setLevel(level)


def _open(path: Path):
    """The nibabel image and its header as stored (before nibabel's fixes).

    nibabel silently "fixes" some broken header fields on load (zero pixdim
    becomes 1, negative pixdim its absolute value); mcube refuses such files
    instead, so the raw header is read too, with ``check=False``.
    Files without a .nii/.nii.gz suffix (recognised by their bytes) are read
    through memory, since nibabel picks the format from the file name.
    """
    import nibabel as nib

    try:
        with quiet_nibabel():
            img, raw_header = _open_quietly(path)
    except FileNotFoundError:
        raise InputNotFoundError(f"{path} does not exist") from None
    except Exception as exc:  # nibabel raises ImageFileError, HeaderDataError, OSError, EOFError...
        raise InputFormatError(f"{path.name}: not a readable NIfTI file ({_reason(exc)})") from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image, nib.Nifti1Pair)):
        raise InputFormatError(f"{path.name}: not a NIfTI image (nibabel read it as {type(img).__name__})")
    return img, raw_header


def _open_quietly(path: Path):
    """Body of :func:`_open` (nibabel's exceptions pass through)."""
    import io

    import nibabel as nib
    from nibabel.openers import ImageOpener

    if path.name.lower().endswith((".nii", ".nii.gz")):
        img = nib.load(str(path))
        with ImageOpener(str(path)) as fh:
            raw_header = type(img.header).from_fileobj(fh, check=False)
    else:
        data = path.read_bytes()
        if data[:2] == b"\x1f\x8b":
            data = gzip.decompress(data)
        klass = nib.Nifti2Image if data[4:8] in (b"n+2\x00", b"ni2\x00") else nib.Nifti1Image
        img = klass.from_bytes(data)
        raw_header = klass.header_class.from_fileobj(io.BytesIO(data), check=False)
    return img, raw_header


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0][:160] if text else type(exc).__name__) or type(exc).__name__


def _header_affine(hdr, name: str, warnings: list[str]) -> tuple[np.ndarray, str]:
    """Index -> LPS mm affine and which header transform it came from."""
    candidates = []
    if int(hdr["sform_code"]) > 0:
        candidates.append("sform")
    if int(hdr["qform_code"]) > 0:
        candidates.append("qform")
    for i, which in enumerate(candidates):
        try:
            ras = hdr.get_sform() if which == "sform" else hdr.get_qform()
            lps = RAS_TO_LPS @ ras
            check_affine(lps, name)
        except Exception as exc:
            if i + 1 < len(candidates):
                warnings.append(f"{which} is unusable ({_reason(exc)}); used the {candidates[i + 1]}")
                continue
            raise InputFormatError(f"{name}: the {which} transform is unusable ({_reason(exc)})") from None
        return lps, which
    zooms = np.asarray(hdr["pixdim"][1:4], dtype=np.float64)
    warnings.append(
        "no sform/qform in the header: assumed axes along L, P, S with the pixdim "
        "voxel size and origin at voxel 0; check the orientation"
    )
    return np.diag([*zooms, 1.0]), "none"


def _integer_result_dtype(lo: float, hi: float) -> np.dtype | None:
    for dt in (np.uint8, np.int8, np.uint16, np.int16, np.int32):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return np.dtype(dt)
    return None


def _apply_scaling(raw: np.ndarray, slope: float, inter: float) -> np.ndarray:
    """``raw * slope + inter`` without float64: integer when exact, else float32."""
    if np.issubdtype(raw.dtype, np.integer) and float(slope).is_integer() and float(inter).is_integer():
        rmin, rmax = int(raw.min()), int(raw.max())
        ends = (rmin * slope + inter, rmax * slope + inter)
        dt = _integer_result_dtype(min(rmin, *ends), max(rmax, *ends))
        if dt is not None:
            out = raw.astype(dt)
            if slope != 1:
                out *= dt.type(slope)
            if inter != 0:
                out += dt.type(inter)
            return np.asarray(out)  # astype of a memmap is a (file-less) memmap
    out = raw.astype(np.float32)
    if slope != 1:
        out *= np.float32(slope)
    if inter != 0:
        out += np.float32(inter)
    return np.asarray(out)


#: Compressed bytes read per step and most bytes inflated per step (bounds
#: the working memory of :func:`_read_gzip_into` whatever the ratio).
_GZ_READ = 1 << 20
_GZ_OUT = 1 << 22


def _read_gzip_into(path: Path, offset: int, out: np.ndarray) -> None:
    """Inflate a gzip file's bytes ``offset ..`` straight into ``out``'s memory.

    nibabel reads a ``.nii.gz`` through :mod:`gzip`, which builds the whole
    payload as ``bytes`` and then copies it into the array: twice the volume
    at the peak (315 MB for a 512x512x300 CT). Here zlib inflates a few MB
    at a time into the preallocated array, so the peak is the volume itself;
    multi-member streams (pigz, bgzip) are followed across members.
    """
    flat = memoryview(out.reshape(-1, order="A")).cast("B")
    nbytes = flat.nbytes
    pos = -int(offset)  # position relative to the first voxel byte
    d = zlib.decompressobj(wbits=31)
    with open(path, "rb") as fh:
        data = b""
        while pos < nbytes:
            if not data:
                data = fh.read(_GZ_READ)
                if not data:
                    raise EOFError("the compressed data ends before the last voxel")
            chunk = memoryview(d.decompress(data, _GZ_OUT))
            if d.eof:  # end of one gzip member; another may follow
                data = d.unused_data
                d = zlib.decompressobj(wbits=31)
            else:
                data = d.unconsumed_tail
            if pos < 0:
                cut = min(-pos, len(chunk))
                chunk = chunk[cut:]
                pos += cut
            m = min(len(chunk), nbytes - pos)
            if m > 0:
                flat[pos:pos + m] = chunk[:m]
                pos += m


def _read_frame(img, t: int | None, n_extra: int, path: Path | None = None) -> np.ndarray:
    """The unscaled voxels of frame ``t`` (None: the 3-D image) as an [i,j,k] array."""
    proxy = img.dataobj
    if t is None:
        if path is not None and path.name.lower().endswith(".gz") and getattr(proxy, "order", "F") in "FC":
            raw = np.empty(proxy.shape, dtype=proxy.dtype, order=proxy.order)
            _read_gzip_into(path, int(proxy.offset), raw)
        else:
            raw = np.asanyarray(proxy.get_unscaled())
        return raw[(slice(None),) * 3 + (0,) * n_extra]
    # Read one frame only (fileslice seeks to it); for .nii.gz this avoids
    # holding every frame in memory to keep one.
    from nibabel.fileslice import fileslice
    from nibabel.openers import ImageOpener

    slicer = (slice(None),) * 3 + (t,) + (0,) * n_extra
    with ImageOpener(proxy.file_like) as fh:
        return fileslice(fh, slicer, proxy.shape, proxy.dtype, proxy.offset, order=proxy.order)


def _extension_label_table(hdr):
    """The label table a NIfTI header extension holds (TotalSegmentator's Caret XML), or None."""
    for ext in getattr(hdr, "extensions", ()) or ():
        try:
            content = ext.get_content()
        except Exception:  # noqa: BLE001 - an unreadable extension is just not a table
            continue
        if isinstance(content, (bytes, str)) and b"<LabelTable" in (content if isinstance(content, bytes) else content.encode()):
            table = parse_caret_label_table(content)
            if table is not None:
                return table
    return None


def load_nifti(path, *, frame: int | str | None = None) -> Volume | list[Volume]:
    """Load a NIfTI image as a Volume (or a list, for ``frame="all"``).

    Parameters
    ----------
    path : path-like
        ``.nii`` or ``.nii.gz`` (NIfTI-1 or NIfTI-2).
    frame : int or "all", optional
        Frame of a 4-D image. Required for 4-D images with more than one frame.

    Returns
    -------
    Volume or list of Volume
        Affine index -> LPS mm; data in the stored dtype unless scaled.
        ``meta`` holds ``source="nifti"``, ``affine_source`` (sform, qform or
        none), ``frame``/``n_frames`` for 4-D input and ``warnings``.

    Raises
    ------
    InputFormatError
        Unreadable or truncated file, 2-D or 5-D data, non-positive voxel
        size, unusable transform.
    UsageError
        A 4-D image without ``frame`` or with an out-of-range frame.
    """
    path = Path(path)
    img, raw_header = _open(path)
    hdr = img.header
    name = path.name
    shape = tuple(int(n) for n in img.shape)
    dims = list(shape)
    while len(dims) > 3 and dims[-1] == 1:  # (x, y, z, 1) is a 3-D image
        dims.pop()
    if len(dims) < 3:
        raise InputFormatError(f"{name}: {len(dims)}-D image {tuple(dims)}; mcube needs a 3-D volume")
    if len(dims) > 4:
        raise InputFormatError(
            f"{name}: {len(dims)}-D image {tuple(dims)}; mcube reads 3-D volumes and 4-D frame series only"
        )
    if any(n == 0 for n in dims):
        raise InputFormatError(f"{name}: empty image (shape {tuple(dims)})")

    zooms = np.asarray(raw_header["pixdim"][1:4], dtype=np.float64)
    if not np.all(np.isfinite(zooms)) or np.any(zooms <= 0):
        raise InputFormatError(
            f"{name}: invalid voxel size pixdim[1:4] = {tuple(float(z) for z in zooms)} "
            "(must be positive); the header is broken"
        )
    warnings: list[str] = []
    affine, affine_source = _header_affine(hdr, name, warnings)
    xyz_units = int(hdr["xyzt_units"]) & 0x07
    affine[:3, :] *= _UNIT_TO_MM.get(xyz_units, 1.0)

    slope, inter = float(img.dataobj.slope), float(img.dataobj.inter)
    if not (math.isfinite(slope) and math.isfinite(inter)):
        raise InputFormatError(f"{name}: non-finite scl_slope/scl_inter ({slope}, {inter})")
    scaled = not (slope == 1.0 and inter == 0.0)
    is_label = int(hdr["intent_code"]) == NIFTI_INTENT_LABEL
    table = _extension_label_table(hdr)
    n_frames = dims[3] if len(dims) == 4 else 1
    extra = len(shape) - len(dims)  # trailing singleton axes, indexed away
    # Before any voxel is read: a header can claim far more than the machine
    # holds (or than the file contains).
    itemsize = hdr.get_data_dtype().itemsize
    every = isinstance(frame, str) and frame.strip().lower() == "all"
    check_memory(dims[:3] + ([n_frames] if every else []), max(itemsize, 4) if scaled else itemsize,
                 f"{name}")

    def build(t: int) -> Volume:
        frame_warnings = list(warnings)
        try:
            raw = _read_frame(img, t if len(dims) == 4 else None, extra, path)
        except Exception as exc:  # truncated/corrupt data: OSError, EOFError, ValueError, zlib.error
            raise InputFormatError(f"{name}: cannot read the voxel data ({_reason(exc)}); the file may be truncated") from None
        data = native_byte_order(raw)
        if scaled:
            data = _apply_scaling(data, slope, inter)
        data = replace_nonfinite(data, frame_warnings)
        meta = {
            "source": "nifti",
            "affine_source": affine_source,
            "rescaled": scaled,
            "warnings": frame_warnings,
        }
        if len(dims) == 4:
            meta.update(frame=t, n_frames=n_frames)
        kind = "labels" if is_label else infer_kind(data)
        names, colors = {}, {}
        if table is not None and data.dtype.kind in "iu":
            # The file says its values are these structures: a label map (even one with a single label).
            kind = "labels"
            names, colors = dict(table.names), dict(table.colors)
            meta["label_source"] = table.source
        return Volume(data=data, affine=affine.copy(), kind=kind, label_names=names, label_colors=colors, meta=meta)

    return select_frames(n_frames, frame, build)
