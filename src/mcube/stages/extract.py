"""Isosurface extraction: a Volume in, a closed, outward, world-space Mesh out.

What this stage guarantees, whatever the input:

* vertices in world millimetres through the *full* affine (spacing, direction
  cosines, origin - oblique and sheared grids included);
* triangles wound outward: the signed volume is positive, also when the affine
  mirrors the index order (negative determinant) and for ``inside="below"``;
* closed surfaces where the object touches the edge of the array (the crop is
  padded with an outside value);
* no cracks or zero-area triangles from ties: when voxel values can equal the
  isovalue exactly (integer HU at an integer iso), the level is moved half a
  quantisation step off the grid - for integer data ``--iso 300`` means
  "inside = value >= 300", extracted at 299.5 (see FIELD-NOTES, skimage #8116).
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ..errors import EmptyResultError, UsageError
from ..model import Mesh, Volume

Inside = Literal["above", "below"]

#: Default isovalue and side per value kind (intensity has none: the user says).
DEFAULT_ISO = {"mask": 0.5, "labels": 0.5, "probability": 0.5, "distance": 0.0}
DEFAULT_INSIDE = {"distance": "below"}


def resolve_iso(volume: Volume, iso: float | None, inside: Inside | None) -> tuple[float, Inside]:
    """Fill in the isovalue and side from the value kind when not given."""
    if inside is None:
        inside = DEFAULT_INSIDE.get(volume.kind, "above")  # type: ignore[assignment]
    if inside not in ("above", "below"):
        raise UsageError(f"--inside must be 'above' or 'below', got {inside!r}")
    if iso is None:
        if volume.kind not in DEFAULT_ISO:
            raise UsageError("intensity data needs an isovalue: pass --iso VALUE (e.g. --iso 300 for bone in CT)")
        iso = DEFAULT_ISO[volume.kind]
    if not math.isfinite(iso):
        raise UsageError(f"--iso must be a finite number, got {iso}")
    return float(iso), inside


def tie_free_level(data: np.ndarray, iso: float, inside: Inside) -> float:
    """The level actually extracted: ``iso`` moved off any exact voxel value.

    A voxel exactly at the level puts the crossing of every edge it shares
    with an outside voxel on the voxel itself: several vertices at one
    position, which any reader that merges coincident vertices turns into
    degenerate faces and non-manifold edges (FIELD-NOTES, "Ties break
    meshes"). So the level moves toward the outside, so that "inside"
    includes the voxels equal to iso:

    * integer data, integral iso: half a step (``> 299.5`` for ``>= 300``);
    * float data holding the exact value (distance fields with exact zeros,
      probability maps with exact 0.5s): by a thousandth of the typical
      value step across the surface, so the crossings near a tie voxel stay
      a thousandth of a voxel apart - distinct at the float32 precision of
      every mesh file - while the surface moves by a thousandth of a voxel.
    """
    toward_outside = -1.0 if inside == "above" else 1.0
    if np.issubdtype(data.dtype, np.integer) or data.dtype == bool:
        return iso + 0.5 * toward_outside if float(iso).is_integer() else iso
    ft = data.dtype.type
    if not np.any(data == ft(iso)):
        return iso
    step = _typical_step(data, iso)
    level = ft(iso + toward_outside * 1e-3 * step)
    while np.any(data == level):  # (a voxel at the shifted level too: nudge on)
        level = np.nextafter(level, ft(toward_outside * np.inf))
    return float(level)


def _typical_step(data: np.ndarray, iso: float) -> float:
    """Median absolute difference between neighbours along the first axis across ``iso``
    (sampled on up to 16 slices of the last axis; 1.0 when nothing crosses)."""
    k = np.unique(np.linspace(0, data.shape[2] - 1, min(16, data.shape[2])).astype(int))
    sub = np.asarray(data[:, :, k], dtype=np.float64)
    a, b = sub[:-1], sub[1:]
    crossing = (a - iso) * (b - iso) <= 0
    d = np.abs(b - a)[crossing & (a != b)]
    return float(np.median(d)) if d.size else 1.0


def _inside_mask(data: np.ndarray, level: float, inside: Inside) -> np.ndarray:
    return data > level if inside == "above" else data < level


def _bbox(mask: np.ndarray) -> tuple[slice, ...] | None:
    """Bounding box of True voxels, one axis reduction at a time (no index arrays)."""
    out = []
    for ax in range(3):
        other = tuple(a for a in range(3) if a != ax)
        hit = np.flatnonzero(mask.any(axis=other))
        if hit.size == 0:
            return None
        out.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(out)


def _pad_value(data: np.ndarray, vmin, vmax, level: float, inside: Inside):
    """An outside value for the pad; the data's own extreme when it is outside.

    The pad takes part in the edge interpolation, so it must be a value the
    data really has (0 for a 0/1 mask, air for CT); only when every voxel is
    inside do we invent one, a full unit beyond the level.
    """
    if inside == "above":
        value = vmin if vmin < level else math.floor(level) - 1
    else:
        value = vmax if vmax > level else math.ceil(level) + 1
    if np.issubdtype(data.dtype, np.integer):
        info = np.iinfo(data.dtype)
        if not info.min <= value <= info.max:
            raise UsageError(f"cannot pad {data.dtype} data outside iso {level}; use a float input")
    return data.dtype.type(value)


def marching_cubes_index(block: np.ndarray, level: float, inside: Inside, engine: str = "skimage"):
    """Run marching cubes on an already padded block; vertices in block index space.

    Returns ``(verts float64 (N,3), faces int64 (M,3))`` with positive signed
    volume in index space.
    """
    if engine == "fast":
        from .mc_engine import marching_cubes_fast

        return marching_cubes_fast(block, level, inside=inside)
    if engine != "skimage":
        raise UsageError(f"unknown engine {engine!r}; use 'skimage' or 'fast'")
    from skimage.measure import marching_cubes

    # skimage wants float32; the copy is 2x an int16 crop, never a float64 4x.
    arr = block if block.dtype == np.float32 else block.astype(np.float32)
    grad = "descent" if inside == "above" else "ascent"
    verts, faces, _, _ = marching_cubes(arr, level, method="lewiner", gradient_direction=grad, allow_degenerate=False)
    # Measured: skimage's winding gives negative signed volume in index space
    # for both gradient directions; flip to outward (tests/test_extract.py).
    return verts.astype(np.float64), faces[:, ::-1].astype(np.int64)


def extract_surface(
    volume: Volume,
    iso: float | None = None,
    *,
    inside: Inside | None = None,
    label: int | None = None,
    engine: str = "fast",
) -> Mesh:
    """Extract the closed isosurface of ``volume`` in world millimetres.

    Parameters
    ----------
    volume : Volume
    iso : float, optional
        Isovalue in the data's units (HU for CT). Defaults by kind: 0.5 for
        masks, labels and probabilities, 0 for distance fields.
    inside : {"above", "below"}, optional
        Which side is the object. Default "below" for distance fields (inside
        negative), else "above".
    label : int, optional
        For label maps: extract the surface of ``data == label`` at 0.5.
    engine : {"fast", "skimage"}
        Marching-cubes implementation (same guarantees): mcube's C
        kernels (default; edge-manifold without merging) or scikit-image's
        Lewiner marching cubes.

    Returns
    -------
    Mesh
        Outward-wound triangles; ``Mesh.label`` set when ``label`` was given.

    Raises
    ------
    EmptyResultError
        No voxel is inside (iso outside the value range, label absent, empty mask).
    """
    data = volume.data
    if label is not None:
        label = int(label)
        mask = data == label
        if not mask.any():
            raise label_absent(volume, label)
        vol = volume.with_data(mask.view(np.uint8), kind="mask")
        mesh = extract_surface(vol, 0.5, inside="above", engine=engine)
        mesh.label = label
        mesh.name = volume.label_names.get(label)
        mesh.color = volume.label_colors.get(label)
        return mesh
    if volume.kind == "labels" and iso is None:
        # A multi-label map without a label: the union of all labels (> 0).
        vol = volume.with_data((data > 0).view(np.uint8), kind="mask")
        return extract_surface(vol, 0.5, inside="above", engine=engine)

    iso, inside = resolve_iso(volume, iso, inside)
    if data.dtype == bool:
        data = data.view(np.uint8)
    elif data.dtype == np.float64 or data.dtype == np.float16:
        # Both engines compare in float32; resolve ties on the values they see.
        data = data.astype(np.float32)
    # Only the outside extreme is always needed (the pad); the other one
    # only for the error message.
    vout = data.min() if inside == "above" else data.max()
    level = tie_free_level(data, iso, inside)
    if (vout > level) if inside == "above" else (vout < level):
        _raise_everything_inside(data, iso, inside, vout)
    pad = _pad_value(data, vout, vout, level, inside)
    a = volume.affine
    mirrored = bool(np.linalg.det(a[:3, :3]) < 0)
    if engine == "fast":
        from .mc_engine import marching_cubes_fast

        # The engine reads the volume in place, with a virtual layer of the
        # pad around it (no crop or padded copy: its bit-packed first pass
        # is the bounding box), writes world vertices and winds faces for
        # the world frame (no second pass over the mesh). Padded grid index
        # 0 is data index -1.
        world, faces = marching_cubes_fast(data, level, inside=inside, flip=mirrored, affine=a,
                                           offset=(-1.0, -1.0, -1.0), pad=pad)
        if len(faces) == 0:  # with the outside pad, any inside voxel makes a surface
            _raise_empty(volume, data, iso, inside, vout)
        return Mesh(world, faces)
    box = _bbox(_inside_mask(data, level, inside))
    if box is None:
        _raise_empty(volume, data, iso, inside, vout)
    # One voxel of real data around the inside region keeps the interpolation
    # exact at the crop border; beyond the array we pad with an outside value.
    lo = [max(s.start - 1, 0) for s in box]
    hi = [min(s.stop + 1, n) for s, n in zip(box, data.shape)]
    window = tuple(slice(a, b) for a, b in zip(lo, hi))
    verts, faces = marching_cubes_index(_padded(data[window], pad), level, inside, engine)
    if mirrored:
        faces = np.ascontiguousarray(faces[:, ::-1])
    verts += np.asarray(lo, dtype=np.float64) - 1.0  # block index 0 is data index lo - 1
    world = verts @ a[:3, :3].T
    world += a[:3, 3]
    return Mesh(world, faces)


def _raise_empty(volume: Volume, data: np.ndarray, iso: float, inside: Inside, vout) -> None:
    vmin, vmax = (vout, data.max()) if inside == "above" else (data.min(), vout)
    if vmin == vmax:
        todo = f"every voxel is {_fmt(vmin)}" + (" (an empty mask)" if volume.kind == "mask" else "") \
            + "; check that this is the right file"
    else:
        todo = "pick an --iso inside that range"
    raise EmptyResultError(
        f"no surface at iso {iso:g} ({'inside above' if inside == 'above' else 'inside below'}); "
        f"values span {_fmt(vmin)}…{_fmt(vmax)}; {todo}"
    )


def _raise_everything_inside(data: np.ndarray, iso: float, inside: Inside, vout) -> None:
    """Every voxel inside: the "surface" would be the box of the scan, not an object."""
    vmin, vmax = (vout, data.max()) if inside == "above" else (data.min(), vout)
    where = "below" if inside == "above" else "above"
    raise EmptyResultError(
        f"iso {iso:g} is {where} every value (values span {_fmt(vmin)}…{_fmt(vmax)}): every voxel is inside and the "
        "surface would be the box of the whole scan; pick an --iso inside that range")


def _padded(crop: np.ndarray, pad) -> np.ndarray:
    """``crop`` with one layer of ``pad`` around it, in one copy.

    The copy keeps the source's memory order (a Fortran-ordered DICOM or
    NIfTI volume stays Fortran: ``np.pad`` would transpose it, 0.25 s on a
    CT).
    """
    shape = tuple(n + 2 for n in crop.shape)
    order = "F" if crop.strides[0] < crop.strides[2] else "C"
    block = np.empty(shape, dtype=crop.dtype, order=order)
    block[0] = block[-1] = pad
    block[:, 0] = block[:, -1] = pad
    block[:, :, 0] = block[:, :, -1] = pad
    block[1:-1, 1:-1, 1:-1] = crop
    return block


def _fmt(v) -> str:
    v = float(v)
    return f"{v:.0f}" if v.is_integer() else f"{v:.4g}"


def label_absent(volume: Volume, label: int) -> EmptyResultError:
    """The error for a label the map does not hold, listing (up to 20 of) those it does."""
    data = volume.data
    present = np.unique(data[data != 0])[:20] if data.size < 50_000_000 else "…"
    return EmptyResultError(f"label {label} is not present; labels found: {_fmt_labels(present)}; pick one of those")


def _fmt_labels(vals) -> str:
    if isinstance(vals, str):
        return vals
    return ", ".join(str(int(v)) for v in vals) or "none"
