"""Multi-label extraction: mcube's ``extract_labels`` against the usual alternatives.

Builds a 512 x 512 x 300 label map with 100 ellipsoidal blobs of varied sizes
(radii 4-70 voxels, neighbours touching along shared faces) and times, in one
run so the ratios are comparable on a shared machine:

* ``extract_labels`` with its defaults (mask Gaussian of one voxel, volume-
  matched level) and unsmoothed at 0.5, each with 2 forked processes, 2
  threads and 1 worker (the threads-vs-processes measurement);
* a naive loop: full-volume ``data == label`` then skimage marching cubes on
  the whole mask, per label (timed on ``--naive`` labels, extrapolated);
* the lead's single-label path ``extract_surface(volume, label=...)`` per label
  (full-volume comparison, crop, marching cubes);
* VTK ``vtkSurfaceNets3D`` (its default smoothing on) and
  ``vtkDiscreteFlyingEdges3D`` on the whole map, STDThread backend.

Each method runs in a fresh interpreter (the map is passed as a temporary
.npy); prints wall and CPU time (medians of ``--repeat``; CPU / wall is the
parallelism obtained), peak resident memory above the loaded map (process
plus children, sampled every 5 ms), the ratio to the first row and the load
average (other jobs on a shared machine stretch wall times).

Run:  PYTHONPATH=src python benchmarks/bench_labels.py [--repeat 3] [--naive 10] [--only KEY ...]
"""
from __future__ import annotations

import argparse
import os
import statistics
import threading
import time

import numpy as np

from mcube.model import Volume
from mcube.stages.extract import extract_surface
from mcube.stages.labels_extract import extract_labels, locate_labels


def make_label_map(shape=(512, 512, 300), n_labels=100, seed=7) -> np.ndarray:
    """Ellipsoids on a jittered grid; where two overlap the nearer centre wins.

    The winner is decided by the normalised ellipsoid radius, so overlapping
    blobs end up sharing a face (touching labels), the rest float in background.
    """
    rng = np.random.default_rng(seed)
    lab = np.zeros(shape, dtype=np.uint8)
    best = np.full(shape, np.float32(1.0), dtype=np.float32)  # normalised radius; inside < 1
    n_side = int(np.ceil(n_labels ** (1 / 3)))
    cells = np.array(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij")).reshape(3, -1).T
    cells = cells[rng.permutation(len(cells))[:n_labels]]
    step = np.asarray(shape) / n_side
    # Log-uniform sizes: a few large organs, many small structures.
    radius = np.exp(rng.uniform(np.log(4.0), np.log(70.0), n_labels))
    for i, (cell, r) in enumerate(zip(cells, radius), start=1):
        c = (cell + 0.5 + rng.uniform(-0.25, 0.25, 3)) * step
        radii = r * rng.uniform(0.6, 1.4, 3)
        lo = np.maximum(np.floor(c - radii).astype(int), 0)
        hi = np.minimum(np.ceil(c + radii).astype(int) + 1, shape)
        g = np.ogrid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        rn = np.sqrt(sum(((gi - ci) / ri) ** 2 for gi, ci, ri in zip(g, c, radii))).astype(np.float32)
        sub = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
        win = rn < best[sub]
        best[sub][win] = rn[win]
        lab[sub][win] = i
    return lab


class PeakRSS:
    """Peak resident memory of this process and its children above the value at entry.

    Sampled every few ms in a thread. Each method runs in a fresh interpreter
    (see ``main``), so memory freed by an earlier method cannot hide a peak.
    """

    def __init__(self, interval=0.005):
        import psutil

        self.proc, self.interval = psutil.Process(), interval

    def _rss(self):
        total = self.proc.memory_info().rss
        for c in self.proc.children(recursive=True):
            try:
                # Forked children share the parent's pages; count what they add.
                total += c.memory_full_info().uss
            except Exception:  # child exited between listing and reading
                pass
        return total

    def __enter__(self):
        self.base = self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(self.interval)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.mb = (self.peak - self.base) / 2**20


def naive_loop(volume: Volume, labels) -> int:
    from skimage.measure import marching_cubes

    faces = 0
    for v in labels:
        mask = volume.data == v
        _, f, _, _ = marching_cubes(mask.astype(np.float32), 0.5)
        faces += len(f)
    return faces


def single_label_loop(volume: Volume, labels) -> int:
    return sum(extract_surface(volume, label=v).n_faces for v in labels)


def vtk_image(labels: np.ndarray, affine: np.ndarray):
    import vtk
    from vtk.util import numpy_support

    img = vtk.vtkImageData()
    img.SetDimensions(*labels.shape)
    sp = np.linalg.norm(affine[:3, :3], axis=0)
    img.SetSpacing(*sp)
    img.SetOrigin(*affine[:3, 3])
    # VTK wants x fastest: Fortran order of our [i, j, k] array.
    arr = numpy_support.numpy_to_vtk(labels.ravel(order="F"), deep=True)
    img.GetPointData().SetScalars(arr)
    return img


def vtk_run(kind: str, img, values) -> int:
    import vtk

    f = vtk.vtkSurfaceNets3D() if kind == "surfacenets" else vtk.vtkDiscreteFlyingEdges3D()
    f.SetInputData(img)
    for i, v in enumerate(values):
        f.SetValue(i, float(v))
    if kind == "surfacenets":
        f.SetOutputMeshTypeToTriangles()
    f.Update()
    return f.GetOutput().GetNumberOfCells()


def cpu_seconds() -> float:
    """User + system CPU of this process and its reaped children."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def timed(fn, repeat):
    """Median wall and CPU seconds over ``repeat`` runs, peak MB, last result.

    CPU time is reported because wall time on a shared 2-core machine depends
    on the other jobs: CPU / wall is the parallelism actually obtained.
    """
    times, cpus, peak, out = [], [], 0.0, None
    for _ in range(repeat):
        with PeakRSS() as p:
            t, c = time.perf_counter(), cpu_seconds()
            out = fn()
            times.append(time.perf_counter() - t)
            cpus.append(cpu_seconds() - c)
        peak = max(peak, p.mb)
    return statistics.median(times), statistics.median(cpus), peak, out


def _faces(out):
    return out if isinstance(out, (int, float)) else sum(m.mesh.n_faces for m in out)


KEYS = ("default-threads", "default-procs", "default-serial", "raw-threads", "raw-procs", "raw-serial",
        "naive", "single", "surfacenets", "dfe")


def methods(volume: Volume, present, sub, img=None):
    """key -> (name, callable, scale): ``scale`` extrapolates a subset to all labels."""
    scale = len(present) / len(sub)
    return {
        "default-threads": ("extract_labels default (sigma 1 vox, volume-matched), 2 threads",
                            lambda: extract_labels(volume), 1.0),
        "default-procs": ("extract_labels default, 2 processes",
                          lambda: extract_labels(volume, parallel="processes"), 1.0),
        "default-serial": ("extract_labels default, 1 worker",
                           lambda: extract_labels(volume, workers=1), 1.0),
        "raw-procs": ("extract_labels unsmoothed at 0.5, 2 processes",
                      lambda: extract_labels(volume, smooth_mask_sigma_mm=0, preserve_volume=False,
                                             parallel="processes"), 1.0),
        "raw-threads": ("extract_labels unsmoothed at 0.5, 2 threads",
                        lambda: extract_labels(volume, smooth_mask_sigma_mm=0, preserve_volume=False,
                                               parallel="threads"), 1.0),
        "raw-serial": ("extract_labels unsmoothed at 0.5, 1 worker",
                       lambda: extract_labels(volume, smooth_mask_sigma_mm=0, preserve_volume=False, workers=1), 1.0),
        "naive": (f"naive: data==label + skimage MC of full mask (x{scale:.0f} from {len(sub)})",
                  lambda: naive_loop(volume, sub), scale),
        "single": (f"extract_surface(label=) per label (x{scale:.0f} from {len(sub)})",
                   lambda: single_label_loop(volume, sub), scale),
        "surfacenets": ("vtkSurfaceNets3D (its default smoothing), STDThread",
                        lambda: vtk_run("surfacenets", img, present), 1.0),
        "dfe": ("vtkDiscreteFlyingEdges3D, STDThread",
                lambda: vtk_run("dfe", img, present), 1.0),
    }


AFFINE = np.diag([0.8, 0.8, 1.5, 1.0])


def worker(key: str, path: str, repeat: int, n_naive: int) -> None:
    """Run one method in this (fresh) interpreter and print a JSON line."""
    import json

    import vtk

    vtk.vtkSMPTools.SetBackend("STDThread")
    volume = Volume(np.load(path), AFFINE, kind="labels")
    present = sorted(locate_labels(volume.data))
    sub = present[:: max(1, len(present) // n_naive)][:n_naive]
    img = vtk_image(volume.data, volume.affine) if key in ("surfacenets", "dfe") else None
    name, fn, scale = methods(volume, present, sub, img)[key]
    # Warm-up outside the timing: first calls of skimage/scipy/vtk, page-in of the map.
    extract_labels(volume, present[:2], workers=1)
    sec, cpu, mb, out = timed(fn, repeat)
    print(json.dumps({"name": name, "sec": sec * scale, "cpu": cpu * scale, "mb": mb,
                      "faces": _faces(out) * scale, "extrapolated": scale != 1.0,
                      "load": os.getloadavg()[0]}))


def main(argv=None):
    import json
    import subprocess
    import sys
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--naive", type=int, default=10, help="labels timed in the naive loops (extrapolated to all)")
    ap.add_argument("--shape", type=int, nargs=3, default=(512, 512, 300))
    ap.add_argument("--only", nargs="*", help="method keys to run")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--map", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.worker, args.map, args.repeat, args.naive)

    t = time.perf_counter()
    data = make_label_map(tuple(args.shape))
    n = len(locate_labels(data))
    from mcube.stages.labels_extract import touching_pairs

    print(f"label map {data.shape} uint8, {n} labels, {len(touching_pairs(data))} touching pairs, "
          f"built in {time.perf_counter() - t:.1f} s; CPUs {len(os.sched_getaffinity(0))}; "
          f"median of {args.repeat}, each method in a fresh interpreter")
    keys = args.only or list(KEYS)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "labels.npy")
        np.save(path, data)
        del data
        for key in keys:
            cmd = [sys.executable, __file__, "--worker", key, "--map", path,
                   "--repeat", str(args.repeat), "--naive", str(args.naive)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
    ref = rows[0]["sec"]
    print(f"{'method':<72} {'wall s':>8} {'cpu s':>8} {'peak MB':>8} {'x first':>8} {'faces':>10} {'load':>5}")
    for r in rows:
        print(f"{r['name']:<72} {r['sec']:8.2f} {r['cpu']:8.2f} {r['mb']:8.0f} {r['sec'] / ref:8.2f} "
              f"{int(r['faces']):>10} {r['load']:5.1f}{'  (extrapolated)' if r['extrapolated'] else ''}")


if __name__ == "__main__":
    main()
