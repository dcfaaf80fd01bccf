"""Tear-free quadric decimation (mcube.stages.decimate).

Geometry comes from analytic phantoms on anisotropic/oblique grids and a
CT-like bone with ~1100 noise specks (the case that makes plain quadric
decimation tear); distances are checked with a brute-force point-to-triangle
routine written here, topology with mcube.mesh.topology.
"""
from __future__ import annotations


import numpy as np
import pytest

from conftest import shared_path
from meshes import area, capped_distance, closed_manifold, random_surface_points, sdf_mesh, vol
from phantoms import rotation, sphere_sdf, torus_area, torus_sdf, torus_volume
from mcube.errors import UsageError
from mcube.model import Mesh
from mcube.stages import clean, decimate as dec, smooth
from mcube.stages.extract import extract_surface
from mcube.mesh.topology import degenerate_faces, duplicate_faces, edge_stats, face_components, nonmanifold_vertices


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


def _thin_plate():
    """A 40 x 30 mm plate 1.6 mm thick (about two voxels) with rounded rim, oblique grid."""
    def fn(x):
        q = np.abs(x) - [20.0, 15.0, 0.8]
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
    return sdf_mesh(fn, (56, 44, 12), (0.8, 0.8, 0.8), (0, 0, 0), rot=rotation(20, 10, 0))


DECIMATION_CASES = {
    "sphere": lambda: sdf_mesh(lambda x: sphere_sdf(x, (4, 5, 6), 12.0), (34, 34, 24), (0.8, 0.8, 1.1), (4, 5, 6)),
    "torus": lambda: sdf_mesh(lambda x: torus_sdf(x, (0, 0, 0), 15.0, 5.0), (52, 52, 40), (0.8, 0.8, 0.9), (0, 0, 0),
                              rot=rotation(30, 0, 10)),
    "thin_plate": _thin_plate,
}


def no_bad_faces(mesh: Mesh) -> bool:
    return not duplicate_faces(mesh.faces).any() and not degenerate_faces(mesh.vertices, mesh.faces).any()


# ----------------------------------------------------------------------------
# shape, volume and topology
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("case", list(DECIMATION_CASES))
def test_decimate_90_percent_closed_manifold_and_volume(case):
    m = DECIMATION_CASES[case]()
    res = dec.decimate(m, reduction=0.9)
    out = res.mesh
    assert closed_manifold(out) and no_bad_faces(out)
    assert out.n_faces == pytest.approx(0.1 * m.n_faces, rel=0.02)
    assert res.reduction == pytest.approx(1 - out.n_faces / m.n_faces)
    assert abs(vol(out) / vol(m) - 1) < 0.01
    assert face_components(out.faces, out.n_vertices)[0] == face_components(m.faces, m.n_vertices)[0]
    if case == "torus":
        assert vol(out) == pytest.approx(torus_volume(15, 5), rel=0.015)
        assert area(out) == pytest.approx(torus_area(15, 5), rel=0.015)


def test_decimate_ct_like_bone_never_tears(bone_mesh):
    import fast_simplification

    from mcube.mesh.selfintersect import self_intersections

    m = bone_mesh
    assert closed_manifold(m) and len(self_intersections(m.vertices, m.faces)) == 0
    # The failure this stage exists for: plain fast-simplification pinches this surface.
    p, f = fast_simplification.simplify(m.vertices, m.faces, 0.9)
    es = edge_stats(f, len(p))
    assert es.nonmanifold_edges + nonmanifold_vertices(f, len(p)) > 0
    n_comp = face_components(m.faces, m.n_vertices)[0]
    assert n_comp > 1000  # noise specks
    for red, crossings in ((0.5, 10), (0.9, 20)):
        res = dec.decimate(m, reduction=red)
        out = res.mesh
        assert closed_manifold(out) and no_bad_faces(out), red
        assert face_components(out.faces, out.n_vertices)[0] == n_comp  # no speck vanished or fused
        assert abs(vol(out) / vol(m) - 1) < 0.01
        assert res.skipped_collapses > 0
        # Specks stop at tetrahedra; the big shapes make up for them: the target is met.
        assert out.n_faces <= round((1 - red) * m.n_faces) + 2 and res.warnings == []
        # Crossing face pairs (measured 6 and 14; fast-simplification's torn meshes: 3 and 2).
        assert len(self_intersections(out.vertices, out.faces)) <= crossings
    # Without the specks likewise.
    body = clean.remove_components(m, min_volume_mm3=5.0)
    res = dec.decimate(body, reduction=0.9)
    assert closed_manifold(res.mesh) and res.warnings == []
    assert res.mesh.n_faces == pytest.approx(0.1 * body.n_faces, rel=0.01)
    assert abs(vol(res.mesh) / vol(body) - 1) < 0.01


def test_decimate_reproduces_fast_simplification_when_nothing_is_refused():
    """On a sphere no collapse is refused: the same collapses, vertices where fast-simplification puts them."""
    import fast_simplification

    m = DECIMATION_CASES["sphere"]()
    c = m.vertices.mean(axis=0)
    target = m.n_faces // 2
    p, f = fast_simplification.simplify(m.vertices - c, m.faces, target_count=target)
    res = dec.decimate(m, target_faces=target)
    assert res.skipped_collapses == 0 and res.mesh.n_faces == f.shape[0]
    ours = res.mesh.vertices - c
    assert np.abs(ours[np.lexsort(ours.T)] - p[np.lexsort(p.T)]).max() < 1e-9
    # and the same triangles (compared by their corner positions)
    def tris(V, F):
        t = np.round(V[F], 9).reshape(len(F), 9)
        return set(map(tuple, t))
    assert tris(ours, res.mesh.faces) == tris(p, f)


def _sphere_with_fin():
    """A sphere (r = 10 mm) carrying a thin fin (1.4 x 12 x 16 mm), oblique grid: a thin part to shave off."""
    def fn(x):
        q = np.abs(x - [0.0, 0.0, 14.0]) - [0.7, 6.0, 8.0]
        fin = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
        return np.minimum(np.linalg.norm(x, axis=-1) - 10.0, fin)
    return sdf_mesh(fn, (40, 40, 56), (0.6, 0.6, 0.6), (0, 0, 4), rot=rotation(20, 10, 0))


def test_cluster_quadrics_carry_the_original_surface_into_a_second_pass():
    """Quadrics summed from the input per output vertex: with the identity map they
    are the kernel's own (the same decimation, up to summation order); as the
    start of a second pass they keep measuring against the input, so 50 % then
    down to 5 % is as close to the input as one pass to 5 %, where fresh
    quadrics take the first output for the truth and drift."""
    from mcube.mesh.deviation import deviation_details

    m = DECIMATION_CASES["torus"]()
    same = dec.decimate(m, reduction=0.5, quadrics=dec.cluster_quadrics(m, np.arange(m.n_vertices), m))
    plain = dec.decimate(m, reduction=0.5)
    assert same.mesh.n_faces == plain.mesh.n_faces
    assert np.abs(same.mesh.vertices - plain.mesh.vertices).max() < 1e-6

    m = _sphere_with_fin()
    target = m.n_faces // 20
    first = dec.decimate(m, reduction=0.5)
    q = dec.cluster_quadrics(m, first.vertex_map, first.mesh)
    remembered = dec.decimate(first.mesh, target_faces=target, quadrics=q).mesh
    fresh = dec.decimate(first.mesh, target_faces=target).mesh
    one_pass = dec.decimate(m, target_faces=target).mesh
    assert closed_manifold(remembered) and remembered.n_faces == fresh.n_faces == one_pass.n_faces
    err = {k: deviation_details(x, m).mean_mm for k, x in
           (("remembered", remembered), ("fresh", fresh), ("one pass", one_pass))}
    # measured: 0.030, 0.034 and 0.030 mm
    assert err["remembered"] <= 1.03 * err["one pass"] < err["fresh"]
    with pytest.raises(UsageError):
        dec.decimate(m, reduction=0.5, quadrics=np.zeros((3, 10)))


@pytest.mark.slow
def test_decimate_max_error_is_respected():
    m = sdf_mesh(lambda x: torus_sdf(x, (0, 0, 0), 12.0, 4.5), (40, 40, 14), (0.8, 0.8, 0.9), (0, 0, 0))
    tol = 0.25
    res = dec.decimate(m, max_error_mm=tol)
    out = res.mesh
    assert closed_manifold(out)
    assert res.max_error_mm <= tol
    assert res.reduction > 0.7  # a torus at 0.8 mm voxels carries little detail
    rng = np.random.default_rng(7)
    d_out = capped_distance(np.vstack([random_surface_points(out, 3000, rng), out.vertices]), m, tol)
    d_in = capped_distance(np.vstack([random_surface_points(m, 3000, rng), m.vertices]), out, tol)
    worst = max(d_out.max(), d_in.max())
    assert worst <= tol  # every sample found a face within the tolerance
    assert worst > 0.6 * tol  # and the budget was used
    # combined with a face target, the stricter of the two wins
    res2 = dec.decimate(m, reduction=0.5, max_error_mm=tol)
    assert res2.mesh.n_faces == pytest.approx(0.5 * m.n_faces, rel=0.01)


def test_decimate_never_returns_a_broken_mesh(monkeypatch):
    """If the kernel ever produced a torn mesh, the input is returned (with a warning)."""
    m = DECIMATION_CASES["sphere"]()
    real = dec._run

    def tearing_run(*args, **kw):
        run = real(*args, **kw)
        run.F = run.F[1:]  # a hole
        return run

    monkeypatch.setattr(dec, "_run", tearing_run)
    res = dec.decimate(m, reduction=0.8)
    assert closed_manifold(res.mesh)
    assert res.mesh.n_faces == m.n_faces
    assert np.array_equal(res.vertex_map, np.arange(m.n_vertices))
    assert any("stopped at 0.0%" in w for w in res.warnings)


@pytest.mark.parametrize("slabs", [False, True], ids=["serial", "slabs"])
def test_decimate_open_and_nonmanifold_input_gets_no_worse(slabs, monkeypatch):
    if slabs:  # the threaded path of large meshes (mcube.stages.decimate_split), on this small one
        from mcube.stages import decimate_split

        monkeypatch.setattr(decimate_split, "MIN_FACES", 1000)
    m = DECIMATION_CASES["sphere"]()
    keep = m.vertices[m.faces].mean(axis=1)[:, 2] < 8.0  # cut the cap off: an open bowl
    bowl = clean._subset(m, keep)
    es0 = edge_stats(bowl.faces, bowl.n_vertices)
    res = dec.decimate(bowl, reduction=0.7)
    es = edge_stats(res.mesh.faces, res.mesh.n_vertices)
    assert es.boundary_edges <= es0.boundary_edges and es.nonmanifold_edges == 0 and es.oriented
    assert nonmanifold_vertices(res.mesh.faces, res.mesh.n_vertices) == 0
    assert any("not closed" in w for w in res.warnings)
    assert res.mesh.n_faces < 0.4 * bowl.n_faces
    # a flipped face: its edges are kept as they are, the rest decimated
    F = m.faces.copy()
    F[0] = F[0, ::-1]
    flipped = m.copy_with(faces=F)
    res = dec.decimate(flipped, reduction=0.5)
    es = edge_stats(res.mesh.faces, res.mesh.n_vertices)
    assert es.misoriented_edges == 3 and es.closed and es.edge_manifold
    assert res.mesh.n_faces == pytest.approx(0.5 * m.n_faces, rel=0.01)
    assert "3 misoriented" in res.warnings[0]


def test_defect_counts_match_mcube_topology():
    """The output check (and the input's, when needed) counts what mcube.mesh.topology counts."""
    m = DECIMATION_CASES["sphere"]()
    V, F = m.vertices, m.faces
    n = len(V)
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]) + n
    cases = {
        "closed": F,
        "open": F[5:],
        "flipped": np.vstack([F[:1, ::-1], F[1:]]),
        "nonmanifold edge": np.vstack([F, [F[0, 0], F[0, 1], n]]),  # a fin on an edge
        # a tetrahedron touching the sphere at one vertex
        "bow tie": np.vstack([F, np.where(tet == n, F[0, 0], tet)]),
    }
    for name, faces in cases.items():
        nv = int(faces.max()) + 1
        es = edge_stats(faces, nv)
        want = dec._Defects(es.boundary_edges, es.nonmanifold_edges, es.misoriented_edges,
                            nonmanifold_vertices(faces, nv))
        assert dec._defects(faces, nv) == want, name
    assert dec._defects(cases["bow tie"], n + 4) == dec._Defects(0, 0, 0, 1)
    assert dec._defects(cases["flipped"], n) == dec._Defects(0, 0, 3, 0)


# ----------------------------------------------------------------------------
# vertex map, frozen vertices, identity
# ----------------------------------------------------------------------------


def test_decimate_vertex_map_explains_every_output_face():
    m = DECIMATION_CASES["torus"]()
    # an unused vertex in the middle of the array
    V = np.insert(m.vertices, 10, [99.0, 99.0, 99.0], axis=0)
    F = np.where(m.faces >= 10, m.faces + 1, m.faces)
    m = m.copy_with(vertices=V, faces=F)
    res = dec.decimate(m, reduction=0.8)
    vm, out = res.vertex_map, res.mesh
    assert vm.dtype == np.int64 and vm.shape == (m.n_vertices,)
    assert vm[10] == -1 and np.count_nonzero(vm < 0) == 1
    assert np.array_equal(np.unique(vm[vm >= 0]), np.arange(out.n_vertices))  # onto
    # Faces are only relabelled, never made: the output faces are exactly the
    # input faces, mapped, whose corners stayed distinct.
    mapped = vm[m.faces]
    alive = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    assert sorted(map(tuple, mapped[alive])) == sorted(map(tuple, out.faces))
    # every input vertex lies near the vertex it was merged into (edges here ~0.8 mm)
    used = vm >= 0
    d = np.linalg.norm(m.vertices[used] - out.vertices[vm[used]], axis=1)
    assert d.max() < 6.0 and np.median(d) < 1.5


def test_decimate_frozen_vertices_neither_move_nor_merge():
    m = DECIMATION_CASES["sphere"]()
    frozen = m.vertices[:, 2] > 12.0  # the top cap
    res = dec.decimate(m, reduction=0.8, frozen=frozen)
    out, vm = res.mesh, res.vertex_map
    assert closed_manifold(out) and no_bad_faces(out)
    # each frozen vertex is its own output vertex, in place, and nothing merged into it
    fv = vm[frozen]
    assert len(np.unique(fv)) == frozen.sum()
    assert np.bincount(vm, minlength=out.n_vertices)[fv].max() == 1
    assert np.abs(out.vertices[fv] - m.vertices[frozen]).max() == 0.0
    # faces with three frozen corners come out unchanged
    inside = frozen[m.faces].all(axis=1)
    assert inside.sum() > 50
    assert set(map(tuple, vm[m.faces[inside]])) <= set(map(tuple, out.faces))
    # the rest was decimated (the cap holds about a tenth of the faces)
    free = ~frozen[m.faces].any(axis=1)
    assert out.n_faces < m.n_faces - 0.7 * free.sum()


def test_decimate_carries_identity_and_rejects_bad_values():
    m = DECIMATION_CASES["sphere"]().copy_with(label=7, name="liver", color=(200, 10, 10), space="RAS")
    out = dec.decimate(m, reduction=0.5).mesh
    assert (out.label, out.name, out.color, out.space) == (7, "liver", (200, 10, 10), "RAS")
    same = dec.decimate(m)  # nothing asked: nothing removed
    assert same.mesh.n_faces == m.n_faces and np.array_equal(same.vertex_map, np.arange(m.n_vertices))
    bad_values = (dict(reduction=1.0), dict(reduction=-0.1), dict(target_faces=2), dict(max_error_mm=0.0),
                  dict(reduction=0.5, frozen=np.zeros(3, bool)))
    for bad in bad_values:
        with pytest.raises(UsageError):
            dec.decimate(m, **bad)


# ----------------------------------------------------------------------------
# real CT
# ----------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.slow
def test_real_ct_bone_decimation_and_smoothing():
    """ct-pancreas at iso 300 (spine, ribs, pelvis; 848 k faces): smoothed, then decimated 50 and 90 %.

    Never torn, no degenerate face made, the target met, volume kept. (Speed
    against fast-simplification is measured by benchmarks/bench_all.py, not here.)
    """
    from mcube.io.load import load_volume

    v = load_volume(shared_path("ct-pancreas", "series"))
    s = smooth.taubin(extract_surface(v, 300))
    n_degenerate = int(degenerate_faces(s.vertices, s.faces).sum())
    for red in (0.5, 0.9):
        res = dec.decimate(s, reduction=red)
        out = res.mesh
        assert closed_manifold(out), red
        assert not duplicate_faces(out.faces).any()
        assert degenerate_faces(out.vertices, out.faces).sum() <= n_degenerate  # none made
        assert out.n_faces <= round((1 - red) * s.n_faces) + 2
        assert abs(vol(out) / vol(s) - 1) < (0.001 if red == 0.5 else 0.015)
        assert np.count_nonzero(res.vertex_map < 0) == 0
