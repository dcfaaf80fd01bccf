"""The ``mcube contours`` job: meshes or masks -> an RT Structure Set on a reference CT.

Radiotherapy planning systems take structures as planar contours on the
slices of the planning CT, not as meshes. :func:`write_rtstruct` cuts each
structure with every slice plane of the reference series and writes closed
polygons, each referencing the SOP Instance of its slice.

Contours
--------
* **Mesh**: the plane-mesh intersection per slice
  (:func:`mcube.mesh.sections.mesh_plane_contours`). Open fragments (a mesh
  that is not closed) are dropped with a warning.
* **Mask** (``kind="mask"`` or one label of ``kind="labels"``) on the
  reference grid, or on a crop of it (same axes and spacing, integer voxel
  offset - what :func:`mcube.io.rtstruct.load_rtstruct_rois` returns):
  marching squares per slice (:func:`mcube.mesh.sections.mask_slice_contours`),
  which mcube's reader fills back to the same voxels. A mask on another grid
  is meshed first (marching cubes at 0.5) and cut like a mesh, with a warning.

Holes
-----
Readers disagree on a hole written as a second contour inside the first:
even-odd (XOR) readers - mcube, platipy, dcmrtstruct2nii - cut it out, union
readers - plastimatch - fill it (the pancreas case's LUNG_R came back 2.7 %
larger). By default (``holes="keyhole"``) every region is therefore written
as **one** polygon, its holes joined to the outline by zero-width channels
(:mod:`mcube.mesh.polygons`): the clinical keyhole convention, which every
reader fills alike. ``holes="separate"`` writes each contour on its own, as
even-odd readers expect and union readers misread. An island inside a hole
is a region of its own either way.

The DICOM encoding is :mod:`mcube.io.rtstruct_write`.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import EmptyResultError, GeometryError, InputFormatError, UsageError
from .io.rtstruct_write import RoiContours, roi_names, write_structure_set
from .io.rtstruct_write import structure_set_label as _set_label
from .mesh.polygons import HOLE_MODES, slice_polygons
from .mesh.sections import mask_slice_contours, mesh_plane_contours
from .model import Mesh, Volume

log = logging.getLogger("mcube")

#: A mask grid matches the reference when axes agree within this (mm per voxel step).
GRID_TOL_MM = 1e-3


@dataclass
class RTStructResult:
    """What :func:`write_rtstruct` wrote."""

    path: Path
    rois: list[dict]  # number, name, color, n_contours, n_slices, n_holes, source ("mesh" | "mask")
    n_slices: int  # reference slices carrying at least one contour
    warnings: list[str] = field(default_factory=list)
    holes: str = "keyhole"


# --------------------------------------------------------------- inputs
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
    from .io.load import load_volume
    from .io.mesh_read import READERS, read_mesh
    from .labels import LabelTable, resolve_labels
    from .io.common import input_stem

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
                v = v.with_data(v.data, label_names={1: input_stem(p)})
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


# --------------------------------------------------------------- reference
def _reference(reference, series_uid: str | None):
    """(Volume, header dataset of one reference image)."""
    import pydicom

    from .errors import InputNotFoundError
    from .io.dicom import load_dicom
    from .io.dicom_scan import quiet_pydicom, scan_dicom

    ref_path = Path(reference)
    scan = scan_dicom(ref_path)
    if not scan.series:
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
    return vol, hdr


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


# --------------------------------------------------------------- contours (index space)
def _mask_contours(mask: np.ndarray, offset: np.ndarray) -> dict[int, list[np.ndarray]]:
    """Marching-squares contours (P, 2) of (i, j) per slice k of a bool mask in reference index order."""
    out: dict[int, list[np.ndarray]] = {}
    for k in np.flatnonzero(mask.any(axis=(0, 1))):
        sl = mask[:, :, k]
        ii = np.flatnonzero(sl.any(axis=1))
        jj = np.flatnonzero(sl.any(axis=0))
        crop = sl[ii[0]: ii[-1] + 1, jj[0]: jj[-1] + 1]
        shift = np.array([ii[0] + offset[0], jj[0] + offset[1]], dtype=np.float64)
        out[int(k + offset[2])] = [c + shift for c in mask_slice_contours(crop)]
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


def _volume_contours(vol: Volume, value, ref: Volume, planes, name: str, warnings: list[str]):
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
        from .stages.extract import extract_surface

        contours, _ = _mesh_contours(extract_surface(sub, 0.5), ref, planes)
        return contours
    arr, offset = placed
    k_ref = np.arange(arr.shape[2]) + offset[2]
    outside = int(np.sum((k_ref < 0) | (k_ref >= ref.shape[2])))
    if outside:
        raise GeometryError(f"ROI {name!r} has voxels on {outside} slice(s) beyond the reference series; "
                            "give the complete series the mask was drawn on")
    return _mask_contours(arr, offset)


def _planes(ref: Volume):
    """(unit normal, increasing plane offsets) of the reference's slice planes, k in order."""
    normal = np.cross(ref.affine[:3, 0], ref.affine[:3, 1])
    normal /= np.linalg.norm(normal)
    heights = ref.index_to_world(np.column_stack([np.zeros((ref.shape[2], 2)), np.arange(ref.shape[2])])) @ normal
    if ref.shape[2] > 1 and heights[1] < heights[0]:
        normal, heights = -normal, -heights  # plane offsets must increase with k
    return normal, heights


def _mesh_contours(mesh: Mesh, ref: Volume, planes):
    """Sections of a mesh per slice k, as (i, j) polygons of the reference's index space."""
    mesh = mesh.to_space("LPS") if mesh.space != "LPS" else mesh
    loops, n_open = mesh_plane_contours(mesh.vertices, mesh.faces, *planes)
    return {k: [ref.world_to_index(p)[:, :2] for p in polys] for k, polys in loops.items()}, n_open


def _to_world(polys: list[np.ndarray], k: int, ref: Volume) -> list[np.ndarray]:
    return [ref.index_to_world(np.column_stack([p, np.full(len(p), float(k))])) for p in polys]


# --------------------------------------------------------------- the job
def write_rtstruct(meshes_or_masks, reference_ct_folder: str | os.PathLike, path: str | os.PathLike, *,
                   series_uid: str | None = None, structure_set_label: str = "mcube",
                   overwrite: bool = True, holes: str = "keyhole") -> RTStructResult:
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
    holes : {"keyhole", "separate"}
        How holes are written (module docstring): one keyholed polygon per
        region (default), or each hole as its own contour.

    Returns
    -------
    RTStructResult

    Raises
    ------
    UsageError
        Nothing to write, a volume that is not a mask/label map, a bad label
        or hole mode.
    InputNotFoundError, InputFormatError, GeometryError
        Reference missing or unusable (no Frame of Reference / Study UID).
    EmptyResultError
        No structure crosses any slice of the reference.
    OutputError
        ``path`` exists (``overwrite=False``) or cannot be written.
    """
    from .io.atomic import check_writable
    from .io.label_table import default_color

    path = Path(path)
    check_writable(path, overwrite)
    label_text = _set_label(structure_set_label)
    if holes not in HOLE_MODES:
        raise UsageError(f"holes must be one of {', '.join(HOLE_MODES)}, got {holes!r}")
    structs = _structures(meshes_or_masks)
    if not structs:
        raise UsageError("no structure given to write as contours")
    ref, hdr = _reference(reference_ct_folder, series_uid)
    uids = list(ref.meta.get("sop_instance_uids") or [None] * ref.shape[2])
    planes = _planes(ref)
    warnings: list[str] = []
    n_interp = sum(u is None for u in uids)
    if n_interp:
        warnings.append(f"{n_interp} slice(s) of the reference were interpolated (gaps); they carry no contours")

    names = roi_names([s[3] for s in structs])
    rois: list[RoiContours] = []
    info: list[dict] = []
    for n, ((kind, obj, value, _, color), name) in enumerate(zip(structs, names), start=1):
        lab = value if value is not None else (obj.label if isinstance(obj, Mesh) else None)
        color = tuple(int(c) for c in color[:3]) if color is not None else default_color(lab if lab else n)
        if kind == "mesh":
            by_slice, n_open = _mesh_contours(obj, ref, planes)
            if n_open:
                warnings.append(f"ROI {name!r}: dropped {n_open} open contour fragment(s); the mesh is not closed")
        else:
            by_slice = _volume_contours(obj, value, ref, planes, name, warnings)
        roi = RoiContours(name, color)
        n_holes = n_left = 0
        for k in sorted(by_slice):
            if uids[k] is None or not by_slice[k]:
                continue
            polys, found, left = slice_polygons(by_slice[k], holes)
            n_holes += found
            n_left += left
            roi.contours[k] = _to_world(polys, k, ref)
        if n_left:
            warnings.append(f"ROI {name!r}: {n_left} hole(s) touch or cross another contour and could not be "
                            "keyholed; written as separate contours")
        if not roi.contours:
            warnings.append(f"ROI {name!r} crosses no slice of the reference; written without contours")
        rois.append(roi)
        info.append({"number": n, "name": name, "color": color, "source": "mesh" if kind == "mesh" else "mask",
                     "n_contours": sum(len(c) for c in roi.contours.values()), "n_slices": len(roi.contours),
                     "n_holes": n_holes})
    if not any(r.contours for r in rois):
        raise EmptyResultError("no structure crosses any slice of the reference series; are the meshes in its "
                               "patient space (LPS, not centred, same patient)?")
    write_structure_set(rois, ref, hdr, path, label=label_text)
    for w in warnings:
        log.debug("rtstruct: %s", w)
    used = sorted({k for r in rois for k in r.contours})
    return RTStructResult(path, info, len(used), warnings, holes)
