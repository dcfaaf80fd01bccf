"""Taubin lambda|mu smoothing: known behaviour on phantoms, and the C kernels against the scipy operator.

Moved here from tests/test_stages.py (issue #6), with tests for the
neighbour lists, the kernels' exactness and their independence of the
number of threads.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import shared_path
from meshes import area, closed_manifold, vol
from mcube.errors import UsageError
from mcube.model import Mesh
from mcube.stages import clean, smooth
from mcube.stages.extract import extract_surface


# ----------------------------------------------------------------------------
# helpers (copies of the tests/test_stages.py ones these tests used)
# ----------------------------------------------------------------------------


def scipy_taubin(mesh: Mesh, iterations: int, lamb: float, mu: float, fix_boundary: bool = True) -> np.ndarray:
    """The pre-issue-6 implementation: scipy.sparse umbrella operator, one product per pass."""
    n = mesh.n_vertices
    counts = smooth._edge_counts(mesh.faces, n)
    W = smooth.umbrella_operator(mesh.faces, n, counts)
    c = mesh.vertices.mean(axis=0)
    v = mesh.vertices - c
    fixed = smooth.boundary_vertex_mask(mesh.faces, n, counts) if fix_boundary else np.zeros(n, bool)
    keep = v[fixed].copy()
    for _ in range(iterations):
        for step in (lamb, mu):
            v += step * (W @ v - v)
            v[fixed] = keep
    v += c
    v[fixed] = mesh.vertices[fixed]
    return v


# ----------------------------------------------------------------------------
# behaviour (moved from tests/test_stages.py)
# ----------------------------------------------------------------------------


def test_mu_from_pass_band():
    mu = smooth.mu_from_pass_band(0.5, 0.1)
    assert 1 / 0.5 + 1 / mu == pytest.approx(0.1)
    assert mu == pytest.approx(-0.526316, abs=1e-6)
    with pytest.raises(UsageError):
        smooth.mu_from_pass_band(0.5, 2.5)


def test_taubin_default_keeps_volume_and_fixes_terracing(terraced_sphere):
    m, R, c = terraced_sphere
    V0, A0 = 4 / 3 * math.pi * R**3, 4 * math.pi * R**2
    raw_area_err = area(m) / A0 - 1
    assert raw_area_err > 0.08  # terracing, as the field notes measured
    s = smooth.taubin(m)
    assert abs(vol(s) / V0 - 1) < 0.01
    assert abs(vol(s) / vol(m) - 1) < 0.01
    area_err = abs(area(s) / A0 - 1)
    assert area_err < 0.03 and area_err < raw_area_err / 3  # measured (15 iterations): 12.4 % -> 1.7 %
    # radii closer to R: the staircase is flattened, not just shrunk
    rad = lambda mm: np.linalg.norm(mm.vertices - c, axis=1)
    assert np.std(rad(s)) < 0.6 * np.std(rad(m))  # measured 0.106 vs 0.202 mm
    assert closed_manifold(s) and np.array_equal(s.faces, m.faces)


def test_taubin_iteration_is_one_lambda_and_one_mu_pass(terraced_sphere):
    """Our n iterations equal trimesh's filter_taubin with 2n passes (same umbrella operator)."""
    import trimesh
    from trimesh.smoothing import filter_taubin

    m = terraced_sphere[0]
    mu = smooth.mu_from_pass_band(0.5, 0.1)
    ours = smooth.taubin(m, 3, lamb=0.5, mu=mu)
    tm = trimesh.Trimesh(m.vertices.copy(), m.faces.copy(), process=False)
    filter_taubin(tm, lamb=0.5, nu=-mu, iterations=6)
    assert np.abs(ours.vertices - tm.vertices).max() < 1e-9


def test_taubin_on_ct_like_bone_keeps_volume(bone_mesh):
    s = smooth.taubin(bone_mesh)
    assert abs(vol(s) / vol(bone_mesh) - 1) < 0.01
    assert area(s) < area(bone_mesh)  # noise and terraces removed
    assert np.isfinite(s.vertices).all()


def test_taubin_holds_open_boundary_fixed(terraced_sphere):
    m = terraced_sphere[0]
    cz = np.median(m.vertices[:, 2])
    keep = m.vertices[m.faces].mean(axis=1)[:, 2] < cz  # a bowl: the lower half
    bowl = clean._subset(m, keep)
    rim = smooth.boundary_vertex_mask(bowl.faces, bowl.n_vertices)
    assert rim.sum() > 20
    s = smooth.taubin(bowl, 10)
    assert np.array_equal(s.vertices[rim], bowl.vertices[rim])
    assert not np.allclose(s.vertices[~rim], bowl.vertices[~rim])


def test_taubin_rejects_bad_parameters(terraced_sphere):
    m = terraced_sphere[0]
    with pytest.raises(UsageError):
        smooth.taubin(m, -1)
    with pytest.raises(UsageError):
        smooth.taubin(m, 5, mu=-0.3)  # |mu| must exceed lambda
    with pytest.raises(UsageError):
        smooth.taubin(m, 5, lamb=1.5)
    assert smooth.taubin(m, 0) is m


# ----------------------------------------------------------------------------
# the C kernels (issue #6)
# ----------------------------------------------------------------------------


def test_neighbour_lists_match_the_sparse_edge_counts(bone_mesh):
    # Add what real meshes carry: a degenerate face (repeated index: a
    # self-neighbour), a duplicated face and an open fan.
    n = bone_mesh.n_vertices
    faces = np.vstack([bone_mesh.faces, [[0, 0, 1]], bone_mesh.faces[:1], [[n, n + 1, n + 2], [n, n + 2, n + 3]]])
    nv = n + 5  # the last vertex is isolated
    indptr, indices, boundary = smooth.neighbour_lists(faces, nv)
    A = smooth._edge_counts(faces, nv)
    A.sort_indices()
    assert np.array_equal(indptr, A.indptr) and np.array_equal(indices, A.indices)
    assert np.array_equal(boundary, smooth.boundary_vertex_mask(faces, nv, A))
    assert boundary[n:n + 4].all() and not boundary[n + 4] and indptr[-1] - indptr[-2] == 0
    with pytest.raises(ValueError):
        smooth.neighbour_lists(faces, n)  # indices beyond the vertex count


@pytest.mark.parametrize("fix_boundary", [True, False])
def test_kernel_equals_scipy_operator(terraced_sphere, fix_boundary):
    m = terraced_sphere[0]
    cz = np.median(m.vertices[:, 2])
    bowl = clean._subset(m, m.vertices[m.faces].mean(axis=1)[:, 2] < cz)  # open rim
    mu = smooth.mu_from_pass_band(0.5, 0.1)
    for mesh in (m, bowl):
        want = scipy_taubin(mesh, 15, 0.5, mu, fix_boundary)
        got = smooth.taubin(mesh, 15, lamb=0.5, mu=mu, fix_boundary=fix_boundary).vertices
        scale = np.abs(mesh.vertices).max()
        assert np.abs(got - want).max() <= 1e-12 * scale
        assert np.abs(got - mesh.vertices).max() > 0.05  # it did smooth


def test_isolated_vertices_stay_put(terraced_sphere):
    # An unreferenced vertex carries no geometry; the sparse version shrank it
    # towards the centroid by (1 - lambda)(1 - mu) per iteration.
    m = terraced_sphere[0]
    lone = np.array([[100.0, 50.0, -30.0]])
    mesh = Mesh(np.vstack([m.vertices, lone]), m.faces)
    s = smooth.taubin(mesh, 10)
    assert np.array_equal(s.vertices[-1], lone[0])
    assert np.abs(s.vertices[:-1] - smooth.taubin(m, 10).vertices).max() < 1e-12 * 100


@pytest.mark.shared
def test_real_ct_kernel_equals_scipy_operator():
    """ct-pancreas bone at iso 300 (848 k faces): the default 15 iterations, C kernels vs scipy."""
    from mcube.io.load import load_volume

    m = extract_surface(load_volume(shared_path("ct-pancreas", "series")), 300, inside="above", engine="fast")
    assert m.n_faces > 500_000
    want = scipy_taubin(m, 15, 0.5, smooth.mu_from_pass_band(0.5, 0.1))
    got = smooth.taubin(m, 15, pass_band=0.1).vertices
    assert np.abs(got - want).max() <= 1e-12 * np.abs(m.vertices).max()
    assert abs(vol(Mesh(got, m.faces)) / vol(m) - 1) < 0.01


def test_default_iterations_are_the_pipelines():
    from mcube.options import DEFAULT_SMOOTH

    assert smooth.DEFAULT_ITERATIONS == DEFAULT_SMOOTH
    assert smooth.taubin.__defaults__[0] == DEFAULT_SMOOTH


def test_neighbour_lists_edge_cases():
    indptr, indices, boundary = smooth.neighbour_lists(np.zeros((0, 3), np.int64), 3)  # no faces
    assert np.array_equal(indptr, [0, 0, 0, 0]) and indices.size == 0 and not boundary.any()
    indptr, indices, boundary = smooth.neighbour_lists(np.zeros((0, 3), np.int64), 0)  # nothing at all
    assert np.array_equal(indptr, [0]) and indices.size == 0 and boundary.size == 0
    indptr, indices, boundary = smooth.neighbour_lists([[2, 0, 1]], 4)  # one face, one isolated vertex
    assert np.array_equal(indptr, [0, 2, 4, 6, 6]) and np.array_equal(indices, [1, 2, 0, 2, 0, 1])
    assert np.array_equal(boundary, [True, True, True, False])
    # a degenerate face (self-neighbour) and a vertex of degree > 32 (the long-row sort)
    n = 40
    fan = np.array([[0, i, i + 1] for i in range(1, n)] + [[0, n, 1], [5, 5, 6]])
    indptr, indices, boundary = smooth.neighbour_lists(fan, n + 1)
    A = smooth._edge_counts(fan, n + 1)
    A.sort_indices()
    assert np.array_equal(indptr, A.indptr) and np.array_equal(indices, A.indices)
    assert np.array_equal(boundary, smooth.boundary_vertex_mask(fan, n + 1, A))
    assert indptr[1] - indptr[0] == n and 5 in indices[indptr[5]:indptr[6]]


def test_one_face_and_huge_coordinates():
    # An open triangle: every vertex is on the rim, so nothing moves when it is held.
    tri = Mesh(np.array([[1e15, 0.0, 0.0], [1e15 + 3.0, 0.0, 0.0], [1e15, 4.0, 1.0]]), np.array([[0, 1, 2]]))
    assert np.array_equal(smooth.taubin(tri, 5).vertices, tri.vertices)
    free = smooth.taubin(tri, 5, fix_boundary=False)
    want = scipy_taubin(tri, 5, 0.5, smooth.mu_from_pass_band(0.5, 0.1), fix_boundary=False)
    assert np.abs(free.vertices - want).max() <= 1e-12 * 1e15
    # a far-off closed mesh: the same moves as at the origin, to the digits the offset leaves
    m = _tetra()
    far = Mesh(m.vertices + 1e9, m.faces)
    assert np.abs(smooth.taubin(far, 3).vertices - 1e9 - smooth.taubin(m, 3).vertices).max() < 1e-5


def _tetra() -> Mesh:
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return Mesh(v, f)


def test_taubin_does_not_depend_on_the_thread_count(terraced_sphere, monkeypatch):
    from mcube import native

    m = terraced_sphere[0]
    runs = []
    try:
        for n_threads, chunk in ((1, 1 << 40), (2, 64), (3, 7)):
            native.set_threads(n_threads)
            monkeypatch.setattr(smooth, "_MIN_CHUNK", chunk)
            runs.append(smooth.taubin(m, 15).vertices)
    finally:
        native.set_threads(None)
    assert all(np.array_equal(r, runs[0]) for r in runs[1:])


def test_taubin_recomputes_normals_when_the_input_had_them(terraced_sphere):
    from mcube.mesh.normals import vertex_normals

    m = terraced_sphere[0]
    s = smooth.taubin(m.copy_with(normals=vertex_normals(m.vertices, m.faces)), 2)
    assert np.array_equal(s.normals, vertex_normals(s.vertices, s.faces))
    assert smooth.taubin(m, 2).normals is None
