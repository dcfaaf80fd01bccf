"""Decimation in slabs on several threads (mcube.stages.decimate_split).

The slab path must give what the serial kernel gives - closed, manifold,
the target met, the same error level - everywhere including along the
seams, whatever the number of threads. Meshes are analytic phantoms on
oblique grids; ``MIN_FACES`` is lowered so they take the slab path (the
real 848 k-face CT bone takes it by default: tests/test_decimate.py and
tests/test_real_data.py).
"""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from meshes import closed_manifold, sdf_mesh, vol
from phantoms import rotation, torus_sdf
from mcube.stages import collapse
from mcube.stages import decimate as dec
from mcube.stages import decimate_split as split
from mcube.stages.collapse import plane_quadrics
from mcube.mesh.deviation import deviation_details


@pytest.fixture(scope="module")
def bumpy_torus():
    """A torus with a bumpy tube (so collapse errors vary), oblique anisotropic grid; ~50 k faces."""
    def fn(x):
        ang = np.arctan2(x[..., 1], x[..., 0])
        return torus_sdf(x, (0, 0, 0), 20.0, 6.0) - 1.2 * np.sin(5 * ang) * np.cos(3 * x[..., 2] / 6.0)
    return sdf_mesh(fn, (110, 110, 44), (0.5, 0.5, 0.7), (0, 0, 0), rot=rotation(25, 10, 5))


@pytest.fixture
def slabs(monkeypatch):
    monkeypatch.setattr(split, "MIN_FACES", 1000)
    return monkeypatch


def _serial(mesh, **kw):
    import mcube.stages.decimate_split as s

    old = s.MIN_FACES
    s.MIN_FACES = 10**12
    try:
        return dec.decimate(mesh, **kw)
    finally:
        s.MIN_FACES = old


def _digest(res):
    return hashlib.md5(res.mesh.vertices.tobytes() + res.mesh.faces.tobytes() + res.vertex_map.tobytes()).hexdigest()


@pytest.mark.parametrize("reduction", [0.5, 0.9])
def test_slabs_match_the_serial_decimation(bumpy_torus, slabs, reduction):
    m = bumpy_torus
    assert m.n_faces > 40_000
    ser = _serial(m, reduction=reduction)
    par = dec.decimate(m, reduction=reduction)
    assert closed_manifold(par.mesh) and par.warnings == []
    target = round((1 - reduction) * m.n_faces)
    assert par.mesh.n_faces == ser.mesh.n_faces and target - 2 <= par.mesh.n_faces <= target
    # the same error level: measured two-sided against the input
    ds, dp = deviation_details(ser.mesh, m), deviation_details(par.mesh, m)
    assert dp.mean_mm == pytest.approx(ds.mean_mm, rel=0.03)
    assert dp.max_mm <= 1.25 * ds.max_mm
    assert abs(vol(par.mesh) / vol(ser.mesh) - 1) < 0.002
    # the vertex map explains every output vertex (the guard splices with it)
    vm = par.vertex_map
    assert (vm >= 0).all() and np.unique(vm).size == par.mesh.n_vertices
    # and it is not the serial mesh: the slab path really ran
    assert _digest(par) != _digest(ser)


def test_seams_are_decimated_like_the_rest(bumpy_torus, slabs):
    """The band pass takes the seam down too: no strip of input-density faces along the cut."""
    m = bumpy_torus
    res = dec.decimate(m, reduction=0.9)
    V0 = m.vertices - m.vertices.mean(axis=0)
    lab = split._face_slabs(V0, m.faces, split.REGIONS)
    seam = split._popcount_gt1(split._vertex_slabs(m.faces, lab, m.n_vertices))
    assert seam.sum() > 100
    # input vertices on the seam keep a vertex of their own no more often than the others do
    size = np.bincount(res.vertex_map, minlength=res.mesh.n_vertices)
    alone = size[res.vertex_map] == 1
    assert alone[seam].mean() < 2 * alone[~seam].mean() + 0.02
    # and output vertices near the cut are as dense as elsewhere (per unit area, +-35 %)
    axis = int(np.argmax(np.ptp(V0, axis=0)))
    cut = np.median(V0[m.faces].mean(axis=1)[:, axis])
    x = res.mesh.vertices[:, axis] - m.vertices.mean(axis=0)[axis]
    xin = V0[:, axis]
    near, near_in = np.abs(x - cut) < 1.5, np.abs(xin - cut) < 1.5
    ratio_near = near.sum() / near_in.sum()
    ratio_all = res.mesh.n_vertices / m.n_vertices
    assert 0.65 < ratio_near / ratio_all < 1.35


def test_slab_result_does_not_depend_on_threads(bumpy_torus, slabs):
    m = bumpy_torus
    first = _digest(dec.decimate(m, reduction=0.8))
    assert _digest(dec.decimate(m, reduction=0.8)) == first
    slabs.setattr(split, "_workers", lambda: 1)
    assert _digest(dec.decimate(m, reduction=0.8)) == first


def test_slabs_keep_frozen_vertices_and_carry_quadrics(bumpy_torus, slabs):
    m = bumpy_torus
    rng = np.random.default_rng(3)
    frozen = np.zeros(m.n_vertices, dtype=bool)
    frozen[rng.choice(m.n_vertices, 500, replace=False)] = True
    # and every vertex near the cut, where slabs and band meet
    V0 = m.vertices - m.vertices.mean(axis=0)
    lab = split._face_slabs(V0, m.faces, split.REGIONS)
    seam = split._popcount_gt1(split._vertex_slabs(m.faces, lab, m.n_vertices))
    frozen[np.flatnonzero(seam)[::3]] = True
    res = dec.decimate(m, reduction=0.8, frozen=frozen)
    out, vm = res.mesh, res.vertex_map
    assert closed_manifold(out)
    assert np.array_equal(out.vertices[vm[frozen]], m.vertices[frozen])  # not moved, bit for bit
    assert (np.bincount(vm, minlength=out.n_vertices)[vm[frozen]] == 1).all()  # nor merged
    # A second pass from the first one's quadrics, through the slab path too.
    q = dec.cluster_quadrics(m, vm, out)
    again = dec.decimate(out, reduction=0.5, quadrics=q)
    serial = _serial(out, reduction=0.5, quadrics=q)
    fresh = _serial(out, reduction=0.5)
    assert closed_manifold(again.mesh)
    d_again, d_serial, d_fresh = (deviation_details(r.mesh, m).mean_mm for r in (again, serial, fresh))
    assert d_again == pytest.approx(d_serial, rel=0.03)
    assert abs(d_serial - d_fresh) > 0.02 * d_serial  # (so the comparison above can tell them apart)


def _cube_sphere(n=24):
    """A closed, oriented quad-sphere (cube subdivided n x n per side, projected), triangulated."""
    idx = {}
    V, F = [], []

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in idx:
            idx[key] = len(V)
            V.append(p)
        return idx[key]

    g = np.linspace(-1, 1, n + 1)
    for axis in range(3):
        for sign in (-1, 1):
            for i in range(n):
                for j in range(n):
                    c = []
                    for a, b in ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)):
                        p = np.zeros(3)
                        p[axis] = sign
                        p[(axis + 1) % 3], p[(axis + 2) % 3] = g[a], g[b]
                        c.append(vid(p))
                    q = [c[0], c[1], c[2], c[3]] if sign > 0 else [c[0], c[3], c[2], c[1]]
                    F += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
    V = np.array(V)
    return V / np.linalg.norm(V, axis=1, keepdims=True) * 10.0, np.array(F, dtype=np.int64)


def test_input_defects_from_slab_counts_are_exact():
    """Closed input: counted from the slabs alone; any defect, on the seam or off it, is found."""
    V, F = _cube_sphere()
    from mcube.stages.collapse import _defects

    calls = []

    def counted(F_, n_):
        calls.append(1)
        return _defects(F_, n_)

    def run(F_):
        calls.clear()
        lab = split._face_slabs(V, F_, 2)
        vmask = split._vertex_slabs(F_, lab, V.shape[0])
        seam = split._popcount_gt1(vmask)
        counts = []
        for r in range(2):
            ids, Vr, Fr, lockr, _ = split._slab_kernel(V, F_, lab, vmask, r, np.zeros(V.shape[0], bool),
                                                      np.zeros((0, 10)))
            counts.append(collapse.Collapse(Vr, Fr, lockr, 7.0).counts)
        return split._input_defects(F_, V.shape[0], lab, seam, counts, counted), seam, lab

    d, seam, lab = run(F)
    assert d == collapse._Defects(0, 0, 0, 0) and calls == []  # no whole-mesh count needed
    assert seam.sum() > 20
    on_seam = np.flatnonzero(seam[F].sum(axis=1) >= 2)[0]
    off_seam = np.flatnonzero(~seam[F].any(axis=1))[0]
    for f in (on_seam, off_seam):
        flipped = F.copy()
        flipped[f] = flipped[f, ::-1]
        d, _, _ = run(flipped)
        assert d.misoriented > 0 and calls == [1]
        holed = np.delete(F, f, axis=0)
        d, _, _ = run(holed)
        assert d.boundary == 3 and calls == [1]


def test_small_meshes_stay_on_the_serial_kernel(bumpy_torus):
    """Below MIN_FACES nothing changes: fast-simplification's collapses (tests/test_decimate.py)."""
    m = bumpy_torus
    assert m.n_faces < split.MIN_FACES
    assert _digest(dec.decimate(m, reduction=0.5)) == _digest(_serial(m, reduction=0.5))


def test_an_empty_slab_falls_back_to_the_serial_kernel(bumpy_torus, slabs):
    m = bumpy_torus
    real = split._face_slabs_and_centroids
    slabs.setattr(split, "_face_slabs_and_centroids",
                  lambda V, F, k: (np.zeros(F.shape[0], dtype=np.int64), real(V, F, k)[1]))
    assert _digest(dec.decimate(m, reduction=0.5)) == _digest(_serial(m, reduction=0.5))


def test_shares_remove_exactly_the_excess():
    assert split._shares([100, 300], 40) == [90, 270]
    stops = split._shares([7, 7, 7], 10)
    assert sum(7 - s for s in stops) == 10 and max(stops) - min(stops) <= 1


def test_band_quadrics_come_from_every_face_that_can_touch_the_band(bumpy_torus):
    """_near_band's face subset holds every face with a corner in the band, in order:
    the cluster quadrics over it are those over all faces, bit for bit."""
    V = np.ascontiguousarray(bumpy_torus.vertices - bumpy_torus.vertices.mean(axis=0))
    F = np.ascontiguousarray(bumpy_torus.faces, dtype=np.int64)
    lab, centroids = split._face_slabs_and_centroids(V, F, 2)
    c, axis, span = centroids
    rng = np.random.default_rng(5)
    cut = np.median(V[:, axis])
    near = np.abs(V[:, axis] - cut) < 2.0 * span  # a band-like slab of vertices ...
    members = np.flatnonzero(near & (rng.random(V.shape[0]) < 0.7))  # ... mapped into a few clusters
    vmap = np.full(V.shape[0], -1, dtype=np.int64)
    vmap[members] = rng.integers(0, 50, size=members.size)
    sub = split._near_band(V, vmap, centroids)
    touching = np.flatnonzero((vmap[F] >= 0).any(axis=1))
    assert np.all(np.isin(touching, sub)) and np.all(np.diff(sub) > 0) and sub.size < 0.8 * F.shape[0]
    assert np.array_equal(plane_quadrics(V, F[sub], vmap, 50), plane_quadrics(V, F, vmap, 50))
