"""What every volume reader shares: value-kind inference, frame selection of
4-D data, the non-finite voxel policy, byte order, geometry checks and the
memory check made from a header before any voxel is read.

It imports only NumPy, so that ``mcube --help`` stays fast; the readers
import their libraries when called.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFormatError, UsageError
from ..model import VALUE_KINDS

#: Working memory of one case per input voxel on top of the voxel itself:
#: the float32 copy marching cubes makes, its padded twin, boolean masks and
#: the mesh arrays. Measured peak RSS of a worker on the 512x512x134 CT at
#: iso 300 with default options (see benchmarks/bench_batch.py).
WORK_BYTES_PER_VOXEL = 12
#: Interpreter and libraries of a process, independent of the input.
BASE_BYTES = 300 * 2**20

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
    set batch planning measured (``WORK_BYTES_PER_VOXEL``:
    marching cubes' float32 copy, masks, mesh arrays) and the interpreter;
    asking for it and failing later would either raise ``MemoryError`` deep in
    a library or, with overcommit, get the process killed.

    Raises
    ------
    ResourceError
        "needs ~X GiB, Y GiB available", with what to do.
    """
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


# ----------------------------------------------------------------- per-structure masks
def crop_to_mask(mask: np.ndarray, affine: np.ndarray, offset=(0, 0, 0)) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]] | None:
    """Crop a mask to its non-zero bounding box.

    Returns ``(cropped, shifted_affine, offset)`` with ``offset`` the index of
    the crop's first voxel in the original grid (added to ``offset`` given),
    or None for an all-zero mask. The crop is a copy, so the full array can be
    freed.
    """
    nz = [np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    if any(n.size == 0 for n in nz):
        return None
    lo = [int(n[0]) for n in nz]
    hi = [int(n[-1]) + 1 for n in nz]
    cropped = np.array(mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    shifted = np.array(affine, dtype=np.float64)
    shifted[:3, 3] = affine[:3, :3] @ np.asarray(lo, float) + affine[:3, 3]
    return cropped, shifted, tuple(int(o) + l for o, l in zip(offset, lo))  # type: ignore[return-value]


def combine_masks(
    masks: Sequence[tuple[int, np.ndarray, Sequence[int]]], shape: Sequence[int]
) -> tuple[np.ndarray, dict[tuple[int, int], int]]:
    """Paint per-structure masks into one label map.

    Parameters
    ----------
    masks : sequence of (label, mask, offset)
        ``mask`` is a cropped array (non-zero = inside, or probability >= 0.5)
        whose first voxel sits at index ``offset`` of the full grid.
    shape : (I, J, K)
        Full grid shape.

    Returns
    -------
    labels : ndarray
        uint8 or uint16 label map; where structures overlap, the later one in
        ``masks`` wins.
    overlaps : dict[(int, int), int]
        Voxel counts of every overlapping pair (only pairs that overlap).
    """
    top = max((int(label) for label, _, _ in masks), default=0)
    dtype = np.uint8 if top <= 255 else np.uint16 if top <= 65535 else np.uint32
    out = np.zeros(tuple(int(s) for s in shape), dtype=dtype)
    overlaps: dict[tuple[int, int], int] = {}
    for label, mask, offset in masks:
        inside = mask >= 0.5 if mask.dtype.kind == "f" else mask != 0
        sl = tuple(slice(int(o), int(o) + n) for o, n in zip(offset, inside.shape))
        region = out[sl]
        clash = region[inside]
        clash = clash[clash != 0]
        if clash.size:
            values, counts = np.unique(clash, return_counts=True)
            for v, c in zip(values.tolist(), counts.tolist()):
                key = (int(v), int(label))
                overlaps[key] = overlaps.get(key, 0) + int(c)
        region[inside] = label
    return out, overlaps


def present_labels(data: np.ndarray) -> list[int]:
    """Sorted non-zero values in an integer label array.

    Works slice by slice so that no full-size int64 copy is made (np.bincount
    and np.unique would each make one).
    """
    data = np.asarray(data)
    if data.dtype.kind not in "uib":
        raise UsageError(f"a label map must hold integers, got {data.dtype}")
    if data.size == 0:
        return []
    if data.dtype.kind == "b" or data.dtype.itemsize <= 2 and data.dtype.kind == "u":
        counts = np.zeros(2 if data.dtype.kind == "b" else np.iinfo(data.dtype).max + 1, dtype=np.int64)
        for k in range(data.shape[-1]):
            counts += np.bincount(data[..., k].ravel(), minlength=counts.size)
        found = np.flatnonzero(counts)
    else:
        found_set: set[int] = set()
        for k in range(data.shape[-1]):
            found_set.update(np.unique(data[..., k]).tolist())
        found = np.array(sorted(found_set), dtype=np.int64)
    if (found < 0).any():
        raise UsageError("a label map must not hold negative values")
    return [int(v) for v in found if v != 0]


def input_stem(path: Path) -> str:
    """The input's name without its volume extension (output files are named after it)."""
    name = path.name.rstrip("/") or "mesh"
    for ext in (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd", ".npy", ".dcm"):
        if name.lower().endswith(ext):
            return name[: -len(ext)] or "mesh"
    return name
