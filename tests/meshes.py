"""Meshes and measuring helpers shared by the stage tests (smooth, decimate, clean, guard).

Everything here is independent of the code under test where it measures:
distances are brute force (Ericson's closest point), topology comes from
mcube.mesh.topology, volumes from the divergence theorem.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from mcube.model import Mesh, Volume
from mcube.stages.extract import extract_surface
from mcube.mesh.measure import signed_volume, surface_area
from mcube.mesh.topology import edge_stats, nonmanifold_vertices
from phantoms import centered_affine, rotation, sphere_sdf, world_grid


def closed_manifold(mesh: Mesh) -> bool:
    es = edge_stats(mesh.faces, mesh.n_vertices)
    return (es.closed and es.edge_manifold and es.oriented
            and nonmanifold_vertices(mesh.faces, mesh.n_vertices) == 0)


def vol(mesh):
    return signed_volume(mesh.vertices, mesh.faces)


def area(mesh):
    return surface_area(mesh.vertices, mesh.faces)


def mask_mesh(mask_fn, shape, spacing, center, rot=None):
    a = centered_affine(shape, spacing, center, rot=rot)
    mask = mask_fn(world_grid(shape, a)).astype(np.uint8)
    return extract_surface(Volume(mask, a, kind="mask"))


def sdf_mesh(field_fn, shape, spacing, center, rot=None):
    a = centered_affine(shape, spacing, center, rot=rot)
    return extract_surface(Volume(field_fn(world_grid(shape, a)).astype(np.float32), a, kind="distance"))


def _tri_d2(P, A, B, C):
    """Brute-force squared point-triangle distance (Ericson), broadcasting - independent of mcube."""
    ab, ac, ap = B - A, C - A, P - A
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = P - B
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = P - C
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(all="ignore"):
        den = va + vb + vc
        q = A + ab * (vb / den)[..., None] + ac * (vc / den)[..., None]
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None], B + (C - B) * t[..., None], q)
        t = d2 / (d2 - d6)
        q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], A + ac * t[..., None], q)
        t = d1 / (d1 - d3)
        q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], A + ab * t[..., None], q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[..., None], C, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[..., None], B, q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[..., None], A, q)
    return ((P - q) ** 2).sum(-1)


def capped_distance(P, mesh, cap):
    """Exact point-to-mesh distance where it is <= ``cap`` (else inf), by brute force on nearby faces."""
    from scipy.spatial import cKDTree

    V, F = mesh.vertices, mesh.faces
    tri = V[F]
    cen = tri.mean(axis=1)
    R = np.linalg.norm(tri - cen[:, None], axis=2).max()
    near = cKDTree(cen).query_ball_point(P, cap + R)
    out = np.full(len(P), np.inf)
    for i, fs in enumerate(near):
        if fs:
            t = tri[fs]
            d = np.sqrt(_tri_d2(P[i][None], t[:, 0], t[:, 1], t[:, 2]).min())
            out[i] = d if d <= cap else np.inf
    return out


def random_surface_points(mesh, n, rng):
    V, F = mesh.vertices, mesh.faces
    w = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    f = rng.choice(len(F), n, p=w / w.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    u, v, t = 1 - r1, r1 * (1 - r2), r1 * r2
    return V[F[f, 0]] * u[:, None] + V[F[f, 1]] * v[:, None] + V[F[f, 2]] * t[:, None]


def ct_like_bone(seed=0) -> Volume:
    """int16 'CT' of a wavy cortical tube with end plates, a marrow cavity, a 1.2 mm fin and noise.

    At iso 300 its surface has an outer shell, marrow walls, a thin fin and
    ~1100 noise specks: the cases that make plain quadric decimation tear.
    """
    shape, sp = (72, 72, 48), (0.7, 0.7, 1.0)
    a = centered_affine(shape, sp, (12, -30, 100), rot=rotation(10, 5, 20))
    p = world_grid(shape, a) - np.array([12.0, -30.0, 100.0])
    r = np.hypot(p[..., 0], p[..., 1])
    R = 14 + 1.5 * np.sin(p[..., 2] / 4.0)
    cortex = (r < R) & (r > R - 2.5) & (np.abs(p[..., 2]) < 20)
    plates = (r < R) & (np.abs(np.abs(p[..., 2]) - 19) < 1.2)
    fin = (np.abs(p[..., 1]) < 0.6) & (p[..., 0] > R) & (p[..., 0] < R + 8) & (np.abs(p[..., 2]) < 15)
    hu = np.where(cortex | plates | fin, 1200.0, np.where(r < R, 150.0, 0.0))
    hu = ndimage.gaussian_filter(hu, 0.8) + np.random.default_rng(seed).normal(0, 90, shape)
    return Volume(np.round(hu).astype(np.int16), a)


def terraced_sphere_case():
    """Binary-mask sphere, r = 15 voxels in-plane, anisotropic 0.7 x 0.7 x 1.2 mm, oblique grid."""
    R = 15 * 0.7
    c = (5.0, -7.0, 20.0)
    m = mask_mesh(lambda x: sphere_sdf(x, c, R) < 0, (38, 38, 24), (0.7, 0.7, 1.2), c, rot=rotation(0, 0, 17))
    return m, R, np.asarray(c)


def octahedron(r: float, outward: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of an octahedron of circumradius ``r`` about the origin (outward or inward wound)."""
    v = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]], dtype=np.float64)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
                 dtype=np.int64)
    return v, (f if outward else f[:, ::-1].copy())


def octahedron_with_cavity() -> Mesh:
    """An octahedron with an octahedral cavity: two shells, one inward-facing (the cavity path of the check)."""
    v0, f0 = octahedron(2.0)
    v1, f1 = octahedron(1.0, outward=False)
    return Mesh(np.concatenate([v0, v1]), np.concatenate([f0, f1 + len(v0)]))
