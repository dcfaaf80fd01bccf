"""Hollowing for resin printing (``--hollow WALL_MM``): keep a wall, empty the inside.

:func:`hollow` returns a volume whose isosurface at 0.5 ("above") is the
shell: the object's own outer surface, wound outward, plus an inner surface
at ``wall_mm`` from it, wound into the cavity (negative signed volume), so
the extracted mesh's signed volume is the material volume.

How the wall is measured
------------------------
The wall is measured from the surface the user will print, not from voxel
centres: the outer marching-cubes surface is extracted exactly as the
pipeline would, and every voxel near either wall face gets its exact signed
distance ``s`` to that mesh (negative inside). The returned field is
``0.5 - max(s, -wall - s) / c`` (clipped to [0, 1]), which is above 0.5
exactly for ``-wall < s < 0``; marching cubes interpolates ``s`` linearly
between voxels, so both faces land with sub-voxel accuracy - the outer one
back on the original surface (to second order in voxel size over the radius
of curvature), the inner one at ``wall_mm`` from it. The result does not
depend on the spacing being isotropic, the grid oblique, or the affine
mirrored.

For binary inputs (masks, labels) the raw surface is terraced by about
+-0.3 voxel and the nearest-point distance from deep voxels sees the innermost
terrace corners, which thickened the wall by 0.13 mm on average (+6.5 %
material for an r = 20 mm sphere in 1 mm voxels). There the inner face is
measured from a Taubin-smoothed copy of the outer surface - the surface the
pipeline's smoothing approaches - which brought the error to 0.1-0.3 %; the
outer face stays the raw surface. Locally the wall can then be up to ~0.4
voxel thinner than asked where the raw surface has an inward terrace corner.

A Euclidean distance transform of the inside mask in millimetres
(``scipy.ndimage.distance_transform_edt`` with the spacing as sampling,
computed slab by slab and clipped, to bound memory) only chooses which voxels
need exact distances: for an inside voxel, the exact distance to the surface
is at most its EDT depth (the segment to the nearest outside voxel centre
crosses the surface) and at least depth minus a voxel diagonal.
"""
from __future__ import annotations

import numpy as np

from ..errors import EmptyResultError, UsageError
from ..model import Volume

#: Voxel distances computed per batch (bounds temporary memory).
_BATCH = 1_000_000


def hollow(volume: Volume, wall_mm: float, *, level: float | None = None, inside: str | None = None,
           label: int | None = None, min_cavity_mm3: float | None = None, engine: str = "fast") -> Volume:
    """A shell of thickness ``wall_mm`` as a volume to extract at 0.5 (inside above).

    Parameters
    ----------
    volume : Volume
        Any kind: the object is decided exactly as extraction decides it.
    wall_mm : float
        Wall thickness in mm; must be at least the largest voxel spacing so
        every grid line through the wall samples it.
    level, inside : optional
        Isovalue and side, as for :func:`mcube.stages.extract.extract_surface`.
    label : int, optional
        Hollow the object ``data == label`` of a label map.
    min_cavity_mm3 : float, optional
        Cavities smaller than this stay solid (a pocket of a few voxels traps
        resin and saves nothing). Default: 8 voxels.
    engine : str
        Marching-cubes engine used for the outer surface.

    Returns
    -------
    Volume
        float32, ``kind="probability"``, on the object's bounding box plus a
        margin (affine shifted to match); ``meta["hollow_wall_mm"]`` and
        ``meta["cavities"]`` (number of cavities kept).

    Raises
    ------
    UsageError
        Non-positive wall, a wall thinner than the largest voxel spacing, or
        a wall that would break through to the cavity somewhere (where the
        part is thinner than twice the wall, or the voxels too coarse to keep
        outside and cavity apart): the message says where and which wall
        thickness works.
    EmptyResultError
        Nothing inside at the level.
    """
    out, breaches = _shell(volume, wall_mm, level=level, inside=inside, label=label,
                           min_cavity_mm3=min_cavity_mm3, engine=engine)
    if breaches.size:
        raise UsageError(_breach_message(volume, out, breaches, wall_mm, level, inside, label, min_cavity_mm3, engine))
    return out


#: Walls tried, as multiples of the one asked for, to suggest one that works.
_SUGGEST = (1.25, 1.5, 2.0, 3.0)


def _breach_message(volume, out, breaches, wall_mm, level, inside, label, min_cavity_mm3, engine) -> str:
    where = out.index_to_world(np.stack(np.unravel_index(breaches[:1], out.shape), axis=1))[0]
    spot = ", ".join(f"{c:.0f}" for c in where)
    hmax = float(volume.spacing.max())
    works = None
    for f in _SUGGEST:
        trial = float(np.ceil(wall_mm * f * 2) / 2)  # half-millimetre steps
        got, left = _shell(volume, trial, level=level, inside=inside, label=label,
                           min_cavity_mm3=min_cavity_mm3, engine=engine)
        if not left.size:
            works = (trial, got.meta["cavities"])
            break
    hint = (f"--hollow {works[0]:g} keeps the wall closed ({works[1]} cavit{'y' if works[1] == 1 else 'ies'})"
            if works else "no wall up to 3x this one keeps the cavity closed")
    return (f"--hollow {wall_mm:g}: the wall would break through to the cavity (first near "
            f"({spot}) mm LPS), where the part is thinner than about twice the wall or its {hmax:g} mm voxels are "
            f"too coarse; {hint}, or resample the volume to voxels of {wall_mm / 3:.2g} mm or less")


def _breaches(g: np.ndarray, m: np.ndarray, affine: np.ndarray, outer, cavities: int, engine: str) -> np.ndarray:
    """Where the shell's wall fails: flat indices of cells near which the extracted hollow differs
    in topology from the part; empty when it does not.

    The extracted shell must be the part's own surface (the same shells with
    the same Euler characteristics) plus cavities facing inward, none with
    more handles than the part. Marching
    cubes joins outside and cavity where the two meet in one grid cell with
    the wall between them only along a diagonal: a tunnel. Those cells are
    where it can happen, so they locate the failure for the message.
    """
    from scipy import ndimage

    from ..mesh.shells import shells
    from .extract import extract_surface

    low = g < 0.5
    if not (low & m).any():
        return np.zeros(0, dtype=np.int64)
    got = shells(extract_surface(Volume(g, affine, kind="probability"), 0.5, engine=engine))
    want = sorted(s.euler for s in shells(outer) if not s.inward)
    inward = [s for s in got if s.inward]
    # Every cavity kept is a closed inward shell (one that opened to the
    # outside merges with the part's surface, whatever that does to its Euler
    # characteristic); a cavity may have fewer handles than the part (the
    # wall around a thin tunnel is solid), never more (the offset surface
    # pinching).
    if sorted(s.euler for s in got if not s.inward) == want and len(inward) == cavities and all(
            s.euler >= min(want) for s in inward):
        return np.zeros(0, dtype=np.int64)
    # 2x2x2 blocks holding both outside and cavity voxels (the same block for both filters)
    o_near = ndimage.maximum_filter(low & ~m, size=2, origin=-1)
    c_near = ndimage.maximum_filter(low & m, size=2, origin=-1)
    cells = np.flatnonzero(o_near & c_near)
    return cells if cells.size else np.flatnonzero(low & m)[:1]


def _shell(volume: Volume, wall_mm: float, *, level, inside, label, min_cavity_mm3, engine) -> tuple[Volume, np.ndarray]:
    """The shell field of :func:`hollow` and the cells where its wall breaks through."""
    from scipy import ndimage

    from .extract import _inside_mask, extract_surface, resolve_iso, tie_free_level
    from .smooth import taubin

    wall = float(wall_mm)
    if not np.isfinite(wall) or wall <= 0:
        raise UsageError(f"--hollow needs a positive wall thickness in mm, got {wall_mm}")
    spacing = volume.spacing
    hmax = float(spacing.max())
    if wall < hmax:
        raise UsageError(f"wall of {wall:g} mm is thinner than the voxel spacing ({hmax:g} mm); "
                         "use a thicker wall or resample the volume finer")
    data = volume.data
    binary = label is not None or volume.kind in ("mask", "labels") or data.dtype == bool
    if label is not None:
        mask = data == int(label)
        if not mask.any():
            raise EmptyResultError(f"label {label} is not present")
        outer = extract_surface(volume, label=int(label), engine=engine)
        src, lvl, side = mask.view(np.uint8), 0.5, "above"
    else:
        iso, side = resolve_iso(volume, level, inside)
        src = data.view(np.uint8) if data.dtype == bool else data
        lvl = tie_free_level(src, iso, side)
        mask = _inside_mask(src, lvl, side)
        outer = extract_surface(volume, iso, inside=side, engine=engine)

    # Crop to the object with a margin of 2 voxels of outside (padded beyond
    # the scan: extraction closes objects at the array edge the same way).
    from .extract import _bbox

    box = _bbox(mask)
    pad = 2
    lo = np.array([s.start for s in box]) - pad
    hi = np.array([s.stop for s in box]) + pad
    src_lo = np.maximum(lo, 0)
    src_hi = np.minimum(hi, data.shape)
    inner_sl = tuple(slice(a - l, b - l) for a, b, l in zip(src_lo, src_hi, lo))
    outer_sl = tuple(slice(a, b) for a, b in zip(src_lo, src_hi))
    m = np.zeros(tuple(hi - lo), dtype=bool)
    m[inner_sl] = mask[outer_sl]
    affine = volume.affine.copy()
    affine[:3, 3] = volume.affine[:3, :3] @ lo.astype(float) + volume.affine[:3, 3]

    # The outer face is the extraction's own surface, exactly: a linear map of
    # the input's values to 0.5 at the level (marching cubes interpolates the
    # same crossings and resolves the same saddles, so the part keeps its
    # topology and position), scaled so no voxel next to the surface clips.
    sign = 1.0 if side == "above" else -1.0
    f_outer = np.zeros(m.shape, dtype=np.float32)
    near = ndimage.binary_dilation(m) ^ ndimage.binary_erosion(m)
    vals = np.full(m.shape, np.nan, dtype=np.float64)
    vals[inner_sl] = sign * (src[outer_sl].astype(np.float64) - float(lvl))
    scale = 2.0 * float(np.nanmax(np.abs(vals[near]))) if np.isfinite(vals[near]).any() else 1.0
    f_outer[:] = np.clip(0.5 + np.nan_to_num(vals, nan=-scale) / max(scale, 1e-30), 0.0, 1.0)
    del vals

    # The inner face: exact distances ``si`` to the reference surface for the
    # voxels near it (see module docs for the bounds), ``0.5 + (wall + si) / c``.
    # A binary mask's surface is terraced (+-0.3 voxel); the distance from deep
    # voxels sees the innermost terrace corners, thickening the wall by ~0.15
    # voxel on average (+6.5 % material on an r = 20 voxel sphere). The inner
    # face is therefore measured from a Taubin-smoothed copy of the outer
    # surface, the one the pipeline's smoothing will approach.
    diag = _max_cell_diagonal(volume.affine)
    reach = wall + hmax + diag
    depth = bounded_depth(m, spacing, reach + hmax)
    inner_band = m & (depth >= wall - hmax - diag) & (depth <= reach)
    # (the pipeline's own Taubin filter, 20 iterations: a binary-mask sphere's
    # mean wall came out at 2.00 mm for 2 asked, against 1.87 from the raw surface)
    ref = taubin(outer, 20, lamb=0.5, mu=-0.53).vertices if binary else outer.vertices
    idx = np.flatnonzero(inner_band)
    si = _signed_distances(idx, m, affine, ref, outer.faces)
    # c = 2 voxels: both ends of every grid edge crossing the inner face stay
    # unclipped (linear interpolation exact), and a wall of one voxel or more
    # already reaches 1 at the outer face, which the minimum then leaves alone.
    c = 2.0 * hmax
    f_inner = np.zeros(m.shape, dtype=np.float32)
    f_inner[~m | (depth < wall - hmax - diag)] = 1.0  # in the wall (or outside, where f_outer decides)
    f_inner.ravel()[idx] = np.clip(0.5 + (wall + si) / c, 0.0, 1.0)
    g = np.minimum(f_outer, f_inner)
    del f_outer, f_inner

    # Everything below 0.5 is either the outside, a cavity worth keeping, or
    # filled: cavities too small to be worth it (a pocket of a few voxels
    # traps resin and saves nothing) and pits of the outside that touch it
    # only along an edge or a corner (marching cubes could close them into a
    # void inside the wall). Components in 6-connectivity, so what stays open
    # is face-connected, which marching cubes keeps connected.
    low = g < 0.5
    lab, n_low = ndimage.label(low)
    rim = np.unique(np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(), lab[:, -1].ravel(),
                                    lab[:, :, 0].ravel(), lab[:, :, -1].ravel()]))
    sizes = np.bincount(lab.ravel(), minlength=n_low + 1)
    min_vox = 8 if min_cavity_mm3 is None else float(min_cavity_mm3) / volume.voxel_volume_mm3
    exterior = np.zeros(n_low + 1, dtype=bool)
    exterior[rim] = True
    keep = exterior | (sizes >= min_vox)
    keep[0] = True  # (label 0: everything at or above 0.5)
    g[~keep[lab]] = 1.0
    kept = int(np.count_nonzero(keep[1:] & ~exterior[1:]))
    del lab
    meta = dict(volume.meta, hollow_wall_mm=wall, cavities=int(kept), crop_offset=lo.tolist())
    out = Volume(g, affine, kind="probability", label_names=dict(volume.label_names),
                 label_colors=dict(volume.label_colors), meta=meta)
    return out, _breaches(g, m, affine, outer, kept, engine)


def _signed_distances(idx, m, affine, vertices, faces) -> np.ndarray:
    """Exact distance from voxel centres ``idx`` (flat, in ``m``) to the mesh; negative inside ``m``."""
    from ..mesh.deviation import point_mesh_distance

    out = np.empty(idx.size, dtype=np.float64)
    for b0 in range(0, idx.size, _BATCH):
        sel = idx[b0:b0 + _BATCH]
        ijk = np.stack(np.unravel_index(sel, m.shape), axis=1).astype(np.float64)
        world = ijk @ affine[:3, :3].T + affine[:3, 3]
        d = point_mesh_distance(world, vertices, faces)
        out[b0:b0 + _BATCH] = np.where(m.ravel()[sel], -d, d)
    return out


def _max_cell_diagonal(affine: np.ndarray) -> float:
    """Longest diagonal of a grid cell in mm (sheared grids have unequal diagonals)."""
    a = affine[:3, :3]
    best = 0.0
    for sy in (1.0, -1.0):
        for sz in (1.0, -1.0):
            best = max(best, float(np.linalg.norm(a @ np.array([1.0, sy, sz]))))
    return best


def bounded_depth(mask: np.ndarray, spacing, max_mm: float, slab: int = 64) -> np.ndarray:
    """Distance (mm) from each inside voxel centre to the nearest outside voxel centre, clipped at ``max_mm``.

    Computed slab by slab along the last axis with an overlap of ``max_mm``:
    a distance up to ``max_mm`` only involves outside voxels within that
    reach, so clipping makes the slabs agree with one global transform while
    the EDT's temporaries (about 20 bytes per voxel) stay slab-sized.
    Outside voxels get 0. float32.
    """
    from scipy import ndimage

    sp = np.asarray(spacing, dtype=np.float64)
    nk = mask.shape[2]
    over = int(np.ceil(max_mm / sp[2])) + 1
    out = np.zeros(mask.shape, dtype=np.float32)
    for k0 in range(0, nk, slab):
        k1 = min(k0 + slab, nk)
        e0, e1 = max(k0 - over, 0), min(k1 + over, nk)
        sub = mask[:, :, e0:e1]
        if not sub[:, :, k0 - e0:k1 - e0].any():
            continue
        if sub.all():
            out[:, :, k0:k1] = max_mm  # no outside voxel within reach
            continue
        d = ndimage.distance_transform_edt(sub, sampling=sp)
        out[:, :, k0:k1] = np.minimum(d[:, :, k0 - e0:k1 - e0], max_mm)
    return out
