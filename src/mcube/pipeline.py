"""The extract pipeline: load -> (fill/hollow) -> extract -> clean -> smooth
-> decimate -> validate -> measure -> write, configured by ExtractOptions.

Each stage is a plain function from :mod:`mcube.stages`; this module only
composes them, times them, and records what each did to the surface so the
report shows the volume drift of smoothing and decimation.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import EmptyResultError
from .model import Mesh, Volume
from .options import ExtractOptions
from .native import each
from .progress import step

log = logging.getLogger("mcube")

MESH_EXTS = (".stl", ".ply", ".obj", ".3mf", ".glb")
MULTI_BODY_EXTS = (".3mf", ".glb", ".obj")


@dataclass
class Result:
    """One finished structure: the final mesh and its report entry."""

    mesh: Mesh
    report: dict
    raw: Mesh | None = None


@dataclass
class Target:
    """Something to mesh: a volume (or crop) plus how to extract it."""

    volume: Volume
    iso: float | None
    inside: str | None
    label: int | None = None
    name: str | None = None
    color: tuple | None = None
    report_label: int | None = None  # id shown in the report when not extracting by label


def stage_record(name: str, t0: float, mesh: Mesh) -> dict:
    from .mesh.measure import signed_volume

    return {
        "name": name,
        "seconds": round(time.perf_counter() - t0, 4),
        "faces": mesh.n_faces,
        "volume_mm3": signed_volume(mesh.vertices, mesh.faces),
    }


def inside_voxel_count(volume: Volume, iso: float, inside: str, label: int | None) -> int:
    """Voxels inside the surface, counted slab by slab (no whole-volume mask)."""
    from .stages.extract import tie_free_level

    data = volume.data
    if label is None:
        level = tie_free_level(data, iso, inside)
    step = max(1, (1 << 24) // max(data.shape[0] * data.shape[1], 1))  # ~16 M voxels per slab
    n = 0
    for k in range(0, data.shape[2], step):
        slab = data[:, :, k:k + step]
        if label is not None:
            n += int(np.count_nonzero(slab == label))
        else:
            n += int(np.count_nonzero(slab > level if inside == "above" else slab < level))
    return n


@dataclass
class Processed:
    """What :func:`process_mesh` made of an extracted surface."""

    mesh: Mesh
    stages: list[dict]
    warnings: list[str]
    #: the surface the deviation is measured against: the one after cleanup
    #: (components the user asked to drop are not a deviation)
    reference: Mesh
    #: the final mesh's print-readiness check when the guarded stages ran it
    check: object = None


def process_mesh(mesh: Mesh, opts: ExtractOptions, *, label_map: bool = False) -> Processed:
    """Run cleanup, smoothing and decimation on an extracted surface."""
    stages: list[dict] = []
    warnings: list[str] = []
    if opts.raw:
        return Processed(mesh, stages, warnings, mesh)
    if opts.keep_largest or opts.min_volume_mm3 > 0:
        from .stages.clean import remove_components

        t0 = time.perf_counter()
        mesh = remove_components(mesh, keep_largest=opts.keep_largest, min_volume_mm3=opts.min_volume_mm3)
        stages.append(stage_record("clean", t0, mesh))
        if mesh.is_empty:
            raise EmptyResultError(
                f"no component is larger than --min-volume {opts.min_volume_mm3:g} mm³; lower it"
            )
    reference = mesh
    iterations = opts.smooth_iterations(label_map)
    decimation = None
    reduction = opts.reduction(label_map)
    if reduction > 0 or opts.target_faces or opts.max_error_mm:
        decimation = {"reduction": reduction, "target_faces": opts.target_faces,
                      "max_error_mm": opts.max_error_mm}
    if iterations <= 0 and decimation is None:
        return Processed(mesh, stages, warnings, reference)
    if label_map and decimation is not None and opts.label_engine() == "surfacenets":
        warnings.append("decimated on its own: this label no longer shares its boundary vertices with its "
                        "neighbours (--decimate 0 keeps them shared)")
    from .stages.guard import smooth_and_decimate

    step("smoothing and decimating" if iterations and decimation else "smoothing" if iterations else "decimating")

    g = smooth_and_decimate(mesh, smooth_iterations=iterations, pass_band=opts.pass_band, decimation=decimation)
    stages += g.stages
    warnings += g.warnings
    g.check.seconds = round(g.check_seconds, 4)
    return Processed(g.mesh, stages, warnings, reference, g.check)


#: Output formats that store vertex normals (STL and 3MF carry none, or facet normals from the winding).
NORMALS_EXTS = (".ply", ".obj", ".glb")


def mesh_one(target: Target, opts: ExtractOptions, *, release: bool = False, normals: bool = True) -> Result:
    """Extract, post-process, validate and measure one structure.

    ``release=True`` drops ``target.volume`` once the surface is extracted, so
    a caller that holds no other reference frees the voxels before the mesh
    stages run (the job runner does; peak memory is then volume or mesh, not both).
    ``normals=False``: no vertex normals, whatever ``opts.normals`` asks (the
    output format stores none).
    """
    from .stages.extract import extract_surface, resolve_iso

    engine = opts.label_engine() if target.label is not None else opts.scalar_engine()
    if engine == "surfacenets":  # one label of a label map, without the others
        return mesh_labels(target.volume, [target], opts, normals=normals)[0]
    vol = target.volume
    stages: list[dict] = []
    iso, inside = (0.5, "above") if target.label is not None else resolve_iso(vol, target.iso, target.inside)
    if opts.fill_holes or opts.hollow_mm:
        vol, iso, inside, vstages = _volume_stages(vol, iso, inside, target.label, opts, engine)
        stages += vstages
        label = None
    else:
        label = target.label
    voxels = None if opts.hollow_mm else inside_voxel_count(vol, iso, inside, label)
    t0 = time.perf_counter()
    step(f"extracting {target.name}" if target.name else "extracting the surface")
    raw = extract_surface(vol, iso, inside=inside, label=label, engine=engine)
    stages.append(stage_record("extract", t0, raw))
    field = None
    if opts.normals == "gradient" and normals:
        field = vol if label is None else vol.with_data((vol.data == label).view(np.uint8), kind="mask")
    voxel_volume = None if voxels is None else voxels * vol.voxel_volume_mm3
    if release:
        target.volume = vol = None
    res = finish_mesh(raw, stages, opts, target=target, iso=iso, inside=inside,
                      voxel_volume_mm3=voxel_volume, normals_field=field, normals=normals)
    if opts.hollow_mm:
        _hollow_report(res, raw)
    return res


def _hollow_report(res: Result, raw: Mesh) -> None:
    """Each shell's topology in the report, and a problem when the final hollow's topology is not the extracted one's.

    A hollowed part is its own outer shells plus cavity shells (inward), no
    cavity with more handles than the part (fewer is fine: the wall around a
    thin tunnel of the part stays solid); smoothing and decimation must not
    change any shell's Euler characteristic.
    """
    from .mesh.shells import shells

    rep = res.report
    rep["material_volume_mm3"] = rep["volume_mm3"]
    final, extracted = shells(res.mesh), shells(raw)
    rep["shells"] = [s.as_dict() for s in final]
    rep["cavities"] = sum(s.inward for s in final)
    problems = []
    if sorted(s.euler for s in final) != sorted(s.euler for s in extracted):
        problems.append("hollow: smoothing or decimation changed the shells' topology "
                        f"(Euler characteristics {sorted(s.euler for s in extracted)} -> {sorted(s.euler for s in final)})")
    outer = [s for s in final if not s.inward]
    cavities = [s for s in final if s.inward]
    if outer and any(c.euler < min(s.euler for s in outer) for c in cavities):
        problems.append(f"hollow: a cavity has more handles than the part (Euler {[c.euler for c in cavities]} "
                        f"inside {[s.euler for s in outer]})")
    if problems:
        rep["problems"] = list(rep.get("problems", [])) + problems
        rep["print_ready"] = False


def mesh_labels(volume: Volume, targets: list[Target], opts: ExtractOptions, *, normals: bool = True) -> list[Result]:
    """All selected labels of one label map.

    Surface nets (the default): one pass makes every label's surface, with
    the boundary between two labels shared exactly. Marching cubes
    (``--engine fast|skimage``): one locating pass, then per-label crops.
    """
    engine = opts.label_engine()
    if engine == "surfacenets":
        return _mesh_labels_surface_nets(volume, targets, opts, normals=normals)
    if opts.fill_holes or opts.hollow_mm:
        return [mesh_one(t, opts, normals=normals) for t in targets]  # mask-level stages work per label
    from .stages.labels_extract import extract_labels

    by_label = {t.label: t for t in targets}
    t0 = time.perf_counter()
    sigma = 0.0 if opts.raw else opts.mask_smooth_mm
    found = extract_labels(volume, list(by_label), smooth_mask_sigma_mm=sigma, preserve_volume=not opts.raw,
                           engine=engine)
    per_label_s = (time.perf_counter() - t0) / max(len(found), 1)
    results = []
    for lm in found:
        tgt = by_label[lm.label]
        stage = {"name": "extract", "seconds": round(per_label_s, 4), "faces": lm.mesh.n_faces,
                 "volume_mm3": _signed_volume(lm.mesh), "mask_sigma_mm": lm.sigma_mm, "mask_level": lm.level}
        res = finish_mesh(lm.mesh, [stage], opts, target=tgt, iso=lm.level, inside="above",
                          voxel_volume_mm3=lm.voxel_volume_mm3, normals_field=None, label_map=True, normals=normals)
        res.report["voxel_count"] = int(lm.voxel_count)
        results.append(res)
    return results


def _mesh_labels_surface_nets(volume: Volume, targets: list[Target], opts: ExtractOptions, *,
                              normals: bool) -> list[Result]:
    """Every target label's surface from one surface-nets pass, each then cleaned, (decimated,) checked and measured.

    An unsmoothed surface (``--raw``) gets the surface-nets check (topology
    plus the local crossing test where sheets meet, see
    :meth:`~mcube.stages.surface_nets.LabelSurfaces.check`) instead of the
    full self-intersection test, which could not find anything else.
    """
    from .stages.extract import label_absent
    from .stages.surface_nets import DEFAULT_ITERATIONS, label_surfaces

    step(f"meshing {len(targets)} label{'s' if len(targets) != 1 else ''} (surface nets)")
    t0 = time.perf_counter()
    iterations = DEFAULT_ITERATIONS if opts.smooth is None else int(opts.smooth)
    surfaces = label_surfaces(volume, [t.label for t in targets], raw=opts.raw, smoothing_iterations=iterations,
                              pass_band=opts.pass_band)
    per_label_s = (time.perf_counter() - t0) / max(len(targets), 1)
    present = {int(v) for v in surfaces.labels}
    if len(targets) == 1 and int(targets[0].label) not in present:
        raise label_absent(volume, int(targets[0].label))

    def finish(tgt: Target) -> Result:
        if int(tgt.label) not in present:
            return Result(Mesh(np.zeros((0, 3)), np.zeros((0, 3))),
                          {"label": tgt.label, "name": tgt.name, "error": str(label_absent(volume, int(tgt.label)))})
        mesh = surfaces.mesh(int(tgt.label))
        stage = {"name": "extract", "seconds": round(per_label_s, 4), "faces": mesh.n_faces,
                 "volume_mm3": _signed_volume(mesh), "engine": "surfacenets",
                 "smoothing_iterations": 0 if surfaces.raw else iterations}
        check = surfaces.check(int(tgt.label)) if surfaces.raw else None
        res = finish_mesh(mesh, [stage], opts, target=tgt, iso=0.5, inside="above",
                          voxel_volume_mm3=surfaces.voxel_volume_mm3(int(tgt.label)), normals_field=None,
                          label_map=True, normals=normals, check=check)
        res.report["voxel_count"] = int(surfaces.voxel_counts[surfaces.index(tgt.label)])
        return res

    step("checking and measuring each structure")
    return each(finish, targets,
                cost=lambda t: surfaces.n_faces(int(t.label)) if int(t.label) in present else 0)


def _signed_volume(mesh: Mesh) -> float:
    from .mesh.measure import signed_volume

    return signed_volume(mesh.vertices, mesh.faces)


def finish_mesh(raw: Mesh, stages: list[dict], opts: ExtractOptions, *, target: Target, iso: float, inside: str,
                voxel_volume_mm3: float | None, normals_field: Volume | None, label_map: bool = False,
                normals: bool = True, check=None) -> Result:
    """Post-process an extracted surface, then validate, measure and build its report entry.

    ``check``: the caller's print-readiness check of ``raw``, used when no
    post-processing stage changes the mesh (else the mesh is checked here).
    """
    from .mesh.check import check_mesh
    from .mesh.measure import measure

    done = process_mesh(raw, opts, label_map=label_map)
    mesh, post, warnings, reference, chk = done.mesh, done.stages, done.warnings, done.reference, done.check
    if chk is None and check is not None and mesh is raw:
        chk = check
    stages = stages + post
    shown = target.label if target.label is not None else target.report_label
    mesh = mesh.copy_with(label=shown, name=target.name, color=target.color)
    if opts.normals == "gradient" and normals_field is not None:
        from .mesh.normals import gradient_normals

        mesh.normals = gradient_normals(mesh, normals_field, inside=inside)
    elif opts.normals != "none" and normals:
        from .mesh.normals import mesh_normals

        mesh.normals = mesh_normals(mesh)
    mesh, rounding_matters = as_written(mesh)
    t0 = time.perf_counter()
    if chk is None or rounding_matters:  # the guarded stages did not run, or checked other coordinates
        step("checking print-readiness")
        chk = check_mesh(mesh)
    else:
        t0 -= chk.seconds
    rep = measure(mesh, chk)
    rep["print_ready"] = chk.print_ready
    rep["problems"] = list(chk.problems)
    rep["self_intersections"] = getattr(chk, "self_intersections", None)
    stages.append({"name": "validate", "seconds": round(time.perf_counter() - t0, 4), "faces": mesh.n_faces,
                   "volume_mm3": rep["volume_mm3"]})
    if opts.deviation and post and reference is not mesh:  # (no stage ran: the deviation is 0 by definition)
        from .mesh.deviation import surface_deviation

        t0 = time.perf_counter()
        step("measuring the deviation")
        dmax, dmean = surface_deviation(mesh, reference)
        rep["max_deviation_mm"], rep["mean_deviation_mm"] = float(dmax), float(dmean)
        stages.append({"name": "deviation", "seconds": round(time.perf_counter() - t0, 4),
                       "faces": mesh.n_faces, "volume_mm3": rep["volume_mm3"]})
    else:
        rep["max_deviation_mm"] = rep["mean_deviation_mm"] = 0.0 if not post else None
    rep["raw_volume_mm3"] = stages[[s["name"] for s in stages].index("extract")]["volume_mm3"]
    rep["voxel_volume_mm3"] = voxel_volume_mm3
    rep["iso"] = iso
    rep["inside"] = inside
    rep["stages"] = stages
    rep["warnings"] = warnings
    if shown is not None or target.name is not None:
        rep = {"label": shown, "name": target.name, **rep}
    return Result(mesh=mesh, report=rep, raw=raw)


def as_written(mesh: Mesh) -> tuple[Mesh, bool]:
    """``mesh`` with its positions rounded to float32, as every mesh file stores them; and whether
    the rounding made two vertices coincide or a face degenerate.

    The report's verdict is then the written file's, as any reader sees it
    (readers merge coincident vertices). Text formats write float32 values
    with all their digits, so they read back the same.
    """
    from .mesh.topology import canonical_vertex_ids, degenerate_faces

    v32 = mesh.vertices.astype(np.float32).astype(np.float64)
    if np.array_equal(v32, mesh.vertices):
        return mesh, False
    rounded = mesh.copy_with(vertices=v32)
    f = mesh.faces
    if f.size == 0:
        return rounded, False
    d32 = np.count_nonzero(degenerate_faces(v32, f))
    worse = d32 > 0 and d32 > np.count_nonzero(degenerate_faces(mesh.vertices, f))
    if not worse:
        used = np.zeros(len(v32), bool)
        used[f.ravel()] = True
        v64 = mesh.vertices if used.all() else mesh.vertices[used]
        v32u = v32 if used.all() else v32[used]

        def coincident(v):
            return np.count_nonzero(canonical_vertex_ids(v) != np.arange(len(v)))

        worse = coincident(v32u) > coincident(v64)
    return rounded, bool(worse)


def _volume_stages(vol: Volume, iso, inside, label, opts, engine):
    """Mask-level stages: cavity filling and hollowing turn the target into a 0/1 mask."""
    stages = []
    if label is not None:
        vol = vol.with_data((vol.data == label).view(np.uint8), kind="mask")
        iso, inside = 0.5, "above"
    if opts.fill_holes:
        from .stages.fill import fill_cavities

        t0 = time.perf_counter()
        vol = fill_cavities(vol, iso, inside)
        iso, inside = 0.5, "above"
        stages.append({"name": "fill_holes", "seconds": round(time.perf_counter() - t0, 4)})
    if opts.hollow_mm:
        from .stages.hollow import hollow

        t0 = time.perf_counter()
        vol = hollow(vol, opts.hollow_mm, level=iso, inside=inside, engine=engine)
        iso, inside = 0.5, "above"
        stages.append({"name": "hollow", "seconds": round(time.perf_counter() - t0, 4)})
    return vol, iso, inside, stages
