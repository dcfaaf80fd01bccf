"""Open any supported volume: one entry point, dispatching on what the path is.

``load_volume`` decides the reader from the path:

* ``.nii``, ``.nii.gz`` -> :func:`mcube.io.nifti.load_nifti`
* ``.nrrd``, ``.nhdr``, ``.mha``, ``.mhd`` -> :func:`mcube.io.itk.load_itk`
* ``.npy`` -> :func:`mcube.io.npy.load_npy` (needs ``spacing``)
* a folder, or a DICOM file (``.dcm``/``.ima``, no extension, or any name
  whose content has the ``DICM`` marker) -> by its Modality: SEG ->
  ``mcube.io.dicomseg.load_seg``, RTSTRUCT -> ``mcube.io.rtstruct.load_rtstruct``,
  anything else -> ``mcube.io.dicom.load_dicom``.

Files whose extension is missing or unknown are recognised by their first
bytes (NIfTI, gzip, NRRD, MetaImage, NumPy, DICOM), because DICOM files are
often named by UID ("1.2.840...5") and scanners export NIfTI without suffix.

This module also holds the helpers every loader shares: value-kind inference,
frame selection for 4-D data and the non-finite voxel policy. It imports only
NumPy so that ``mcube --help`` stays fast; the readers import their libraries
when called.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import InputFormatError, InputNotFoundError, UsageError
from ..model import VALUE_KINDS, Volume

SUPPORTED = ".nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, .npy, a DICOM folder or DICOM file"

#: Elements per block when scanning a volume (bounded temporaries: a
#: 512^3 int16 CT is scanned with ~8 MB of scratch instead of 1 GB).
_BLOCK = 1 << 22

#: A label map has at most this many distinct values (brief, issue 2).
MAX_LABELS = 512


# --------------------------------------------------------------------------
# kind inference
# --------------------------------------------------------------------------
def _blocks(data: np.ndarray):
    """Yield 1-D views of ``data`` in blocks of about ``_BLOCK`` elements.

    ``ravel(order="K")`` is a view for C- or F-contiguous arrays (memory maps,
    transposed SimpleITK buffers), so nothing the size of the volume is copied.
    """
    flat = data.ravel(order="K")
    for start in range(0, flat.size, _BLOCK):
        yield flat[start : start + _BLOCK]


def _is_integral(data: np.ndarray) -> bool:
    return all(bool(np.all(np.floor(b) == b)) for b in _blocks(data))


def _count_distinct_small(data: np.ndarray, vmax: int) -> int:
    """Number of distinct values of non-negative integer data ``<= vmax``.

    ``np.bincount`` per block: O(n) with no sort; each block is cast to intp
    (bincount's requirement), which is why it is done in blocks.
    """
    counts = np.zeros(vmax + 1, dtype=np.int64)
    for b in _blocks(data):
        counts += np.bincount(b.astype(np.intp, copy=False), minlength=vmax + 1)
    return int(np.count_nonzero(counts))


def _piecewise_constant_fraction(data: np.ndarray) -> float:
    """Among neighbour pairs along one axis whose voxel is non-zero, the share that are equal.

    Label maps are piecewise constant (0.76-0.97 on the shared pyradiomics,
    TotalSegmentator and dcmqi label maps); images are noisy (0.02-0.22 on
    the CT/MR there, including 8-bit MR with < 512 grey levels). Zero voxels
    are left out so that a large empty background (skull-stripped MR) does
    not make an image look constant. Computed slab by slab along the last
    axis to bound the temporaries.
    """
    axis = next((a for a in range(3) if data.shape[a] > 1), None)
    if axis is None:
        return 1.0
    moved = np.moveaxis(data, axis, 0)
    step = max(1, _BLOCK // max(1, moved.shape[0] * moved.shape[1]))
    equal = total = 0
    for k0 in range(0, moved.shape[2], step):
        slab = moved[:, :, k0 : k0 + step]
        later, earlier = slab[1:], slab[:-1]
        nonzero = later != 0
        total += int(np.count_nonzero(nonzero))
        equal += int(np.count_nonzero((later == earlier) & nonzero))
    return 1.0 if total == 0 else equal / total


def _looks_like_labels(data: np.ndarray, vmax: int) -> bool:
    return _count_distinct_small(data, vmax) <= MAX_LABELS and _piecewise_constant_fraction(data) >= 0.6


def infer_kind(data: np.ndarray) -> str:
    """Guess what voxel values mean from the values alone.

    Parameters
    ----------
    data : ndarray
        Voxel array in its native dtype (not modified, not copied whole).

    Returns
    -------
    str
        ``"mask"``: boolean, or every value is 0 or 1 (any dtype);
        ``"labels"``: integer values (integer dtype, or a float array holding
        only whole numbers - label maps saved as float32/float64 are common)
        with min >= 0, max <= 65535, at most 512 distinct values, and
        piecewise constant (at least 60 % of the neighbour pairs of non-zero
        voxels equal - this keeps 8-bit MR with < 512 grey levels out);
        ``"probability"``: float values within [0, 1], not all 0/1;
        ``"intensity"``: anything else.

    Notes
    -----
    This is a heuristic and callers can override it (``kind=`` /
    ``--kind``): an 8-bit grey-scale image (uint8, 0-255) looks like a label
    map. A CT stored unsigned with an intercept is recognised as intensity
    only once the loader has applied the rescale (negative values) or, raw,
    by its large range and many distinct values. Distinct values are counted
    with ``np.bincount`` (O(n), no sort) in bounded blocks.
    """
    if data.size == 0:
        return "intensity"
    if data.dtype == bool:
        return "mask"
    if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)):
        return "intensity"
    vmin, vmax = data.min(), data.max()
    if np.issubdtype(data.dtype, np.floating):
        if not (math.isfinite(vmin) and math.isfinite(vmax)):
            return "intensity"
        if vmin >= 0 and vmax <= 1:
            binary = all(not np.any((b != 0) & (b != 1)) for b in _blocks(data))
            return "mask" if binary else "probability"
        if vmin >= 0 and vmax <= 65535 and _is_integral(data) and _looks_like_labels(data, int(vmax)):
            return "labels"
        return "intensity"
    if vmin >= 0 and vmax <= 1:
        return "mask"
    if vmin >= 0 and vmax <= 65535 and _looks_like_labels(data, int(vmax)):
        return "labels"
    return "intensity"


def check_kind(kind: str | None) -> str | None:
    """Validate a user-given kind (``None`` passes through)."""
    if kind is not None and kind not in VALUE_KINDS:
        raise UsageError(f"unknown kind {kind!r}; use one of {', '.join(VALUE_KINDS)}")
    return kind


# --------------------------------------------------------------------------
# helpers shared by the readers
# --------------------------------------------------------------------------
def normalise_frame(frame) -> int | str | None:
    """``None``, a non-negative int, or ``"all"`` (strings of digits accepted)."""
    if frame is None:
        return None
    if isinstance(frame, str):
        text = frame.strip().lower()
        if text == "all":
            return "all"
        if text.isdigit():
            return int(text)
    elif isinstance(frame, (int, np.integer)) and not isinstance(frame, bool) and frame >= 0:
        return int(frame)
    raise UsageError(f"--frame must be a frame number (0, 1, ...) or 'all', got {frame!r}")


def select_frames(
    n_frames: int,
    frame,
    build: Callable[[int], Volume],
) -> Volume | list[Volume]:
    """Apply the 4-D frame rule to an image with ``n_frames`` frames.

    ``build(t)`` makes the Volume of frame ``t``. A 3-D image counts as one
    frame: ``frame`` may then be None, 0 or "all" (which gives a one-item
    list, so callers asking for "all" always get a list).
    """
    frame = normalise_frame(frame)
    if frame == "all":
        return [build(t) for t in range(n_frames)]
    if frame is None:
        if n_frames > 1:
            raise UsageError(
                f"4-D image with {n_frames} frames; pass --frame N (0-{n_frames - 1}) or --frame all"
            )
        return build(0)
    if frame >= n_frames:
        raise UsageError(f"--frame {frame} is out of range: the image has {n_frames} frame(s), 0-{n_frames - 1}")
    return build(frame)


def native_byte_order(data: np.ndarray) -> np.ndarray:
    """Big-endian files give '>i2' arrays; numba/VTK want native order (one copy)."""
    return data if data.dtype.isnative else np.asarray(data.astype(data.dtype.newbyteorder("=")))


def replace_nonfinite(data: np.ndarray, warnings: list[str]) -> np.ndarray:
    """Replace NaN/Inf voxels by the finite minimum, recording a warning.

    Why the minimum: with the default ``inside="above"`` a replaced voxel is
    outside every surface, so a NaN hole (typical of masked or resampled
    maps) can never add material. Integer data cannot hold NaN and is
    returned untouched. The array is copied only when something is replaced
    (a read-only or memory-mapped array is never written).
    """
    if not np.issubdtype(data.dtype, np.floating):
        return data
    n_bad = sum(int(b.size - np.count_nonzero(np.isfinite(b))) for b in _blocks(data))
    if n_bad == 0:
        return data
    if n_bad == data.size:
        raise InputFormatError("every voxel is NaN or infinite; the image holds no usable values")
    finite_min = min(
        float(np.min(b, where=np.isfinite(b), initial=np.inf)) for b in _blocks(data)
    )
    out = np.array(data, copy=True)
    out[~np.isfinite(out)] = finite_min
    warnings.append(f"{n_bad} NaN/infinite voxel(s) replaced by the finite minimum {finite_min:g}")
    return out


def available_memory() -> int | None:
    """Bytes of memory a new allocation can get: psutil's "available", capped by
    a cgroup v2 limit when one is set (containers); None when unknown."""
    avail = _meminfo_available()
    if avail is None:
        try:
            import psutil

            avail = int(psutil.virtual_memory().available)
        except Exception:  # noqa: BLE001 - no psutil or no /proc: skip the check
            return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = Path("/sys/fs/cgroup/memory.current").read_text().strip()
        if limit.isdigit() and used.isdigit():
            avail = min(avail, max(0, int(limit) - int(used)))
    except OSError:
        pass
    return avail


def _meminfo_available() -> int | None:
    """Linux's MemAvailable (what psutil reports there, without its 9 ms import)."""
    try:
        with open("/proc/meminfo", "rb") as fh:
            for line in fh:
                if line.startswith(b"MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(shape: Sequence[int], itemsize: int, what: str) -> None:
    """Refuse, before allocating, a volume the pipeline cannot hold in memory.

    The need is the voxels in their loaded dtype plus the per-voxel working
    set batch planning measured (``batch_discover.WORK_BYTES_PER_VOXEL``:
    marching cubes' float32 copy, masks, mesh arrays) and the interpreter;
    asking for it and failing later would either raise ``MemoryError`` deep in
    a library or, with overcommit, get the process killed.

    Raises
    ------
    ResourceError
        "needs ~X GiB, Y GiB available", with what to do.
    """
    from ..batch_discover import BASE_BYTES, WORK_BYTES_PER_VOXEL
    from ..errors import ResourceError

    voxels = 1
    for n in shape:
        voxels *= max(1, int(n))
    need = voxels * (int(itemsize) + WORK_BYTES_PER_VOXEL) + BASE_BYTES
    avail = available_memory()
    if avail is not None and need > avail:
        dims = "x".join(str(int(n)) for n in shape)
        raise ResourceError(
            f"{what} ({dims} voxels) needs ~{need / 2**30:.1f} GiB of memory, {avail / 2**30:.1f} GiB available; "
            "crop or downsample it, or use a machine with more memory"
        )


def affine_from_itk(spacing: Sequence[float], direction: np.ndarray, origin: Sequence[float]) -> np.ndarray:
    """Index->LPS affine from ITK-style spacing, direction (columns = axes) and origin."""
    affine = np.eye(4)
    affine[:3, :3] = np.asarray(direction, float).reshape(3, 3) * np.asarray(spacing, float)
    affine[:3, 3] = origin
    return affine


def check_affine(affine: np.ndarray, what: str) -> None:
    """A usable geometry is finite and invertible."""
    if not np.all(np.isfinite(affine)):
        raise InputFormatError(f"{what} has a non-finite (NaN/Inf) voxel-to-world transform")
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    if np.any(spacing <= 0) or abs(np.linalg.det(affine[:3, :3])) < 1e-12 * float(np.prod(spacing)):
        raise InputFormatError(f"{what} has a degenerate voxel-to-world transform (zero spacing or collinear axes)")


# --------------------------------------------------------------------------
# dispatcher
# --------------------------------------------------------------------------
def _sniff(path: Path) -> str | None:
    """Format from the first bytes, for files without a telling extension."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(560)
    except OSError as exc:
        raise InputNotFoundError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(head) >= 132 and head[128:132] == b"DICM":
        return "dicom"
    if head[:2] == b"\x1f\x8b":
        return "nifti"  # gzip: the only compressed single-file format we read
    if len(head) >= 348 and head[344:348] in (b"n+1\x00", b"ni1\x00"):
        return "nifti"
    if len(head) >= 8 and head[4:8] in (b"n+2\x00", b"ni2\x00"):
        return "nifti"
    if head.startswith(b"NRRD000"):
        return "itk"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    text = head[:200].lower()
    if b"objecttype" in text and b"=" in text:
        return "itk"
    # DICOM without the 128-byte preamble (old ACR-NEMA style exports): group
    # 0x0008 tags in explicit or implicit little endian at offset 0.
    if head[:2] in (b"\x08\x00", b"\x02\x00") and len(head) >= 8:
        return "dicom"
    return None


def _format_of(path: Path) -> str | None:
    name = path.name.lower()
    if path.is_dir():
        return "dicom-dir"
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith((".nrrd", ".nhdr", ".mha", ".mhd")):
        return "itk"
    if name.endswith(".npy"):
        return "npy"
    if name.endswith((".dcm", ".dicom", ".ima")):
        return "dicom"
    return _sniff(path)


def _dicom_modality(path: Path) -> str:
    import pydicom

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, specific_tags=["Modality"], force=True)
        return str(getattr(ds, "Modality", "") or "").upper()  # decoded lazily: may raise too
    except Exception as exc:  # pydicom raises many types on broken files
        raise InputFormatError(f"{path.name} is not a readable DICOM file ({type(exc).__name__})") from None


def load_volume(
    path: str | os.PathLike,
    *,
    frame: int | str | None = None,
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
    series_uid: str | None = None,
    kind: str | None = None,
    reference=None,
) -> Volume | list[Volume]:
    """Load a volume from any supported file or folder.

    Parameters
    ----------
    path : path-like
        File or DICOM folder.
    frame : int or "all", optional
        Which frame of a 4-D image; ``"all"`` returns a list of Volumes.
    spacing, origin : sequence of 3 floats, optional
        Voxel size and position (mm, LPS) of a ``.npy`` array; refused for
        formats that carry their own geometry.
    series_uid : str, optional
        Which series of a DICOM folder holding several.
    kind : str, optional
        Override the inferred value kind (intensity, labels, mask,
        probability, distance).
    reference : optional
        Reference image (folder or Volume) for an RTSTRUCT, passed through.

    Returns
    -------
    Volume or list of Volume
        ``meta["source"]`` names the format and ``meta["warnings"]`` lists
        anything the reader fixed or assumed.

    Raises
    ------
    InputNotFoundError
        The path does not exist.
    InputFormatError
        Unknown or unreadable format.
    UsageError
        Options that do not apply to this input.
    """
    path = Path(path)
    kind = check_kind(kind)
    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    fmt = _format_of(path)
    if fmt is None:
        raise InputFormatError(f"{path.name}: unknown volume format; supported: {SUPPORTED}")
    if fmt != "npy" and (spacing is not None or origin is not None):
        raise UsageError("--spacing/--origin only apply to .npy input (other formats carry their own geometry)")
    if series_uid is not None and fmt not in ("dicom", "dicom-dir"):
        raise UsageError("--series only applies to DICOM input")

    if fmt == "nifti":
        from .nifti import load_nifti

        result = load_nifti(path, frame=frame)
    elif fmt == "itk":
        from .itk import load_itk

        result = load_itk(path, frame=frame)
    elif fmt == "npy":
        from .npy import load_npy

        result = load_npy(path, spacing=spacing, origin=origin, frame=frame)
    else:
        modality = "" if fmt == "dicom-dir" else _dicom_modality(path)
        if modality == "SEG":
            from .dicomseg import load_seg

            result = load_seg(path)
        elif modality == "RTSTRUCT":
            from .rtstruct import load_rtstruct

            result = load_rtstruct(path, reference=reference)
        else:
            from .dicom import load_dicom

            result = load_dicom(path, series_uid=series_uid)
        if frame is not None and not isinstance(result, list):
            if normalise_frame(frame) not in (0, "all"):
                raise UsageError("--frame applies to 4-D images; this DICOM input is 3-D")
            if normalise_frame(frame) == "all":
                result = [result]

    for vol in result if isinstance(result, list) else [result]:
        vol.meta.setdefault("source", fmt.replace("-dir", ""))
        vol.meta.setdefault("warnings", [])
        if kind is not None:
            vol.kind = kind
    return result
