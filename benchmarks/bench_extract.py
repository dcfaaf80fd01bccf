"""Benchmark the marching-cubes engines on CT-sized volumes, in one run.

    python benchmarks/bench_extract.py [--quick]

Cases: a 512x512x300 int16 CT-like slice stack at iso 299.5, a smooth
512^3 float32 field at 0 (and the same field at 128^3 and 256^3 for
scaling), and the real ../shared/data/ct-pancreas series at 299.5 when it
is there. mcube: see benchmarks/mcube_source.py. Tools: mcube's engine (C, 2 threads), scikit-image Lewiner
(single-threaded), VTK vtkFlyingEdges3D with 1 and 2 threads (skipped with
a note when vtk is missing).

Time: one subprocess per case loads the volume, warms every tool up (a
tiny volume for imports and library loads, then one full-size call), then
runs rounds in which every tool runs once, in rotating order. Reported:
the median over rounds of each tool's wall time and of its ratio to
VTK-2-threads *in the same round*, which cancels most of the drift of a
shared machine (other jobs come and go between rounds, not within one).

Memory: one fresh subprocess per (case, tool) makes one full-size call;
extra = peak RSS during it (Linux VmHWM, reset just before the call) minus
RSS before it. That counts everything the call allocates, outputs and
C/C++ buffers included, which tracemalloc would not see for VTK or mcube's kernels,
and a fresh process keeps one tool's heap from hiding another's.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PANCREAS = REPO.parent / "shared" / "data" / "ct-pancreas" / "series"
TOOLS = ("mcube", "skimage", "vtk-1t", "vtk-2t")


# --------------------------------------------------------------------------
# Volumes
# --------------------------------------------------------------------------


def ct_like(shape=(512, 512, 300), seed=0) -> np.ndarray:
    """CT-like int16 data[i, j, k], Fortran-ordered like a stack of slices.

    Air at -1000, a soft-tissue ellipse at 40 HU, a spine (700 HU) whose
    radius varies along k, a canal, 12 ribs (500 HU) turning slowly with k,
    N(0, 25) noise.
    """
    ni, nj, nk = shape
    rng = np.random.default_rng(seed)
    out = np.empty((nk, nj, ni), np.int16)  # C (k, j, i) == Fortran (i, j, k)
    i = (np.arange(ni) - ni / 2)[None, :] * (512 / ni)
    j = (np.arange(nj) - nj / 2)[:, None] * (512 / nj)
    body = (i / 230) ** 2 + (j / 170) ** 2 < 1
    for k in range(nk):
        sl = np.where(body, 40.0, -1000.0)
        sl[i**2 + (j - 100) ** 2 < (28 + 6 * np.sin(2 * np.pi * k / 25)) ** 2] = 700
        sl[i**2 + (j - 140) ** 2 < 10**2] = 20
        for n in range(12):
            a = 2 * np.pi * n / 12 + 0.4 * k / max(nk - 1, 1)
            sl[(i - 200 * np.cos(a)) ** 2 + (j - 140 * np.sin(a)) ** 2 < 7**2] = 500
        sl += rng.normal(0, 25, sl.shape)
        out[k] = np.clip(sl, -1024, 3071).astype(np.int16)
    return out.transpose(2, 1, 0)


def smooth_field(n: int) -> np.ndarray:
    """A rippled sphere as a float32 implicit field on an n^3 grid (Fortran order)."""
    x = ((np.arange(n, dtype=np.float32) - n / 2) * (512 / n)).astype(np.float32)
    out = np.empty((n, n, n), np.float32, order="F")
    for k in range(n):
        X, Y = np.meshgrid(x, x, indexing="ij")
        z = x[k]
        r = np.sqrt(X**2 + Y**2 + z**2)
        out[:, :, k] = 200 + 20 * np.sin(X / 15) * np.sin(Y / 17) * np.sin(z / 19) - r
    return out


def pancreas_ct() -> np.ndarray | None:
    """The ct-pancreas series as int16 HU data[i, j, k] (sorted along z), or None."""
    if not PANCREAS.is_dir():
        return None
    import pydicom

    slices = []
    for p in sorted(PANCREAS.glob("*.dcm")):
        ds = pydicom.dcmread(p)
        hu = ds.pixel_array.astype(np.int32) * int(getattr(ds, "RescaleSlope", 1)) + int(ds.RescaleIntercept)
        slices.append((float(ds.ImagePositionPatient[2]), hu.astype(np.int16)))
    slices.sort(key=lambda s: s[0])
    # (k, rows, cols) C-order == (cols, rows, k) = (i, j, k) Fortran order.
    return np.stack([s[1] for s in slices]).transpose(2, 1, 0)


# --------------------------------------------------------------------------
# Tools (run inside the worker process)
# --------------------------------------------------------------------------


def _tool(name: str):
    """A function ``run(volume, iso) -> n_faces`` for a tool, or None if unavailable."""
    if name == "mcube":
        import mcube_source

        mcube_source.use()
        from mcube.stages.mc_engine import marching_cubes_fast

        def run(vol, iso):
            return len(marching_cubes_fast(vol, iso)[1])

        return run
    if name == "skimage":
        from skimage.measure import marching_cubes

        def run(vol, iso):
            return len(marching_cubes(vol, iso, method="lewiner")[1])

        return run
    if name.startswith("vtk"):
        try:
            import vtk
            from vtk.util import numpy_support
        except ImportError:
            return None
        threads = 2 if name == "vtk-2t" else 1

        def run(vol, iso):
            # The pip wheel's default backend is Sequential; STDThread threads.
            vtk.vtkSMPTools.SetBackend("STDThread" if threads > 1 else "Sequential")
            vtk.vtkSMPTools.Initialize(threads)
            # VTK wants x fastest: the Fortran ravel of data[i, j, k] is a view.
            img = vtk.vtkImageData()
            img.SetDimensions(*vol.shape)
            img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(vol.ravel(order="F"), deep=False))
            fe = vtk.vtkFlyingEdges3D()
            fe.SetInputData(img)
            fe.SetValue(0, iso)
            fe.ComputeNormalsOff()
            fe.ComputeGradientsOff()
            fe.ComputeScalarsOff()
            fe.Update()
            return fe.GetOutput().GetNumberOfCells()

        return run
    raise ValueError(name)


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise KeyError(field)


def _reset_peak() -> bool:
    """Reset VmHWM (peak RSS) to the current RSS; False where Linux cannot."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _warm(run, vol, iso) -> float:
    """Seconds of a first call on a tiny volume (imports, library loads)."""
    tiny = np.zeros((4, 4, 4), vol.dtype)
    tiny[1:3, 1:3, 1:3] = np.iinfo(vol.dtype).max if vol.dtype.kind in "iu" else 1
    t0 = time.perf_counter()
    run(tiny, 0.5)
    return time.perf_counter() - t0


def memory_worker(tool: str, path: str, iso: float) -> dict:
    run = _tool(tool)
    if run is None:
        return {"skipped": "vtk is not installed"}
    vol = np.load(path)
    first = _warm(run, vol, iso)
    # Peak RSS of this call alone: VmHWM after resetting it. (ru_maxrss
    # would also carry the parent's RSS at fork time across the exec.)
    exact = _reset_peak()
    rss0 = _status_mb("VmRSS")
    n_faces = run(vol, iso)
    peak = _status_mb("VmHWM") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"faces": n_faces, "extra_mb": max(0.0, peak - rss0), "first_call": first}


def timing_worker(path: str, iso: float, rounds: int) -> dict:
    vol = np.load(path)
    runs = {t: _tool(t) for t in TOOLS}
    runs = {t: r for t, r in runs.items() if r is not None}
    for r in runs.values():
        _warm(r, vol, iso)
        r(vol, iso)
    times = {t: [] for t in runs}
    names = list(runs)
    for k in range(rounds):
        for t in names[k % len(names) :] + names[: k % len(names)]:
            t0 = time.perf_counter()
            runs[t](vol, iso)
            times[t].append(time.perf_counter() - t0)
    out = {t: {"time": statistics.median(v)} for t, v in times.items()}
    if "vtk-2t" in times:
        for t, v in times.items():
            out[t]["ratio"] = statistics.median(a / b for a, b in zip(v, times["vtk-2t"]))
    return out


def _spawn(args, env=None) -> dict:
    cmd = [sys.executable, __file__, *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        last = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"
        return {"skipped": f"failed: {last}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the 512^3 field and the real CT")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--memory-worker", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--timing-worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_worker:
        tool, path, iso = args.memory_worker
        print(json.dumps(memory_worker(tool, path, float(iso))))
        return
    if args.timing_worker:
        path, iso, rounds = args.timing_worker
        print(json.dumps(timing_worker(path, float(iso), int(rounds))))
        return

    cases = [("CT-like 512x512x300 int16", lambda: ct_like(), 299.5)]
    cases += [(f"field {n}^3 float32", (lambda n=n: smooth_field(n)), 0.0) for n in (128, 256)]
    if not args.quick:
        cases.append(("field 512^3 float32", lambda: smooth_field(512), 0.0))
        if PANCREAS.is_dir():
            cases.append(("ct-pancreas 512x512x134 int16", pancreas_ct, 299.5))
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        header = f"{'case':32s} {'tool':8s} {'time s':>8s} {'x vtk-2t':>9s} {'extra MB':>9s} {'faces':>10s}"
        header += "  first call s"
        print(header)
        print("-" * len(header))
        for name, build, iso in cases:
            vol = build()
            path = os.path.join(tmp, "vol.npy")
            np.save(path, vol)
            mb = vol.nbytes / 2**20
            del vol
            timing = _spawn(["--timing-worker", path, repr(iso), str(args.rounds)])
            for tool in TOOLS:
                mem = _spawn(["--memory-worker", tool, path, repr(iso)])
                if "skipped" in mem:
                    print(f"{name:32s} {tool:8s} skipped: {mem['skipped']}")
                    continue
                t = timing.get(tool, {})
                ratio = f"{t['ratio']:9.2f}" if "ratio" in t else f"{'-':>9s}"
                secs = f"{t['time']:8.3f}" if "time" in t else f"{'-':>8s}"
                print(
                    f"{name:32s} {tool:8s} {secs} {ratio} {mem['extra_mb']:9.0f} {mem['faces']:10d}"
                    f"  {mem['first_call']:.2f}"
                )
            print(f"{'':32s} (input {mb:.0f} MB, {args.rounds} interleaved rounds)")
            os.remove(path)


if __name__ == "__main__":
    main()
