"""The decimation's certified distance bound (mcube.mesh.bounds): its kernels against
brute force, the sampling's cover, and the two-sided figure on known answers."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mcube.mesh import bounds
from mcube.mesh.deviation import point_mesh_distance
from test_deviation import CENTER, icosphere


def _bumpy(subdiv=3, scale=0.3, seed=1):
    rng = np.random.default_rng(seed)
    m = icosphere(subdiv, 10.0)
    return np.ascontiguousarray(m.vertices + rng.normal(scale=scale, size=m.vertices.shape)), \
        np.ascontiguousarray(m.faces, dtype=np.int64)


def test_surface_samples_cover_the_surface_and_lie_on_their_faces():
    v, f = _bumpy()
    spacing = 0.7
    pts, owner, cover = bounds.surface_samples(v, f, spacing)
    assert cover <= spacing / np.sqrt(3) + 1e-12
    # every sample is on the face it names
    for p, t in zip(pts[::37], owner[::37]):
        assert point_mesh_distance(p[None], v, f[t:t + 1])[0] < 1e-12
    # random surface points are within the cover of a sample
    rng = np.random.default_rng(2)
    t = rng.integers(0, len(f), 5000)
    r = rng.uniform(size=(5000, 2))
    r[r.sum(axis=1) > 1] = 1 - r[r.sum(axis=1) > 1]
    x = v[f[t, 0]] + r[:, :1] * (v[f[t, 1]] - v[f[t, 0]]) + r[:, 1:] * (v[f[t, 2]] - v[f[t, 0]])
    assert cKDTree(pts).query(x)[0].max() <= cover
    # vertices and centroids come first, then the lattice
    assert len(pts) == len(v) + len(f) + len(bounds.lattice_points(v, f, np.clip(
        np.ceil(bounds.face_stats(v, f)[0] / spacing), 1, bounds.MAX_DIVISIONS).astype(np.int64))[0])
    np.testing.assert_array_equal(pts[:len(v)], v)
    none, none_owner, none_cover = bounds.surface_samples(v, np.zeros((0, 3), np.int64), spacing)
    assert none.shape == (0, 3) and none_owner.shape == (0,) and none_cover == 0.0


def test_ring_bound_is_an_attained_distance():
    v, f = _bumpy()
    rptr, ridx = bounds.vertex_face_csr(f, len(v))
    for k in range(len(v)):  # the CSR lists every face at every corner, in face order
        np.testing.assert_array_equal(ridx[rptr[k]:rptr[k + 1]], np.flatnonzero((f == k).any(axis=1)))
    rng = np.random.default_rng(3)
    p = CENTER + rng.normal(scale=9.0, size=(2000, 3))
    exact = point_mesh_distance(p, v, f)
    _, near = cKDTree(v).query(p, k=6)
    got = bounds.ring_bound(p, near, rptr, ridx, v, f)
    assert np.all(got >= exact - 1e-12)
    assert np.mean(got <= exact + 1e-12) > 0.9  # usually the nearest face is in the rings
    every = np.tile(np.arange(len(v)), (len(p), 1))  # all vertices: all faces, the exact distance
    np.testing.assert_allclose(bounds.ring_bound(p, every, rptr, ridx, v, f), exact, rtol=1e-12, atol=1e-12)


def test_face_bound_certifies_every_point_of_each_face():
    va, fa = _bumpy(3, 0.25, seed=4)
    vb, fb = _bumpy(2, 0.25, seed=5)
    rptr, ridx = bounds.vertex_face_csr(fb, len(vb))
    pts, owner, _ = bounds.surface_samples(vb, fb, 0.5)
    _, ik = cKDTree(pts).query(va, k=4)
    cand = owner[ik]
    rep = np.full(len(va), -1, np.int64)
    bound = bounds.face_bound(va, fa, cand, rep, vb, fb, rptr, ridx)
    # dense samples of each face of A: none farther from B than its face's bound
    dense, down, _ = bounds.surface_samples(va, fa, 0.1)
    d = point_mesh_distance(dense, vb, fb)
    worst = np.zeros(len(fa))
    np.maximum.at(worst, down, d)
    corners = point_mesh_distance(va, vb, fb)
    np.maximum.at(worst, np.arange(len(fa)).repeat(3), corners[fa.ravel()])
    assert np.all(worst <= bound + 1e-12)
    assert np.median(bound / np.maximum(worst, 1e-9)) < 1.5  # and it is not loose
    # with a cap, faces are only refined until they are below it
    capped = bounds.face_bound(va, fa, cand, rep, vb, fb, rptr, ridx, cap=0.8)
    assert np.all(capped >= worst - 1e-12)
    # the same bound on one thread and on many
    from mcube import native

    try:
        native.set_threads(1)
        one = bounds.face_bound(va, fa, cand, rep, vb, fb, rptr, ridx)
    finally:
        native.set_threads(None)
    np.testing.assert_array_equal(one, bound)


def test_face_errors_known_answers():
    m = icosphere(3, 10.0)
    v, f = np.ascontiguousarray(m.vertices), np.ascontiguousarray(m.faces, dtype=np.int64)
    spacing = float(np.median(np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1)))
    fe = bounds.FaceErrors(v, f, spacing)
    every = np.ones(len(f), dtype=bool)
    ea, eb = fe.errors(v, f, every, every)
    assert ea.max() < 1e-12 and eb.max() < 1e-12
    grown = CENTER + 1.01 * (v - CENTER)  # every vertex 0.1 mm out
    ea, eb = fe.errors(grown, f, every, every)
    assert 0.099 <= ea.max() <= 0.1 + 1e-3 and ea.min() > 0.09  # (A's corners are 0.1 mm inside B's flat faces)
    assert eb.max() == pytest.approx(0.1, abs=2e-3) and eb.min() > 0.09  # every face of B is 0.1 mm out
    none = np.zeros(len(f), dtype=bool)
    ea, eb = fe.errors(grown, f, none, none)
    assert not ea.any() and not eb.any()
