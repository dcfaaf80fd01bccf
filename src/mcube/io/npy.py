"""NumPy ``.npy`` arrays: voxels only, so the caller supplies the geometry.

The array is indexed ``[i, j, k]`` like every mcube volume and is
memory-mapped read-only (``mmap_mode="r"``), so opening a large array costs
nothing until it is used. ``spacing`` (mm) is required - an array has no
voxel size and guessing 1 mm would silently scale every measurement - and
``origin`` (LPS mm of voxel (0, 0, 0)) defaults to 0. The axes are taken to
run along L, P and S (identity directions). A 4-D array is a frame series
along its last axis, as for NIfTI.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFormatError, InputNotFoundError, UsageError
from ..model import Volume
from .common import check_memory, infer_kind, native_byte_order, replace_nonfinite, select_frames


def _three_floats(values, what: str, positive: bool) -> np.ndarray:
    try:
        arr = np.asarray([float(v) for v in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(f"--{what} needs 3 numbers in mm, got {values!r}") from None
    if arr.shape != (3,) or not all(math.isfinite(v) for v in arr):
        raise UsageError(f"--{what} needs 3 finite numbers in mm, got {values!r}")
    if positive and np.any(arr <= 0):
        raise UsageError(f"--{what} values must be positive, got {tuple(arr.tolist())}")
    return arr


def load_npy(
    path,
    *,
    spacing: Sequence[float] | None,
    origin: Sequence[float] | None = None,
    frame: int | str | None = None,
) -> Volume | list[Volume]:
    """Load a 3-D (or 4-D) ``.npy`` array with the given voxel geometry.

    Parameters
    ----------
    path : path-like
        ``.npy`` file (no pickled objects).
    spacing : sequence of 3 floats
        Voxel size in mm along i, j, k. Required.
    origin : sequence of 3 floats, optional
        LPS position in mm of voxel (0, 0, 0); default (0, 0, 0).
    frame : int or "all", optional
        Frame of a 4-D array (last axis).

    Returns
    -------
    Volume or list of Volume
        ``affine = diag(spacing)`` with ``origin`` as translation.

    Raises
    ------
    UsageError
        No or invalid ``spacing``/``origin``.
    InputFormatError
        Not a loadable array, object dtype, wrong number of dimensions.
    """
    path = Path(path)
    if spacing is None:
        raise UsageError(f"{path.name}: a .npy array has no voxel size; pass --spacing SX SY SZ (mm)")
    sp = _three_floats(spacing, "spacing", positive=True)
    org = np.zeros(3) if origin is None else _three_floats(origin, "origin", positive=False)
    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputFormatError(f"{path.name}: not a readable .npy array ({str(exc).splitlines()[0][:160]})") from None
    if not isinstance(arr, np.ndarray):
        raise InputFormatError(f"{path.name}: expected a single array (.npy), not an archive")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputFormatError(f"{path.name}: unsupported array dtype {arr.dtype}; need integer, float or bool voxels")
    if arr.ndim not in (3, 4):
        raise InputFormatError(f"{path.name}: {arr.ndim}-D array {arr.shape}; need a 3-D volume (or 4-D frames)")
    if arr.size == 0:
        raise InputFormatError(f"{path.name}: empty array (shape {arr.shape})")
    check_memory(arr.shape[:3], arr.dtype.itemsize, path.name)  # mapped, but the pipeline reads it all
    affine = np.eye(4)
    affine[:3, :3] = np.diag(sp)
    affine[:3, 3] = org
    n_frames = arr.shape[3] if arr.ndim == 4 else 1

    def build(t: int) -> Volume:
        warnings: list[str] = []
        data = arr[..., t] if arr.ndim == 4 else arr
        data = replace_nonfinite(native_byte_order(data), warnings)
        meta = {"source": "npy", "warnings": warnings}
        if arr.ndim == 4:
            meta.update(frame=t, n_frames=n_frames)
        return Volume(data=data, affine=affine.copy(), kind=infer_kind(data), meta=meta)

    return select_frames(n_frames, frame, build)
