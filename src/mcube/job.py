"""One `mcube extract` job: input path in, mesh file(s) and a JSON report out.

Used by the CLI and, per case, by `mcube batch`. All checks that can fail
cheaply (output exists, folder unwritable, bad option combinations) run before
the volume is loaded; all files are written atomically, meshes first and the
report last, so a report on disk means its meshes are complete.
"""
from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .errors import EmptyResultError, UsageError, ValidationError
from .io.atomic import atomic_write_text, check_folder, check_writable
from .io.common import input_stem
from .model import Mesh, Volume
from .options import ExtractOptions
from .progress import step
from .pipeline import (MESH_EXTS, MULTI_BODY_EXTS, NORMALS_EXTS, Result, Target, mesh_labels,
                       mesh_one)

log = logging.getLogger("mcube")


@dataclass
class OutputPlan:
    """Where things go. ``folder`` set: one file per structure inside it."""

    mesh_path: Path | None  # single file (one mesh, or multi-body .3mf/.glb/.obj)
    folder: Path | None
    ext: str
    report_path: Path


def plan_outputs(input_path: Path, output: str | Path | None, multi: bool, report: str | Path | None,
                 fmt: str = ".stl") -> OutputPlan:
    """Decide file names from ``-o``: a folder (ends with / or exists as one) or a mesh file."""
    stem = input_stem(Path(input_path))
    out = Path(output) if output is not None else Path(".")
    is_dir = output is None or str(output).endswith(("/", "\\")) or out.is_dir() or out.suffix == ""
    if is_dir:
        if multi:
            folder = out / stem if output is None else out
            rep = Path(report) if report else folder / f"{stem}.json"
            return OutputPlan(None, folder, fmt, rep)
        mesh_path = out / f"{stem}{fmt}"
    else:
        ext = out.suffix.lower()
        if ext not in MESH_EXTS:
            raise UsageError(f"unknown output format {ext!r}; use one of {', '.join(MESH_EXTS)} or a folder")
        if multi and ext not in MULTI_BODY_EXTS:
            raise UsageError(
                f"several structures cannot go into one {ext} file; give a folder (-o out/) or a .3mf/.glb/.obj file"
            )
        mesh_path = out
    rep = Path(report) if report else mesh_path.with_suffix(".json")
    return OutputPlan(mesh_path, None, mesh_path.suffix.lower(), rep)


def _targets(volume: Volume | list[Volume], opts: ExtractOptions) -> tuple[list[Target], bool]:
    """Expand the loaded input into structures to mesh; returns (targets, multi)."""
    from .labels import LabelTable, names_for, present_labels, resolve_labels, user_table

    if isinstance(volume, list):
        if volume and "frame" in volume[0].meta:  # 4-D, --frame all
            return [Target(v, opts.iso, opts.inside, name=f"frame{v.meta['frame']}") for v in volume], True
        # Per-structure masks (overlapping SEG segments, RTSTRUCT ROIs), each cropped to its box.
        ids = [int(v.meta.get("label", i + 1)) for i, v in enumerate(volume)]
        table = LabelTable.from_names({i: v.meta.get("name") or f"structure_{i}" for i, v in zip(ids, volume)})
        keep = set(resolve_labels(opts.labels or "all", ids, table.merged(user_table(opts.label_table))))
        return [Target(v, 0.5, "above", name=v.meta.get("name") or f"structure_{i}", color=v.meta.get("color"),
                       report_label=i) for i, v in zip(ids, volume) if i in keep], True
    if opts.label is not None:
        if volume.kind not in ("labels", "mask"):
            raise UsageError(f"--label needs a label map or mask; this input holds {volume.kind} values (try --kind labels)")
        lab = int(opts.label)
        table = names_for(volume, opts.label_table)
        name = table.names.get(lab)
        return [Target(volume, None, None, lab, name, table.colors.get(lab))], False
    if opts.labels is not None:
        if volume.kind == "mask" and str(opts.labels).strip() in ("all", "1"):
            return [Target(volume, 0.5, "above")], False
        if volume.kind != "labels":
            raise UsageError(
                f"--labels needs a label map; this input holds {volume.kind} values (use --kind labels to force)")
        table = names_for(volume, opts.label_table)
        ids = resolve_labels(opts.labels, present_labels(volume.data), table)
        return [Target(volume, None, None, int(i), table.name(int(i)), table.color(int(i))) for i in ids], True
    if volume.kind == "labels":
        raise UsageError(_which_labels_hint(volume, names_for(volume, opts.label_table), present_labels(volume.data)))
    return [Target(volume, opts.iso, opts.inside)], False


def _which_labels_hint(volume: Volume, table, present: list[int]) -> str:
    """A label map given without --labels: its values are structure ids, not intensities to threshold."""
    shown = ", ".join(f"{i} {table.name(i)}" for i in present[:8])
    more = f", ... ({len(present) - 8} more)" if len(present) > 8 else ""
    first = table.names.get(present[0], str(present[0])) if present else "1"
    return (f"this is a label map with {len(present)} label(s) ({shown}{more}); say which to mesh: "
            f"--labels all (one mesh each), --labels {first}, or --kind mask for their union as one object")


def run_extract(input_path: str | Path, output: str | Path | None, opts: ExtractOptions, *,
                report: str | Path | None = None, overwrite: bool = False, fmt: str = ".stl") -> dict:
    """Run one extract job and return its report (also written to disk)."""
    t_start = time.perf_counter()
    input_path = Path(input_path)
    multi_hint = opts.labels is not None or (opts.frame == "all")
    # Everything that can be checked before loading is: a job that cannot
    # write its outputs must fail before it does any work.
    if output is not None and not str(output).endswith(("/", "\\")) and Path(output).suffix.lower() in MESH_EXTS:
        plan = plan_outputs(input_path, output, multi_hint, report, fmt)
        check_writable(plan.mesh_path, overwrite)
        check_writable(plan.report_path, overwrite)
    else:
        check_folder(Path(output) if output is not None else Path("."))
        if report is not None:
            check_writable(Path(report), overwrite)
    t0 = time.perf_counter()
    load_args = dict(frame=opts.frame, spacing=opts.spacing, origin=opts.origin, series_uid=opts.series,
                     kind=opts.kind, reference=opts.reference)
    from .io.load import load_volume

    step(f"loading {input_path.name}")
    volume = load_volume(input_path, **load_args)
    load_s = time.perf_counter() - t0
    targets, multi = _targets(volume, opts)
    plan = plan_outputs(input_path, output, multi, report, fmt)
    planned = _planned_files(plan, targets)
    existing = [p for p in planned if p.exists()]
    if existing and not overwrite:
        from .errors import OutputError

        shown = ", ".join(str(p) for p in existing[:3]) + (f" and {len(existing) - 3} more" if len(existing) > 3 else "")
        raise OutputError(f"{shown} already exist{'s' if len(existing) == 1 else ''}; pass --overwrite to replace "
                          f"{'it' if len(existing) == 1 else 'them'}, or write elsewhere with -o")
    for p in planned:
        check_writable(p, overwrite)
    results: list[Result] = []
    label_targets = [t for t in targets if t.label is not None and t.volume is volume]
    if label_targets and len(label_targets) == len(targets):
        results = mesh_labels(volume, targets, opts, normals=plan.ext in NORMALS_EXTS)
        targets = []
    label_targets = None
    # From here on the report needs only the header: the voxels can go as soon
    # as the (last) structure using them is extracted, before the mesh stages
    # (peak memory is then the larger of the two, not their sum).
    header = _header(volume)
    pending, targets = targets, [Target(_header(t.volume), t.iso, t.inside, t.label, t.name, t.color, t.report_label)
                                 for t in targets]
    volume = None
    while pending:
        tgt = pending.pop(0)
        try:
            results.append(mesh_one(tgt, opts, release=True, normals=plan.ext in NORMALS_EXTS))
        except EmptyResultError as exc:
            if not multi:
                raise
            log.warning("%s: %s", tgt.name, exc)
            results.append(Result(Mesh(np.zeros((0, 3)), np.zeros((0, 3))), {"label": tgt.label, "name": tgt.name,
                                                                              "error": str(exc)}))
    good = [r for r in results if not r.mesh.is_empty]
    if not good:
        raise EmptyResultError("no structure produced a surface: " + "; ".join(r.report.get("error", "") for r in results))
    if opts.strict:
        bad = [r for r in good if not r.report.get("print_ready")]
        if bad:
            r = bad[0]
            who = f"{r.report.get('name')}: " if multi else ""
            raise ValidationError(f"{who}mesh is not print-ready ({'; '.join(r.report['problems'])}); nothing written")
    meshes = [_final_space(r.mesh, opts) for r in good]
    planned = [p for p in _planned_files(plan, targets) if not p.exists()]
    try:
        step("writing")
        written = _write_meshes(plan, meshes, good, opts)
        rep = _report(input_path, header, opts, results, written, load_s, time.perf_counter() - t_start, multi)
        atomic_write_text(plan.report_path, json.dumps(rep, indent=2, default=_json_default) + "\n")
    except BaseException:
        # A failed or interrupted job leaves no outputs: the meshes already
        # renamed into place go too (files that were there before are kept).
        for p in planned:
            with contextlib.suppress(OSError):
                p.unlink()
        raise
    rep["report_path"] = str(plan.report_path)
    rep["output_paths"] = [str(w) for w in written]
    return rep


def _planned_files(plan: OutputPlan, targets: list[Target]) -> list[Path]:
    """The files the job writes: the mesh(es), then the report."""
    if plan.mesh_path is not None:
        files = [plan.mesh_path]
    else:
        from .labels import safe_filename

        names = [t.name or f"label_{t.label}" for t in targets]
        files = [plan.folder / f"{n}{plan.ext}" for n in _unique_safe(names, safe_filename)]
    return files + [plan.report_path]


def _unique_safe(names, safe_filename):
    seen: dict[str, int] = {}
    out = []
    for n in names:
        s = safe_filename(n)
        if s in seen:
            seen[s] += 1
            s = f"{s}_{seen[s]}"
        else:
            seen[s] = 1
        out.append(s)
    return out


def _header(volume):
    """The volume (or list of volumes) without its voxels: geometry, kind and metadata."""
    if isinstance(volume, list):
        return [_header(v) for v in volume]
    return volume.with_data(np.broadcast_to(np.zeros((), volume.data.dtype), volume.data.shape))


def _final_space(mesh: Mesh, opts: ExtractOptions) -> Mesh:
    if opts.center:
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        mesh = mesh.copy_with(vertices=mesh.vertices - shift)
    return mesh.to_space(opts.space)


def _write_meshes(plan: OutputPlan, meshes: list[Mesh], results: list[Result], opts) -> list[str]:
    from .io.mesh_write import write_mesh

    if plan.mesh_path is not None:
        write_mesh(meshes if len(meshes) > 1 or plan.ext in (".3mf", ".glb") else meshes[0], plan.mesh_path,
                   space=opts.space)
        for r in results:
            r.report["file"] = plan.mesh_path.name
        return [str(plan.mesh_path)]
    from .labels import safe_filename

    names = _unique_safe([m.name or f"label_{m.label}" for m in meshes], safe_filename)
    out = []
    for m, r, n in zip(meshes, results, names):
        p = plan.folder / f"{n}{plan.ext}"
        write_mesh(m, p, space=opts.space)
        r.report["file"] = p.name
        out.append(str(p))
    return out


def _report(input_path, volume, opts, results, written, load_s, total_s, multi) -> dict:
    vol0 = volume[0] if isinstance(volume, list) else volume
    warnings = list(vol0.meta.get("warnings", []))
    head = {
        "mcube_version": __version__,
        "input": input_path.name,
        "source": vol0.meta.get("source"),
        "modality": vol0.meta.get("modality"),
        "space": opts.space,
        "shape": list(vol0.shape),
        "spacing_mm": [round(float(s), 6) for s in vol0.spacing],
        "outputs": [Path(w).name for w in written],
        "seconds": round(total_s, 3),
        "load_seconds": round(load_s, 3),
        "options": {k: v for k, v in opts.to_dict().items() if v not in (None, False)},
        "warnings": warnings,
    }
    if vol0.kind == "labels" or vol0.label_names:
        head["label_names_from"] = vol0.meta.get("label_source")
    if multi:
        head["labels"] = [r.report for r in results]
        good = [r.report for r in results if "volume_mm3" in r.report]
        head["volume_mm3"] = float(sum(g["volume_mm3"] for g in good))
        head["volume_ml"] = head["volume_mm3"] / 1000
        head["surface_area_mm2"] = float(sum(g["surface_area_mm2"] for g in good))
        head["faces"] = int(sum(g["faces"] for g in good))
        head["watertight"] = all(g["watertight"] for g in good)
        head["manifold"] = all(g["manifold"] for g in good)
        head["print_ready"] = all(g.get("print_ready") for g in good)
        return head
    r = results[0].report
    if opts.space == "RAS" and r.get("bbox_mm"):
        lo, hi = np.array(r["bbox_mm"])
        lo, hi = lo * [-1, -1, 1], hi * [-1, -1, 1]
        r["bbox_mm"] = [np.minimum(lo, hi).tolist(), np.maximum(lo, hi).tolist()]
    return {**head, **r, "warnings": warnings + r.get("warnings", [])}


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
