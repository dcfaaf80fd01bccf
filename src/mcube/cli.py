"""The `mcube` command line: parses arguments and calls the library.

Errors: every :class:`mcube.errors.McubeError` becomes one line on stderr,
``mcube: error: ...``, and its documented exit code; a traceback only with
``--debug``. See README "Errors and exit codes".
"""
from __future__ import annotations

import logging
import os
import signal
import sys
from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(
    name="mcube",
    help="Medical volumes to accurate, print-ready surface meshes (LPS millimetres).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors on stderr."),
) -> None:
    _state["debug"] = debug
    logging.basicConfig(format="mcube: %(levelname)s: %(message)s", level=logging.ERROR if quiet else logging.WARNING,
                        stream=sys.stderr, force=True)
    logging.getLogger("mcube").setLevel(logging.DEBUG if debug else (logging.ERROR if quiet else logging.INFO))


def _floats3(text: Optional[str], what: str):
    if text is None:
        return None
    from .errors import UsageError

    try:
        vals = tuple(float(v) for v in text.replace("x", ",").split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise UsageError(f"{what} takes three numbers, e.g. 0.8,0.8,2.5; got {text!r}")
    return vals


def _frame(text: Optional[str]):
    if text is None or text == "all":
        return text
    from .errors import UsageError

    try:
        return int(text)
    except ValueError:
        raise UsageError(f"--frame takes a frame number or 'all', got {text!r}") from None


@app.command()
def extract(
    input: Path = typer.Argument(..., help="NIfTI/NRRD/MHA/.npy file, DICOM folder or file, DICOM SEG, RTSTRUCT."),
    output: Optional[str] = typer.Option(None, "--output", "-o", help="Mesh file (.stl .ply .obj .3mf .glb) or folder/."),
    iso: Optional[float] = typer.Option(None, "--iso", help="Isovalue (HU for CT). Default 0.5 for masks, 0 for distance fields."),
    inside: Optional[str] = typer.Option(None, "--inside", help="above|below: which side of iso is the object."),
    label: Optional[int] = typer.Option(None, "--label", help="One label of a label map (one mesh)."),
    labels: Optional[str] = typer.Option(None, "--labels", help="all | 1,5,7 | liver,spleen: one mesh per label."),
    label_table: Optional[Path] = typer.Option(None, "--label-table", help="Label names/colours (TOML, JSON, CSV, ITK-SNAP, Slicer .ctbl)."),
    kind: Optional[str] = typer.Option(None, "--kind", help="Override value kind: intensity|labels|mask|probability|distance."),
    preset: Optional[str] = typer.Option(None, "--preset", help="A preset from configs/ (see `mcube presets`)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file with option values."),
    frame: Optional[str] = typer.Option(None, "--frame", help="4-D images: frame number or 'all'."),
    series: Optional[str] = typer.Option(None, "--series", help="DICOM SeriesInstanceUID to use (see `mcube info`)."),
    spacing: Optional[str] = typer.Option(None, "--spacing", help=".npy input: voxel spacing in mm, e.g. 1,1,2.5."),
    origin: Optional[str] = typer.Option(None, "--origin", help=".npy input: LPS origin of voxel 0 in mm."),
    reference: Optional[Path] = typer.Option(None, "--reference", help="RTSTRUCT: the referenced CT folder."),
    keep_largest: Optional[bool] = typer.Option(None, "--keep-largest/--keep-all", help="Keep only the largest component."),
    min_volume: Optional[float] = typer.Option(None, "--min-volume", help="Drop components smaller than this (mm³)."),
    smooth: Optional[int] = typer.Option(None, "--smooth", help="Taubin iterations (0 = off). Default 15; 0 for label maps (masks are Gaussian-smoothed)."),
    pass_band: Optional[float] = typer.Option(None, "--pass-band", help="Taubin pass-band k_pb (default 0.1)."),
    decimate: Optional[float] = typer.Option(None, "--decimate", help="Fraction of faces removed, 0-1 (0 = off). Default 0.5."),
    target_faces: Optional[int] = typer.Option(None, "--target-faces", help="Decimate to about this many faces."),
    max_error: Optional[float] = typer.Option(None, "--max-error", help="Stop decimation at this deviation (mm)."),
    raw: Optional[bool] = typer.Option(None, "--raw", help="Plain marching cubes: no cleanup, smoothing or decimation."),
    fill_holes: Optional[bool] = typer.Option(None, "--fill-holes", help="Fill internal cavities before extraction."),
    hollow: Optional[float] = typer.Option(None, "--hollow", help="Hollow to this wall thickness (mm)."),
    mask_smooth: Optional[float] = typer.Option(None, "--mask-smooth", help="Label maps: Gaussian sigma (mm) on each mask."),
    space: Optional[str] = typer.Option(None, "--space", help="lps (default) or ras."),
    center: Optional[bool] = typer.Option(None, "--center", help="Move the mesh to the print-bed origin."),
    strict: Optional[bool] = typer.Option(None, "--strict/--no-strict", help="Fail (write nothing) unless print-ready."),
    normals: Optional[str] = typer.Option(None, "--normals", help="mesh|gradient|none (PLY/OBJ vertex normals)."),
    engine: Optional[str] = typer.Option(None, "--engine", help="skimage|fast marching cubes."),
    report: Optional[Path] = typer.Option(None, "--report", help="Report path (default: beside the mesh, .json)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
    fmt: str = typer.Option("stl", "--format", help="Mesh format when -o is a folder: stl|ply|obj|3mf|glb."),
    preview: Optional[Path] = typer.Option(None, "--preview", help="Also render a PNG preview."),
    json_out: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout."),
) -> None:
    """Extract a surface mesh and a measurement report."""
    from .options import ExtractOptions
    from .presets import load_config_file, load_preset

    layers = []
    if preset:
        layers.append(load_preset(preset))
    if config:
        layers.append(load_config_file(config))
    layers.append(dict(
        iso=iso, inside=inside, label=label, labels=labels, label_table=str(label_table) if label_table else None,
        kind=kind, frame=_frame(frame), series=series, spacing=_floats3(spacing, "--spacing"),
        origin=_floats3(origin, "--origin"), reference=str(reference) if reference else None,
        keep_largest=keep_largest, min_volume_mm3=min_volume, smooth=smooth, pass_band=pass_band,
        decimate=decimate, target_faces=target_faces, max_error_mm=max_error, raw=raw, fill_holes=fill_holes,
        hollow_mm=hollow, mask_smooth_mm=mask_smooth, space=space, center=center, strict=strict,
        normals=normals, engine=engine,
    ))
    opts = ExtractOptions.merged(*layers)
    from .job import run_extract

    rep = run_extract(input, output, opts, report=report, overwrite=overwrite, fmt="." + fmt.lower().lstrip("."))
    if preview is not None:
        from .render.preview import render_report_meshes

        render_report_meshes(rep, preview, overwrite=overwrite)
    if json_out:
        import json

        typer.echo(json.dumps(rep, indent=2, default=str))
    else:
        from .summary import summarize

        typer.echo(summarize(rep))


@app.command()
def info(
    input: Path = typer.Argument(..., help="Volume file or DICOM folder."),
    show_phi: bool = typer.Option(False, "--show-phi", help="Also show patient identifiers (names, IDs, dates)."),
    json_out: bool = typer.Option(False, "--json", help="JSON output."),
) -> None:
    """Geometry, value range and DICOM series found, without identifiers."""
    from .info import describe

    d = describe(input, show_phi=show_phi)
    if json_out:
        import json

        typer.echo(json.dumps(d, indent=2, default=str))
    else:
        from .summary import format_info

        typer.echo(format_info(d))


@app.command()
def presets() -> None:
    """List the presets in configs/."""
    from .presets import list_presets, load_preset

    for name, desc in list_presets().items():
        vals = ", ".join(f"{k}={v}" for k, v in load_preset(name).items())
        typer.echo(f"{name:12s} {desc}\n{'':12s} {vals}")


@app.command()
def check(
    meshes: List[Path] = typer.Argument(..., help="STL/PLY/OBJ/3MF files."),
    json_out: bool = typer.Option(False, "--json", help="JSON output."),
) -> None:
    """Print-readiness check; exit 0 only when every mesh is print-ready."""
    from .checkcmd import run_check

    code = run_check(meshes, json_out=json_out)
    raise typer.Exit(code)


# ----------------------------------------------------------------- batch ---
# `mcube batch` (issue 5). The work is in mcube.batch.run; this block only parses.
@app.command()
def batch(
    root: Path = typer.Argument(..., help="Folder of cases: DICOM series (any nesting) and NIfTI/NRRD/MHA files."),
    output: Path = typer.Option(..., "--output", "-o", help="Output folder: OUTDIR/<case>/<stem>.stl + report, manifests."),
    pattern: Optional[str] = typer.Option(None, "--pattern", help="Glob relative to ROOT that narrows the cases, e.g. '*/seg.nii.gz'."),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="Cases in parallel (default: CPU count)."),
    resume: bool = typer.Option(False, "--resume", help="Skip cases already complete in OUTDIR; redo the rest."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler tcp://HOST:PORT (shared filesystem), or 'local'."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List cases and planned outputs; write nothing."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo every case, replacing outputs."),
    iso: Optional[float] = typer.Option(None, "--iso", help="Isovalue for intensity inputs (HU for CT)."),
    inside: Optional[str] = typer.Option(None, "--inside", help="above|below: which side of iso is the object."),
    label: Optional[int] = typer.Option(None, "--label", help="Label maps: one label (other inputs use --iso)."),
    labels: Optional[str] = typer.Option(None, "--labels", help="Label maps: all | 1,5,7 | names, one mesh per label (other inputs use --iso)."),
    label_table: Optional[Path] = typer.Option(None, "--label-table", help="Label names/colours file."),
    kind: Optional[str] = typer.Option(None, "--kind", help="Override value kind of every input."),
    preset: Optional[str] = typer.Option(None, "--preset", help="A preset from configs/ (see `mcube presets`)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file with option values."),
    frame: Optional[str] = typer.Option(None, "--frame", help="4-D images: frame number or 'all'."),
    keep_largest: Optional[bool] = typer.Option(None, "--keep-largest/--keep-all", help="Keep only the largest component."),
    min_volume: Optional[float] = typer.Option(None, "--min-volume", help="Drop components smaller than this (mm³)."),
    smooth: Optional[int] = typer.Option(None, "--smooth", help="Taubin iterations (0 = off). Default 15; 0 for label maps (masks are Gaussian-smoothed)."),
    pass_band: Optional[float] = typer.Option(None, "--pass-band", help="Taubin pass-band k_pb (default 0.1)."),
    decimate: Optional[float] = typer.Option(None, "--decimate", help="Fraction of faces removed, 0-1 (0 = off). Default 0.5."),
    target_faces: Optional[int] = typer.Option(None, "--target-faces", help="Decimate to about this many faces."),
    max_error: Optional[float] = typer.Option(None, "--max-error", help="Stop decimation at this deviation (mm)."),
    raw: Optional[bool] = typer.Option(None, "--raw", help="Plain marching cubes: no cleanup, smoothing or decimation."),
    fill_holes: Optional[bool] = typer.Option(None, "--fill-holes", help="Fill internal cavities before extraction."),
    hollow: Optional[float] = typer.Option(None, "--hollow", help="Hollow to this wall thickness (mm)."),
    mask_smooth: Optional[float] = typer.Option(None, "--mask-smooth", help="Label maps: Gaussian sigma (mm) on each mask."),
    space: Optional[str] = typer.Option(None, "--space", help="lps (default) or ras."),
    center: Optional[bool] = typer.Option(None, "--center", help="Move each mesh to the print-bed origin."),
    strict: Optional[bool] = typer.Option(None, "--strict/--no-strict", help="Fail a case (write nothing) unless print-ready."),
    normals: Optional[str] = typer.Option(None, "--normals", help="mesh|gradient|none (PLY/OBJ vertex normals)."),
    engine: Optional[str] = typer.Option(None, "--engine", help="skimage|fast marching cubes."),
    fmt: str = typer.Option("stl", "--format", help="Mesh format: stl|ply|obj|3mf|glb."),
    html: bool = typer.Option(False, "--html", help="Also write OUTDIR/report.html with a preview per case."),
) -> None:
    """Extract every case under ROOT in parallel; writes OUTDIR/manifest.csv/.json."""
    from .errors import PartialFailure
    from .options import ExtractOptions
    from .presets import load_config_file, load_preset

    layers = []
    if preset:
        layers.append(load_preset(preset))
    if config:
        layers.append(load_config_file(config))
    layers.append(dict(
        iso=iso, inside=inside, label=label, labels=labels, label_table=str(label_table) if label_table else None,
        kind=kind, frame=_frame(frame), keep_largest=keep_largest, min_volume_mm3=min_volume, smooth=smooth,
        pass_band=pass_band, decimate=decimate, target_faces=target_faces, max_error_mm=max_error, raw=raw,
        fill_holes=fill_holes, hollow_mm=hollow, mask_smooth_mm=mask_smooth, space=space, center=center,
        strict=strict, normals=normals, engine=engine,
    ))
    opts = ExtractOptions.merged(*layers)
    from .batch.run import format_plan, run_batch

    res = run_batch(root, output, opts, pattern=pattern, workers=workers, resume=resume, overwrite=overwrite,
                    fmt=fmt, scheduler=scheduler, dry_run=dry_run, html=html)
    if dry_run:
        typer.echo(format_plan(res))
        return
    n, ok, failed, skipped = len(res.rows), res.count("ok"), res.count("failed"), res.count("skipped")
    typer.echo(f"batch: {ok} ok, {failed} failed, {skipped} skipped of {n} case(s); manifest {res.manifest_path}")
    if failed:
        what = "all" if failed == n else f"{failed} of"
        raise PartialFailure(f"{what} {n} case(s) failed (see {res.manifest_path}); "
                             "fix them and rerun with --resume to redo only those")
# --------------------------------------------------------------- /batch ---


# ------------------------------------------------------ preview, contours ---
# `mcube preview` and `mcube contours` (issue 8). Work in mcube.render.preview and
# mcube.contours; this block only parses.
def _size(text: str):
    from .errors import UsageError

    try:
        w, h = (int(v) for v in text.lower().replace(",", "x").split("x"))
    except ValueError:
        w = h = 0
    if not (64 <= w <= 8192 and 64 <= h <= 8192):
        raise UsageError(f"--size takes WIDTHxHEIGHT in pixels (64-8192), e.g. 1200x420; got {text!r}")
    return w, h


@app.command()
def preview(
    meshes: List[Path] = typer.Argument(..., help="Mesh files (STL/PLY/OBJ/3MF/GLB) or extract report JSONs."),
    output: Path = typer.Option(..., "--output", "-o", help="PNG to write."),
    views: str = typer.Option("anterior,left,superior", "--views",
                              help="Comma-separated: anterior posterior left right superior inferior."),
    size: str = typer.Option("1200x420", "--size", help="Image size WIDTHxHEIGHT in pixels."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing PNG."),
) -> None:
    """Render standard anatomical views of meshes to a PNG (offscreen, no GPU)."""
    from .errors import UsageError
    from .io.atomic import check_writable

    if output.suffix.lower() != ".png":
        raise UsageError(f"-o must be a .png file, got {output.name}")
    check_writable(output, overwrite)
    wh = _size(size)
    from .io.mesh_read import read_mesh
    from .render.preview import render_preview, report_meshes

    view_list = [v.strip() for v in views.split(",") if v.strip()]
    loaded = []
    for p in meshes:
        if p.suffix.lower() == ".json":
            loaded.extend(report_meshes(p))
            continue
        got = read_mesh(p)
        bodies = got if isinstance(got, list) else [got]
        for i, m in enumerate(bodies):
            # Unnamed bodies are named after their file, for the legend.
            loaded.append(m if m.name else m.copy_with(name=p.stem if len(bodies) == 1 else f"{p.stem} {i + 1}"))
    out = render_preview(loaded, output, size=wh, views=view_list)
    typer.echo(f"preview: {len(loaded)} mesh(es), {', '.join(view_list)} -> {out}")


@app.command()
def contours(
    inputs: List[Path] = typer.Argument(..., help="Mesh files, or a mask / label map on the CT grid (NIfTI, NRRD...)."),
    reference: Path = typer.Option(..., "--reference", help="The CT (DICOM folder) the structures belong to."),
    output: Path = typer.Option(..., "--output", "-o", help="RTSTRUCT file to write (.dcm)."),
    name: Optional[List[str]] = typer.Option(None, "--name",
                                             help="ROI name (repeat per structure; default from the file)."),
    label: Optional[str] = typer.Option(None, "--labels", help="Label maps: all | 1,5,7 | names (default all)."),
    series: Optional[str] = typer.Option(None, "--series", help="SeriesInstanceUID in the reference folder."),
    label_text: str = typer.Option("mcube", "--structure-set-label", help="StructureSetLabel (max 16 characters)."),
    holes: str = typer.Option("keyhole", "--holes",
                              help="keyhole: one contour per region, holes joined by a zero-width channel "
                                   "(every reader fills it alike) | separate: holes as their own contours."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing file."),
) -> None:
    """Write meshes or masks as an RT Structure Set on a reference CT's slices."""
    from .errors import UsageError
    from .io.atomic import check_writable

    if holes not in ("keyhole", "separate"):
        raise UsageError(f"--holes takes keyhole or separate, got {holes!r}")
    check_writable(output, overwrite)
    from .contours import load_structures, write_rtstruct

    items = load_structures(inputs, labels=label, names=name)
    res = write_rtstruct(items, reference, output, series_uid=series, structure_set_label=label_text,
                         holes=holes)
    rois = ", ".join(f"{r['name']} ({r['n_contours']})" for r in res.rois)
    typer.echo(f"contours: {len(res.rois)} ROI(s) [{rois}] on {res.n_slices} slice(s) -> {res.path}")
    for w in res.warnings:
        logging.getLogger("mcube").warning("%s", w)
# ----------------------------------------------------- /preview, contours ---


def _on_sigterm(signum, frame):
    # Unwind through the atomic writers (they delete their temporary files).
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> None:
    """The ``mcube`` console command; exits with a documented code (README "Exit codes")."""
    sys.exit(_main(sys.argv[1:] if argv is None else argv))


def _usage_error() -> type:
    """The ClickException class this Typer's parser raises.

    Typer 0.2x parses with its own copy of click (``typer._click``), whose
    exceptions are not the installed click's: catching ``click.ClickException``
    turned every mistyped option into an "internal error" (exit 70). Taken from
    Typer's public classes, so this holds with and without the copy (its
    ``typer.Abort`` is the parser's Abort in both).
    """
    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _main(argv: list[str]) -> int:
    from .errors import McubeError

    debug = "--debug" in argv
    if not debug:
        import warnings

        # Library warnings (numpy, pydicom, highdicom...) are two-line messages
        # that can quote header values; mcube logs what users need in its own words.
        warnings.simplefilter("ignore")
        os.environ.setdefault("PYTHONWARNINGS", "ignore")  # batch worker processes too
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not in the main thread (tests calling main())
        pass
    cmd = typer.main.get_command(app)
    usage_error = _usage_error()
    try:
        code = cmd.main(args=argv, prog_name="mcube", standalone_mode=False)
    except McubeError as exc:
        if debug:
            raise
        sys.stderr.write(f"mcube: error: {' '.join(str(exc).splitlines())}\n")  # one line, always
        return exc.exit_code
    except usage_error as exc:
        exc.show()
        return exc.exit_code
    except (KeyboardInterrupt, typer.Abort):
        from .io.atomic import remove_partial_outputs

        remove_partial_outputs()
        sys.stderr.write("mcube: interrupted; partial outputs removed\n")
        return 130
    except MemoryError:
        if debug:
            raise
        sys.stderr.write("mcube: error: out of memory; try a smaller input, --labels subsets, or a machine with more RAM\n")
        return 8
    except Exception as exc:  # a bug: say so, briefly
        if debug:
            raise
        from .errors import bug_summary

        sys.stderr.write(f"mcube: internal error: {bug_summary(exc)} (a bug; rerun with --debug for the traceback)\n")
        return 70
    if code == 130:
        # Typer (>= 0.16) turns KeyboardInterrupt - so also our SIGTERM - into a
        # returned 130 instead of raising it: say so, as for the raised case.
        from .io.atomic import remove_partial_outputs

        remove_partial_outputs()
        sys.stderr.write("mcube: interrupted; partial outputs removed\n")
    return code if isinstance(code, int) else 0
