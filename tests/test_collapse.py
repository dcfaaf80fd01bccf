"""The C collapse core of the decimation (mcube.stages.collapse, native/decimate.c) and the
one-pass helpers of the slab path (native/decimate_split.c), against plain NumPy.

The decimation's results are tested in tests/test_decimate.py and
tests/test_decimate_split.py; here the kernels' own contracts, including the
edge cases a caller can hand them: no faces, one face, degenerate faces,
huge coordinates.
"""
from __future__ import annotations

import numpy as np
import pytest

from meshes import closed_manifold, sdf_mesh
from phantoms import rotation, sphere_sdf
from mcube.model import Mesh
from mcube.mesh.topology import edge_stats
from mcube.stages import collapse, decimate as dec, decimate_split as split


@pytest.fixture(scope="module")
def sphere():
    return sdf_mesh(lambda x: sphere_sdf(x, (4, 5, 6), 12.0), (34, 34, 24), (0.8, 0.8, 1.1), (4, 5, 6))


def _planes(V, F):
    """Unit normals and offsets per face, plain NumPy (zero for a zero-area face)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    ln = np.sqrt((n * n).sum(axis=1))
    n = np.divide(n, ln[:, None], out=np.zeros_like(n), where=ln[:, None] > 0)
    d = -(n * V[F[:, 0]]).sum(axis=1)
    return np.column_stack([n, d])


def _quadric_rows(p):
    a, b, c, d = p.T
    return np.column_stack([a * a, a * b, a * c, a * d, b * b, b * c, b * d, c * c, c * d, d * d])


def test_plane_quadrics_match_numpy():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(40, 3)) * 10
    F = rng.integers(0, 40, size=(120, 3))
    F[0] = [3, 3, 5]  # repeated index
    V[7] = V[6] + 2 * (V[8] - V[6])  # collinear corners: zero area
    F[1] = [6, 7, 8]
    vmap = rng.integers(-1, 9, size=40)  # -1: no image
    Q = collapse.plane_quadrics(V, F, vmap, 9)
    rows = _quadric_rows(_planes(V, F))
    want = np.zeros((9, 10))
    for q in range(3):
        ok = vmap[F[:, q]] >= 0
        np.add.at(want, vmap[F[ok, q]], rows[ok])
    assert np.allclose(Q, want, rtol=1e-12, atol=1e-9) and np.isfinite(Q).all()
    assert np.array_equal(collapse.plane_quadrics(V, F[:0], vmap, 9), np.zeros((9, 10)))


def test_collapse_counts_are_the_edge_defects(sphere):
    """The ring pass of the collapse start counts what edge_stats counts (and flags the ends)."""
    V, F = sphere.vertices - sphere.vertices.mean(axis=0), sphere.faces
    n = len(V)
    cases = {
        "closed": F,
        "open": F[5:],
        "flipped": np.vstack([F[:1, ::-1], F[1:]]),
        "fin": np.vstack([F, [F[0, 0], F[0, 1], n]]),
    }
    for name, faces in cases.items():
        nv = int(faces.max()) + 1
        Vc = np.vstack([V, np.ones((nv - n, 3))])
        c = collapse.Collapse(Vc, faces, np.zeros(nv, bool), 7.0)
        es = edge_stats(faces, nv)
        assert list(c.counts) == [es.boundary_edges, es.nonmanifold_edges, es.misoriented_edges, 0], name
        assert c.alive == len(faces)


def test_tiny_and_degenerate_inputs_are_left_whole():
    # one triangle: every collapse would leave fewer than three vertices
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]], dtype=np.int64)
    run = collapse._run(V, F, np.zeros(3, bool), 0, 7.0)
    assert np.array_equal(run.F, F) and np.array_equal(run.V, V) and np.array_equal(run.rep, [0, 1, 2])
    # a tetrahedron is as small as a closed surface gets
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    run = collapse._run(V, F, np.zeros(4, bool), 0, 7.0)
    assert run.F.shape == (4, 3) and run.skipped > 0
    # no faces at all
    run = collapse._run(V, F[:0], np.zeros(4, bool), 0, 7.0)
    assert run.F.shape == (0, 3) and (run.rep == -1).all()
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert dec.decimate(empty, reduction=0.5).mesh.n_faces == 0


def test_degenerate_faces_and_huge_coordinates(sphere):
    """A zero-area face and a collinear sliver in the input, far from the origin: no NaN, no tear."""
    far = sphere.copy_with(vertices=sphere.vertices + 1e6)
    V, F = far.vertices.copy(), far.faces.copy()
    a, b, c = F[0]
    V[c] = 0.5 * (V[a] + V[b])  # face 0 collinear (its neighbours fold a little)
    res = dec.decimate(far.copy_with(vertices=V, faces=F), reduction=0.7)
    assert np.isfinite(res.mesh.vertices).all()
    es = edge_stats(res.mesh.faces, res.mesh.n_vertices)
    assert es.closed and es.edge_manifold and es.oriented
    assert res.mesh.n_faces < 0.35 * sphere.n_faces
    plain = dec.decimate(far, reduction=0.7)
    assert closed_manifold(plain.mesh) and plain.mesh.n_faces == pytest.approx(0.3 * sphere.n_faces, rel=0.01)


def test_collapse_reaches_the_target_and_maps_every_vertex(sphere):
    V, F = sphere.vertices - sphere.vertices.mean(axis=0), sphere.faces
    c = collapse.Collapse(V, F, np.zeros(len(V), bool), 7.0)
    assert np.array_equal(c.V, V) and c.V is not V  # copied
    for it in range(collapse.MAX_SWEEPS):
        if c.alive <= 1000 or not c.sweep(it, 1000):
            break
    run = c.finish()
    assert 998 <= run.F.shape[0] <= 1000 and c.arrays is None
    assert (run.rep >= 0).all() and np.array_equal(np.unique(run.rep), np.arange(run.V.shape[0]))
    assert np.array_equal(run.rep[run.oid], np.arange(run.V.shape[0]))  # oid: one input vertex of each
    assert np.array_equal(run.single, np.bincount(run.rep) == 1)
    # vertices that absorbed nothing did not move
    assert np.array_equal(run.V[run.single], V[run.oid[run.single]])


# ----------------------------------------------------------------------------
# the slab path's helpers
# ----------------------------------------------------------------------------


def _random_mesh(rng, n=60, m=200):
    return rng.normal(size=(n, 3)) * [30.0, 5.0, 8.0], rng.integers(0, n, size=(m, 3))


@pytest.mark.parametrize("m", [0, 1, 200])
def test_slab_helpers_match_numpy(m):
    rng = np.random.default_rng(m)
    V, F = _random_mesh(rng, m=m)
    n = len(V)
    c, axis, span = split._centroid_sums(V, F)
    assert axis == int(np.argmax(V.max(axis=0) - V.min(axis=0)))
    assert np.array_equal(c, V[F[:, 0], axis] + V[F[:, 1], axis] + V[F[:, 2], axis])
    assert span == (np.ptp(V[F, axis], axis=1).max() if m else 0.0)
    cuts = np.array([-10.0, 0.0, 25.0])
    lab = split._slab_labels(c, cuts)
    assert np.array_equal(lab, np.searchsorted(cuts, c, side="right"))
    vmask = split._vertex_slabs(F, lab, n)
    want = np.zeros(n, np.uint32)
    np.bitwise_or.at(want, F.ravel(), np.repeat(np.uint32(1) << lab.astype(np.uint32), 3))
    assert vmask.dtype == np.uint32 and np.array_equal(vmask, want)
    seam = split._popcount_gt1(vmask)
    locked = rng.random(n) < 0.2
    Q0 = rng.normal(size=(n, 10))
    for r in range(4):
        ids, Vr, Fr, lockr, Qr = split._slab_kernel(V, F, lab, vmask, r, locked, Q0)
        assert np.array_equal(ids, np.flatnonzero(vmask & (1 << r)))
        assert np.array_equal(Vr, V[ids]) and np.array_equal(Qr, Q0[ids])
        assert np.array_equal(lockr, locked[ids] | (vmask[ids] != (1 << r)))
        assert np.array_equal(ids[Fr], F[lab == r])
        assert split._slab_kernel(V, F, lab, vmask, r, locked, np.zeros((0, 10)))[4].shape == (0, 10)
    a, b, sl = split._seam_half_edges(F, seam, lab)
    E = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    keep = seam[E[:, 0]] & seam[E[:, 1]]
    assert np.array_equal(np.column_stack([a, b]), E[keep]) and np.array_equal(sl, np.repeat(lab, 3)[keep])
    core = rng.random(n) < 0.1
    band, rim = split._band_kernel(F, core, n, 2)
    near, want_band = core.copy(), np.zeros(m, bool)
    for _ in range(2):
        want_band |= near[F].any(axis=1)
        near[F[want_band].ravel()] = True
    want_rim = np.zeros(n, bool)
    want_rim[F[~want_band].ravel()] = True
    assert np.array_equal(band, want_band) and np.array_equal(rim, want_rim)
