"""Multi-label surfaces: mcube's surface nets against vtkSurfaceNets3D, side by side.

Two label maps:

* ``big``: 512 x 512 x 300, 100 ellipsoidal blobs of varied sizes (radii
  4-70 voxels, neighbours touching along shared faces), 0.8 x 0.8 x 1.5 mm;
* ``atlas``: a brain-atlas-like map at 1 mm, 143 x 155 x 181, uint16 ids up
  to 2035: 70 cortical parcels (1001-1035, 2001-2035: a folded shell cut
  into wavy, ragged Voronoi regions), white matter, cerebellum, brainstem,
  ventricles and nested deep structures (about 110 labels).

Three measurements, in one run:

1. **In-process extraction + smoothing of all labels** (each tool with its
   defaults; VTK: ``vtkSurfaceNets3D``, STDThread backend, 2 threads, its
   default constrained smoothing, triangles out; mcube: ``label_surfaces``,
   2 threads: extraction, lambda|mu smoothing, volume matching and the
   crossing guard). One fresh interpreter per map runs rounds in which both
   tools run once, in rotating order; reported: medians of wall and CPU
   seconds, and the median of the per-round ratios (which cancels most of a
   shared machine's drift).
2. **Peak memory** of one call, one fresh interpreter per (map, tool): peak
   resident memory above the loaded map, sampled every 5 ms.
3. **The whole command** on the atlas as a ``.nii.gz``, each run a fresh
   process, alternating: a VTK script (import vtk, load with nibabel,
   ``vtkSurfaceNets3D``, write one ``.vtp``) against ``mcube extract
   ATLAS.nii.gz --labels all -o out/`` (surface nets, every structure
   written as its own STL, checked and reported), and, for reference,
   ``--engine fast`` (per-label marching cubes on Gaussian-smoothed masks,
   decimated by half).

Run:  PYTHONPATH=src python benchmarks/bench_labels.py [--repeat 5] [--only big atlas] [--skip-command]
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
import threading
import time

import numpy as np

import mcube_source

mcube_source.use()

SPACING = {"big": (0.8, 0.8, 1.5), "atlas": (1.0, 1.0, 1.0)}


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


def make_atlas(shape=(143, 155, 181), seed=3, noise=0.003) -> np.ndarray:
    """A brain-atlas-like uint16 label map at 1 mm (about 110 labels, ids up to 2035).

    Cortex: the shell between a folded outer surface and a folded white-matter
    surface, cut into 35 parcels per hemisphere by the nearest of random
    directions, with wavy boundaries (a smooth random field) and ragged ones
    (``noise``: per-voxel jitter of the nearest-direction test), as registered
    parcellations are. Inside: white matter per hemisphere, nested deep
    structures (ellipsoids per hemisphere), ventricles, brainstem, cerebellum.
    """
    rng = np.random.default_rng(seed)
    ni, nj, nk = shape
    g = np.ogrid[0:ni, 0:nj, 0:nk]
    c = np.array([ni / 2, nj / 2, nk / 2 + 5])
    R = np.array([62.0, 72.0, 62.0])
    x, y, z = [(gi - ci) / ri for gi, ci, ri in zip(g, c, R)]
    r = np.sqrt(x * x + y * y + z * z).astype(np.float32)
    th = np.arctan2(y, x)
    ph = np.arctan2(z, np.sqrt(x * x + y * y))
    fold = (0.07 * np.sin(11 * th) * np.cos(9 * ph) + 0.05 * np.sin(17 * th + 5 * ph)
            + 0.04 * np.cos(23 * ph - 4 * th) + 0.03 * np.sin(31 * th - 13 * ph)).astype(np.float32)
    brain = r < 1.0 + fold
    wm = r < 0.93 + fold * 1.6 - 0.04
    lab = np.zeros(shape, np.uint16)
    n = 35
    u = rng.normal(size=(2 * n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u[:n, 0] = -np.abs(u[:n, 0])
    u[n:, 0] = np.abs(u[n:, 0])
    ids = np.concatenate([1001 + np.arange(n), 2001 + np.arange(n)]).astype(np.uint16)
    idx = np.nonzero(brain & ~wm)
    P = np.stack([x.reshape(-1)[idx[0]], y.reshape(-1)[idx[1]], z.reshape(-1)[idx[2]]], 1)
    P /= np.linalg.norm(P, axis=1, keepdims=True) + 1e-9
    wav = sum(np.sin(f * (P @ rng.normal(size=3)) + rng.uniform(0, 6.3)) for f in (5, 9, 14))[:, None]
    d = P @ u.T + 0.03 * wav * rng.normal(size=(1, 2 * n)) + rng.normal(scale=noise, size=(len(P), 2 * n))
    lab[idx] = ids[np.argmax(d, axis=1)]
    lab[wm & (x < 0)] = 2
    lab[wm & (x >= 0)] = 41
    deep = [(10, (0.18, 0.05, 0.05), (0.12, 0.16, 0.12)), (11, (0.22, -0.25, 0.15), (0.07, 0.15, 0.08)),
            (12, (0.38, -0.05, 0.0), (0.08, 0.16, 0.12)), (13, (0.30, -0.02, -0.02), (0.04, 0.08, 0.07)),
            (17, (0.35, 0.25, -0.30), (0.06, 0.18, 0.07)), (18, (0.35, 0.02, -0.35), (0.07, 0.07, 0.07)),
            (4, (0.10, -0.05, 0.18), (0.05, 0.30, 0.10)), (5, (0.12, 0.35, -0.05), (0.03, 0.05, 0.04)),
            (26, (0.15, -0.35, -0.15), (0.04, 0.05, 0.04)), (28, (0.12, 0.05, -0.25), (0.06, 0.08, 0.05)),
            (30, (0.30, 0.10, 0.20), (0.02, 0.02, 0.02)), (31, (0.12, 0.35, 0.15), (0.03, 0.03, 0.03))]
    right = {10: 49, 11: 50, 12: 51, 13: 52, 17: 53, 18: 54, 4: 43, 5: 44, 26: 58, 28: 60, 30: 62, 31: 63}
    for lid, cc, rr in deep:
        for side in (-1, 1):
            q = ((x - side * cc[0]) / rr[0]) ** 2 + ((y - cc[1]) / rr[1]) ** 2 + ((z - cc[2]) / rr[2]) ** 2
            lab[(q < 1) & brain] = lid if side < 0 else right[lid]
    lab[(x / 0.02) ** 2 + ((y - 0.05) / 0.15) ** 2 + ((z + 0.05) / 0.08) ** 2 < 1] = 14
    bs = (x / 0.1) ** 2 + ((y - 0.35) / 0.12) ** 2 + ((z + 0.75) / 0.35) ** 2 < 1
    lab[bs] = 16
    lab[(x / 0.03) ** 2 + ((y - 0.45) / 0.03) ** 2 + ((z + 0.55) / 0.05) ** 2 < 1] = 15
    for side, (cg, cw) in ((-1, (8, 7)), (1, (47, 46))):
        q = ((x - side * 0.3) / 0.35) ** 2 + ((y - 0.7) / 0.25) ** 2 + ((z + 0.6) / 0.25) ** 2
        cer = (q < 1) & ~bs
        lab[cer] = cg
        lab[cer & (q < 0.6)] = cw
    for t, cid in enumerate(range(251, 256)):
        lab[(x / 0.05) ** 2 + ((y - (-0.3 + 0.15 * t)) / 0.08) ** 2 + ((z - 0.3) / 0.04) ** 2 < 1] = cid
    lab[(r < 1.06) & (lab == 0) & (r > 1.0 + fold)] = 24
    return lab


class PeakRSS:
    """Peak resident memory of this process above the value at entry, sampled every few ms."""

    def __init__(self, interval=0.005):
        import psutil

        self.proc, self.interval = psutil.Process(), interval

    def __enter__(self):
        self.base = self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.interval)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.mb = (self.peak - self.base) / 2**20


# ---------------------------------------------------------------------------
# The two tools
# ---------------------------------------------------------------------------

def vtk_image(labels: np.ndarray, spacing):
    import vtk
    from vtk.util import numpy_support

    img = vtk.vtkImageData()
    img.SetDimensions(*labels.shape)
    img.SetSpacing(*spacing)
    # VTK wants x fastest: Fortran order of our [i, j, k] array.
    img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(labels.ravel(order="F"), deep=True))
    return img


def run_vtk(img, values) -> int:
    import vtk

    f = vtk.vtkSurfaceNets3D()
    f.SetInputData(img)
    for i, v in enumerate(values):
        f.SetValue(i, float(v))
    f.SetOutputMeshTypeToTriangles()
    f.Update()
    return f.GetOutput().GetNumberOfCells()


def run_mcube(volume) -> int:
    from mcube.stages.surface_nets import label_surfaces

    return len(label_surfaces(volume).triangles)


def _load(path, case):
    from mcube.model import Volume

    data = np.load(path)
    return data, Volume(data, np.diag(list(SPACING[case]) + [1.0]), kind="labels")


def worker_time(case: str, path: str, repeat: int) -> None:
    """Interleaved rounds of both tools in this interpreter; prints one JSON line."""
    import vtk

    vtk.vtkSMPTools.SetBackend("STDThread")
    data, volume = _load(path, case)
    img = vtk_image(data, SPACING[case])
    values = np.unique(data)[1:]
    tools = {"mcube": lambda: run_mcube(volume), "vtk": lambda: run_vtk(img, values)}
    faces = {k: fn() for k, fn in tools.items()}  # warm-up (library loads, caches)
    rows = {k: [] for k in tools}
    order = list(tools)
    for r in range(repeat):
        for k in order[r % 2:] + order[:r % 2]:
            c0, t0 = time.process_time(), time.perf_counter()
            tools[k]()
            rows[k].append((time.perf_counter() - t0, time.process_time() - c0))
    ratio_w = statistics.median(a[0] / b[0] for a, b in zip(rows["mcube"], rows["vtk"]))
    ratio_c = statistics.median(a[1] / b[1] for a, b in zip(rows["mcube"], rows["vtk"]))
    print(json.dumps({k: {"wall": statistics.median(x[0] for x in v), "cpu": statistics.median(x[1] for x in v),
                          "faces": faces[k]} for k, v in rows.items()} | {"ratio_wall": ratio_w, "ratio_cpu": ratio_c,
                                                                           "labels": int(len(values)),
                                                                           "load": os.getloadavg()[0]}))


def worker_memory(case: str, path: str, tool: str) -> None:
    import vtk

    vtk.vtkSMPTools.SetBackend("STDThread")
    data, volume = _load(path, case)
    if tool == "vtk":
        img = vtk_image(data, SPACING[case])
        values = np.unique(data)[1:]
        small = vtk_image(data[:8, :8, :8].copy(), SPACING[case])
        run_vtk(small, np.unique(data[:8, :8, :8])[1:] if data[:8, :8, :8].any() else [1])
        fn = lambda: run_vtk(img, values)  # noqa: E731
    else:
        from mcube.model import Volume

        run_mcube(Volume(data[:8, :8, :8].copy(), volume.affine, kind="labels"))
        fn = lambda: run_mcube(volume)  # noqa: E731
    with PeakRSS() as p:
        fn()
    print(json.dumps({"mb": p.mb}))


VTK_SCRIPT = r'''
import sys, numpy as np, nibabel as nib, vtk
from vtk.util import numpy_support
vtk.vtkSMPTools.SetBackend("STDThread")
img = nib.load(sys.argv[1]); lab = np.asarray(img.dataobj)
im = vtk.vtkImageData(); im.SetDimensions(*lab.shape); im.SetSpacing(*img.header.get_zooms()[:3])
im.GetPointData().SetScalars(numpy_support.numpy_to_vtk(lab.ravel(order="F"), deep=True))
f = vtk.vtkSurfaceNets3D(); f.SetInputData(im)
for i, v in enumerate(np.unique(lab)[1:]): f.SetValue(i, float(v))
f.SetOutputMeshTypeToTriangles(); f.Update()
w = vtk.vtkXMLPolyDataWriter(); w.SetFileName(sys.argv[2]); w.SetInputData(f.GetOutput()); w.Write()
'''


def _child_run(cmd, env=None) -> tuple[float, float]:
    """Wall and CPU (user + system of the child) seconds of one fresh process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def whole_command(atlas: np.ndarray, repeat: int, tmp: str) -> dict:
    import nibabel as nib

    nii = os.path.join(tmp, "atlas.nii.gz")
    img = nib.Nifti1Image(atlas, np.diag([-1.0, -1.0, 1.0, 1.0]))
    img.set_data_dtype(np.uint16)
    nib.save(img, nii)
    script = os.path.join(tmp, "vtk_surfacenets.py")
    with open(script, "w") as f:
        f.write(VTK_SCRIPT)
    env = mcube_source.child_env()
    cmds = {
        "vtk script": [sys.executable, script, nii, os.path.join(tmp, "out.vtp")],
        "mcube extract (defaults: surface nets)": [sys.executable, "-m", "mcube", "extract", nii, "--labels", "all",
                                                   "-o", os.path.join(tmp, "out_a") + "/", "--overwrite"],
        "mcube extract --engine fast": [sys.executable, "-m", "mcube", "extract", nii, "--labels", "all",
                                        "-o", os.path.join(tmp, "out_b") + "/", "--engine", "fast", "--overwrite"],
    }
    for cmd in cmds.values():  # warm-up: OS caches, any on-disk compilation cache
        _child_run(cmd, env)
    rows = {k: [] for k in cmds}
    keys = list(cmds)
    for r in range(repeat):
        for k in keys[r % len(keys):] + keys[:r % len(keys)]:
            rows[k].append(_child_run(cmds[k], env))
    out = {}
    for k, v in rows.items():
        out[k] = {"wall": statistics.median(x[0] for x in v), "cpu": statistics.median(x[1] for x in v)}
    rep = json.load(open(os.path.join(tmp, "out_a", "atlas.json")))
    out["print_ready"] = all(lab.get("print_ready") for lab in rep["labels"])
    out["structures"] = len(rep["labels"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--only", nargs="*", choices=["big", "atlas"], default=["big", "atlas"])
    ap.add_argument("--skip-command", action="store_true", help="skip the fresh-process whole-command comparison")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--memory", help=argparse.SUPPRESS)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--map", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker == "time":
        return worker_time(args.case, args.map, args.repeat)
    if args.worker == "memory":
        return worker_memory(args.case, args.map, args.memory)

    print(f"CPUs {len(os.sched_getaffinity(0))}, load {os.getloadavg()[0]:.1f}; medians of {args.repeat} rounds")
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        maps = {}
        for case in args.only:
            t = time.perf_counter()
            maps[case] = make_label_map() if case == "big" else make_atlas()
            path = os.path.join(tmp, f"{case}.npy")
            np.save(path, maps[case])
            print(f"{case}: {maps[case].shape} {maps[case].dtype}, {len(np.unique(maps[case])) - 1} labels, "
                  f"built in {time.perf_counter() - t:.1f} s")
        print(f"\n{'in-process, extraction + smoothing':<40} {'mcube wall':>10} {'cpu':>6} {'VTK wall':>9} {'cpu':>6} "
              f"{'x wall':>7} {'x cpu':>6} {'mcube MB':>9} {'VTK MB':>7} {'x MB':>5}  faces mcube / VTK")
        for case in args.only:
            path = os.path.join(tmp, f"{case}.npy")
            cmd = [sys.executable, __file__, "--worker", "time", "--case", case, "--map", path,
                   "--repeat", str(args.repeat)]
            t = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()[-1])
            mem = {}
            for tool in ("mcube", "vtk"):
                cmd = [sys.executable, __file__, "--worker", "memory", "--memory", tool, "--case", case, "--map", path]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                mem[tool] = json.loads(out.splitlines()[-1])["mb"]
            m, v = t["mcube"], t["vtk"]
            results[case] = {"ratio_wall": t["ratio_wall"], "ratio_cpu": t["ratio_cpu"], "labels": t["labels"],
                             "mb_ratio": mem["mcube"] / max(mem["vtk"], 1e-9)}
            print(f"{case + ' (' + str(t['labels']) + ' labels)':<40} {m['wall']:10.3f} {m['cpu']:6.3f} {v['wall']:9.3f} "
                  f"{v['cpu']:6.3f} {t['ratio_wall']:7.2f} {t['ratio_cpu']:6.2f} {mem['mcube']:9.0f} {mem['vtk']:7.0f} "
                  f"{mem['mcube'] / max(mem['vtk'], 1e-9):5.2f}  {m['faces']} / {v['faces']}  (load {t['load']:.1f})")
        if not args.skip_command and "atlas" in maps:
            res = whole_command(maps["atlas"], args.repeat, tmp)
            ref = res["vtk script"]
            print(f"\n{'whole command, atlas, fresh processes':<44} {'wall':>7} {'cpu':>7} {'x VTK wall':>11} {'x cpu':>6}")
            for k in ("vtk script", "mcube extract (defaults: surface nets)", "mcube extract --engine fast"):
                r = res[k]
                print(f"{k:<44} {r['wall']:7.2f} {r['cpu']:7.2f} {r['wall'] / ref['wall']:11.2f} {r['cpu'] / ref['cpu']:6.2f}")
            print(f"({res['structures']} structures, all print-ready: {res['print_ready']})")
            results["command"] = {"ratio_wall": res["mcube extract (defaults: surface nets)"]["wall"] / ref["wall"],
                                  "print_ready": res["print_ready"], "structures": res["structures"]}
    return results


if __name__ == "__main__":
    main()
