"""Fast topology and self-intersection kernels against independent references.

The compiled passes behind ``check_mesh`` (one per-vertex topology pass, a
union-find for components, a hash table for welding, subset queries of the
self-intersection BVH) must give exactly what the straightforward sort- and
graph-based formulations give, on meshes broken in every way they count.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import phantoms as P
from mcube.mesh.bvh import TriangleBVH
from mcube.mesh.check import check_mesh
from mcube.mesh.selfintersect import count_self_intersections, self_intersections, star_vertices
from mcube.mesh.topology import canonical_vertex_ids, degenerate_faces, edge_stats, face_components, topology_counts
from mcube.model import Mesh, Volume
from mcube.stages.extract import extract_surface

CENTER = np.array([12.3, -31.7, 104.2])


def sdf_sphere(radius, center=CENTER, spacing=1.0):
    n = int(2 * radius / spacing) + 8
    a = P.centered_affine((n, n, n), (spacing,) * 3, center + 0.37, np.eye(3))
    sdf = P.sphere_sdf(P.world_grid((n, n, n), a), center, radius)
    return extract_surface(Volume(sdf.astype(np.float32), a, kind="distance"))


@pytest.fixture(scope="module")
def sphere():
    return sdf_sphere(10.0)


# ----------------------------------------------------------------------------
# References: the sort- and graph-based formulations the kernels replaced
# ----------------------------------------------------------------------------


def ref_edge_counts(f, nv):
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.minimum(he[:, 0], he[:, 1]) * nv + np.maximum(he[:, 0], he[:, 1])
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    fwd = np.add.reduceat((he[:, 0] < he[:, 1])[order].astype(int), starts)
    return (starts.size, int((counts == 1).sum()), int((counts > 2).sum()),
            int(((counts == 2) & (fwd != 1)).sum()))


def ref_nonmanifold_vertices(f, nv):
    """Per vertex, a Python union-find over its (non-degenerate) faces linked across edges."""
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    fans = {}
    for t in np.flatnonzero(good):
        for v in f[t]:
            fans.setdefault(int(v), []).append(t)
    bad = 0
    for v, ts in fans.items():
        parent = list(range(len(ts)))

        def find(x):
            while parent[x] != x:
                x = parent[x]
            return x
        by_other = {}
        for x, t in enumerate(ts):
            for w in f[t]:
                if w != v:
                    by_other.setdefault(int(w), []).append(x)
        for xs in by_other.values():
            for y in xs[1:]:
                parent[find(y)] = find(xs[0])
        bad += len({find(x) for x in range(len(ts))}) > 1
    return bad


def ref_components(f, nv):
    g = coo_matrix((np.ones(2 * len(f)), (np.r_[f[:, 0], f[:, 1]], np.r_[f[:, 1], f[:, 2]])), shape=(nv, nv))
    _, vlab = connected_components(g, directed=False)
    uniq, lab = np.unique(vlab[f[:, 0]], return_inverse=True)
    return uniq.size, lab


def broken(sphere, seed):
    """A sphere with holes, flipped patches, duplicates (both windings), degenerate and glued faces."""
    rng = np.random.default_rng(seed)
    f = sphere.faces[rng.random(sphere.n_faces) > 0.15]
    f = np.vstack([f, f[:30], f[40:50, ::-1], [[3, 3, 4], [5, 6, 5], [7, 7, 7], [7, 7, 7], [3, 4, 3]]])
    f[100:140] = f[100:140, ::-1]
    # A fin glued along an existing edge: three faces on one edge.
    f = np.vstack([f, [[f[500, 0], f[500, 1], f[900, 2]]]])
    return np.ascontiguousarray(f), sphere.n_vertices


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_topology_counts_match_references(sphere, seed):
    f, nv = broken(sphere, seed)
    c = topology_counts(f, nv)
    n_e, n_b, n_nm, n_mis = ref_edge_counts(f, nv)
    assert (c.n_edges, c.boundary_edges, c.nonmanifold_edges, c.misoriented_edges) == (n_e, n_b, n_nm, n_mis)
    assert n_b > 100 and n_nm > 10 and n_mis > 10  # every kind is exercised
    assert c.duplicate_faces == len(f) - np.unique(np.sort(f, axis=1), axis=0).shape[0] > 30
    assert c.nonmanifold_vertices == ref_nonmanifold_vertices(f, nv) > 50
    es = edge_stats(f, nv)
    assert (es.n_edges, es.boundary_edges) == (n_e, n_b)
    # open_face marks exactly the faces owning a boundary edge.
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.minimum(he[:, 0], he[:, 1]) * nv + np.maximum(he[:, 0], he[:, 1])
    u, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    want = np.zeros(len(f), bool)
    want[np.tile(np.arange(len(f)), 3)[cnt[inv] == 1]] = True
    assert np.array_equal(c.open_face, want)


def test_big_fan_takes_the_sorting_path():
    # A cone with 200 faces at its apex (beyond the insertion-sort size), and a bow tie there.
    n = 200
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rim = np.c_[np.cos(ang), np.sin(ang), np.zeros(n)]
    v = np.vstack([[0, 0, 1.0], rim, [0, 0, -1.0]])
    i = np.arange(n)
    f = np.vstack([np.c_[np.zeros(n, int), 1 + i, 1 + (i + 1) % n], np.c_[np.full(n, n + 1), 1 + (i + 1) % n, 1 + i]])
    c = topology_counts(f, len(v))
    assert (c.boundary_edges, c.nonmanifold_edges, c.misoriented_edges, c.nonmanifold_vertices) == (0, 0, 0, 0)
    assert c.n_edges == 3 * n
    # A second cone sharing only the apex: one non-manifold vertex, still closed.
    v2 = np.vstack([v, v[1:] + [0, 0, 2.0]])
    f2 = f.copy() + n + 1
    f2[f2 == n + 1] = 0  # the first cone's apex is the second's tip (index n+1 shifted)
    c2 = topology_counts(np.vstack([f, f2]), len(v2))
    assert c2.nonmanifold_vertices == ref_nonmanifold_vertices(np.vstack([f, f2]), len(v2)) == 1


@pytest.mark.parametrize("seed", [0, 1])
def test_face_components_match_scipy_labels(sphere, seed):
    f, nv = broken(sphere, seed)
    # Add separate shells, numbered out of order.
    other = sdf_sphere(4.0, center=CENTER + 40)
    f = np.vstack([other.faces + nv, f])
    nv += other.n_vertices
    n, lab = face_components(f, nv)
    n_ref, lab_ref = ref_components(f, nv)
    assert n == n_ref >= 2 and np.array_equal(lab, lab_ref)


def test_canonical_ids_match_a_lexsort_reference():
    rng = np.random.default_rng(5)
    base = rng.integers(-4, 5, size=(3000, 3)) * 0.5  # 729 distinct rows: many exact repeats
    base[:20] = 0.0
    base[20:30] = -0.0
    base[30:35] = np.nan
    got = canonical_vertex_ids(base)
    key = np.where(np.isnan(base), 0.0, base) + 0.0
    ref = np.empty(len(base), int)
    first = {}
    for i, row in enumerate(map(tuple, key)):
        ref[i] = i if np.isnan(base[i]).any() else first.setdefault(row, i)
    assert np.array_equal(got, ref)
    assert (got != np.arange(len(base))).sum() > 2000


def test_degenerate_faces_subset_equals_full(sphere):
    v = sphere.vertices.copy()
    f = sphere.faces
    a, b, c = f[100]
    v[c] = 0.5 * (v[a] + v[b])
    full = degenerate_faces(v, f)
    assert full.sum() == 1
    idx = np.r_[np.arange(0, 300, 7), 100]
    sub = degenerate_faces(v, f, among=idx)
    want = np.zeros_like(full)
    want[idx] = full[idx]
    assert np.array_equal(sub, want) and sub[100]
    mask = np.zeros(len(f), bool)
    mask[idx] = True
    assert np.array_equal(degenerate_faces(v, f, among=mask), want)


# ----------------------------------------------------------------------------
# Subset queries of the self-intersection test
# ----------------------------------------------------------------------------


def dented_sphere(sphere):
    """Push a cap of the sphere through the centre and out past the far wall."""
    v = sphere.vertices.copy()
    d = v - CENTER
    cap = d[:, 0] > 7.0  # the +x cap, about 3 mm deep
    v[cap, 0] -= 2 * 10.0 + 1.5
    return Mesh(v, sphere.faces), cap


def two_spheres():
    a = sdf_sphere(10.0)
    b = sdf_sphere(8.0, center=CENTER + [11.0, 0.4, -0.3])
    return Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + a.n_vertices])), a.n_faces


def rows_with(pairs, faces_set):
    keep = np.isin(pairs, faces_set).any(axis=1)
    return pairs[keep]


def test_subset_pairs_equal_full_pairs_on_a_dent(sphere):
    mesh, cap = dented_sphere(sphere)
    full = self_intersections(mesh.vertices, mesh.faces)
    assert len(full) > 20
    # The crossings are between the pushed cap and the rest.
    cap_face = cap[mesh.faces].any(axis=1)
    assert np.all(cap_face[full].any(axis=1))
    bvh = TriangleBVH(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(2)
    subsets = [np.flatnonzero(cap_face), cap_face, np.flatnonzero(~cap_face)[::3],
               rng.choice(mesh.n_faces, 200, replace=False), np.unique(full[:, 1])[:5], np.array([], int)]
    for s in subsets:
        idx = np.flatnonzero(s) if s.dtype == bool else s
        got = self_intersections(mesh.vertices, mesh.faces, among=s, bvh=bvh)
        assert np.array_equal(got, rows_with(full, idx)), len(idx)
        assert count_self_intersections(mesh.vertices, mesh.faces, among=s, bvh=bvh) == len(got)
    # The whole mesh as a subset is the full result.
    assert np.array_equal(self_intersections(mesh.vertices, mesh.faces, among=np.arange(mesh.n_faces)), full)


def test_subset_pairs_equal_full_pairs_on_overlapping_spheres():
    mesh, n_a = two_spheres()
    full = self_intersections(mesh.vertices, mesh.faces)
    assert len(full) > 50 and np.all((full[:, 0] < n_a) & (full[:, 1] >= n_a))
    cen = mesh.vertices[mesh.faces].mean(axis=1)
    for s in [np.arange(n_a), np.arange(n_a, mesh.n_faces), np.flatnonzero(cen[:, 2] > CENTER[2])]:
        got = self_intersections(mesh.vertices, mesh.faces, among=s)
        assert np.array_equal(got, rows_with(full, s))
    # Unwelded soup: subsets see adjacent faces through welded positions too.
    v = mesh.vertices[mesh.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    assert np.array_equal(self_intersections(v, f, among=np.arange(0, n_a, 2)), rows_with(full, np.arange(0, n_a, 2)))


def test_subset_argument_is_validated(sphere):
    with pytest.raises(ValueError, match="among"):
        self_intersections(sphere.vertices, sphere.faces, among=np.array([sphere.n_faces]))
    with pytest.raises(ValueError, match="among"):
        self_intersections(sphere.vertices, sphere.faces, among=np.ones(3, bool))


def test_bvh_boxes_contain_their_children(sphere):
    b = TriangleBVH(sphere.vertices, sphere.faces)
    p = 1 << b.log2_leaves
    nb = b.node_box
    kids = np.arange(1, p)
    for c in (2 * kids, 2 * kids + 1):
        real = np.isfinite(nb[c, 0])
        assert np.all(nb[kids[real], :3] <= nb[c[real], :3]) and np.all(nb[kids[real], 3:] >= nb[c[real], 3:])
    # Every triangle box lies in its leaf box; the order is a permutation.
    leaf = p + np.arange(sphere.n_faces) // 4
    assert np.all(nb[leaf, :3] <= b.tri_box[:, :3]) and np.all(nb[leaf, 3:] >= b.tri_box[:, 3:])
    assert np.array_equal(np.sort(b.order), np.arange(sphere.n_faces))
    assert np.array_equal(b.faces, sphere.faces[b.order])


def test_check_counts_on_a_dent_and_cavities(sphere):
    mesh, _ = dented_sphere(sphere)
    res = check_mesh(mesh)
    assert res.self_intersections == len(self_intersections(mesh.vertices, mesh.faces))
    assert res.boundary_edges == 0 and res.nonmanifold_edges == 0
    # Nested cavities: a sphere holding an inward shell holding an outward one.
    outer, mid, inner = sdf_sphere(14.0), sdf_sphere(9.0), sdf_sphere(4.0)
    v = np.vstack([outer.vertices, mid.vertices, inner.vertices])
    f = np.vstack([outer.faces, mid.faces[:, ::-1] + outer.n_vertices,
                   inner.faces + outer.n_vertices + mid.n_vertices])
    res = check_mesh(Mesh(v, f))
    assert res.print_ready, res.problems
    assert (res.shells, res.cavities, res.inverted_shells) == (3, 1, 0)
    want = 4 / 3 * math.pi * (14.0 ** 3 - 9.0 ** 3 + 4.0 ** 3)
    assert res.volume_mm3 == pytest.approx(want, rel=0.01)


# ----------------------------------------------------------------------------
# Flat fans: pairs sharing one such vertex are not tested
# ----------------------------------------------------------------------------


def _fan(angles, radii=None, heights=None, closed=True):
    """Vertex 0 at the origin, one ring vertex per angle, faces (0, i, i+1) counter-clockwise seen from +z."""
    k = len(angles)
    radii = np.ones(k) if radii is None else np.asarray(radii, float)
    heights = np.zeros(k) if heights is None else np.asarray(heights, float)
    ring = np.c_[radii * np.cos(angles), radii * np.sin(angles), heights]
    v = np.vstack([[0.0, 0.0, 0.0], ring]) + CENTER
    f = np.array([[0, 1 + i, 1 + (i + 1) % k] for i in range(k if closed else k - 1)])
    return v, f


def test_star_vertices_are_the_flat_closed_fans():
    six = np.linspace(0, 2 * np.pi, 7)[:-1]
    v, f = _fan(six, heights=[0.3, -0.2, 0.5, 0.1, -0.4, 0.2])  # a bumpy but flat-projecting fan
    assert star_vertices(v, f)[0]
    assert star_vertices(v, f[:, ::-1].copy())[0]  # the same fan wound the other way: flat seen from -z
    assert not star_vertices(v, f[:-1])[0]  # open: a boundary vertex
    # Twelve faces winding twice around the vertex, every sector counter-clockwise
    # and each neighbour once in, once out: a fold no single sector shows.
    twice = np.deg2rad(np.r_[np.arange(6) * 60.0, np.arange(6) * 60.0 + 30.0])
    v2, f2 = _fan(twice)
    assert not star_vertices(v2, f2)[0]
    # One face flipped over its neighbours (a decimation fold-over): a clockwise sector.
    v3 = v.copy()
    v3[3] = CENTER + [0.9 * np.cos(six[0] + 0.2), 0.9 * np.sin(six[0] + 0.2), 0.0]  # ring vertex 3 dragged past 1
    assert not star_vertices(v3, f)[0]
    # A sliver sector (sine < 1e-6) is not trusted.
    thin = np.r_[0.0, 1e-8, np.linspace(2.0, 2 * np.pi, 5)[:-1]]
    assert not star_vertices(*_fan(thin))[0]
    # Non-finite coordinates: never.
    v4 = v.copy()
    v4[2, 0] = np.nan
    assert not star_vertices(v4, f)[0]


def test_star_shortcut_gives_the_same_pairs(sphere):
    """With the flat-fan shortcut the pairs are exactly those of the full test:
    on a sphere with a pushed-through cap, on noisy versions full of folds
    (thousands of crossings, fans of every kind) and on two overlapping spheres."""
    rng = np.random.default_rng(7)
    meshes = [dented_sphere(sphere)[0], two_spheres()[0]]
    for scale in (0.15, 0.4):
        meshes.append(Mesh(sphere.vertices + rng.normal(0, scale, sphere.vertices.shape), sphere.faces))
    for mesh in meshes:
        star = star_vertices(mesh.vertices, mesh.faces)
        assert 0.05 < star.mean() < 1.0
        full = self_intersections(mesh.vertices, mesh.faces)
        assert np.array_equal(self_intersections(mesh.vertices, mesh.faces, star=star), full)
        bvh = TriangleBVH(mesh.vertices, mesh.faces)
        some = rng.choice(mesh.n_faces, 300, replace=False)
        assert np.array_equal(self_intersections(mesh.vertices, mesh.faces, among=some, bvh=bvh, star=star),
                              rows_with(full, some))
        assert count_self_intersections(mesh.vertices, mesh.faces, star=star) == len(full)
    assert len(self_intersections(meshes[-1].vertices, meshes[-1].faces)) > 1000
    with pytest.raises(ValueError, match="star"):
        self_intersections(sphere.vertices, sphere.faces, star=np.ones(3, dtype=bool))


def test_star_of_some_vertices_only(sphere):
    star = star_vertices(sphere.vertices, sphere.faces)
    some = np.array([0, 5, 5, 17, sphere.n_vertices - 1])
    part = star_vertices(sphere.vertices, sphere.faces, only=some)
    assert np.array_equal(part[some], star[some]) and part.sum() == star[np.unique(some)].sum()


# ----------------------------------------------------------------------------
# The C kernels against plain NumPy/Python references, edge cases, threads
# ----------------------------------------------------------------------------


def test_bvh_leaf_size_matches_the_kernels():
    from mcube.mesh import bvh

    assert bvh._leaf_size() == bvh.LEAF


def test_vertex_face_incidence_matches_a_stable_sort():
    from mcube.mesh.topology import vertex_face_incidence

    rng = np.random.default_rng(4)
    f = rng.integers(0, 50, size=(400, 3))
    f[:20, 1] = f[:20, 0]  # degenerate faces too
    inc = vertex_face_incidence(f, 60)  # (ten unused vertices)
    corners = np.argsort(f.ravel(), kind="stable")  # by vertex, then face, then position
    t, q = corners // 3, corners % 3
    assert np.array_equal(inc.start, np.r_[0, np.cumsum(np.bincount(f.ravel(), minlength=60))])
    assert np.array_equal(inc.corner, corners)
    assert np.array_equal(inc.nxt, f[t, (q + 1) % 3]) and np.array_equal(inc.prv, f[t, (q + 2) % 3])
    with pytest.raises(ValueError, match="face indices"):
        vertex_face_incidence(f, 40)


def test_duplicate_faces_one_definition(sphere):
    from mcube.mesh.topology import duplicate_faces

    f, nv = broken(sphere, 1)
    dup = duplicate_faces(f)
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    want = np.ones(len(f), bool)
    want[first] = False
    assert np.array_equal(dup, want) and dup.sum() > 30
    assert dup.sum() == topology_counts(f, nv).duplicate_faces
    # Indices past the packed-key range take the row-wise path: the same marks.
    assert np.array_equal(duplicate_faces(f + (1 << 22)), want)
    assert duplicate_faces(np.zeros((0, 3), int)).shape == (0,)


def _kd_order_reference(rows, logp):
    """The kd ordering level by level (all cells of one level, then the next), in plain Python."""
    P = rows.copy()

    def select(s, e, k, ax):
        lo, hi, target = s, e - 1, s + k
        while hi > lo:
            n = hi - lo + 1
            if n > 32 * 63:
                sample = np.sort([P[lo + (q * (n - 1)) // 62, ax] for q in range(63)])
                pivot = sample[min(62, ((target - lo) * 63) // n)]
            else:
                a, b, c = P[lo, ax], P[(lo + hi) // 2, ax], P[hi, ax]
                pivot = max(min(a, b), min(max(a, b), c))
            i, j = lo, hi
            while i <= j:
                while P[i, ax] < pivot:
                    i += 1
                while P[j, ax] > pivot:
                    j -= 1
                if i <= j:
                    P[[i, j]] = P[[j, i]]
                    i += 1
                    j -= 1
            if target <= j:
                hi = j
            elif target >= i:
                lo = i
            else:
                break

    cells, cap = [(0, len(P))], (1 << logp) * 4
    while cap > 4:
        half, nxt = cap // 2, []
        for s, e in cells:
            k = min(e - s, half)
            if k < e - s:
                ext = P[s:e, :3].max(axis=0) - P[s:e, :3].min(axis=0)
                ax = 1 if ext[1] > ext[0] and ext[1] >= ext[2] else 2 if ext[2] > ext[0] and ext[2] > ext[1] else 0
                select(s, e, k, ax)
            nxt += [(s, s + k), (s + k, e)]
        cells, cap = nxt, half
    return P[:, 3].astype(np.int64)


def test_kd_order_matches_the_level_by_level_reference():
    """The C build (top levels breadth-first, then depth first per thread) gives the reference's order."""
    s = sdf_sphere(14.0)  # ~5 k faces: the sampled pivot runs at the top levels
    assert s.n_faces > 32 * 63 * 2
    b = TriangleBVH(s.vertices, s.faces)
    cen = s.vertices[s.faces].mean(axis=1)
    rows = np.c_[(s.vertices[s.faces[:, 0]] + s.vertices[s.faces[:, 1]] + s.vertices[s.faces[:, 2]]) / 3.0,
                 np.arange(s.n_faces)]
    assert np.allclose(rows[:, :3], cen)
    assert np.array_equal(b.order, _kd_order_reference(rows, b.log2_leaves))
    assert np.array_equal(b.tri_box, np.c_[s.vertices[b.faces].min(axis=1), s.vertices[b.faces].max(axis=1)])


def test_empty_single_and_degenerate_meshes():
    from mcube.mesh.check import winding_numbers
    from mcube.mesh.topology import vertex_face_incidence

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0, 0]], float)
    none = np.zeros((0, 3), int)
    for f in (none, np.array([[0, 1, 2]]), np.array([[0, 1, 3], [0, 1, 2], [0, 0, 2]])):
        b = TriangleBVH(v, f)
        assert b.node_box.shape == (2 << b.log2_leaves, 6) and np.array_equal(np.sort(b.order), np.arange(len(f)))
        assert len(self_intersections(v, f)) == 0 == count_self_intersections(v, f)
        assert not star_vertices(v, f).any()
        assert vertex_face_incidence(f, 4).start[-1] == 3 * len(f)
        n, lab = face_components(f, 4)
        assert n == (len(f) > 0) and np.all(lab == 0)
        assert np.array_equal(winding_numbers(v, f, v), np.zeros(4, int))
    one = topology_counts(np.array([[0, 1, 2]]), 3)
    assert (one.n_edges, one.boundary_edges, one.nonmanifold_vertices) == (3, 3, 0) and one.open_face.all()
    assert topology_counts(none, 3).n_edges == 0
    assert check_mesh(Mesh(v, [[0, 1, 2]])).problems == ["3 open edges (1 hole)"]
    # A zero-area face lying on its neighbour: skipped by the pair test, reported as degenerate.
    res = check_mesh(Mesh(v, [[0, 1, 3], [0, 1, 2]]))
    assert res.degenerate_faces == 1 and res.self_intersections == 0
    assert canonical_vertex_ids(np.zeros((0, 3))).shape == (0,)


def test_huge_coordinates_give_the_same_pairs():
    """Scaling by a power of two is exact, and every tolerance is relative: the same pairs at 1e60 mm."""
    mesh, _ = two_spheres()
    full = self_intersections(mesh.vertices, mesh.faces)
    big = mesh.vertices * 2.0 ** 200
    assert np.array_equal(self_intersections(big, mesh.faces), full) and len(full) > 50
    assert np.array_equal(star_vertices(big, mesh.faces), star_vertices(mesh.vertices, mesh.faces))
    a, b = check_mesh(mesh), check_mesh(Mesh(big, mesh.faces))
    assert (a.problems, a.shells, a.degenerate_faces) == (b.problems, b.shells, b.degenerate_faces)
    assert b.volume_mm3 == pytest.approx(a.volume_mm3 * 2.0 ** 600, rel=1e-12)


def test_check_passes_match_numpy(sphere):
    from mcube.mesh.check import _extents, _face_geometry, winding_numbers

    rng = np.random.default_rng(9)
    v = sphere.vertices + rng.normal(0, 0.3, sphere.vertices.shape)
    f = np.ascontiguousarray(sphere.faces)
    v[7] = np.nan
    finite = np.isfinite(v).all(axis=1)
    used, box, n_used, scale = _extents(v, f, finite)
    want_used = np.zeros(len(v), bool)
    want_used[f.ravel()] = True
    want_used &= finite
    assert np.array_equal(used, want_used) and n_used == want_used.sum()
    assert np.array_equal(box, [v[want_used].min(axis=0), v[want_used].max(axis=0)])
    assert scale == (v[finite].max(axis=0) - v[finite].min(axis=0)).max()
    o = v[finite].mean(axis=0)
    vol6, area2, deg = _face_geometry(v, f, finite, o, scale)
    w = np.where(finite[:, None], v, 0.0)
    a, b, c = (w[f[:, q]] - o for q in range(3))
    want_vol = a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1]) + a[:, 1] * (b[:, 2] * c[:, 0] - b[:, 0] * c[:, 2]) \
        + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])
    cr = np.cross(b - a, c - a)
    assert np.array_equal(vol6, want_vol) and np.allclose(area2, np.linalg.norm(cr, axis=1), rtol=1e-14)
    assert not deg.any()
    # Winding numbers: 1 well inside the (unperturbed) sphere, 0 well outside.
    pts = CENTER + rng.uniform(-14, 14, (500, 3))
    r = np.linalg.norm(pts - CENTER, axis=1)
    wn = winding_numbers(sphere.vertices, sphere.faces, pts)
    assert np.array_equal(wn[r < 9], np.ones((r < 9).sum())) and not wn[r > 11].any()


def test_results_do_not_depend_on_the_thread_count(sphere):
    from mcube import native

    mesh = Mesh(sphere.vertices + np.random.default_rng(3).normal(0, 0.4, sphere.vertices.shape), sphere.faces)
    big = Mesh(np.vstack([mesh.vertices + [30.0 * k, 0, 0] for k in range(30)]),
               np.vstack([mesh.faces + k * mesh.n_vertices for k in range(30)]))  # past the parallel thresholds

    def run():
        b = TriangleBVH(big.vertices, big.faces)
        c = topology_counts(big.faces, big.n_vertices)
        return (b.order, b.node_box, self_intersections(big.vertices, big.faces),
                star_vertices(big.vertices, big.faces), c.n_edges, c.open_face,
                check_mesh(big, locate=True).bad_faces)
    try:
        native.set_threads(1)
        one = run()
        native.set_threads(3)
        three = run()
    finally:
        native.set_threads(None)
    assert len(one[2]) > 1000
    for x, y in zip(one, three):
        assert np.array_equal(x, y)
