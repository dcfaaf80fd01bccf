"""mcube against the tools users would pick instead, in one run (issues #6, #16, #18).

    python benchmarks/bench_all.py [--quick] [--rounds 3]

Sections (each tool in its own process where memory is reported, peers
skipped with a note when not installed):

1. start-up: ``mcube --help``;
2. extraction: mcube's engine vs scikit-image Lewiner and VTK
   ``vtkFlyingEdges3D`` (1 and 2 threads) on a 512x512x300 int16 CT-like
   volume and a 512^3 float32 field (the workers of bench_extract.py);
3. mesh stages on the ~1 M-face bone surface: Taubin vs trimesh's
   ``filter_taubin``, decimation to 50 % and 10 % vs fast-simplification
   (with the topology of both results), connected components;
4. whole command: ``mcube extract ../shared/data/ct-pancreas/series --iso 300``
   (defaults: smoothing, decimation, full print-readiness check, deviation)
   vs dicom2stl with its defaults and shrinking off (FIELD-NOTES), wall time
   and peak RSS; the same with ``--preset print`` (strict, error-bounded
   decimation) against the default; the README's quick start in a fresh
   process (nothing is compiled at run time: the first run is any run);
   peak RSS of ``mcube extract`` on the 512x512x300 volume against its size
   plus the interpreter's baseline (the same command on a tiny volume);
5. scaling: the whole command on the field at 128^3, 256^3, 512^3;
6. label maps (bench_labels.py): surface nets against vtkSurfaceNets3D
   in-process on a 512x512x300 100-label map and a ~110-label brain-atlas-like
   map, and the whole command against a fresh-process VTK script.

Timings on shared machines drift: tools are interleaved round by round and
the ratios are medians of per-round ratios. The summary at the end lists
each target of issue #6 with the measured value.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
import bench_extract as bx  # noqa: E402  (volumes and extraction workers)

PANCREAS = REPO.parent / "shared" / "data" / "ct-pancreas" / "series"
MCUBE = [sys.executable, "-m", "mcube"]
summary: list[tuple[str, str, str, bool | None]] = []


def target(name: str, measured: str, goal: str, ok: bool | None) -> None:
    summary.append((name, measured, goal, ok))


def run_child(cmd: list[str]) -> tuple[float, float, int, str]:
    """(wall seconds, peak RSS MB of the child alone, exit code, stderr tail).

    The peak comes from GNU time when it is there: a child forked from this
    (large) process would report this process's RSS at fork time as its own
    ru_maxrss, whatever it allocates after exec.
    """
    gnu_time = shutil.which("time") or ("/usr/bin/time" if os.path.exists("/usr/bin/time") else None)
    peak_file = None
    if gnu_time:
        fd, peak_file = tempfile.mkstemp(suffix=".rss")
        os.close(fd)
        cmd = [gnu_time, "-f", "%M", "-o", peak_file, *cmd]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    peak = ru.ru_maxrss / 1024.0
    if peak_file:
        with open(peak_file) as fh:
            lines = [ln for ln in fh.read().split() if ln.isdigit()]
        os.unlink(peak_file)
        if lines:
            peak = int(lines[-1]) / 1024.0
    return wall, peak, os.waitstatus_to_exitcode(status), err.strip()[-300:]


def mesh_state(path: Path) -> str:
    from mcube.mesh.check import check_mesh
    from mcube.io.mesh_read import read_mesh

    r = check_mesh(read_mesh(path))
    if r.print_ready:
        return "print-ready"
    return "; ".join(r.problems)[:70]


def save_nifti(data: np.ndarray, path: Path, spacing=(0.8, 0.8, 1.0)) -> None:
    import nibabel as nib

    nib.save(nib.Nifti1Image(data, np.diag([*spacing, 1.0])), str(path))


# --------------------------------------------------------------------------
# 1. start-up
# --------------------------------------------------------------------------


def section_startup(tmp: Path) -> None:
    walls = [run_child(MCUBE + ["--help"])[0] for _ in range(5)]
    t = statistics.median(walls)
    print(f"\n## 1. start-up\nmcube --help: {t:.3f} s (median of 5)")
    target("start-up `mcube --help`", f"{t:.2f} s", "< 0.5 s", t < 0.5)
    # The README's quick start, in fresh processes: the compiled kernels come with the
    # install, so the first run after it is like every other.
    sample = Path(__file__).resolve().parents[1] / "sample_data" / "ct_phantom.nii.gz"
    cmd = MCUBE + ["-q", "extract", str(sample), "--iso", "300", "--overwrite", "-o", str(tmp / "quick") + "/"]
    runs = [run_child(cmd)[0] for _ in range(3)]
    print(f"README quick start: {runs[0]:.2f} s first, {statistics.median(runs[1:]):.2f} s after")
    target("README quick start, first run", f"{runs[0]:.2f} s", "<= 20 s", runs[0] <= 20)


# --------------------------------------------------------------------------
# 2. extraction
# --------------------------------------------------------------------------


def section_extract(tmp: Path, rounds: int, quick: bool) -> None:
    print("\n## 2. extraction (marching cubes only)")
    cases = [("CT-like 512x512x300 int16", bx.ct_like, 299.5)]
    if not quick:
        cases.append(("field 512^3 float32", lambda: bx.smooth_field(512), 0.0))
    hdr = f"{'case':28s} {'tool':8s} {'time s':>8s} {'x vtk-2t':>9s} {'extra MB':>9s} {'faces':>10s}"
    print(hdr + "\n" + "-" * len(hdr))
    for name, build, iso in cases:
        vol = build()
        path = tmp / "vol.npy"
        np.save(path, vol)
        mb = vol.nbytes / 2**20
        del vol
        timing = bx._spawn(["--timing-worker", str(path), repr(iso), str(rounds)])
        for tool in bx.TOOLS:
            mem = bx._spawn(["--memory-worker", tool, str(path), repr(iso)])
            if "skipped" in mem:
                print(f"{name:28s} {tool:8s} skipped: {mem['skipped']}")
                continue
            t = timing.get(tool, {})
            ratio = t.get("ratio")
            print(f"{name:28s} {tool:8s} {t.get('time', float('nan')):8.3f} "
                  f"{ratio if ratio is not None else float('nan'):9.2f} {mem['extra_mb']:9.0f} {mem['faces']:10d}")
            if tool == "mcube" and ratio is not None:
                target(f"extraction, {name}", f"{ratio:.2f}x vtkFlyingEdges3D-2t", "<= 1.0x", ratio <= 1.0)
        print(f"{'':28s} (input {mb:.0f} MB, {rounds} interleaved rounds)")
        path.unlink()


# --------------------------------------------------------------------------
# 3. mesh stages
# --------------------------------------------------------------------------


def stages_worker(repeat: int) -> dict:
    import mcube_source

    mcube_source.use()
    import fast_simplification
    import trimesh
    from trimesh.smoothing import filter_taubin

    from mcube.mesh.check import check_mesh
    from mcube.model import Mesh, Volume
    from mcube.stages.decimate import decimate
    from mcube.stages.extract import extract_surface
    from mcube.stages.smooth import mu_from_pass_band, taubin
    from mcube.mesh.topology import face_components

    if PANCREAS.is_dir():
        from mcube.io.load import load_volume

        vol, what = load_volume(PANCREAS), "ct-pancreas bone surface, iso 200"
        m = extract_surface(vol, 200)
    else:
        vol = Volume(bx.ct_like((512, 512, 300)), np.diag([0.8, 0.8, 1.0, 1.0]))
        m, what = extract_surface(vol, 299.5), "CT-like bone surface"
    del vol

    def timed(fn):
        fn()
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            out = fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts), out

    def topo(V, F):
        r = check_mesh(Mesh(np.asarray(V, float), np.asarray(F, np.int64)), intersections=False)
        return {"open": r.boundary_edges, "nm_edges": r.nonmanifold_edges, "nm_verts": r.nonmanifold_vertices,
                "dup": r.duplicate_faces, "degenerate": r.degenerate_faces}

    out = {"surface": what, "faces": m.n_faces}
    mu = mu_from_pass_band(0.5, 0.1)
    out["taubin10_mcube"], s = timed(lambda: taubin(m, 10))
    out["taubin15_mcube"], _ = timed(lambda: taubin(m, 15))

    def tm(passes):
        return filter_taubin(trimesh.Trimesh(m.vertices.copy(), m.faces.copy(), process=False),
                             lamb=0.5, nu=-mu, iterations=passes)

    out["taubin10_trimesh"], _ = timed(lambda: tm(10))
    out["taubin30_trimesh"], _ = timed(lambda: tm(30))
    out["components"], (n, _) = timed(lambda: face_components(m.faces, m.n_vertices))
    out["n_components"] = int(n)
    c = s.vertices.mean(axis=0)
    for r in (0.5, 0.9):
        t_fs, (p, f) = timed(lambda: fast_simplification.simplify(s.vertices - c, s.faces, r))
        t_mc, res = timed(lambda: decimate(s, reduction=r))
        out[f"dec{r}"] = {"fs": t_fs, "mcube": t_mc, "fs_faces": len(f), "mcube_faces": res.mesh.n_faces,
                          "fs_topo": topo(p, f), "mcube_topo": topo(res.mesh.vertices, res.mesh.faces)}
    return out


def section_stages(repeat: int) -> None:
    print("\n## 3. mesh stages")
    r = json.loads(subprocess.run([sys.executable, __file__, "--stages-worker", str(repeat)],
                                  capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1])
    print(f"surface: {r['surface']}, {r['faces']:,} faces")
    t10, t30 = r["taubin10_trimesh"], r["taubin30_trimesh"]
    print(f"Taubin  mcube 10 it (20 passes) {r['taubin10_mcube']:.3f} s, 15 it (30 passes) {r['taubin15_mcube']:.3f} s;"
          f" trimesh filter_taubin 10 passes {t10:.3f} s, 30 passes {t30:.3f} s")
    ratio = r["taubin15_mcube"] / t10
    print(f"        ratio mcube default (30 passes) / trimesh 10 passes = {ratio:.2f};"
          f" per pass {r['taubin15_mcube'] / t30:.2f}")
    target("Taubin, mcube default (15 it) vs trimesh filter_taubin(10)", f"{ratio:.2f}x", "<= 1.0x", ratio <= 1.0)
    for red in ("0.5", "0.9"):
        d = r[f"dec{red}"]
        ratio = d["mcube"] / d["fs"]
        torn = any(d["mcube_topo"].values())
        print(f"Decimate to {1 - float(red):.0%}: mcube {d['mcube']:.3f} s ({d['mcube_faces']:,} faces) {d['mcube_topo']}")
        print(f"                fast-simplification {d['fs']:.3f} s ({d['fs_faces']:,} faces) {d['fs_topo']}")
        target(f"decimation to {1 - float(red):.0%} vs fast-simplification", f"{ratio:.2f}x, "
               + ("TORN" if torn else "closed manifold"), "<= 1.0x, never torn", ratio <= 1.0 and not torn)
    print(f"Connected components: {r['components']:.3f} s ({r['n_components']} shells)")
    target("connected components, ~1 M faces", f"{r['components']:.3f} s", "well under 1 s", r["components"] < 0.3)


# --------------------------------------------------------------------------
# 4. whole command
# --------------------------------------------------------------------------


def section_whole(tmp: Path, repeat: int) -> None:
    print("\n## 4. whole command")
    # (the one installed with this interpreter first: a venv's, even when not activated)
    d2s = shutil.which("dicom2stl", path=str(Path(sys.executable).parent)) or shutil.which("dicom2stl")
    hdr = f"{'input':26s} {'tool':22s} {'wall s':>7s} {'peak MB':>8s} {'faces':>9s}  result"
    print(hdr + "\n" + "-" * len(hdr))
    if PANCREAS.is_dir():
        tools = {"mcube extract": MCUBE + ["-q", "extract", str(PANCREAS), "--iso", "300", "--overwrite",
                                           "-o", str(tmp / "mcube.stl")],
                 "mcube --preset print": MCUBE + ["-q", "extract", str(PANCREAS), "--iso", "300", "--preset", "print",
                                                  "--overwrite", "-o", str(tmp / "print.stl")]}
        if d2s:
            tools["dicom2stl"] = [d2s, "-i", "300", "--disable", "shrink", "-o", str(tmp / "d2s.stl"), str(PANCREAS)]
        else:
            print("note: dicom2stl is not installed (pip install dicom2stl): skipped")
        run_child(tools["mcube extract"])  # warm the disk cache
        walls = {k: [] for k in tools}
        peaks = {k: 0.0 for k in tools}
        for i in range(repeat):
            for name in list(tools)[i % len(tools):] + list(tools)[: i % len(tools)]:
                w, rss, rc, err = run_child(tools[name])
                if rc != 0:
                    print(f"{name}: exit {rc}: {err}")
                walls[name].append(w)
                peaks[name] = max(peaks[name], rss)
        for name, cmd in tools.items():
            out = Path(cmd[cmd.index("-o") + 1])
            from mcube.io.mesh_read import read_mesh

            faces = read_mesh(out).n_faces if out.exists() else 0
            print(f"{'ct-pancreas (134 slices)':26s} {name:22s} {statistics.median(walls[name]):7.2f} "
                  f"{peaks[name]:8.0f} {faces:9,d}  {mesh_state(out) if out.exists() else 'no output'}")
        ratio_print = statistics.median(a / b for a, b in zip(walls["mcube --preset print"], walls["mcube extract"]))
        print(f"--preset print / default wall time: {ratio_print:.2f} (median of {repeat} interleaved pairs)")
        target("--preset print vs the default command", f"{ratio_print:.2f}x", "<= 3x", ratio_print <= 3.0)
        target("whole command on ct-pancreas", f"{statistics.median(walls['mcube extract']):.2f} s",
               "<= 2.7 s (2.3 + 0.4)", statistics.median(walls["mcube extract"]) <= 2.7)
        if "dicom2stl" in walls:
            ratios = [a / b for a, b in zip(walls["mcube extract"], walls["dicom2stl"])]
            ratio = statistics.median(ratios)
            print(f"mcube / dicom2stl wall time: {ratio:.2f} (median of {repeat} interleaved pairs)")
            target("whole command on ct-pancreas vs dicom2stl", f"{ratio:.2f}x", "<= 0.3x", ratio <= 0.3)
    else:
        print("note: ../shared/data/ct-pancreas is absent: the dicom2stl comparison is skipped")

    # Peak memory on the 512x512x300 int16 volume against the interpreter's baseline.
    big, tiny = tmp / "ct512x300.nii", tmp / "tiny.nii"
    vol = bx.ct_like()
    nbytes = vol.nbytes
    save_nifti(vol, big)
    del vol
    t = np.full((8, 8, 8), -1000, np.int16)
    t[2:6, 2:6, 2:6] = 700
    save_nifti(t, tiny)
    base = [run_child(MCUBE + ["-q", "extract", str(tiny), "--iso", "300", "--overwrite",
                               "-o", str(tmp / "tiny.stl")])[1] for _ in range(2)]
    baseline = min(base)
    w, peak, rc, err = run_child(MCUBE + ["-q", "extract", str(big), "--iso", "300", "--overwrite",
                                          "-o", str(tmp / "big.stl")])
    extra = (peak - baseline) / (nbytes / 2**20)
    state = mesh_state(tmp / "big.stl") if rc == 0 else f"exit {rc}: {err}"
    print(f"{'CT-like 512x512x300 int16':26s} {'mcube extract':22s} {w:7.2f} {peak:8.0f} {'':9s}  {state}")
    print(f"  volume {nbytes / 2**20:.0f} MB; baseline (same command, 8^3 volume) {baseline:.0f} MB;"
          f" peak - baseline = {extra:.2f}x the volume")
    target("peak RSS, mcube extract 512x512x300 int16", f"baseline + {extra:.2f}x volume", "<= baseline + 3x",
           extra <= 3.0)
    big.unlink()


# --------------------------------------------------------------------------
# 5. scaling
# --------------------------------------------------------------------------


def section_scaling(tmp: Path, quick: bool) -> None:
    print("\n## 5. scaling: whole command on the rippled-sphere field")
    sizes = (128, 256) if quick else (128, 256, 512)
    hdr = f"{'grid':8s} {'wall s':>7s} {'extract s':>9s} {'faces':>10s} {'ns/voxel':>9s} {'us/face':>8s}"
    print(hdr + "\n" + "-" * len(hdr))
    rows = []
    for n in sizes:
        path = tmp / f"field{n}.nii"
        save_nifti(bx.smooth_field(n), path, spacing=(512 / n,) * 3)
        out = tmp / f"field{n}"
        cmd = MCUBE + ["-q", "extract", str(path), "--iso", "0", "--overwrite", "-o", str(out) + "/"]
        run_child(cmd)
        w, _, rc, err = run_child(cmd)
        rep = json.loads(next(out.glob("*.json")).read_text()) if rc == 0 else {}
        ext = next((s["seconds"] for s in rep.get("stages", []) if s["name"] == "extract"), float("nan"))
        faces = rep.get("faces", 0)
        raw_faces = next((s["faces"] for s in rep.get("stages", []) if s["name"] == "extract"), 0)
        rows.append((n, w, ext, raw_faces))
        print(f"{n:>3d}^3    {w:7.2f} {ext:9.3f} {faces:10,d} {ext / n**3 * 1e9:9.2f} "
              f"{(w / raw_faces * 1e6) if raw_faces else float('nan'):8.2f}")
        path.unlink()
    if len(rows) >= 2:
        (n0, w0, e0, f0), (n1, w1, e1, f1) = rows[-2], rows[-1]
        ext_growth = (e1 / e0) / ((n1 / n0) ** 3)
        whole_growth = (w1 / w0) / (f1 / f0)
        print(f"{n0}^3 -> {n1}^3: extraction time x{e1 / e0:.1f} for x{(n1 / n0) ** 3:.0f} voxels "
              f"({ext_growth:.2f} of linear); whole command x{w1 / w0:.1f} for x{f1 / f0:.1f} faces")
        target("scaling, extraction time / voxels", f"{ext_growth:.2f} of linear", "<= ~1 (linear)", ext_growth <= 1.2)
        target("scaling, whole-command time / faces", f"{whole_growth:.2f} of linear", "<= ~1 (linear)",
               whole_growth <= 1.2)


# --------------------------------------------------------------------------
# 6. label maps
# --------------------------------------------------------------------------


def section_labels(rounds: int) -> None:
    print("\n## 6. label maps (benchmarks/bench_labels.py)")
    try:
        import vtk  # noqa: F401
    except ImportError:
        print("note: vtk is not installed (pip install vtk): skipped")
        return
    import bench_labels

    res = bench_labels.main(["--repeat", str(max(rounds, 7))])  # (short rounds: more of them)
    for case, what in (("big", "512x512x300, 100 labels"), ("atlas", f"brain-atlas-like, {res['atlas']['labels']} labels")):
        r = res[case]["ratio_wall"]
        target(f"surface nets vs vtkSurfaceNets3D, {what}", f"{r:.2f}x wall ({res[case]['ratio_cpu']:.2f}x CPU)",
               "<= 1.5x", r <= 1.5)
    c = res["command"]
    target("label map whole command vs a VTK script", f"{c['ratio_wall']:.2f}x ({c['structures']} files)",
           "<= 1.0x", c["ratio_wall"] <= 1.0 and c["print_ready"])


def _byte_compile_mcube() -> None:
    """Write mcube's .pyc files once, as ``pip install .`` does at install time.

    An editable install under PYTHONDONTWRITEBYTECODE=1 (this project's
    machines set it) would otherwise recompile every mcube module in every
    child process: ~0.1 s per command that no installed user pays.
    """
    import compileall

    import mcube

    compileall.compile_dir(str(Path(mcube.__file__).parent), quiet=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the 512^3 cases")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--stages-worker", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.stages_worker:
        print(json.dumps(stages_worker(args.stages_worker)))
        return
    import platform

    _byte_compile_mcube()
    print(f"# mcube issue #6 benchmark: python {platform.python_version()}, {os.cpu_count()} CPUs, "
          f"{platform.machine()}, load average {os.getloadavg()[0]:.1f}, {time.strftime('%Y-%m-%d %H:%M')}")
    with tempfile.TemporaryDirectory(prefix="mcube-bench-") as d:
        tmp = Path(d)
        section_startup(tmp)
        section_extract(tmp, args.rounds, args.quick)
        section_stages(args.rounds)
        section_whole(tmp, args.rounds)
        section_scaling(tmp, args.quick)
    section_labels(args.rounds)
    print("\n## summary (issue #6 targets)")
    w = max(len(s[0]) for s in summary)
    for name, measured, goal, ok in summary:
        mark = "n/a" if ok is None else ("met" if ok else "NOT MET")
        print(f"{name:{w}s}  {measured:34s} target {goal:22s} {mark}")


if __name__ == "__main__":
    main()
