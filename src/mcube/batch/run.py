"""`mcube batch`: every case under a folder, in parallel, with a manifest.

One case (a DICOM image series or a NIfTI/NRRD/MHA file, see
:mod:`mcube.batch.discover`) is one :func:`mcube.job.run_extract` call in a
worker process: locally in a :class:`~concurrent.futures.ProcessPoolExecutor`
(forkserver, one case per worker process so its memory goes back to the
system), or on a Dask cluster (``--scheduler``). Outputs go to
``OUTDIR/<case id>/``; ``OUTDIR/manifest.csv``, ``manifest.json`` and
``manifest_labels.csv`` are rewritten atomically after every finished case.

Failure isolation: a case's error - an :class:`~mcube.errors.McubeError`,
any other exception, or the death of its worker process - becomes a failed
manifest row and the batch goes on. The report JSON of a case is written
last by ``run_extract``, so ``--resume`` trusts exactly the cases whose
report is on disk and whose listed meshes are complete.

Label options (``--label``, ``--labels``) apply to label maps and masks;
intensity inputs in the same batch (CT/MR series, intensity NIfTI) are
extracted at ``--iso`` as if those options were not given, so one run can
mesh a tree of scans and their segmentations.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

from .discover import Case, Discovery, discover_cases
from ..errors import (
    InputNotFoundError,
    Interrupted,
    McubeError,
    OutputError,
    ResourceError,
    UsageError,
)
from ..io.atomic import TMP_PREFIX, atomic_write_text
from ..options import ExtractOptions

log = logging.getLogger("mcube")

#: Columns of manifest.csv (manifest.json rows have the same keys plus
#: ``labels``, a list of per-label entries for label maps).
MANIFEST_FIELDS = ["case", "input", "status", "error", "outputs", "report", "seconds", "volume_ml",
                   "surface_area_mm2", "faces", "watertight", "n_labels"]
#: Columns of manifest_labels.csv: one row per (case, label) of label-map cases.
LABEL_FIELDS = ["case", "label", "name", "file", "volume_ml", "surface_area_mm2", "faces", "watertight", "error"]

WORKER_DIED = "worker died (out of memory?)"
INTERRUPTED = "interrupted before it finished; rerun with --resume"

#: Modules the forkserver imports once, so each fresh worker process starts
#: in milliseconds instead of re-importing SciPy and friends (measured: 8
#: one-case workers 5.2 s with spawn, 1.1 s with a preloaded forkserver).
#: Importing these starts no thread beyond OpenBLAS's (numba starts its
#: threading layer only at the first parallel call; VTK is not preloaded),
#: so forking from the server stays safe. Missing modules are skipped.
_PRELOAD = ["numpy", "scipy.ndimage", "scipy.sparse.csgraph", "skimage.measure", "nibabel", "pydicom", "numba",
            "mcube.job", "mcube.pipeline", "mcube.io.load", "mcube.io.dicom", "mcube.io.nifti", "mcube.io.itk",
            "mcube.io.mesh_write", "mcube.stages.extract", "mcube.mesh.measure", "mcube.stages.mc_engine",
            "mcube.mesh.deviation", "mcube.mesh.check", "mcube.mesh.selfintersect", "mcube.batch.run"]

#: Cases one worker process runs before it is replaced. The first case in a
#: process pays ~1 s of one-off costs (numba loading its cached kernels, lazy
#: imports; measured 1.17 s vs 0.12 s for the second 40^3 case), while the
#: memory a finished case leaves behind stays bounded (~600 MB after each
#: 512x512x134 CT case, reused by the next case) and goes back to the system
#: when the process is replaced.
CASES_PER_WORKER = 4


# ---------------------------------------------------------------------------
# one case (runs in a worker)
# ---------------------------------------------------------------------------
def run_case(task: dict) -> dict:
    """Run one case and return its manifest row; never raises for a case's own errors.

    Parameters
    ----------
    task : dict
        Made by the batch: ``case``, ``input`` (absolute), ``rel_input``,
        ``case_dir`` (absolute), ``options`` (:class:`ExtractOptions`),
        ``fmt``, ``overwrite``, ``fmt_case`` ("dicom", "nifti", ...) and
        ``root`` (to shorten paths in error messages).

    Returns
    -------
    dict
        A manifest row (see :data:`MANIFEST_FIELDS`) plus ``warnings``.
    """
    from ..job import run_extract

    t0 = time.perf_counter()
    row = _empty_row(task["case"], task["rel_input"])
    row.update(_run_case(task, run_extract))
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def _run_case(task: dict, run_extract) -> dict:
    row: dict = {}
    with _CaptureWarnings() as captured:
        try:
            opts = _case_options(task)
            rep = run_extract(task["input"], task["case_dir"] + os.sep, opts, overwrite=task["overwrite"],
                              fmt=task["fmt"])
            row.update(_metrics(rep, task["case"], Path(rep["report_path"]).name))
            row["status"] = "ok"
        except McubeError as exc:
            row.update(status="failed", error=_short(str(exc), task))
        except MemoryError:
            row.update(status="failed", error="out of memory; run it alone with --workers 1 or on a larger machine")
        except Exception as exc:  # noqa: BLE001 - a bug in one case must not stop the batch
            from ..errors import bug_summary  # its message could quote header values: not into the manifest

            row.update(status="failed", error=_short(f"internal error: {bug_summary(exc)}", task))
    row["warnings"] = [_short(w, task) for w in captured]
    return row


def _case_options(task: dict) -> ExtractOptions:
    """The batch options as they apply to this case (series, label options)."""
    opts: ExtractOptions = task["options"]
    if task.get("series_uid"):
        opts = replace(opts, series=task["series_uid"])
    if opts.label is None and opts.labels is None:
        return opts
    if opts.kind is not None:
        label_map = opts.kind in ("labels", "mask")
    elif task["fmt_case"] == "dicom":
        label_map = False  # an image series holds intensities
    else:
        from ..io.load import load_volume

        vol = load_volume(task["input"], frame=0 if opts.frame == "all" else opts.frame)
        label_map = all(v.kind in ("labels", "mask") for v in (vol if isinstance(vol, list) else [vol]))
        del vol
    return opts if label_map else replace(opts, label=None, labels=None, label_table=None)


class _CaptureWarnings:
    """Collect the ``mcube`` logger's warnings of this thread during one case.

    A filter on the logger takes every record this thread logs (warnings are
    kept, the rest dropped), so worker output never garbles the parent's
    progress bar and the parent can log them with the case id. Keyed by
    thread, so concurrent in-process Dask tasks stay apart.
    """

    _active: dict[int, list[str]] = {}

    def __enter__(self) -> list[str]:
        import threading

        self._key = threading.get_ident()
        self._active[self._key] = msgs = []
        logger = logging.getLogger("mcube")
        if _capture_filter not in logger.filters:
            logger.addFilter(_capture_filter)
        return msgs

    def __exit__(self, *exc) -> bool:
        self._active.pop(self._key, None)
        return False


def _capture_filter(record: logging.LogRecord) -> bool:
    msgs = _CaptureWarnings._active.get(record.thread)
    if msgs is None:
        return True
    if record.levelno >= logging.WARNING:
        msgs.append(record.getMessage())
    return False


def _short(message: str, task: dict) -> str:
    """One line, with absolute batch paths shortened to paths relative to ROOT/OUTDIR."""
    for base in (task.get("case_dir"), task.get("outdir"), task.get("root")):
        if base:
            message = message.replace(base.rstrip(os.sep) + os.sep, "").replace(base, ".")
    return " ".join(message.split())


def _worker_init(threads: int) -> None:
    """Per worker process: signal handling, a parent watchdog, CPU threads shared fairly."""
    import multiprocessing
    import signal
    import threading

    # SIGTERM/Ctrl-C end a worker at once, even inside a long C call.
    # Unwinding through the atomic writers with KeyboardInterrupt was tried:
    # it lands in arbitrary __del__ methods (llvmlite, numba) that print
    # "Exception ignored" tracebacks, and waits for C code to return. The
    # batch removes its cases' temporary files once every worker has exited,
    # and --resume removes any that a killed batch left.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    parent = multiprocessing.parent_process()
    if parent is not None and parent.sentinel is not None:
        # A batch killed outright (SIGKILL, OOM killer) cannot stop its
        # workers; they leave on their own instead of lingering idle forever.
        threading.Thread(target=_exit_with_parent, args=(parent.sentinel,), daemon=True).start()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)  # this process's entry point: BLAS pools read these at their start
    from ..native import set_threads

    set_threads(threads)


def _exit_with_parent(sentinel) -> None:
    from multiprocessing.connection import wait

    wait([sentinel])
    os._exit(1)


# ---------------------------------------------------------------------------
# manifest rows
# ---------------------------------------------------------------------------
def _empty_row(case_id: str, rel_input: str, status: str = "pending") -> dict:
    return {"case": case_id, "input": rel_input, "status": status, "error": "", "outputs": [], "report": "",
            "seconds": None, "volume_ml": None, "surface_area_mm2": None, "faces": None, "watertight": None,
            "n_labels": None, "labels": None}


def _metrics(rep: dict, case_id: str, report_name: str) -> dict:
    """Manifest fields from a report (the returned dict or the JSON on disk)."""
    vol_ml = rep.get("volume_ml")
    if vol_ml is None and rep.get("volume_mm3") is not None:
        vol_ml = rep["volume_mm3"] / 1000.0
    out = {
        "outputs": [f"{case_id}/{Path(name).name}" for name in rep.get("outputs", [])],
        "report": f"{case_id}/{report_name}",
        "volume_ml": _num(vol_ml),
        "surface_area_mm2": _num(rep.get("surface_area_mm2")),
        "faces": rep.get("faces"),
        "watertight": rep.get("watertight"),
        "n_labels": None,
        "labels": None,
    }
    if isinstance(rep.get("labels"), list):
        labels = []
        for e in rep["labels"]:
            ml = e.get("volume_ml", None if e.get("volume_mm3") is None else e["volume_mm3"] / 1000.0)
            labels.append({"label": e.get("label"), "name": e.get("name"),
                           "file": f"{case_id}/{e['file']}" if e.get("file") else "",
                           "volume_ml": _num(ml), "surface_area_mm2": _num(e.get("surface_area_mm2")),
                           "faces": e.get("faces"), "watertight": e.get("watertight"), "error": e.get("error", "")})
        out["labels"] = labels
        out["n_labels"] = len(labels)
    return out


def _num(v):
    return None if v is None else round(float(v), 6)


# ---------------------------------------------------------------------------
# manifest files
# ---------------------------------------------------------------------------
class Manifest:
    """The batch's rows in case order, written atomically as CSV + JSON.

    Rows of cases not yet finished say ``pending``; a batch killed outright
    (SIGKILL, power loss) leaves a manifest that tells what was left.
    """

    def __init__(self, outdir: Path, cases: list[Case], opts: ExtractOptions, fmt: str):
        self.outdir = outdir
        self.rows = {c.case_id: _empty_row(c.case_id, c.rel_input) for c in cases}
        self.header = {"mcube_version": _version(), "format": fmt.lstrip("."),
                       "options": {k: v for k, v in opts.to_dict().items() if v is not None}}
        self.t0 = time.perf_counter()

    def set(self, row: dict) -> None:
        self.rows[row["case"]] = {k: row.get(k) for k in _empty_row("", "")}

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in ("ok", "failed", "skipped", "interrupted", "pending")}
        for r in self.rows.values():
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out

    def write(self) -> None:
        # Ctrl-C/SIGTERM waits for the few milliseconds this takes, so the
        # manifests always describe one moment and leave no temporary file.
        with _signals_deferred():
            self._write()

    def _write(self) -> None:
        rows = list(self.rows.values())
        doc = {**self.header, "summary": {"cases": len(rows), **self.counts(),
                                          "seconds": round(time.perf_counter() - self.t0, 3)},
               "cases": rows}
        atomic_write_text(self.outdir / "manifest.json", json.dumps(doc, indent=2) + "\n")
        atomic_write_text(self.outdir / "manifest.csv", _csv(MANIFEST_FIELDS, [_flat(r) for r in rows]))
        label_rows = [{"case": r["case"], **e} for r in rows for e in (r["labels"] or [])]
        atomic_write_text(self.outdir / "manifest_labels.csv", _csv(LABEL_FIELDS, label_rows))


def _flat(row: dict) -> dict:
    out = dict(row)
    out["outputs"] = ";".join(row["outputs"] or [])
    return out


def _csv(fields: list[str], rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r.get(k) is None else r.get(k) for k in fields})
    return buf.getvalue()


def _version() -> str:
    from .. import __version__

    return __version__


# ---------------------------------------------------------------------------
# resume: is a case already done?
# ---------------------------------------------------------------------------
def report_path(case: Case, outdir: Path) -> Path:
    """Where ``run_extract`` writes the report of ``case`` (``<stem>.json`` in its folder)."""
    from ..io.common import input_stem

    return outdir / case.case_id / f"{input_stem(case.input)}.json"


def finished_row(case: Case, outdir: Path, opts: ExtractOptions) -> dict | None:
    """A ``skipped`` manifest row when ``case`` is complete on disk, else None.

    Complete: the report parses, names this input, was made with the same
    options (label options and the series aside: they are decided per case),
    and every mesh it lists exists with a plausible size - a binary STL must
    be exactly ``84 + 50 * n_faces`` bytes with the face count the report
    gives, a GLB as long as its header says, a 3MF a readable zip.
    """
    path = report_path(case, outdir)
    try:
        rep = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rep, dict) or rep.get("input") != case.input.name or not rep.get("outputs"):
        return None
    if _comparable(rep.get("options", {})) != _comparable(_report_options(opts)):
        log.info("%s: made with other options; redoing it", case.case_id)
        return None
    faces = {}
    if isinstance(rep.get("labels"), list):
        faces = {e.get("file"): e.get("faces") for e in rep["labels"] if e.get("file")}
    elif len(rep["outputs"]) == 1:
        faces = {rep["outputs"][0]: rep.get("faces")}
    for name in rep["outputs"]:
        if not mesh_file_ok(path.parent / Path(name).name, faces.get(name)):
            return None
    row = _empty_row(case.case_id, case.rel_input, "skipped")
    row.update(_metrics(rep, case.case_id, path.name))
    row["seconds"] = rep.get("seconds")
    return row


_CASE_KEYS = ("label", "labels", "label_table", "series")


def _report_options(opts: ExtractOptions) -> dict:
    # The same filter run_extract applies when it writes "options".
    return {k: v for k, v in opts.to_dict().items() if v not in (None, False)}


def _comparable(options: dict) -> dict:
    return json.loads(json.dumps({k: v for k, v in options.items() if k not in _CASE_KEYS}, default=str))


def mesh_file_ok(path: Path, n_faces: int | None = None) -> bool:
    """Cheap completeness check of a written mesh file (no full parse)."""
    try:
        size = path.stat().st_size
        if size == 0:
            return False
        ext = path.suffix.lower()
        with open(path, "rb") as fh:
            head = fh.read(84)
        if ext == ".stl":
            if len(head) < 84:
                return False
            n = int.from_bytes(head[80:84], "little")
            if size == 84 + 50 * n:
                return n_faces is None or n == n_faces
            # ASCII STL: complete when it ends with its "endsolid" line.
            return head.lstrip().lower().startswith(b"solid") and b"endsolid" in _tail(path).lower()
        if ext == ".glb":
            return head[:4] == b"glTF" and int.from_bytes(head[8:12], "little") == size
        if ext == ".3mf":
            import zipfile

            return zipfile.is_zipfile(path)
        if ext == ".ply":
            return head.startswith(b"ply")
        return True
    except OSError:
        return False


def _tail(path: Path, n: int = 256) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(max(0, path.stat().st_size - n))
        return fh.read()


def remove_temp_files(outdir: Path) -> int:
    """Delete ``.mcube-tmp-*`` files a killed worker left under ``outdir``."""
    n = 0
    for dirpath, _dirs, files in os.walk(outdir):
        for name in files:
            if name.startswith(TMP_PREFIX):
                try:
                    os.unlink(os.path.join(dirpath, name))
                    n += 1
                except FileNotFoundError:
                    pass
    return n


# ---------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------
def _gb(n: float) -> str:
    return f"{n / 2**30:.1f}"


def memory_error(case: Case, budget: float | None, total: float | None, parallel: int) -> str | None:
    """The ResourceError message when ``case`` does not fit ``budget`` bytes, else None."""
    need = case.est_bytes
    if need is None or budget is None or need <= budget:
        return None
    if total is not None and need <= total and parallel > 1:
        return (f"needs ~{_gb(need)} GB, {_gb(budget)} GB available per worker with {parallel} workers; "
                "use --workers 1")
    return f"needs ~{_gb(need)} GB, {_gb(total or budget)} GB available; use a machine with more memory"


# ---------------------------------------------------------------------------
# progress
# ---------------------------------------------------------------------------
class _Progress:
    """A rich progress bar on a terminal, else one log line per finished case."""

    def __init__(self, total: int, bar: bool | None):
        self.total, self.done, self.failed = total, 0, 0
        self._bar = None
        if bar is None:
            bar = sys.stderr.isatty()
        if bar and total:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
                TimeRemainingColumn

            self._bar = Progress(TextColumn("batch"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("[red]{task.fields[failed]} failed"), TimeElapsedColumn(),
                                 TextColumn("ETA"), TimeRemainingColumn(), console=Console(stderr=True))
            self._task = self._bar.add_task("batch", total=total, failed=0)
            self._bar.start()

    def finished(self, row: dict) -> None:
        self.done += 1
        bad = row["status"] != "ok"
        self.failed += bad
        secs = f"{row['seconds']:.1f} s" if row.get("seconds") is not None else ""
        if bad:
            msg = f"[{self.done}/{self.total}] failed {row['case']}: {row['error']}"
        else:
            vol = f", {row['volume_ml']:.2f} mL" if row.get("volume_ml") is not None else ""
            msg = f"[{self.done}/{self.total}] ok {row['case']} ({secs}{vol})"
        for w in row.get("warnings") or []:
            self.note(f"{row['case']}: {w}", logging.WARNING)
        if self._bar is not None:
            self._bar.update(self._task, advance=1, failed=self.failed)
            if bad:
                self._bar.console.print(msg, markup=False, highlight=False)
        else:
            log.log(logging.WARNING if bad else logging.INFO, "%s", msg)

    def note(self, msg: str, level: int = logging.INFO) -> None:
        if self._bar is not None:
            self._bar.console.print(msg, markup=False, highlight=False)
        else:
            log.log(level, "%s", msg)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


# ---------------------------------------------------------------------------
# the batch
# ---------------------------------------------------------------------------
@dataclass
class BatchResult:
    """What a batch did (or, with ``dry_run``, would do)."""

    outdir: Path
    rows: list[dict]
    discovery: Discovery
    dry_run: bool = False
    planned: dict[str, list[str]] = field(default_factory=dict)  # dry run: case -> files
    memory: dict[str, int | None] = field(default_factory=dict)  # dry run: case -> bytes

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)

    @property
    def manifest_path(self) -> Path:
        return self.outdir / "manifest.csv"


def run_batch(root: str | os.PathLike, outdir: str | os.PathLike, opts: ExtractOptions | None = None, *,
              pattern: str | None = None, workers: int | None = None, resume: bool = False,
              overwrite: bool = False, fmt: str = ".stl", scheduler: str | None = None, client=None,
              dry_run: bool = False, progress: bool | None = None,
              memory_available: float | None = None, html: bool = False) -> BatchResult:
    """Run every case under ``root`` into ``outdir``.

    Parameters
    ----------
    root : path
        Folder of cases (see :func:`mcube.batch.discover.discover_cases`).
    outdir : path
        Output folder: ``<case>/<stem>.<fmt>`` + report per case, manifests at the top.
    opts : ExtractOptions, optional
        Options for every case (defaults when None).
    pattern : str, optional
        Glob relative to ``root`` that narrows the cases.
    workers : int, optional
        Parallel cases; default ``os.cpu_count()``. With Dask, the size of a
        ``"local"`` cluster (an external cluster has its own).
    resume : bool
        Skip cases already complete on disk; redo the rest.
    overwrite : bool
        Redo every case, replacing existing outputs.
    fmt : str
        Mesh format, ``.stl`` ``.ply`` ``.obj`` ``.3mf`` ``.glb``.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler, or ``"local"`` for an
        in-process ``LocalCluster`` (threads; no crash isolation - for tests).
    client : distributed.Client, optional
        An existing Dask client (library use); overrides ``scheduler``.
    dry_run : bool
        Only discover and plan; nothing is written.
    progress : bool, optional
        Force the progress bar on/off; default: on when stderr is a terminal.
    memory_available : float, optional
        Bytes of memory to plan with (default: ``psutil`` available memory).
    html : bool
        Also write ``OUTDIR/report.html`` with a preview per case
        (:func:`mcube.render.html.write_html_report`).

    Returns
    -------
    BatchResult
        Rows in case order; the caller decides the exit status.

    Raises
    ------
    InputNotFoundError
        No cases found.
    OutputError
        ``outdir`` holds results and neither ``resume`` nor ``overwrite`` is set.
    UsageError
        Bad ``workers``/``fmt``/``scheduler``.
    Interrupted
        Ctrl-C or SIGTERM; the manifest marks unfinished cases ``interrupted``.
    """
    from ..pipeline import MESH_EXTS

    opts = opts or ExtractOptions()
    fmt = "." + fmt.lower().lstrip(".")
    if fmt not in MESH_EXTS:
        raise UsageError(f"unknown mesh format {fmt!r}; use one of {', '.join(e[1:] for e in MESH_EXTS)}")
    workers = _cpu_count() if workers is None else int(workers)
    if workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers}")
    if resume and overwrite:
        raise UsageError("give either --resume (keep finished cases) or --overwrite (redo all), not both")
    out = Path(outdir).absolute()
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file; -o must be a folder for a batch")
    found = discover_cases(root, pattern, exclude=[out])
    if not found.cases:
        what = f" matching --pattern {pattern!r}" if pattern else ""
        raise InputNotFoundError(
            f"no cases{what} under {root}: no DICOM image series and no NIfTI/NRRD/MHA files found"
            + (f" ({found.n_filtered} other case(s) did not match)" if found.n_filtered else "")
        )
    cases = found.cases
    done: dict[str, dict] = {}
    if not overwrite:
        for c in cases:
            row = finished_row(c, out, opts) if resume or dry_run else None
            if row is not None:
                done[c.case_id] = row
    if dry_run:
        return _plan(out, found, done, opts, fmt, resume)
    if not resume and not overwrite:
        existing = sum(report_path(c, out).exists() for c in cases)
        if existing:
            raise OutputError(
                f"{out} already holds results for {existing} of these {len(cases)} case(s); "
                "pass --resume to finish the batch or --overwrite to redo every case"
            )
    dask_client, owned = _dask_client(scheduler, client, workers)  # unreachable: fail before writing
    try:
        _check_outdir(out)
        log.info("%d case(s) under %s%s", len(cases), root, _discovery_notes(found))
        manifest = Manifest(out, cases, opts, fmt)
        if resume:
            n_tmp = remove_temp_files(out)
            if n_tmp:
                log.info("resume: removed %d temporary file(s) left by an interrupted run", n_tmp)
            if done:
                log.info("resume: %d of %d case(s) already done, skipped", len(done), len(cases))
        for row in done.values():
            manifest.set(row)
        todo = [c for c in cases if c.case_id not in done]

        budget, total, parallel = _memory_budget(dask_client, workers, len(todo), memory_available)
        tasks = []
        for c in todo:
            err = memory_error(c, budget, total, parallel)
            if err is not None:
                row = _empty_row(c.case_id, c.rel_input, "failed")
                row["error"] = str(ResourceError(err))
                row["seconds"] = 0.0
                manifest.set(row)
            else:
                tasks.append(_task(c, found.root, out, opts, fmt, overwrite or resume))
        manifest.write()
        bar = _Progress(len(todo), progress)
        for row in manifest.rows.values():
            if row["status"] == "failed":
                bar.finished(row)

        def finished(row: dict) -> None:
            manifest.set(row)
            manifest.write()
            bar.finished(row)

        try:
            if dask_client is not None:
                _run_dask(dask_client, tasks, finished)
            else:
                run_local(tasks, workers, finished)
        except KeyboardInterrupt:
            bar.close()
            n = 0
            by_id = {c.case_id: c for c in todo}
            for cid, row in manifest.rows.items():
                if row["status"] != "pending":
                    continue
                # A worker may have finished its case as the stop came: it is done on disk.
                got = finished_row(by_id[cid], out, opts) if cid in by_id else None
                if got is not None:
                    got["status"] = "ok"
                    manifest.set(got)
                else:
                    row.update(status="interrupted", error=INTERRUPTED)
                    n += 1
            manifest.write()
            ok = manifest.counts()["ok"]
            raise Interrupted(f"batch interrupted: {ok} case(s) finished, {n} not; "
                              f"rerun with --resume to finish ({out / 'manifest.csv'})") from None
        finally:
            bar.close()
    finally:
        for thing in owned:
            thing.close()
    if html:  # issue 8: the HTML report (htmlreport.py owns it)
        from ..render.html import write_html_report

        write_html_report(out, list(manifest.rows.values()))
    return BatchResult(out, list(manifest.rows.values()), found)


def _cpu_count() -> int:
    """CPUs this process may use (the affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _check_outdir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"output folder {out} is not writable")


def _task(case: Case, root: Path, out: Path, opts: ExtractOptions, fmt: str, overwrite: bool) -> dict:
    return {"case": case.case_id, "input": str(case.input), "rel_input": case.rel_input,
            "case_dir": str(out / case.case_id), "outdir": str(out), "root": str(root),
            "options": opts, "series_uid": case.series_uid, "fmt": fmt, "fmt_case": case.fmt,
            "overwrite": overwrite}


def _plan(out: Path, found: Discovery, done: dict, opts: ExtractOptions, fmt: str, resume: bool) -> BatchResult:
    from ..io.common import input_stem

    multi = opts.labels is not None or opts.frame == "all"
    rows, planned, memory = [], {}, {}
    for c in found.cases:
        stem = input_stem(c.input)
        status = "skipped" if c.case_id in done and resume else ("done" if c.case_id in done else "planned")
        row = _empty_row(c.case_id, c.rel_input, status)
        rows.append(row)
        mesh = f"{c.case_id}/{stem}{fmt}"
        if multi and c.fmt != "dicom":
            mesh += f" (a label map: one {fmt} per label)"
        planned[c.case_id] = [mesh, f"{c.case_id}/{stem}.json"]
        memory[c.case_id] = c.est_bytes
    return BatchResult(out, rows, found, dry_run=True, planned=planned, memory=memory)


def format_plan(result: BatchResult) -> str:
    """Text listing of a dry run: one line per case."""
    width = max(len(r["case"]) for r in result.rows)
    lines = []
    for r in result.rows:
        mem = result.memory.get(r["case"])
        mem_s = f"~{_gb(mem)} GB" if mem else "? GB"
        tag = {"skipped": "  (done: skipped)", "done": "  (done: needs --resume or --overwrite)"}.get(r["status"], "")
        lines.append(f"{r['case']:<{width}}  {r['input']}  ->  {', '.join(result.planned[r['case']])}  "
                     f"[{mem_s}]{tag}")
    lines.append(f"{len(result.rows)} case(s) -> {result.outdir}{_discovery_notes(result.discovery)}")
    return "\n".join(lines)


def _discovery_notes(d: Discovery) -> str:
    extra = []
    if d.n_non_image:
        extra.append(f"{d.n_non_image} non-image DICOM object(s) (RTSTRUCT/SEG/...) not cases")
    if d.n_unreadable:
        extra.append(f"{d.n_unreadable} unreadable DICOM file(s) skipped")
    if d.n_filtered:
        extra.append(f"{d.n_filtered} case(s) excluded by --pattern")
    return f"; {'; '.join(extra)}" if extra else ""


def _memory_budget(client, workers: int, n_tasks: int, available: float | None):
    """(bytes per running case, bytes in total, cases running at once)."""
    if client is not None and available is None:
        info = client.scheduler_info().get("workers", {})
        per = [w["memory_limit"] / max(1, w.get("nthreads", 1)) for w in info.values() if w.get("memory_limit")]
        if not per:
            return None, None, 1
        return min(per), max(w["memory_limit"] for w in info.values() if w.get("memory_limit")), 1
    if available is None:
        import psutil

        available = psutil.virtual_memory().available
    parallel = max(1, min(workers, n_tasks))
    return available / parallel, available, parallel


# ---------------------------------------------------------------------------
# local execution
# ---------------------------------------------------------------------------
def _mp_context():
    import multiprocessing

    try:
        ctx = multiprocessing.get_context("forkserver")
    except ValueError:  # no forkserver (Windows): spawn is the safe choice
        return multiprocessing.get_context("spawn")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def run_local(tasks: list[dict], workers: int, finished, fn=run_case,
              cases_per_worker: int = CASES_PER_WORKER) -> None:
    """Run ``fn(task)`` for every task in worker processes, calling ``finished(row)`` for each.

    Each of the ``workers`` slots is a one-worker :class:`ProcessPoolExecutor`
    (forked from a preloaded forkserver in ~15 ms) that is given one case at a
    time and replaced after ``cases_per_worker`` cases, so memory goes back to
    the system. A worker that dies (OOM killer, segfault) breaks only its
    own executor: the one case it was running is marked ``worker died``, the
    slot gets a fresh executor and the rest go on.

    Why not one shared pool with ``max_tasks_per_child``: on Python 3.11 its
    manager thread respawns workers during shutdown (fixed in 3.12), so an
    interrupted batch hung at exit in 3 of 8 trials; and in a shared pool a
    dead worker breaks every case in flight.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = _mp_context()
    threads = max(1, _cpu_count() // max(1, workers))
    pending = deque(tasks)
    idle: list[list] = []  # [executor, cases run] slots ready for a case
    running: dict = {}  # future -> (task, slot)
    try:
        while pending or running:
            while pending and len(running) < workers:
                task = pending.popleft()
                with _signals_deferred():
                    # Ctrl-C in the middle of a process start would leave a
                    # half-started worker printing a traceback.
                    slot = idle.pop() if idle else [
                        ProcessPoolExecutor(1, mp_context=ctx, initializer=_worker_init, initargs=(threads,)), 0]
                    running[slot[0].submit(fn, task)] = (task, slot)
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in done:
                task, slot = running.pop(fut)
                slot[1] += 1
                try:
                    row = fut.result()
                except BrokenProcessPool:
                    row = _died_row(task)
                    slot[1] = cases_per_worker  # dead: replace it
                except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                    row = _empty_row(task["case"], task["rel_input"], "failed")
                    row["error"] = f"internal error: {type(exc).__name__}: {exc}"
                if slot[1] >= cases_per_worker or not pending:
                    slot[0].shutdown(wait=False)  # the worker exits; joined in the background
                else:
                    idle.append(slot)
                finished(row)
    except BaseException:
        _stop_workers([slot[0] for _, slot in running.values()] + [slot[0] for slot in idle])
        # Every worker is gone now: nothing else writes in the case folders, so
        # remove what one killed mid-write may have left (atomic writers clean
        # up on SIGTERM, but not when killed after the grace period).
        for task in tasks:
            remove_temp_files(Path(task["case_dir"]))
        raise
    for slot in idle:
        slot[0].shutdown(wait=False)


@contextlib.contextmanager
def _signals_deferred():
    """Hold Ctrl-C/SIGTERM until the block ends, then act on them as usual.

    Masking the signals with ``pthread_sigmask`` is not enough: the kernel
    hands a process-directed signal to any thread not blocking it (the
    executors' manager threads) and Python then runs the handler in the main
    thread anyway. So the Python-level handlers are swapped for one that
    only records the signal. Main thread only (``signal.signal``'s rule).
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    sigs = [signal.SIGINT, signal.SIGTERM]
    old = {sig: signal.signal(sig, lambda signum, frame: got.append(signum)) for sig in sigs}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if got:
            handler = old[got[0]]
            if callable(handler):
                handler(got[0], None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), got[0])


def _died_row(task: dict) -> dict:
    row = _empty_row(task["case"], task["rel_input"], "failed")
    row["error"] = WORKER_DIED
    return row


def _stop_workers(executors: list) -> None:
    """Interrupted: SIGTERM every worker, wait for them (SIGKILL after 10 s)."""
    import multiprocessing

    procs = multiprocessing.active_children()
    for ex in executors:
        ex.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        try:
            proc.terminate()
        except (OSError, ValueError):
            pass
    deadline = time.monotonic() + 10
    for proc in procs:
        proc.join(max(0.05, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()
            proc.join(1)


# ---------------------------------------------------------------------------
# Dask
# ---------------------------------------------------------------------------
def _dask_client(scheduler: str | None, client, workers: int):
    """(client or None, things to close afterwards) for ``--scheduler`` / ``client``."""
    if client is not None:
        return client, []
    if not scheduler:
        return None, []
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise UsageError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from None
    # Dask logs every connection at INFO; mcube's own lines are what matter here.
    logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=False, dashboard_address=None)
        c = Client(cluster)
        return c, [c, cluster]
    if "://" not in scheduler:
        raise UsageError(f"--scheduler takes tcp://HOST:PORT or 'local', got {scheduler!r}")
    try:
        c = Client(scheduler, timeout=10)
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"cannot reach the Dask scheduler at {scheduler} ({type(exc).__name__}); "
                         "start one with `dask scheduler` and workers with `dask worker ADDRESS`") from None
    return c, [c]


def _run_dask(client, tasks: list[dict], finished) -> None:
    """Submit every task to the cluster; a task's exception or a killed worker becomes a failed row."""
    from distributed import as_completed

    futures = {client.submit(run_case, t, key=f"mcube-case-{i}-{os.getpid()}-{time.time_ns()}", pure=False): t
               for i, t in enumerate(tasks)}
    try:
        for fut in as_completed(list(futures)):
            task = futures.pop(fut)
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, lost connection, ...
                row = _empty_row(task["case"], task["rel_input"], "failed")
                killed = type(exc).__name__ == "KilledWorker"
                row["error"] = WORKER_DIED if killed else f"{type(exc).__name__}: {exc}"
            finished(row)
    except KeyboardInterrupt:
        client.cancel(list(futures))
        raise
