"""One batch case, as a worker runs it: options for this case, the extract job, its manifest row.

Never raises for a case's own errors: an :class:`~mcube.errors.McubeError`,
any other exception or a memory error becomes a ``failed`` row with a
one-line, identifier-free reason (paths shortened to ROOT/OUTDIR).
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import replace
from pathlib import Path

from ..errors import McubeError
from ..options import ExtractOptions

log = logging.getLogger("mcube")

WORKER_DIED = "worker died (out of memory?)"
INTERRUPTED = "interrupted before it finished; rerun with --resume"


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
    row = empty_row(task["case"], task["rel_input"])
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
            row.update(metrics(rep, task["case"], Path(rep["report_path"]).name))
            row["status"] = "ok"
        except McubeError as exc:
            row.update(status="failed", error=short(str(exc), task))
        except MemoryError:
            row.update(status="failed", error="out of memory; run it alone with --workers 1 or on a larger machine")
        except Exception as exc:  # noqa: BLE001 - a bug in one case must not stop the batch
            from ..errors import bug_summary  # its message could quote header values: not into the manifest

            row.update(status="failed", error=short(f"internal error: {bug_summary(exc)}", task))
    row["warnings"] = [short(w, task) for w in captured]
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


def short(message: str, task: dict) -> str:
    """One line, with absolute batch paths shortened to paths relative to ROOT/OUTDIR."""
    for base in (task.get("case_dir"), task.get("outdir"), task.get("root")):
        if base:
            message = message.replace(base.rstrip(os.sep) + os.sep, "").replace(base, ".")
    return " ".join(message.split())


def worker_init(threads: int) -> None:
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
def empty_row(case_id: str, rel_input: str, status: str = "pending") -> dict:
    return {"case": case_id, "input": rel_input, "status": status, "error": "", "outputs": [], "report": "",
            "seconds": None, "volume_ml": None, "surface_area_mm2": None, "faces": None, "watertight": None,
            "print_ready": None, "n_labels": None, "labels": None}


def metrics(rep: dict, case_id: str, report_name: str) -> dict:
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
        "print_ready": rep.get("print_ready"),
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
                           "faces": e.get("faces"), "watertight": e.get("watertight"),
                           "print_ready": e.get("print_ready"), "error": e.get("error", "")})
        out["labels"] = labels
        out["n_labels"] = len(labels)
    return out


def _num(v):
    return None if v is None else round(float(v), 6)
