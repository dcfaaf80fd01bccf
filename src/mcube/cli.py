"""The `mcube` command line: parses arguments and calls the library.

Errors: every :class:`mcube.errors.McubeError` becomes one line on stderr,
``mcube: error: ...``, and its documented exit code; a traceback only with
``--debug``. See README "Errors and exit codes".
"""
from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Annotated, List, Optional

import typer

app = typer.Typer(
    name="mcube",
    help="Medical volumes to accurate, print-ready surface meshes (LPS millimetres).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False, "quiet": False}


def _version(value: bool) -> None:
    if value:
        from . import __version__

        typer.echo(f"mcube {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks for errors.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print only errors (and what --json asks for).")] = False,
    version: Annotated[Optional[bool], typer.Option(
        "--version", callback=_version, is_eager=True, help="Print mcube's version and exit.")] = None,
) -> None:
    _state["debug"], _state["quiet"] = debug, quiet
    logging.basicConfig(format="mcube: %(levelname)s: %(message)s", level=logging.ERROR if quiet else logging.WARNING,
                        stream=sys.stderr, force=True)
    logging.getLogger("mcube").setLevel(logging.DEBUG if debug else (logging.ERROR if quiet else logging.INFO))


@contextlib.contextmanager
def _progress():
    """Show what a long job is doing on stderr, when stderr is a terminal and not -q (rich)."""
    if _state["quiet"] or not sys.stderr.isatty():
        yield
        return
    from rich.console import Console

    from .progress import listening

    with Console(stderr=True).status("starting", spinner="dots") as status:
        with listening(lambda text: status.update(text)):
            yield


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


# ------------------------------------------------------------ extract options ---
# The extract options, defined once and shared by `extract` and `batch`
# (Typer reads each parameter's Annotated metadata). ``None`` means "not
# given": the preset, the config file and then ExtractOptions' defaults
# decide, in that order (mcube.options).
Iso = Annotated[Optional[float], typer.Option(
    "--iso", help="Isovalue in data units (HU for CT). Default: 0.5 masks/labels/probabilities, 0 distance fields; "
    "required for intensity images.")]
Inside = Annotated[Optional[str], typer.Option(
    "--inside", help="above|below: which side of the iso is the object. Default: below for distance fields, else above.")]
Label = Annotated[Optional[int], typer.Option("--label", help="One label of a label map: one mesh.")]
Labels = Annotated[Optional[str], typer.Option(
    "--labels", help="Label maps: all | 1,5,7 | liver,spleen: one mesh per label.")]
LabelTable = Annotated[Optional[str], typer.Option(
    "--label-table", help="Names and colours: a file (TOML, JSON, CSV/TSV, ITK-SNAP, Slicer .ctbl, FreeSurfer LUT) "
    "or 'totalsegmentator'. Default: the names the input carries, else a table beside it, else label_<id>.")]
Kind = Annotated[Optional[str], typer.Option(
    "--kind", help="What the values mean: intensity|labels|mask|probability|distance. Default: inferred.")]
Preset = Annotated[Optional[str], typer.Option("--preset", help="Option values from configs/NAME.toml (see `mcube presets`).")]
Config = Annotated[Optional[Path], typer.Option("--config", help="Option values from a TOML file; flags override.")]
Frame = Annotated[Optional[str], typer.Option("--frame", help="4-D images: a frame number, or 'all' (one mesh each).")]
KeepLargest = Annotated[Optional[bool], typer.Option(
    "--keep-largest/--keep-all", help="Keep only the largest part / keep every part. Default: keep all.")]
MinVolume = Annotated[Optional[float], typer.Option("--min-volume", help="Drop parts smaller than this (mm³). Default 0.")]
Smooth = Annotated[Optional[int], typer.Option(
    "--smooth", help="Taubin iterations, one lambda and one mu pass each (0 = off). Default 15; label maps: 8 of surface nets' constrained smoothing (0 after per-label marching cubes).")]
PassBand = Annotated[Optional[float], typer.Option("--pass-band", help="Taubin pass-band k_pb. Default 0.1.")]
Decimate = Annotated[Optional[float], typer.Option(
    "--decimate", help="Fraction of faces removed, 0-1 (0 = off). Default 0.5; 0 for label maps (surface nets), whose neighbouring labels then share their boundary vertices.")]
TargetFaces = Annotated[Optional[int], typer.Option("--target-faces", help="Decimate to about this many faces instead.")]
MaxError = Annotated[Optional[float], typer.Option(
    "--max-error", help="Keep the decimated surface within MM of its input (two-sided; decimation stops at features and is undone locally where it would exceed). Default off.")]
Raw = Annotated[Optional[bool], typer.Option("--raw", help="Plain marching cubes: no cleanup, smoothing or decimation.")]
FillHoles = Annotated[Optional[bool], typer.Option("--fill-holes", help="Fill internal cavities before extraction.")]
Hollow = Annotated[Optional[float], typer.Option("--hollow", help="Hollow to this wall thickness (mm). Default off.")]
MaskSmooth = Annotated[Optional[float], typer.Option(
    "--mask-smooth", help="Label maps meshed by marching cubes (--engine fast|skimage): Gaussian sigma (mm) on each mask. Default one voxel.")]
Space = Annotated[Optional[str], typer.Option("--space", help="lps|ras: coordinates of the written mesh. Default lps.")]
Center = Annotated[Optional[bool], typer.Option(
    "--center", help="Move the mesh to the print-bed origin (centre x/y, base at z = 0).")]
Strict = Annotated[Optional[bool], typer.Option(
    "--strict/--no-strict", help="Write nothing unless print-ready. Default off (on in --preset print).")]
Normals = Annotated[Optional[str], typer.Option(
    "--normals", help="mesh|gradient|none: vertex normals of PLY/OBJ/GLB outputs. Default mesh.")]
Engine = Annotated[Optional[str], typer.Option(
    "--engine", help="fast|skimage|surfacenets: mcube's marching cubes, scikit-image's Lewiner, or multi-label surface nets. Default: surfacenets for label maps (one pass, shared boundaries), fast otherwise.")]
Series = Annotated[Optional[str], typer.Option(
    "--series", help="DICOM SeriesInstanceUID when a folder holds several (see `mcube info`). "
    "Default: the one with most slices.")]
Spacing = Annotated[Optional[str], typer.Option("--spacing", help=".npy input: voxel spacing in mm, e.g. 1,1,2.5.")]
Origin = Annotated[Optional[str], typer.Option(
    "--origin", help=".npy input: LPS position of voxel 0 in mm. Default: 0,0,0.")]
Reference = Annotated[Optional[Path], typer.Option("--reference", help="RTSTRUCT: the image series it was drawn on.")]
Format = Annotated[str, typer.Option("--format", help="Mesh format when -o is a folder: stl|ply|obj|3mf|glb.")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace existing outputs.")]


def _options(preset, config, **values):
    """ExtractOptions from a preset, a config file and the flags given (later layers win)."""
    from .options import ExtractOptions
    from .presets import load_config_file, load_preset

    layers = []
    if preset:
        layers.append(load_preset(preset))
    if config:
        layers.append(load_config_file(config))
    values["frame"] = _frame(values.get("frame"))
    for key, what in (("spacing", "--spacing"), ("origin", "--origin")):
        if key in values:
            values[key] = _floats3(values[key], what)
    for key in ("reference", "label_table"):
        if values.get(key) is not None:
            values[key] = str(values[key])
    renamed = {"min_volume": "min_volume_mm3", "max_error": "max_error_mm", "hollow": "hollow_mm",
               "mask_smooth": "mask_smooth_mm"}
    layers.append({renamed.get(k, k): v for k, v in values.items()})
    return ExtractOptions.merged(*layers)


@app.command()
def extract(
    input: Annotated[Path, typer.Argument(help="NIfTI/NRRD/MHA/.npy file, DICOM folder or file, DICOM SEG, RTSTRUCT.")],
    output: Annotated[Optional[str], typer.Option(
        "--output", "-o", help="Mesh file (.stl .ply .obj .3mf .glb) or folder (ends with /). Default: the current folder.")] = None,
    iso: Iso = None, inside: Inside = None, label: Label = None, labels: Labels = None, label_table: LabelTable = None,
    kind: Kind = None, preset: Preset = None, config: Config = None, frame: Frame = None,
    series: Series = None, spacing: Spacing = None, origin: Origin = None, reference: Reference = None,
    keep_largest: KeepLargest = None, min_volume: MinVolume = None, smooth: Smooth = None, pass_band: PassBand = None,
    decimate: Decimate = None, target_faces: TargetFaces = None, max_error: MaxError = None, raw: Raw = None,
    fill_holes: FillHoles = None, hollow: Hollow = None, mask_smooth: MaskSmooth = None, space: Space = None,
    center: Center = None, strict: Strict = None, normals: Normals = None, engine: Engine = None,
    report: Annotated[Optional[Path], typer.Option("--report", help="Report path. Default: beside the mesh, .json.")] = None,
    overwrite: Overwrite = False,
    fmt: Format = "stl",
    preview: Annotated[Optional[Path], typer.Option("--preview", help="Also render a PNG preview of the meshes here.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the report as JSON on stdout (also with -q).")] = False,
) -> None:
    """Extract surface meshes and a measurement report."""
    opts = _options(preset, config, iso=iso, inside=inside, label=label, labels=labels, label_table=label_table,
                    kind=kind, frame=frame, series=series, spacing=spacing, origin=origin, reference=reference,
                    keep_largest=keep_largest, min_volume=min_volume, smooth=smooth, pass_band=pass_band,
                    decimate=decimate, target_faces=target_faces, max_error=max_error, raw=raw,
                    fill_holes=fill_holes, hollow=hollow, mask_smooth=mask_smooth, space=space, center=center,
                    strict=strict, normals=normals, engine=engine)
    from .job import run_extract

    with _progress():
        rep = run_extract(input, output, opts, report=report, overwrite=overwrite, fmt="." + fmt.lower().lstrip("."))
        if preview is not None:
            from .render.preview import render_report_meshes

            rep["preview"] = str(render_report_meshes(rep, preview, overwrite=overwrite))
    if json_out:
        import json

        typer.echo(json.dumps(rep, indent=2, default=str))
    elif not _state["quiet"]:
        from .summary import summarize

        typer.echo(summarize(rep))


@app.command()
def info(
    input: Annotated[Path, typer.Argument(help="Volume file, DICOM folder or file, SEG, RTSTRUCT.")],
    reference: Annotated[Optional[Path], typer.Option(
        "--reference", help="RTSTRUCT: the image series it was drawn on (for voxel counts).")] = None,
    series: Annotated[Optional[str], typer.Option(
        "--series", help="DICOM folder: the series to describe. Default: the one with most slices.")] = None,
    show_phi: Annotated[bool, typer.Option("--show-phi", help="Also show patient identifiers (names, IDs, dates).")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="JSON output.")] = False,
) -> None:
    """Geometry, values, DICOM series, labels, segments and ROIs of an input; no identifiers."""
    from .info import describe

    d = describe(input, show_phi=show_phi, reference=reference, series_uid=series)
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
@app.command()
def batch(
    root: Annotated[Path, typer.Argument(help="Folder of cases: DICOM series (any nesting) and NIfTI/NRRD/MHA files.")],
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="Output folder: OUTDIR/<case>/<stem>.<format> + report, and the manifests.")],
    pattern: Annotated[Optional[str], typer.Option(
        "--pattern", help="Glob relative to ROOT that narrows the cases, e.g. '*/seg.nii.gz'. Default: every case.")] = None,
    workers: Annotated[Optional[int], typer.Option(
        "--workers", "-j", help="Cases in parallel. Default: the usable CPU cores.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Keep cases already complete in OUTDIR; redo the rest.")] = False,
    scheduler: Annotated[Optional[str], typer.Option(
        "--scheduler", help="Dask scheduler tcp://HOST:PORT (shared filesystem), or 'local'. Default: local processes.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List cases, planned outputs and memory; write nothing.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo every case, replacing outputs.")] = False,
    iso: Iso = None, inside: Inside = None, label: Label = None, labels: Labels = None, label_table: LabelTable = None,
    kind: Kind = None, preset: Preset = None, config: Config = None, frame: Frame = None,
    keep_largest: KeepLargest = None, min_volume: MinVolume = None, smooth: Smooth = None, pass_band: PassBand = None,
    decimate: Decimate = None, target_faces: TargetFaces = None, max_error: MaxError = None, raw: Raw = None,
    fill_holes: FillHoles = None, hollow: Hollow = None, mask_smooth: MaskSmooth = None, space: Space = None,
    center: Center = None, strict: Strict = None, normals: Normals = None, engine: Engine = None,
    fmt: Format = "stl",
    html: Annotated[bool, typer.Option("--html", help="Also write OUTDIR/report.html with a preview per case.")] = False,
) -> None:
    """Extract every case under ROOT in parallel; writes OUTDIR/manifest.csv/.json."""
    from .errors import PartialFailure

    opts = _options(preset, config, iso=iso, inside=inside, label=label, labels=labels, label_table=label_table,
                    kind=kind, frame=frame, keep_largest=keep_largest, min_volume=min_volume, smooth=smooth,
                    pass_band=pass_band, decimate=decimate, target_faces=target_faces, max_error=max_error, raw=raw,
                    fill_holes=fill_holes, hollow=hollow, mask_smooth=mask_smooth, space=space, center=center,
                    strict=strict, normals=normals, engine=engine)
    from .batch.run import format_plan, run_batch

    with _progress():
        res = run_batch(root, output, opts, pattern=pattern, workers=workers, resume=resume, overwrite=overwrite,
                        fmt=fmt, scheduler=scheduler, dry_run=dry_run, html=html)
    if dry_run:
        typer.echo(format_plan(res))
        return
    n, ok, failed = len(res.rows), res.count("ok"), res.count("failed")
    if not _state["quiet"]:
        kept = f" ({res.kept} kept from the earlier run)" if getattr(res, "kept", 0) else ""
        typer.echo(f"batch: {ok} ok{kept}, {failed} failed of {n} case(s); manifest {res.manifest_path}")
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
                                             help="ROI name, repeated once per structure. Default: the structure's own name, else the file's."),
    label: Optional[str] = typer.Option(None, "--labels", help="Label maps: all | 1,5,7 | names. Default: all."),
    series: Optional[str] = typer.Option(None, "--series", help="SeriesInstanceUID in the reference folder. Default: the one with most slices."),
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


# ------------------------------------------------------------------ view ---
# `mcube view` (issue 19). Payloads in mcube.render.view, the server in mcube.serve.
@app.command()
def view(
    input: Annotated[Path, typer.Argument(
        help="Anything `mcube extract` takes: DICOM folder, NIfTI/NRRD/MHA, label map, SEG, RTSTRUCT.")],
    preset: Annotated[Optional[str], typer.Option(
        "--preset", help="Starting preset (bone, skin, soft_tissue; see `mcube presets`). "
        "Default: bone for CT, Otsu's threshold for other scans, 0.5 for masks.")] = None,
    iso: Annotated[Optional[float], typer.Option(
        "--iso", help="Starting isovalue in data units (HU for CT); wins over --preset. Default: the preset's.")] = None,
    port: Annotated[int, typer.Option("--port", help="Port to listen on (0: any free port).")] = 0,
    host: Annotated[str, typer.Option("--host", help="Address to listen on; anything but loopback gets a warning.")
                    ] = "127.0.0.1",
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Do not open a browser; just print the URL.")] = False,
    export_dir: Annotated[Path, typer.Option("--export-dir", help="Folder the Export button writes into.")] = Path("."),
    series: Series = None, reference: Reference = None,
    frame: Annotated[Optional[int], typer.Option("--frame", help="4-D images: the frame to show. Default: required for 4-D.")
                     ] = None,
    kind: Kind = None, label_table: LabelTable = None, spacing: Spacing = None, origin: Origin = None,
) -> None:
    """Interactive 3-D view in the browser: drag the iso, toggle labels, export what you see."""
    from .errors import OutputError

    if not export_dir.is_dir():
        raise OutputError(f"--export-dir {export_dir} is not a folder; create it first")
    if preset is not None:
        from .presets import load_preset

        load_preset(preset)  # unknown names: exit 2 before loading anything
    load_options = dict(series=series, reference=str(reference) if reference else None, frame=frame, kind=kind,
                        spacing=_floats3(spacing, "--spacing"), origin=_floats3(origin, "--origin"))
    from .io.load import load_volume
    from .render.view import prepare

    loaded = load_volume(input, frame=frame, spacing=load_options["spacing"], origin=load_options["origin"],
                         series_uid=series, kind=kind, reference=load_options["reference"])
    model = prepare(loaded, input, preset=preset, iso=iso, load_options=load_options, label_table=label_table)
    from .serve import serve

    raise typer.Exit(serve(model, host=host, port=port, export_dir=export_dir, open_browser=not no_browser))
# ----------------------------------------------------------------- /view ---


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


def _usage_line(exc) -> str:
    """A parser error as one line, pointing at the command's --help."""
    message = " ".join(exc.format_message().split())
    ctx = getattr(exc, "ctx", None)
    where = ctx.command_path if ctx is not None and getattr(ctx, "command_path", None) else "mcube"
    return f"{message} (see `{where} --help`)"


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
        sys.stderr.write(f"mcube: error: {_usage_line(exc)}\n")
        return 2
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
