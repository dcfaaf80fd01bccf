"""Print-readiness check and self-intersection detection.

Each deliberately broken mesh must be caught with the right reason and
nothing else; good marching-cubes meshes (also on oblique, anisotropic and
mirrored grids, where flat regions are coplanar only up to rounding) pass;
the narrow phase agrees with an independent linear-programming reference.
"""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import pytest
from scipy.optimize import linprog

import phantoms as P
from admesh import admesh_report, needs_admesh, opens_as_single_manifold_part, write_stl
from mcube.mesh.check import CheckResult, check_mesh
from mcube.model import Mesh, Volume
from mcube.mesh.selfintersect import count_self_intersections, self_intersections, triangles_intersect
from mcube.stages.extract import extract_surface
from mcube.mesh.topology import canonical_vertex_ids, inconsistent_face_count, nonmanifold_vertices, topology_counts

CENTER = np.array([12.3, -31.7, 104.2])
OBLIQUE = (P.rotation(20, -35, 50), (0.7, 0.9, 1.3), False)
MIRRORED = (P.rotation(-15, 25, 110), (0.8, 1.1, 1.2), True)


def _grid(shape, grid, center):
    rot, sp, mirror = grid
    r = np.eye(3) if rot is None else rot
    if mirror:
        r = r @ np.diag([1.0, -1.0, 1.0])
    return P.centered_affine(shape, sp, center, r)


def mc_sphere(radius=10.0, center=CENTER, grid=(None, (1.0, 1.0, 1.0), False), kind="mask"):
    """Marching cubes of a sphere: a binary mask (default) or its distance field."""
    n = int(2 * radius / min(grid[1])) + 8
    a = _grid((n, n, n), grid, center + 0.37)
    sdf = P.sphere_sdf(P.world_grid((n, n, n), a), center, radius)
    vol = Volume((sdf < 0).astype(np.uint8), a, kind="mask") if kind == "mask" else \
        Volume(sdf.astype(np.float32), a, kind="distance")
    return extract_surface(vol)


@pytest.fixture(scope="module")
def sphere():
    return mc_sphere()


def only(res: CheckResult, fragment: str) -> None:
    """The check failed with exactly one problem, and it mentions `fragment`."""
    assert not res.print_ready
    assert len(res.problems) == 1 and fragment in res.problems[0], res.problems


# ----------------------------------------------------------------------------
# Good meshes pass
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("grid", [(None, (1.0, 1.0, 1.0), False), OBLIQUE, MIRRORED],
                         ids=["iso", "oblique", "mirrored"])
def test_good_marching_cubes_mesh_passes(grid):
    mesh = mc_sphere(10.0, grid=grid)
    res = check_mesh(mesh)
    assert res.print_ready and res.problems == [], res.problems
    assert res.shells == 1 and res.cavities == 0 and res.self_intersections == 0
    # Measurements, not just flags: binary-mask MC is within ~1 % in volume at r = 10 voxels.
    assert res.volume_mm3 == pytest.approx(4 / 3 * math.pi * 1000, rel=0.02)
    assert res.area_mm2 == pytest.approx(4 * math.pi * 100, rel=0.15)
    lo, hi = np.array(res.bbox_mm)
    assert np.allclose((lo + hi) / 2, CENTER, atol=0.5) and np.allclose(hi - lo, 20.0, atol=1.0)


def test_l_shape_on_oblique_grid_has_no_false_intersections():
    # Large flat faces resampled obliquely: neighbours are coplanar only up to
    # rounding, the case the 2-D coplanar path exists for.
    shape = (70, 60, 45)
    a = _grid(shape, OBLIQUE, CENTER)
    corner = CENTER - np.array([20.0, 12.0, 9.0])
    vol = Volume(P.l_shape_mask(P.world_grid(shape, a), corner), a, kind="mask")
    mesh = extract_surface(vol)
    res = check_mesh(mesh)
    assert res.print_ready, res.problems
    # Bar 40x10x10 + foot 10x25x10 (overlapping 10x10x10) + knob 10x10x8, mm^3.
    assert res.volume_mm3 == pytest.approx(4000 + 2500 - 1000 + 800, rel=0.03)


def test_cavity_is_not_inside_out():
    outer = mc_sphere(12.0)
    inner = mc_sphere(6.0)
    mesh = Mesh(np.vstack([outer.vertices, inner.vertices]),
                np.vstack([outer.faces, inner.faces[:, ::-1] + outer.n_vertices]))
    res = check_mesh(mesh)
    assert res.print_ready, res.problems
    assert res.shells == 2 and res.cavities == 1 and res.inverted_shells == 0
    v_out = check_mesh(outer).volume_mm3
    v_in = check_mesh(inner).volume_mm3
    assert res.volume_mm3 == pytest.approx(v_out - v_in, rel=1e-9)


# ----------------------------------------------------------------------------
# Broken meshes are caught, each with the right reason
# ----------------------------------------------------------------------------


def test_removed_face_is_a_hole(sphere):
    res = check_mesh(sphere.copy_with(faces=sphere.faces[1:]))
    only(res, "3 open edges (1 hole)")
    assert res.boundary_edges == 3 and res.holes == 1


def test_two_holes_are_counted(sphere):
    # Two faces far apart: two separate holes.
    far = int(np.argmax(np.linalg.norm(sphere.vertices[sphere.faces[:, 0]] - sphere.vertices[sphere.faces[0, 0]],
                                       axis=1)))
    keep = np.ones(sphere.n_faces, bool)
    keep[[0, far]] = False
    res = check_mesh(sphere.copy_with(faces=sphere.faces[keep]))
    only(res, "6 open edges (2 holes)")


def test_flipped_face_is_inconsistent_winding(sphere):
    f = sphere.faces.copy()
    f[17] = f[17, ::-1]
    res = check_mesh(sphere.copy_with(faces=f))
    only(res, "1 face wound inconsistently")
    assert res.misoriented_edges == 3 and res.inconsistent_faces == 1


def test_flipped_patch_counts_the_minority(sphere):
    f = sphere.faces.copy()
    f[:40] = f[:40, ::-1]  # a patch (MC emits faces in spatial order)
    assert inconsistent_face_count(f, sphere.n_vertices) == 40
    f2 = sphere.faces[:, ::-1].copy()
    f2[:5] = sphere.faces[:5]  # the minority is the 5 unflipped faces
    assert inconsistent_face_count(f2, sphere.n_vertices) == 5


def test_duplicated_face(sphere):
    res = check_mesh(sphere.copy_with(faces=np.vstack([sphere.faces, sphere.faces[3:4]])))
    assert "1 duplicated face" in res.problems and res.duplicate_faces == 1
    # The copy also makes its three edges shared by three faces: reported too, truthfully.
    assert "3 non-manifold edges" in res.problems and not res.print_ready


def test_inside_out_sphere(sphere):
    res = check_mesh(sphere.copy_with(faces=sphere.faces[:, ::-1]))
    only(res, "inward-facing (negative volume)")
    assert res.volume_mm3 < 0 and res.inverted_shells == 1


def test_inverted_shell_beside_a_body_is_reported():
    a = mc_sphere(8.0)
    b = mc_sphere(5.0, center=CENTER + [30.0, 0, 0])
    mesh = Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces[:, ::-1] + a.n_vertices]))
    res = check_mesh(mesh)
    only(res, "1 inward-facing shell (negative volume)")
    assert res.shells == 2 and res.cavities == 0


def test_bow_tie_vertex():
    # Two tetrahedra touching at one vertex: closed, edge-manifold, but not a 2-manifold.
    t = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    tf = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    v = np.vstack([t, -t[1:]])  # second tetra mirrored through the shared vertex 0
    f2 = tf.copy() + 3
    f2[f2 == 3] = 0  # vertex 0 is shared
    f2 = f2[:, ::-1]  # point reflection flips orientation: re-wind outward
    mesh = Mesh(v, np.vstack([tf, f2]))
    res = check_mesh(mesh)
    only(res, "1 non-manifold vertex")
    assert res.nonmanifold_vertices == 1 and res.boundary_edges == 0 and res.shells == 1
    assert res.volume_mm3 == pytest.approx(2 / 6)


def test_degenerate_face(sphere):
    # Move a vertex onto the midpoint of the opposite edge of one of its faces:
    # still closed and manifold, one face has zero area.
    v = sphere.vertices.copy()
    a, b, c = sphere.faces[100]
    v[c] = 0.5 * (v[a] + v[b])
    mesh = sphere.copy_with(vertices=v)
    res = check_mesh(mesh)
    assert "1 degenerate face" in res.problems and res.degenerate_faces == 1
    # Its neighbours now touch along the edge a-b (c lies on it): real contacts,
    # reported as such, and only there.
    assert res.problems == ["1 degenerate face", f"{res.self_intersections} self-intersecting face pairs"]
    pairs = self_intersections(mesh.vertices, mesh.faces)
    near = np.any(np.isin(mesh.faces, [a, b, c]), axis=1)
    assert np.all(near[pairs].any(axis=1))


def test_interpenetrating_spheres_ring():
    a = mc_sphere(10.0)
    # Off-grid offset: the second sphere is sampled differently (a 12-voxel shift
    # would make terraces of both coincide exactly - duplicated faces after welding).
    b = mc_sphere(10.0, center=CENTER + [12.0, 0.31, -0.17])
    mesh = Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + a.n_vertices]))
    res = check_mesh(mesh)
    only(res, "self-intersecting face pairs")
    pairs = self_intersections(mesh.vertices, mesh.faces)
    assert len(pairs) == res.self_intersections > 50
    # Every pair is one face of each sphere, and both lie on the ring: the circle
    # x = 6 mm from the first centre, radius sqrt(100 - 36) = 8 mm, about the x axis.
    assert np.all((pairs[:, 0] < a.n_faces) & (pairs[:, 1] >= a.n_faces))
    cen = mesh.vertices[mesh.faces[pairs.ravel()]].mean(axis=1) - CENTER
    assert np.all(np.abs(cen[:, 0] - 6.0) < 1.0)
    assert np.all(np.abs(np.hypot(cen[:, 1], cen[:, 2]) - 8.0) < 1.0)
    # The ring is closed: the faces of sphere a involved go all the way round.
    ang = np.degrees(np.arctan2(cen[::2, 2], cen[::2, 1]))
    assert np.histogram(ang, bins=12, range=(-180, 180))[0].min() > 0


def test_empty_and_bad_meshes():
    only(check_mesh(Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))), "no faces")
    only(check_mesh(Mesh(np.eye(3), [[0, 1, 7]])), "face indices out of range")
    s = mc_sphere(6.0)
    v = s.vertices.copy()
    v[5] = np.nan
    res = check_mesh(s.copy_with(vertices=v))
    assert "1 vertex with non-finite coordinates" in res.problems and not res.print_ready


def test_multi_body_list_and_json():
    a, b = mc_sphere(6.0), mc_sphere(4.0, center=CENTER + 30)
    out = check_mesh([a.copy_with(name="skull"), b.copy_with(faces=b.faces[1:], name="jaw")])
    assert [r.name for r in out] == ["skull", "jaw"]
    assert out[0].print_ready and not out[1].print_ready
    d = json.loads(json.dumps(out[1].to_dict()))
    assert d["print_ready"] is False and d["boundary_edges"] == 3 and d["faces"] == b.n_faces - 1
    assert set(("faces", "vertices", "shells", "volume_mm3", "area_mm2", "bbox_mm", "problems")) <= set(d)


def _corner_graph_nonmanifold_vertices(f, nv):
    """Reference: corners (face, vertex) linked across each edge shared by two
    faces; a vertex whose corners form more than one component is non-manifold."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    m = len(f)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    q = np.repeat([0, 1, 2], m)  # corner index of he[:, 0] in its face; he[:, 1] is at (q + 1) % 3
    t = np.tile(np.arange(m), 3)
    key = np.minimum(he[:, 0], he[:, 1]) * nv + np.maximum(he[:, 0], he[:, 1])
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])  # consecutive half-edges of one edge
    i, j = order[same], order[same + 1]

    def corner(h, vert):
        qq = np.where(f[t[h], q[h]] == vert, q[h], (q[h] + 1) % 3)
        return 3 * t[h] + qq
    rows = np.r_[corner(i, he[i, 0]), corner(i, he[i, 1])]
    cols = np.r_[corner(j, he[i, 0]), corner(j, he[i, 1])]
    g = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(3 * m, 3 * m))
    _, lab = connected_components(g, directed=False)
    vert_of_corner = f.ravel()
    pairs = np.unique(np.c_[vert_of_corner, lab], axis=0)
    return int(np.count_nonzero(np.bincount(pairs[:, 0]) > 1))


def test_nonmanifold_vertex_count_matches_corner_graph(sphere):
    # The compiled per-vertex fan count agrees with an independent corner-graph formulation.
    rng = np.random.default_rng(3)
    for _ in range(5):
        keep = rng.random(sphere.n_faces) > 0.3  # ragged patches: many bow-ties
        f = sphere.faces[keep]
        n = topology_counts(f, sphere.n_vertices).nonmanifold_vertices
        ref = _corner_graph_nonmanifold_vertices(f, sphere.n_vertices)
        assert n == nonmanifold_vertices(f, sphere.n_vertices) == ref
        assert n > 20


@needs_admesh
def test_admesh_opens_good_mesh_as_one_manifold_part(sphere, tmp_path):
    rep = admesh_report(write_stl(sphere, tmp_path / "good.stl"))
    assert opens_as_single_manifold_part(rep), rep
    assert rep["facets"] == sphere.n_faces
    assert rep["volume_mm3"] == pytest.approx(check_mesh(sphere).volume_mm3, rel=1e-4)


@needs_admesh
def test_admesh_agrees_on_a_hole(sphere, tmp_path):
    rep = admesh_report(write_stl(sphere.copy_with(faces=sphere.faces[1:]), tmp_path / "hole.stl"))
    assert not opens_as_single_manifold_part(rep)
    assert rep["disconnected_facets"] == 3 and rep["facets_added"] == 1


# ----------------------------------------------------------------------------
# Narrow phase against an independent reference
# ----------------------------------------------------------------------------


def _lp_margin(p, q, shared=None):
    """Independent reference by linear programming on barycentric coordinates.

    Disjoint faces (shared None): the largest t such that a common point has
    every barycentric coordinate >= t in both faces (t > 0: interiors meet,
    t < 0: apart). Shared vertex (indices (i, j) of it in p and q): the
    largest weight 1 - lambda_i a common point can put away from it.
    """
    n = 7
    a_eq = np.zeros((5, n))
    a_eq[:3, :3] = p.T
    a_eq[:3, 3:6] = -q.T
    a_eq[3, :3] = 1
    a_eq[4, 3:6] = 1
    b_eq = [0, 0, 0, 1, 1]
    c = np.zeros(n)
    c[6] = -1
    if shared is None:
        a_ub = np.zeros((6, n))
        for k in range(6):
            a_ub[k, k], a_ub[k, 6] = -1, 1
        res = linprog(c, a_ub, np.zeros(6), a_eq, b_eq, bounds=[(-10, 10)] * 6 + [(-10, 10)], method="highs")
    else:
        i, j = shared
        a_ub = np.zeros((2, n))
        a_ub[0, i], a_ub[0, 6] = 1, 1  # lambda_i + s <= 1
        a_ub[1, 3 + j], a_ub[1, 6] = 1, 1
        res = linprog(c, a_ub, [1, 1], a_eq, b_eq, bounds=[(0, 1)] * 6 + [(0, 1)], method="highs")
    return -res.fun if res.status == 0 else -np.inf


def test_narrow_phase_basic_cases():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0],  # 0-2: T in z = 0
                  [0.5, 0.5, -1], [0.5, 0.5, 1], [3, 3, 1],  # 3-5: pierces T
                  [0.5, 0.5, 0.5], [1, 0.5, 1], [0.5, 1, 1],  # 6-8: above T
                  [0.2, 0.2, 0], [3, 0.2, 0], [0.2, 3, 0],  # 9-11: coplanar, overlapping
                  [5, 5, 0], [6, 5, 0], [5, 6, 0],  # 12-14: coplanar, apart
                  [1, 1, 0], [1, 1, 1], [2, 2, 1],  # 15-17: touches T's hypotenuse at (1, 1, 0)
                  [-1, -1, 0.0], [0, -1, 0], [1, 1, 1]], float)  # 18-20
    t = [0, 1, 2]
    assert triangles_intersect(v, t, [3, 4, 5])
    assert not triangles_intersect(v, t, [6, 7, 8])
    assert triangles_intersect(v, t, [9, 10, 11])
    assert not triangles_intersect(v, t, [12, 13, 14])
    assert triangles_intersect(v, t, [15, 16, 17])  # touching counts for non-adjacent faces
    # Shared vertex 0: a face through the interior of T's angle pierces it...
    assert triangles_intersect(v, t, [0, 3, 5])
    # ...a face leaving vertex 0 on the other side does not.
    assert not triangles_intersect(v, t, [0, 18, 19])
    assert not triangles_intersect(v, t, [0, 19, 20])
    # Shared edge 0-1: fold-over (coplanar, same side) vs. ordinary neighbours.
    w = np.vstack([v, [[1, 1, 0], [1, -1, 0], [1, 1, 1]]])  # 21, 22, 23
    assert triangles_intersect(w, t, [1, 0, 21])
    assert not triangles_intersect(w, t, [1, 0, 22])
    assert not triangles_intersect(w, t, [1, 0, 23])
    # Coincident positions with different indices count as shared.
    u = np.vstack([v, v[:1]])  # 24 is a copy of vertex 0
    assert not triangles_intersect(u, t, [len(u) - 1, 19, 20])


def test_nearly_collinear_edges_are_not_a_false_pair():
    # Regression, from a smoothed + decimated CT bone: two faces 5 degrees apart
    # whose long edges lie on one line (to 1e-10 mm) with a 2.5 mm gap between
    # them. The 3-D line test is degenerate here; the 2-D path must see the gap.
    v = np.array([[-1.9165400252466638, 21.32830069539602, -24.820079336809275],
                  [-1.9165400253040024, 21.328300695443733, -9.644018359047088],
                  [-2.583085630313668, 20.963411465162885, -11.325123935108234],
                  [-1.9165400253040028, 21.328300695443733, -4.644018359047085],
                  [-1.9165400253040032, 21.328300695443733, -7.144018359047085],
                  [-1.24972088479328, 21.617309649300275, -12.05198199583798]])
    assert _lp_margin(v[:3], v[3:]) < -0.1  # clearly apart
    assert not triangles_intersect(v, [0, 1, 2], [3, 4, 5])
    # Let the edges overlap along the line (z -12 .. -9.6): a contact, reported.
    w = v.copy()
    w[4, 2] = -12.0
    assert triangles_intersect(w, [0, 1, 2], [3, 4, 5])
    # Same family, from a filled + hollowed CT: exactly coplanar faces sharing a
    # vertex, their far edges on one line with a gap. Area-based 2-D tolerances
    # gave inconsistent signs here; distance-based ones see the gap.
    u = np.array([[5.3298280541441185, 17.916832302954912, -9.421088069987231],
                  [5.329828054092175, 17.916832302991644, -22.097275591202234],
                  [5.606343153495123, 17.249634080568583, -11.097419705911756],
                  [5.329828054144117, 17.916832302954912, 4.172661930012766],
                  [5.329828054144117, 17.916832302954912, -6.921088069987231]])
    assert _lp_margin(u[[0, 1, 2]], u[[3, 4, 2]], shared=(2, 2)) < 1e-9  # they meet only at the shared vertex
    assert not triangles_intersect(u, [0, 1, 2], [3, 4, 2])
    u2 = u.copy()
    u2[4, 2] = -12.0  # now the wedges overlap
    assert _lp_margin(u2[[0, 1, 2]], u2[[3, 4, 2]], shared=(2, 2)) > 1e-3
    assert triangles_intersect(u2, [0, 1, 2], [3, 4, 2])


def test_narrow_phase_matches_linear_programming():
    rng = np.random.default_rng(11)
    checked = {"disjoint": [0, 0], "shared": [0, 0]}
    for trial in range(400):
        p = rng.normal(size=(3, 3))
        q = rng.normal(size=(3, 3)) + rng.normal(scale=0.5, size=3)
        if trial % 2:
            q[0] = p[0]  # share vertex 0
            margin = _lp_margin(p, q, shared=(0, 0))
            if 1e-9 < margin < 1e-3:
                continue  # too close to touching to be a fair test of either method
            truth = margin >= 1e-3
            v = np.vstack([p, q[1:]])
            got = triangles_intersect(v, [0, 1, 2], [0, 3, 4])
            key = "shared"
        else:
            margin = _lp_margin(p, q)
            if abs(margin) < 1e-6:
                continue
            truth = margin > 0
            got = triangles_intersect(np.vstack([p, q]), [0, 1, 2], [3, 4, 5])
            key = "disjoint"
        assert got == truth, (trial, margin, p, q)
        checked[key][int(truth)] += 1
    # Both outcomes well represented for both kinds of pair.
    assert min(min(c) for c in checked.values()) >= 30, checked


def test_two_icospheres_against_brute_force():
    import trimesh

    s = trimesh.creation.icosphere(2, radius=10.0)
    v = np.vstack([s.vertices, s.vertices + [12.0, 0.5, 0.3]])
    f = np.vstack([s.faces, s.faces + len(s.vertices)])
    got = {tuple(p) for p in self_intersections(v, f)}
    # Reference: every cross pair with overlapping boxes, classified by LP.
    tri = v[f]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    n = len(s.faces)
    want, unsure = set(), set()
    for i in range(n):
        js = np.flatnonzero(np.all((lo[n:] <= hi[i]) & (hi[n:] >= lo[i]), axis=1)) + n
        for j in js:
            m = _lp_margin(tri[i], tri[j])
            if m > 1e-6:
                want.add((i, j))
            elif m > -1e-6:
                unsure.add((i, j))
    assert len(want) > 40
    assert want <= got and got <= want | unsure
    assert count_self_intersections(v, f) == len(got)
    assert len(self_intersections(v, f, max_pairs=5)) == 5


def test_canonical_ids_merge_exact_duplicates_only():
    v = np.array([[0, 0, 0], [1, 2, 3], [0, 0, 0], [-0.0, 0, 0], [1, 2, 3 + 1e-12]])
    assert canonical_vertex_ids(v).tolist() == [0, 1, 0, 0, 4]


def test_unwelded_soup_is_checked_as_welded(sphere):
    # Every face with its own three vertices (an STL soup): neighbours only share positions.
    v = sphere.vertices[sphere.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    assert count_self_intersections(v, f) == 0
    assert count_self_intersections(v, f, weld=False) > sphere.n_faces  # every neighbour "touches"
    res = check_mesh(Mesh(v, f))
    assert res.print_ready, res.problems
    assert res.welded_vertices == len(v) - sphere.n_vertices


def test_coincident_faces_of_two_shells_are_duplicates(sphere):
    # Two copies of one sphere with separate vertices: after welding, every face is doubled.
    mesh = Mesh(np.vstack([sphere.vertices, sphere.vertices]),
                np.vstack([sphere.faces, sphere.faces + sphere.n_vertices]))
    res = check_mesh(mesh)
    assert res.duplicate_faces == sphere.n_faces and not res.print_ready


def test_smooth_field_mesh_has_no_intersections():
    # A gyroid capped by a ball (saddles everywhere), extracted from a float field on an oblique grid.
    n = 64
    a = _grid((n, n, n), OBLIQUE, CENTER)
    xyz = P.world_grid((n, n, n), a) - CENTER
    k = 2 * math.pi / 12.0
    g = (np.sin(k * xyz[..., 0]) * np.cos(k * xyz[..., 1]) + np.sin(k * xyz[..., 1]) * np.cos(k * xyz[..., 2])
         + np.sin(k * xyz[..., 2]) * np.cos(k * xyz[..., 0]))
    field = np.maximum(g, (np.linalg.norm(xyz, axis=-1) - 18.0) / 5.0).astype(np.float32)
    mesh = extract_surface(Volume(field, a, kind="distance"))
    assert mesh.n_faces > 20_000
    assert count_self_intersections(mesh.vertices, mesh.faces) == 0


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("MCUBE_BENCH"), reason="benchmark: set MCUBE_BENCH=1")
def test_million_face_timing():
    n = 200
    a = np.diag([0.7, 0.8, 1.1, 1.0])
    xyz = P.world_grid((n, n, n), a)
    xyz -= xyz.mean(axis=(0, 1, 2))
    k = 2 * math.pi / 22.0 / 0.8
    g = (np.sin(k * xyz[..., 0]) * np.cos(k * xyz[..., 1]) + np.sin(k * xyz[..., 1]) * np.cos(k * xyz[..., 2])
         + np.sin(k * xyz[..., 2]) * np.cos(k * xyz[..., 0]))
    field = np.maximum(g, (np.linalg.norm(xyz, axis=-1) - 64.0) / 8.0).astype(np.float32)
    mesh = extract_surface(Volume(field, a, kind="distance"))
    check_mesh(mesh)  # warm-up (first touches of the arrays)
    t0, c0 = time.perf_counter(), time.process_time()
    res = check_mesh(mesh)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"\ncheck_mesh: {mesh.n_faces} faces in {dt:.2f} s wall, {cpu:.2f} s CPU; problems: {res.problems}")
    assert mesh.n_faces > 900_000 and res.self_intersections == 0
    assert dt < 30.0


def test_any_tree_order_gives_the_same_check():
    """check_mesh(tree_order=...) only changes the search tree: same pairs, cavities and verdict; bad orders ignored."""
    from meshes import octahedron_with_cavity

    solid = octahedron_with_cavity()
    v, f = solid.vertices, solid.faces
    crossing = Mesh(np.concatenate([v, v[:6] + [1.5, 0.3, 0.2]]), np.concatenate([f, f[:8] + len(v)]))
    ref = check_mesh(crossing, locate=True)
    assert ref.self_intersections > 0 and ref.cavities == 1
    rng = np.random.default_rng(7)
    m = crossing.n_faces
    dup = np.arange(m)
    dup[1] = 0
    for order in (rng.permutation(m), np.arange(m)[::-1], dup, np.arange(m - 1), np.arange(m) + 1):
        got = check_mesh(crossing, locate=True, tree_order=order)
        assert np.array_equal(got.intersecting_pairs, ref.intersecting_pairs)
        assert (got.problems, got.cavities, got.inverted_shells) == (ref.problems, ref.cavities, ref.inverted_shells)
        assert np.array_equal(got.bad_faces, ref.bad_faces)
    assert np.array_equal(check_mesh(crossing, locate=True, tree_order=dup).tree_order, ref.tree_order)
