"""Benchmark the mesh stages against the libraries they replace, in one run.

    PYTHONPATH=src python benchmarks/bench_stages.py [--iso 200] [--vtk] [--max-error 0.5]

Surface: ../shared/data/ct-pancreas/series at ``--iso`` (200 HU gives ~1.1 M
faces; 300 is the bone surface, ~0.85 M), or a synthetic noisy CT-like
volume when the shared data is absent. Times are medians of ``--repeat``
runs after a warm-up (these machines drift by +-50 %: read the ratios).

Prints, for the same mesh:
* Taubin: mcube ``taubin(n)`` vs trimesh ``filter_taubin(2n)`` (same filter:
  trimesh counts single passes), optionally VTK windowed sinc; volume and
  area change.
* Decimation to 50 % and 10 %: mcube ``decimate`` vs plain
  fast-simplification (optionally ``vtkQuadricDecimation``, and pymeshlab
  when installed): time, open / non-manifold edges, non-manifold vertices,
  duplicate faces, components, volume change.
* ``decimate(max_error_mm=...)``: time, reduction reached, error bound.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
import mcube_source  # noqa: E402

mcube_source.use()

from mcube.model import Mesh, Volume  # noqa: E402
from mcube.stages import decimate as dec  # noqa: E402
from mcube.stages import smooth  # noqa: E402
from mcube.stages.extract import extract_surface  # noqa: E402
from mcube.mesh.measure import signed_volume, surface_area  # noqa: E402
from mcube.mesh.topology import duplicate_faces, edge_stats, face_components, nonmanifold_vertices  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"


def timed(fn, repeat):
    fn()  # warm-up (imports, library loads)
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def defects(V, F) -> str:
    F = np.asarray(F, dtype=np.int64)
    es = edge_stats(F, len(V))
    nmv = nonmanifold_vertices(F, len(V))
    dup = int(duplicate_faces(F).sum())
    ncomp = face_components(F, len(V))[0]
    return (f"open {es.boundary_edges:5d}  nm-edges {es.nonmanifold_edges:5d}  nm-verts {nmv:4d}  "
            f"dup {dup:4d}  comps {ncomp}")


def load_surface(iso: float) -> tuple[Mesh, str]:
    series = SHARED / "ct-pancreas" / "series"
    if series.exists():
        from mcube.io.load import load_volume

        v = load_volume(series)
        return extract_surface(v, iso), f"ct-pancreas at iso {iso:g}"
    from meshes import ct_like_bone  # synthetic fallback, upsampled to ~1 M faces

    v = ct_like_bone()
    big = np.kron(v.data, np.ones((3, 3, 3), dtype=np.int16))
    a = v.affine.copy()
    a[:3, :3] /= 3
    return extract_surface(Volume(big, a), 300), "synthetic CT-like bone (shared data absent)"


def bench_taubin(m: Mesh, iters: int, repeat: int, use_vtk: bool):
    import trimesh
    from trimesh.smoothing import filter_taubin

    v0, a0 = signed_volume(m.vertices, m.faces), surface_area(m.vertices, m.faces)
    t_ours, s = timed(lambda: smooth.taubin(m, iters), repeat)
    mu = smooth.mu_from_pass_band(0.5, 0.1)

    def tm_run():
        tm = trimesh.Trimesh(m.vertices.copy(), m.faces.copy(), process=False)
        return filter_taubin(tm, lamb=0.5, nu=-mu, iterations=2 * iters)

    t_tm, tm = timed(tm_run, repeat)
    same = float(np.abs(np.asarray(tm.vertices) - s.vertices).max())
    print(f"\nTaubin, {iters} lambda|mu iterations = {2 * iters} passes ({m.n_faces:,} faces)")
    print(f"  mcube taubin          {t_ours:6.3f} s   dV {signed_volume(s.vertices, s.faces) / v0 - 1:+.3%}"
          f"  dA {surface_area(s.vertices, s.faces) / a0 - 1:+.3%}")
    print(f"  trimesh filter_taubin {t_tm:6.3f} s   (same result within {same:.1e} mm)   ratio {t_ours / t_tm:.2f}")
    if use_vtk:
        t_vtk = _vtk_sinc(m, iters, repeat)
        print(f"  vtk windowed sinc     {t_vtk:6.3f} s   ({iters} iterations, pass band 0.1)")
    return s


def _polydata(m):
    """The mesh as a vtkPolyData (copies; VTK keeps its own arrays)."""
    import vtk
    from vtk.util import numpy_support as ns

    pts = vtk.vtkPoints()
    pts.SetData(ns.numpy_to_vtk(m.vertices, deep=True))
    cells = vtk.vtkCellArray()
    conn = np.hstack([np.full((m.n_faces, 1), 3), m.faces]).astype(np.int64).ravel()
    cells.SetCells(m.n_faces, ns.numpy_to_vtkIdTypeArray(conn, deep=True))
    pd = vtk.vtkPolyData()
    pd.SetPoints(pts)
    pd.SetPolys(cells)
    return pd


def _vtk_sinc(m, iters, repeat):
    import vtk

    def run():
        pd = _polydata(m)
        f = vtk.vtkWindowedSincPolyDataFilter()
        f.SetInputData(pd)
        f.SetNumberOfIterations(iters)
        f.SetPassBand(0.1)
        f.NormalizeCoordinatesOn()
        f.Update()
        return f.GetOutput()

    return timed(run, repeat)[0]


def bench_decimate(m: Mesh, reduction: float, repeat: int, use_vtk: bool):
    import fast_simplification

    v0 = signed_volume(m.vertices, m.faces)
    c = m.vertices.mean(axis=0)
    t_fs, (p, f) = timed(lambda: fast_simplification.simplify(m.vertices - c, m.faces, reduction), repeat)
    t_ours, res = timed(lambda: dec.decimate(m, reduction=reduction), repeat)
    t_chk, _ = timed(lambda: (edge_stats(res.mesh.faces, res.mesh.n_vertices),
                              nonmanifold_vertices(res.mesh.faces, res.mesh.n_vertices)), 1)
    o = res.mesh
    print(f"\nDecimation to {1 - reduction:.0%} of {m.n_faces:,} faces")
    print(f"  fast-simplification   {t_fs:6.3f} s  {len(f):8,d} faces  dV {signed_volume(p, f) / v0 - 1:+.3%}  "
          + defects(p, f))
    print(f"  mcube decimate        {t_ours:6.3f} s  {o.n_faces:8,d} faces  dV {signed_volume(o.vertices, o.faces) / v0 - 1:+.3%}  "
          + defects(o.vertices, o.faces))
    print(f"    ratio {t_ours / t_fs:.2f} (its own topology check is ~{t_chk:.2f} s of it); rounds {res.rounds}, "
          f"refused collapses {res.skipped_collapses:,}; warnings {res.warnings or 'none'}")
    if use_vtk:
        t_vtk, (vp, vf) = timed(lambda: _vtk_quadric(m, reduction), 1)
        print(f"  vtkQuadricDecimation  {t_vtk:6.3f} s  {len(vf):8,d} faces  dV {signed_volume(vp, vf) / v0 - 1:+.3%}  "
              + defects(vp, vf))
    try:
        import pymeshlab  # noqa: F401  (GPL: only if the user installed it)
    except ImportError:
        pass
    else:
        t_ml, (mp, mf) = timed(lambda: _meshlab(m, reduction), 1)
        print(f"  pymeshlab quadric     {t_ml:6.3f} s  {len(mf):8,d} faces  " + defects(mp, mf))
    return res


def _vtk_quadric(m, reduction):
    import vtk
    from vtk.util import numpy_support as ns

    pd = _polydata(m)
    q = vtk.vtkQuadricDecimation()
    q.SetInputData(pd)
    q.SetTargetReduction(reduction)
    q.Update()
    out = q.GetOutput()
    V = ns.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    F = ns.vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    return V, F


def _meshlab(m, reduction):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(m.vertices, m.faces))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int((1 - reduction) * m.n_faces))
    cm = ms.current_mesh()
    return cm.vertex_matrix(), cm.face_matrix()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iso", type=float, default=200.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--smooth", type=int, default=smooth.DEFAULT_ITERATIONS)
    ap.add_argument("--max-error", type=float, default=0.5)
    ap.add_argument("--vtk", action="store_true", help="also time VTK's windowed sinc and quadric decimation")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    m, what = load_surface(args.iso)
    print(f"surface: {what}: {m.n_faces:,} faces, {m.n_vertices:,} vertices "
          f"(built in {time.perf_counter() - t0:.1f} s); input: {defects(m.vertices, m.faces)}")
    s = bench_taubin(m, args.smooth, args.repeat, args.vtk)
    for red in (0.5, 0.9):
        bench_decimate(s, red, args.repeat, args.vtk)
    t, res = timed(lambda: dec.decimate(s, max_error_mm=args.max_error), 1)
    print(f"\nmax_error_mm={args.max_error}: {t:.2f} s, reduction {res.reduction:.1%} "
          f"({res.mesh.n_faces:,} faces), error bound {res.max_error_mm:.3f} mm; "
          + defects(res.mesh.vertices, res.mesh.faces))


if __name__ == "__main__":
    main()
