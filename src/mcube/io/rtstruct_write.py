"""Write meshes or masks as an RT Structure Set (RTSTRUCT) on a reference image series.

Radiotherapy planning systems take structures as planar contours on the
slices of the planning CT, not as meshes. :func:`write_rtstruct` intersects
each structure with every slice plane of the reference series and writes the
closed polygons, each referencing the SOP Instance of its slice.

Contours
--------
* **Mesh**: the plane-mesh intersection per slice. A vertex exactly on a plane
  counts as above it (symbolic perturbation), so every crossed triangle gives
  one segment between two of its edges, and segments chain through shared
  edges into closed loops - for a closed 2-manifold mesh, exactly. Segments
  follow the mesh winding, so outer boundaries run counter-clockwise about
  the slice normal and holes clockwise. Open fragments (a mesh that is not
  closed) are dropped with a warning.
* **Mask** (``kind="mask"`` or one label of ``kind="labels"``) on the
  reference grid, or on a crop of it (same axes and spacing, integer voxel
  offset - what :func:`mcube.io.rtstruct.load_rtstruct_rois` returns):
  marching squares (``skimage.measure.find_contours`` at 0.5 on the padded
  slice) per slice. The polygons pass between voxel centres, so rasterising
  them back with the even-odd rule at voxel centres gives the same voxels.
  A mask on another grid is meshed first (marching cubes at 0.5) and cut
  like a mesh, with a warning.

Holes and islands are separate ``CLOSED_PLANAR`` contours on the same slice,
which even-odd (XOR) readers - mcube, Eclipse, RayStation, 3D Slicer - fill
correctly.

The file
--------
RT Structure Set IOD: Patient and General Study modules copied from the
reference (the structure set belongs to that patient's study; the values are
never logged or put in messages), RT Series with a new Series Instance UID,
Frame of Reference, General Equipment, Structure Set (Referenced Frame of
Reference -> Study -> Series -> every image of the reference), ROI Contour
(ROIDisplayColor,
ContourImageSequence per contour), RT ROI Observations, SOP Common with a new
SOP Instance UID, UTF-8 character set. Implicit VR Little Endian, the
transfer syntax every DICOM reader supports and the one without the 64 KB
limit explicit VR puts on a DS element (long contours exceed it).
"""
from __future__ import annotations

import datetime
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import EmptyResultError, GeometryError, InputFormatError, UsageError
from ..model import Mesh, Volume

log = logging.getLogger("mcube")

RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
#: RTReferencedStudySequence's ReferencedSOPClassUID: Study Component Management, by convention.
STUDY_SOP_CLASS = "1.2.840.10008.3.1.2.3.1"
#: A mask grid matches the reference when axes agree within this (mm per voxel step).
GRID_TOL_MM = 1e-3
#: Coordinates are written with this many decimals (0.1 um).
DECIMALS = 4


@dataclass
class RTStructResult:
    """What :func:`write_rtstruct` wrote."""

    path: Path
    rois: list[dict]  # number, name, color, n_contours, n_slices, source ("mesh" | "mask")
    n_slices: int  # reference slices carrying at least one contour
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------- mesh -> contours
def mesh_plane_contours(vertices: np.ndarray, faces: np.ndarray, normal: np.ndarray, heights: np.ndarray):
    """Closed polygons where a mesh crosses planes ``x . normal = h``.

    Parameters
    ----------
    vertices : ndarray (N, 3)
    faces : ndarray (M, 3)
        Consistently wound (outward, counter-clockwise).
    normal : ndarray (3,)
        Unit normal shared by the planes.
    heights : ndarray (K,)
        Plane offsets, increasing.

    Returns
    -------
    loops : dict[int, list[ndarray]]
        Plane index -> closed polygons, each (P, 3) without the closing
        repeat, counter-clockwise about ``normal`` for outer boundaries.
    n_open : int
        Chains that did not close (open or non-manifold mesh), dropped.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    h = np.asarray(heights, dtype=np.float64)
    if f.size == 0 or h.size == 0:
        return {}, 0
    d = v @ np.asarray(normal, dtype=np.float64)
    df = d[f]
    # Plane k crosses a face when some vertex is below it and some at/above: dmin < h_k <= dmax.
    first = np.searchsorted(h, df.min(axis=1), side="right")
    last = np.searchsorted(h, df.max(axis=1), side="right")
    count = last - first
    face = np.repeat(np.arange(f.shape[0]), count)
    if face.size == 0:
        return {}, 0
    plane = first[face] + (np.arange(face.size) - np.repeat(np.cumsum(count) - count, count))
    above = df[face] >= h[plane][:, None]
    n_above = above.sum(axis=1)
    # The lone vertex (alone on its side) and its two neighbours in winding order.
    lone = np.where(n_above == 1, np.argmax(above, axis=1), np.argmin(above, axis=1))
    fv = f[face]
    rows = np.arange(face.size)
    a = fv[rows, lone]
    b = fv[rows, (lone + 1) % 3]
    c = fv[rows, (lone + 2) % 3]
    # Lone vertex above: the cut runs from edge ab to edge ca along n x (face normal).
    up = n_above == 1
    s_from = np.where(up, _edge_key(plane, a, b, v.shape[0]), _edge_key(plane, c, a, v.shape[0]))
    s_to = np.where(up, _edge_key(plane, c, a, v.shape[0]), _edge_key(plane, a, b, v.shape[0]))
    keys, inv = np.unique(np.concatenate([s_from, s_to]), return_inverse=True)
    start, end = inv[: face.size], inv[face.size:]
    points, point_plane = _edge_points(keys, v, d, h)
    succ = np.full(keys.size, -1, dtype=np.int64)
    succ[start] = end
    loops, n_open = _chain(succ, np.bincount(start, minlength=keys.size), np.bincount(end, minlength=keys.size))
    out: dict[int, list[np.ndarray]] = {}
    for loop in loops:
        poly = _clean_polygon(points[loop])
        if poly is not None:
            out.setdefault(int(point_plane[loop[0]]), []).append(poly)
    for k in list(out):
        out[k] = _drop_twins(out[k])
        if not out[k]:
            del out[k]
    return out, n_open


def _drop_twins(polys: list[np.ndarray]) -> list[np.ndarray]:
    """Remove pairs of loops made of the same points (a plane touching the mesh along a ring).

    Cut just below a ring of vertices lying in the plane (the top of a torus,
    the lid of a box), the surface gives an infinitely thin band: two loops
    through the same points with opposite orientation. Even-odd readers
    cancel them anyway; others would fill the disc.
    """
    if len(polys) < 2:
        return polys
    keys = [frozenset(map(tuple, np.round(p, 6).tolist())) for p in polys]
    drop: set[int] = set()
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            if i not in drop and j not in drop and len(keys[i]) == len(keys[j]) and keys[i] == keys[j]:
                drop.update((i, j))
    return [p for i, p in enumerate(polys) if i not in drop]


def _edge_key(plane: np.ndarray, p: np.ndarray, q: np.ndarray, n: int) -> np.ndarray:
    """One id per (plane, undirected edge): both faces of an edge name its crossing alike."""
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    return (plane.astype(np.int64) * n + lo) * n + hi


def _edge_points(keys: np.ndarray, v: np.ndarray, d: np.ndarray, h: np.ndarray):
    n = v.shape[0]
    plane = keys // (n * n)
    lo = (keys // n) % n
    hi = keys % n
    # Interpolated from the (lo, hi) order, so both faces get bit-identical points.
    t = (h[plane] - d[lo]) / (d[hi] - d[lo])
    return v[lo] + t[:, None] * (v[hi] - v[lo]), plane


def _chain(succ: np.ndarray, n_out: np.ndarray, n_in: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Cycles of the successor map; chains that end or branch are counted, not returned."""
    bad = (n_out != 1) | (n_in != 1)
    seen = np.zeros(succ.size, dtype=bool)
    succ_l = succ.tolist()
    loops, n_open = [], 0
    for s in range(succ.size):
        if seen[s]:
            continue
        path = [s]
        seen[s] = True
        nxt = succ_l[s]
        while nxt >= 0 and not seen[nxt]:
            seen[nxt] = True
            path.append(nxt)
            nxt = succ_l[nxt]
        idx = np.asarray(path, dtype=np.int64)
        if nxt == s and not bad[idx].any():
            loops.append(idx)
        else:
            n_open += 1
    return loops, n_open


def _clean_polygon(p: np.ndarray, tol: float = 1e-7) -> np.ndarray | None:
    """Drop repeated points (a vertex on the plane yields one per edge); None if degenerate."""
    step = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1)
    p = p[step > tol]
    if p.shape[0] < 3:
        return None
    centred = p - p.mean(axis=0)
    area2 = np.linalg.norm(np.cross(centred, np.roll(centred, -1, axis=0)).sum(axis=0))
    return p if area2 > 1e-9 else None


# --------------------------------------------------------------- mask -> contours
def mask_slice_contours(mask2d: np.ndarray) -> list[np.ndarray]:
    """Closed marching-squares polygons (P, 2) of (i, j) indices around a 2-D mask's voxels."""
    from skimage.measure import find_contours

    m = np.asarray(mask2d).astype(np.float32)
    out = []
    for c in find_contours(np.pad(m, 1), 0.5):
        c = c[:-1] if c.shape[0] > 1 and np.allclose(c[0], c[-1]) else c
        if c.shape[0] >= 3:
            out.append(c - 1.0)
    return out


def on_reference_grid(mask: np.ndarray, vol: Volume, ref: Volume) -> tuple[np.ndarray, np.ndarray] | None:
    """``mask`` (on ``vol``'s grid) in the reference's index order, and its voxel offset there.

    The grids match when ``vol``'s index axes are the reference's, possibly
    permuted or reversed (a NIfTI written in another slice order), with the
    same spacing and an integer voxel offset. Returns None otherwise.
    """
    m = np.linalg.inv(ref.affine) @ vol.affine
    rot, shift = m[:3, :3], m[:3, 3]
    perm = np.argmax(np.abs(rot), axis=0)  # reference axis of each mask axis
    sign = np.sign(rot[perm, np.arange(3)])
    ideal = np.zeros((3, 3))
    ideal[perm, np.arange(3)] = sign
    tol = GRID_TOL_MM / float(np.min(ref.spacing))
    if sorted(perm) != [0, 1, 2] or not np.allclose(rot, ideal, atol=tol):
        return None
    if np.any(np.abs(shift - np.rint(shift)) > 10 * tol):
        return None
    arr = mask
    for a in range(3):
        if sign[a] < 0:
            arr = np.flip(arr, axis=a)
    # Result axis b comes from the mask axis a with perm[a] == b.
    arr = np.transpose(arr, np.argsort(perm))
    offset = np.empty(3, dtype=np.int64)
    for a in range(3):
        b = perm[a]
        start = shift[b] - (mask.shape[a] - 1 if sign[a] < 0 else 0)
        offset[b] = int(np.rint(start))
    return arr, offset


def _mask_contours(mask: np.ndarray, offset: np.ndarray, ref: Volume) -> dict[int, list[np.ndarray]]:
    """Marching-squares contours per slice of a bool mask in reference index order."""
    out: dict[int, list[np.ndarray]] = {}
    for k in np.flatnonzero(mask.any(axis=(0, 1))):
        sl = mask[:, :, k]
        ii = np.flatnonzero(sl.any(axis=1))
        jj = np.flatnonzero(sl.any(axis=0))
        crop = sl[ii[0]: ii[-1] + 1, jj[0]: jj[-1] + 1]
        kr = int(k + offset[2])
        for c in mask_slice_contours(crop):
            ijk = np.column_stack([c[:, 0] + ii[0] + offset[0], c[:, 1] + jj[0] + offset[1], np.full(len(c), kr)])
            out.setdefault(kr, []).append(ref.index_to_world(ijk))
    return out


def _crop(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounding box of True voxels and its start index (None when empty)."""
    lo, hi = [], []
    for ax in range(3):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax)))
        if hit.size == 0:
            return None
        lo.append(int(hit[0]))
        hi.append(int(hit[-1]) + 1)
    return mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], np.array(lo)


# --------------------------------------------------------------- inputs
@dataclass
class _Roi:
    name: str
    color: tuple[int, int, int]
    source: str
    contours: dict[int, list[np.ndarray]] = field(default_factory=dict)


def _structures(items) -> list[tuple[str, object, int | None, str | None, tuple | None]]:
    """(kind, object, label value, name, colour) per ROI, in input order."""
    if isinstance(items, (Mesh, Volume)):
        items = [items]
    out = []
    for it in items:
        if isinstance(it, (list, tuple)):
            out.extend(_structures(it))
        elif isinstance(it, Mesh):
            out.append(("mesh", it, it.label, it.name, it.color))
        elif isinstance(it, Volume):
            if it.kind == "mask":
                name = it.meta.get("name") or it.label_names.get(1)
                out.append(("mask", it, None, name, it.label_colors.get(1) or it.meta.get("color")))
            elif it.kind == "labels":
                for v in _present(it.data):
                    out.append(("label", it, v, it.label_names.get(v) or f"label_{v}", it.label_colors.get(v)))
            else:
                raise UsageError(f"contours need meshes, masks or label maps; got a volume of {it.kind} values "
                                 "(give a mask, or mesh it first with mcube extract)")
        else:
            raise UsageError(f"cannot write {type(it).__name__} as an RTSTRUCT structure")
    return out


def _present(data: np.ndarray) -> list[int]:
    """Nonzero label values present, ascending (bincount: one pass, no sort of the volume)."""
    if np.issubdtype(data.dtype, np.integer) and data.size and data.min() >= 0 and data.max() < 1 << 16:
        return [int(i) for i in np.flatnonzero(np.bincount(data.ravel())) if i != 0]
    return [int(v) for v in np.unique(data) if v != 0]


def load_structures(paths: Sequence[str | os.PathLike], *, labels: str | None = None,
                    names: Sequence[str] | None = None) -> list[Mesh | Volume]:
    """Read mesh files and mask / label-map volumes for :func:`write_rtstruct` (the CLI's inputs).

    Parameters
    ----------
    paths : sequence of path
        Mesh files (STL/PLY/OBJ/3MF/GLB) or volumes (NIfTI, NRRD, MHA...).
    labels : str, optional
        ``--labels`` selection applied to label maps (default: all present).
    names : sequence of str, optional
        ROI names, one per resulting structure, in order.
    """
    from .load import load_volume
    from .mesh_read import READERS, read_mesh
    from ..labels import LabelTable, resolve_labels

    out: list[Mesh | Volume] = []
    for p in map(Path, paths):
        if p.suffix.lower() in READERS:
            got = read_mesh(p)
            got = got if isinstance(got, list) else [got]
            for i, m in enumerate(got):
                out.append(m if m.name else m.copy_with(name=p.stem if len(got) == 1 else f"{p.stem}_{i + 1}"))
            continue
        vol = load_volume(p)
        for v in vol if isinstance(vol, list) else [vol]:
            if v.kind == "labels" and labels not in (None, "", "all"):
                keep = resolve_labels(labels, _present(v.data), LabelTable(v.label_names))
                v = v.with_data(np.where(np.isin(v.data, keep), v.data, 0).astype(v.data.dtype))
            if v.kind == "mask" and not (v.meta.get("name") or v.label_names.get(1)):
                v = v.with_data(v.data, label_names={1: _stem(p)})
            out.append(v)
    if names:
        flat = _structures(out)
        if len(names) != len(flat):
            raise UsageError(f"--name given {len(names)} time(s) for {len(flat)} structure(s)")
        it = iter(names)
        renamed: list[Mesh | Volume] = []
        for obj in out:
            if isinstance(obj, Mesh):
                renamed.append(obj.copy_with(name=next(it)))
            elif obj.kind == "mask":
                renamed.append(obj.with_data(obj.data, label_names={1: next(it)}, meta={**obj.meta, "name": None}))
            else:
                ids = _present(obj.data)
                renamed.append(obj.with_data(obj.data, label_names={**obj.label_names, **{i: next(it) for i in ids}}))
        out = renamed
    return out


def _stem(p: Path) -> str:
    from .common import input_stem

    return input_stem(p)


# --------------------------------------------------------------- reference
def _reference(reference, series_uid: str | None):
    """(Volume, header dataset of one reference image, SOP Class UID)."""
    import pydicom

    from .dicom import load_dicom
    from .dicom_scan import quiet_pydicom, scan_dicom

    ref_path = Path(reference)
    scan = scan_dicom(ref_path)
    if not scan.series:
        from ..errors import InputNotFoundError

        raise InputNotFoundError(f"no DICOM image series in reference {ref_path}")
    vol = load_dicom(ref_path, series_uid=series_uid, scan=scan)
    chosen = scan.get(vol.meta["series_key"])
    with quiet_pydicom():
        hdr = pydicom.dcmread(chosen.headers[0].path, stop_before_pixels=True)
    if not vol.meta.get("frame_of_reference_uid"):
        raise InputFormatError("the reference images carry no FrameOfReferenceUID, so an RTSTRUCT cannot be "
                               "anchored to them; give the original (not anonymised-away) series")
    if not vol.meta.get("study_uid"):
        raise InputFormatError("the reference images carry no StudyInstanceUID; give the original series")
    return vol, hdr, str(hdr.get("SOPClassUID", "") or "1.2.840.10008.5.1.4.1.1.2")


# --------------------------------------------------------------- writing
def write_rtstruct(meshes_or_masks, reference_ct_folder: str | os.PathLike, path: str | os.PathLike, *,
                   series_uid: str | None = None, structure_set_label: str = "mcube",
                   overwrite: bool = True) -> RTStructResult:
    """Write structures as an RTSTRUCT on the slices of a reference image series.

    Parameters
    ----------
    meshes_or_masks : Mesh, Volume or sequence of them
        World-space (LPS; RAS meshes are converted) meshes, ``kind="mask"``
        volumes (nonzero = inside) and ``kind="labels"`` volumes (one ROI per
        nonzero label). ROI names come from ``Mesh.name`` / ``label_names``
        (else ``ROI_n``), colours from ``Mesh.color`` / ``label_colors``
        (else the label palette).
    reference_ct_folder : path
        The image series (DICOM folder, or one file of it) the structures
        belong to.
    path : path
        The RTSTRUCT to write (atomically).
    series_uid : str, optional
        SeriesInstanceUID of the reference when its folder holds several.
    structure_set_label : str
        StructureSetLabel (16 characters at most).
    overwrite : bool
        Replace ``path`` if it exists.

    Returns
    -------
    RTStructResult

    Raises
    ------
    UsageError
        Nothing to write, a volume that is not a mask/label map, a bad label.
    InputNotFoundError, InputFormatError, GeometryError
        Reference missing or unusable (no Frame of Reference / Study UID).
    EmptyResultError
        No structure crosses any slice of the reference.
    OutputError
        ``path`` exists (``overwrite=False``) or cannot be written.
    """
    from .label_table import default_color
    from .atomic import check_writable

    path = Path(path)
    check_writable(path, overwrite)
    label_text = str(structure_set_label or "mcube")
    if len(label_text) > 16:
        raise UsageError(f"the structure set label may have 16 characters at most, got {len(label_text)}")
    structs = _structures(meshes_or_masks)
    if not structs:
        raise UsageError("no structure given to write as contours")
    ref, hdr, image_class = _reference(reference_ct_folder, series_uid)
    uids = list(ref.meta.get("sop_instance_uids") or [None] * ref.shape[2])
    frames = ref.meta.get("frame_numbers") or [None] * len(uids)
    normal = np.cross(ref.affine[:3, 0], ref.affine[:3, 1])
    normal /= np.linalg.norm(normal)
    heights = ref.index_to_world(np.column_stack([np.zeros((ref.shape[2], 2)), np.arange(ref.shape[2])])) @ normal
    if ref.shape[2] > 1 and heights[1] < heights[0]:
        normal, heights = -normal, -heights  # plane offsets must increase with k
    warnings: list[str] = []
    n_interp = sum(u is None for u in uids)
    if n_interp:
        warnings.append(f"{n_interp} slice(s) of the reference were interpolated (gaps); they carry no contours")

    rois: list[_Roi] = []
    taken: set[str] = set()
    for n, (kind, obj, value, name, color) in enumerate(structs, start=1):
        name = _unique(_roi_name(name, n), taken)
        lab = value if value is not None else (obj.label if isinstance(obj, Mesh) else None)
        color = tuple(int(c) for c in color[:3]) if color is not None else default_color(lab if lab else n)
        roi = _Roi(name, color, "mesh" if kind == "mesh" else "mask")
        if kind == "mesh":
            roi.contours, n_open = _mesh_on_slices(obj, normal, heights)
            if n_open:
                warnings.append(f"ROI {name!r}: dropped {n_open} open contour fragment(s); the mesh is not closed")
        else:
            roi.contours = _volume_contours(obj, value, ref, normal, heights, name, warnings)
        dropped = [k for k in roi.contours if uids[k] is None]
        for k in dropped:
            del roi.contours[k]
        if not roi.contours:
            warnings.append(f"ROI {name!r} crosses no slice of the reference; written without contours")
        rois.append(roi)
    if not any(r.contours for r in rois):
        raise EmptyResultError("no structure crosses any slice of the reference series; are the meshes in its "
                               "patient space (LPS, not centred, same patient)?")
    ds = _dataset(rois, ref, hdr, image_class, uids, frames, label_text)
    _save(ds, path)
    used = sorted({k for r in rois for k in r.contours})
    for w in warnings:
        log.debug("rtstruct: %s", w)
    info = [{"number": i, "name": r.name, "color": r.color, "source": r.source,
             "n_contours": sum(len(c) for c in r.contours.values()), "n_slices": len(r.contours)}
            for i, r in enumerate(rois, start=1)]
    return RTStructResult(path, info, len(used), warnings)


def _volume_contours(vol: Volume, value, ref: Volume, normal, heights, name: str, warnings: list[str]):
    mask = vol.data != 0 if value is None else vol.data == value
    got = _crop(mask)
    if got is None:
        return {}
    crop, lo = got
    # The crop's own grid: same axes, origin moved to its first voxel.
    sub = Volume(crop.view(np.uint8), vol.affine.copy(), "mask")
    sub.affine[:3, 3] = vol.index_to_world(lo[None].astype(float))[0]
    placed = on_reference_grid(crop, sub, ref)
    if placed is None:
        warnings.append(f"ROI {name!r}: the mask is not on the reference grid; contours are cut from its "
                        "marching-cubes surface")
        from ..stages.extract import extract_surface

        contours, _ = _mesh_on_slices(extract_surface(sub, 0.5), normal, heights)
        return contours
    arr, offset = placed
    k_ref = np.arange(arr.shape[2]) + offset[2]
    outside = int(np.sum((k_ref < 0) | (k_ref >= ref.shape[2])))
    if outside:
        raise GeometryError(f"ROI {name!r} has voxels on {outside} slice(s) beyond the reference series; "
                            "give the complete series the mask was drawn on")
    return _mask_contours(arr, offset, ref)


def _mesh_on_slices(mesh: Mesh, normal, heights):
    mesh = mesh.to_space("LPS") if mesh.space != "LPS" else mesh
    return mesh_plane_contours(mesh.vertices, mesh.faces, normal, heights)


def _roi_name(name: str | None, n: int) -> str:
    # ROIName is an LO: 64 characters, no backslash or control characters.
    text = " ".join(str(name or f"ROI_{n}").replace("\\", "/").split())
    return text[:64] or f"ROI_{n}"


def _unique(name: str, taken: set[str]) -> str:
    out, i = name, 2
    while out.lower() in taken:
        out = f"{name[:60]}_{i}"
        i += 1
    taken.add(out.lower())
    return out


def _contour_bytes(points: np.ndarray) -> bytes:
    flat = np.round(np.asarray(points, dtype=np.float64).ravel(), DECIMALS)
    if not np.all(np.abs(flat) < 1e7):
        raise GeometryError("contour coordinates beyond 10 km: the structure is not in the reference's space")
    flat[flat == 0] = 0.0  # no "-0.0000"
    text = ("\\".join([f"%.{DECIMALS}f"] * flat.size)) % tuple(flat.tolist())
    raw = text.encode("ascii")
    return raw + b" " if len(raw) % 2 else raw


def _dataset(rois: list[_Roi], ref: Volume, hdr, image_class: str, uids, frames, label_text: str):
    from pydicom.dataelem import DataElement
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence as Seq
    from pydicom.uid import generate_uid

    from .. import __version__

    now = datetime.datetime.now()
    date, time = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    ds = Dataset()
    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.InstanceCreationDate, ds.InstanceCreationTime = date, time
    ds.SOPClassUID = RTSTRUCT_SOP_CLASS
    ds.SOPInstanceUID = generate_uid()
    # Patient and General Study modules: the structure set joins the reference's study.
    for key in ("PatientName", "ReferringPhysicianName"):
        value = hdr.get(key)
        setattr(ds, key, str(value) if value is not None else "")
    for key in ("PatientID", "PatientBirthDate", "PatientSex", "StudyDate", "StudyTime", "StudyID",
                "AccessionNumber"):
        value = hdr.get(key)
        setattr(ds, key, str(value) if value is not None else "")
    ds.StudyInstanceUID = str(ref.meta["study_uid"])
    # Frame of Reference module (required in the IOD since DICOM 2019 when contours are present).
    ds.FrameOfReferenceUID = str(ref.meta["frame_of_reference_uid"])
    ds.PositionReferenceIndicator = str(hdr.get("PositionReferenceIndicator", "") or "")
    # RT Series and General Equipment.
    ds.Modality = "RTSTRUCT"
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = None
    ds.SeriesDate, ds.SeriesTime = date, time
    ds.SeriesDescription = "mcube contours"
    ds.OperatorsName = ""
    ds.Manufacturer = "mcube"
    ds.SoftwareVersions = str(__version__)
    # Structure Set.
    ds.StructureSetLabel = label_text
    ds.StructureSetDate, ds.StructureSetTime = date, time
    for_uid = str(ref.meta["frame_of_reference_uid"])
    image_ref = {}
    for k, uid in enumerate(uids):
        if uid is None:
            continue
        item = Dataset()
        item.ReferencedSOPClassUID = image_class
        item.ReferencedSOPInstanceUID = str(uid)
        if frames[k] is not None:
            item.ReferencedFrameNumber = int(frames[k])
        image_ref[k] = item
    series = Dataset()
    series.SeriesInstanceUID = str(ref.meta.get("series_uid") or hdr.get("SeriesInstanceUID", ""))
    series.ContourImageSequence = Seq(list(image_ref.values()))
    study = Dataset()
    study.ReferencedSOPClassUID = STUDY_SOP_CLASS
    study.ReferencedSOPInstanceUID = ds.StudyInstanceUID
    study.RTReferencedSeriesSequence = Seq([series])
    frame = Dataset()
    frame.FrameOfReferenceUID = for_uid
    frame.RTReferencedStudySequence = Seq([study])
    ds.ReferencedFrameOfReferenceSequence = Seq([frame])
    ss_rois, roi_contours, observations = [], [], []
    for number, roi in enumerate(rois, start=1):
        item = Dataset()
        item.ROINumber = number
        item.ReferencedFrameOfReferenceUID = for_uid
        item.ROIName = roi.name
        item.ROIGenerationAlgorithm = "AUTOMATIC"
        ss_rois.append(item)
        rc = Dataset()
        rc.ROIDisplayColor = list(roi.color)
        contours = []
        for k in sorted(roi.contours):
            for poly in roi.contours[k]:
                c = Dataset()
                c.ContourNumber = len(contours) + 1
                ref_img = Dataset()
                ref_img.ReferencedSOPClassUID = image_class
                ref_img.ReferencedSOPInstanceUID = image_ref[k].ReferencedSOPInstanceUID
                if "ReferencedFrameNumber" in image_ref[k]:
                    ref_img.ReferencedFrameNumber = image_ref[k].ReferencedFrameNumber
                c.ContourImageSequence = Seq([ref_img])
                c.ContourGeometricType = "CLOSED_PLANAR"
                c.NumberOfContourPoints = int(poly.shape[0])
                # Pre-encoded DS text: pydicom's per-value DS objects cost ~30 us each (16 s for
                # the 311 k coordinates of a 5-ROI abdominal set). Under implicit VR no VR is
                # stored, so these bytes are exactly the DS element a reader sees; "OB" only
                # makes pydicom write them verbatim (a "UN" would be converted back to DS).
                c.add(DataElement(0x30060050, "OB", _contour_bytes(poly), already_converted=True))
                contours.append(c)
        if contours:
            rc.ContourSequence = Seq(contours)
        rc.ReferencedROINumber = number
        roi_contours.append(rc)
        obs = Dataset()
        obs.ObservationNumber = number
        obs.ReferencedROINumber = number
        obs.RTROIInterpretedType = ""
        obs.ROIInterpreter = ""
        observations.append(obs)
    ds.StructureSetROISequence = Seq(ss_rois)
    ds.ROIContourSequence = Seq(roi_contours)
    ds.RTROIObservationsSequence = Seq(observations)
    return ds


def _save(ds, path: Path) -> None:
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ImplicitVRLittleEndian

    from .atomic import atomic_open

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ImplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    meta.ImplementationVersionName = "MCUBE"
    ds.file_meta = meta
    with atomic_open(path, "wb") as fh:
        ds.save_as(fh, enforce_file_format=True)
