"""The batch's manifests (CSV + JSON, rewritten atomically) and what ``--resume`` trusts.

A case's report is written last by ``run_extract``, so a case is complete
exactly when its report parses, was made with the same options, and every
mesh it lists is on disk whole (:func:`finished_row`).
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import os
import time
from pathlib import Path

from ..io.atomic import TMP_PREFIX, atomic_write_text
from ..options import ExtractOptions
from .case import empty_row, metrics
from .discover import Case

log = logging.getLogger("mcube")


#: Columns of manifest.csv (manifest.json rows have the same keys plus
#: ``labels``, a list of per-label entries for label maps).
MANIFEST_FIELDS = ["case", "input", "status", "error", "outputs", "report", "seconds", "volume_ml",
                   "surface_area_mm2", "faces", "watertight", "print_ready", "n_labels"]


#: Columns of manifest_labels.csv: one row per (case, label) of label-map cases.
LABEL_FIELDS = ["case", "label", "name", "file", "volume_ml", "surface_area_mm2", "faces", "watertight", "print_ready",
                "error"]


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
        self.rows = {c.case_id: empty_row(c.case_id, c.rel_input) for c in cases}
        self.header = {"mcube_version": _version(), "format": fmt.lstrip("."),
                       "options": {k: v for k, v in opts.to_dict().items() if v is not None}}
        self.t0 = time.perf_counter()

    def set(self, row: dict) -> None:
        self.rows[row["case"]] = {k: row.get(k) for k in empty_row("", "")}

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in ("ok", "failed", "interrupted", "pending")}
        for r in self.rows.values():
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out

    def write(self) -> None:
        # Ctrl-C/SIGTERM waits for the few milliseconds this takes, so the
        # manifests always describe one moment and leave no temporary file.
        with signals_deferred():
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
    """The ``ok`` manifest row of ``case`` (its figures from its report) when it is complete on disk, else None.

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
    row = empty_row(case.case_id, case.rel_input, "ok")
    row.update(metrics(rep, case.case_id, path.name))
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


@contextlib.contextmanager
def signals_deferred():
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
