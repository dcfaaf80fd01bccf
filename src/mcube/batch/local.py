"""Local execution of a batch: one-case worker processes from a preloaded forkserver."""
from __future__ import annotations

import os
import time
from collections import deque
from pathlib import Path

from .case import WORKER_DIED, empty_row, run_case, worker_init
from .manifest import remove_temp_files, signals_deferred


#: Modules the forkserver imports once, so each fresh worker process starts
#: in milliseconds instead of re-importing SciPy and friends (measured: 8
#: one-case workers 5.2 s with spawn, 1.1 s with a preloaded forkserver).
#: Importing these starts no thread beyond OpenBLAS's (mcube's kernel threads
#: start at the first parallel call), so forking from the server stays safe.
#: Missing modules are skipped.
_PRELOAD = ["numpy", "scipy.ndimage", "scipy.sparse.csgraph", "skimage.measure", "nibabel", "pydicom",
            "mcube.job", "mcube.pipeline", "mcube.io.load", "mcube.io.dicom", "mcube.io.nifti", "mcube.io.itk",
            "mcube.io.mesh_write", "mcube.stages.extract", "mcube.mesh.measure", "mcube.stages.mc_engine",
            "mcube.mesh.deviation", "mcube.mesh.check", "mcube.mesh.selfintersect", "mcube.batch.run"]


#: Cases one worker process runs before it is replaced. The first case in a
#: process pays one-off costs (lazy imports, the kernel library's load), while the
#: memory a finished case leaves behind stays bounded (~600 MB after each
#: 512x512x134 CT case, reused by the next case) and goes back to the system
#: when the process is replaced.
CASES_PER_WORKER = 4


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
    threads = max(1, cpu_count() // max(1, workers))
    pending = deque(tasks)
    idle: list[list] = []  # [executor, cases run] slots ready for a case
    running: dict = {}  # future -> (task, slot)
    try:
        while pending or running:
            while pending and len(running) < workers:
                task = pending.popleft()
                with signals_deferred():
                    # Ctrl-C in the middle of a process start would leave a
                    # half-started worker printing a traceback.
                    slot = idle.pop() if idle else [
                        ProcessPoolExecutor(1, mp_context=ctx, initializer=worker_init, initargs=(threads,)), 0]
                    running[slot[0].submit(fn, task)] = (task, slot)
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in done:
                task, slot = running.pop(fut)
                slot[1] += 1
                try:
                    row = fut.result()
                except BrokenProcessPool:
                    row = died_row(task)
                    slot[1] = cases_per_worker  # dead: replace it
                except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                    row = empty_row(task["case"], task["rel_input"], "failed")
                    row["error"] = f"internal error: {type(exc).__name__}: {exc}"
                if slot[1] >= cases_per_worker or not pending:
                    slot[0].shutdown(wait=False)  # the worker exits; joined in the background
                else:
                    idle.append(slot)
                finished(row)
    except BaseException:
        stop_workers([slot[0] for _, slot in running.values()] + [slot[0] for slot in idle])
        # Every worker is gone now: nothing else writes in the case folders, so
        # remove what one killed mid-write may have left (atomic writers clean
        # up on SIGTERM, but not when killed after the grace period).
        for task in tasks:
            remove_temp_files(Path(task["case_dir"]))
        raise
    for slot in idle:
        slot[0].shutdown(wait=False)


def died_row(task: dict) -> dict:
    row = empty_row(task["case"], task["rel_input"], "failed")
    row["error"] = WORKER_DIED
    return row


def stop_workers(executors: list) -> None:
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


def cpu_count() -> int:
    """CPUs this process may use (the affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
