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

import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputNotFoundError, Interrupted, OutputError, ResourceError, UsageError
from ..options import ExtractOptions
from .case import INTERRUPTED, empty_row
from .cluster import dask_client, run_dask
from .discover import Case, Discovery, discover_cases
from .local import cpu_count, run_local
from .manifest import Manifest, finished_row, remove_temp_files, report_path

log = logging.getLogger("mcube")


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
    #: cases the earlier run had finished (``--resume``): listed ``ok`` with their earlier figures
    kept: int = 0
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
    workers = cpu_count() if workers is None else int(workers)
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
    cluster_client, owned = dask_client(scheduler, client, workers)  # unreachable: fail before writing
    try:
        _check_outdir(out)
        log.info("%d case(s) under %s%s", len(cases), root, _discovery_notes(found))
        manifest = Manifest(out, cases, opts, fmt)
        if resume:
            n_tmp = remove_temp_files(out)
            if n_tmp:
                log.info("resume: removed %d temporary file(s) left by an interrupted run", n_tmp)
            if done:
                log.info("resume: %d of %d case(s) finished by the earlier run, kept", len(done), len(cases))
        for row in done.values():
            manifest.set(row)
        todo = [c for c in cases if c.case_id not in done]

        budget, total, parallel = _memory_budget(cluster_client, workers, len(todo), memory_available)
        tasks = []
        for c in todo:
            err = memory_error(c, budget, total, parallel)
            if err is not None:
                row = empty_row(c.case_id, c.rel_input, "failed")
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
            if cluster_client is not None:
                run_dask(cluster_client, tasks, finished)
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
    return BatchResult(out, list(manifest.rows.values()), found, kept=len(done))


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
        status = "kept" if c.case_id in done and resume else ("done" if c.case_id in done else "planned")
        row = empty_row(c.case_id, c.rel_input, status)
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
        tag = {"kept": "  (done: kept)", "done": "  (done: needs --resume or --overwrite)"}.get(r["status"], "")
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


