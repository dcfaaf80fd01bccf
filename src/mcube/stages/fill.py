"""Cavity filling before extraction (``--fill-holes``).

A cavity is a background region that is not connected to the outside of the
volume through face-adjacent (6-connected) background voxels. Filling works
on the bounding-box crop of the object (background on the crop's faces is
connected to the outside, since beyond the box there is no object), so its
cost follows the object, not the scan.

Mesh-level cleanup (dropping small shells) belongs to the clean stage and is
not repeated here.
"""
from __future__ import annotations

import numpy as np

from ..errors import EmptyResultError, UsageError
from ..model import Volume


def fill_holes(volume_or_mask: Volume | np.ndarray, *, labels=None):
    """Fill internal cavities of a binary mask or of each label of a label map.

    Parameters
    ----------
    volume_or_mask : Volume or ndarray
        A boolean/0-1 array, a ``kind="mask"`` Volume, or a ``kind="labels"``
        Volume. For intensity data use :func:`fill_cavities`.
    labels : iterable of int, optional
        Label map only: the labels to fill (default all). A cavity of label
        ``L`` is filled with ``L`` where it is background (0); voxels of other
        labels nested inside it are kept.

    Returns
    -------
    Same type as the input
        ndarray -> bool array; Volume -> Volume with the same dtype and kind.
    """
    from scipy import ndimage

    if isinstance(volume_or_mask, np.ndarray):
        return _fill_binary(volume_or_mask != 0)
    vol = volume_or_mask
    if vol.kind == "mask":
        filled = _fill_binary(vol.data != 0)
        return vol.with_data(filled.astype(vol.data.dtype, copy=False))
    if vol.kind != "labels":
        raise UsageError(f"fill_holes needs a mask or label map, got {vol.kind} data; "
                         "use fill_cavities(volume, level, inside) to threshold first")
    data = vol.data
    out = data.copy()
    present = np.unique(data)
    present = present[present != 0]
    wanted = present if labels is None else [int(v) for v in labels]
    # find_objects indexes by label value: only for integer maps with sane labels.
    usable = data.dtype.kind in "iu" and present.size and 0 < present.min() and present.max() < 1_000_000
    objects = ndimage.find_objects(data) if usable else None
    for lab in wanted:
        if objects is not None and 0 < lab <= len(objects) and objects[lab - 1] is not None:
            sl = objects[lab - 1]
        else:
            sl = _bbox(data == lab)
            if sl is None:
                continue
        region = data[sl] == lab
        add = _fill_binary(region) & ~region & (data[sl] == 0)
        out[sl][add] = lab
    return vol.with_data(out)


def fill_cavities(volume: Volume, level: float | None = None, inside: str | None = None, *,
                  label: int | None = None, as_mask: bool | None = None) -> Volume:
    """Threshold (as extraction would), fill the cavities, and return a volume to extract at 0.5.

    Parameters
    ----------
    volume : Volume
    level : float, optional
        Isovalue (defaults by kind, as in :func:`mcube.stages.extract.resolve_iso`).
        Inside is decided exactly as extraction decides it (integer data at an
        integer iso: ``value >= iso``).
    inside : {"above", "below"}, optional
    label : int, optional
        Fill the object ``data == label`` of a label map instead.
    as_mask : bool, optional
        ``True``: a uint8 0/1 mask. ``False``: a float32 field in [0, 1] equal
        to ``0.5 + (value - level) / (2 * max|value - level|)`` (sign flipped
        for ``inside="below"``) with cavity voxels set to 1 - an affine
        rescaling, so marching cubes at 0.5 crosses every edge exactly where
        it crossed the original data at the level, keeping sub-voxel surface
        accuracy. Default: ``True`` for masks and label maps (nothing is lost),
        ``False`` for intensity, probability and distance data.

    Returns
    -------
    Volume
        ``kind="mask"`` (uint8) or ``kind="probability"`` (float32); inside is
        ``> 0.5`` in both. The array is the object's bounding box plus one
        voxel (clipped to the scan), with the affine shifted to match, so it
        costs memory in proportion to the object.
    """
    from .extract import _bbox, _inside_mask, resolve_iso, tie_free_level

    data = volume.data
    if label is not None:
        mask = data == int(label)
        if not mask.any():
            raise EmptyResultError(f"label {label} is not present")
        lvl, side, binary = 0.5, "above", True
    else:
        iso, side = resolve_iso(volume, level, inside)
        src = data.view(np.uint8) if data.dtype == bool else data
        lvl = tie_free_level(src, iso, side)
        mask = _inside_mask(src, lvl, side)
        if not mask.any():
            raise EmptyResultError(f"nothing inside at iso {iso:g}; values span {src.min()}…{src.max()}")
        binary = volume.kind in ("mask", "labels")
    box = _bbox(mask)
    lo = [max(s.start - 1, 0) for s in box]
    hi = [min(s.stop + 1, n) for s, n in zip(box, data.shape)]
    sl = tuple(slice(a, b) for a, b in zip(lo, hi))
    m = mask[sl]
    filled = _fill_binary(m)
    affine = volume.affine.copy()
    affine[:3, 3] = volume.affine[:3, :3] @ np.asarray(lo, float) + volume.affine[:3, 3]
    meta = dict(volume.meta, filled_cavity_voxels=int(filled.sum() - m.sum()), crop_offset=lo)
    if as_mask is None:
        as_mask = binary
    if as_mask:
        return Volume(filled.view(np.uint8), affine, kind="mask", label_names=dict(volume.label_names),
                      label_colors=dict(volume.label_colors), meta=meta)
    crop = (data.view(np.uint8) if data.dtype == bool else data)[sl]
    sign = 1.0 if side == "above" else -1.0
    vmin, vmax = float(crop.min()), float(crop.max())
    span = 2.0 * max(abs(vmax - lvl), abs(vmin - lvl), 1e-30)
    g = np.empty(crop.shape, dtype=np.float32)
    # In place, chunk by slice: no float64 copy of the crop.
    for k in range(crop.shape[2]):
        g[:, :, k] = 0.5 + sign * (crop[:, :, k].astype(np.float64) - lvl) / span
    g[filled & ~m] = 1.0
    return Volume(g, affine, kind="probability", label_names=dict(volume.label_names),
                  label_colors=dict(volume.label_colors), meta=meta)


def _fill_binary(mask: np.ndarray) -> np.ndarray:
    """binary_fill_holes on the bounding box of ``mask`` (bool in, bool out)."""
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    out = mask.copy()
    box = _bbox(mask)
    if box is None:
        return out
    out[box] = ndimage.binary_fill_holes(mask[box])
    return out


def _bbox(mask):
    from .extract import _bbox as bbox

    return bbox(mask)
