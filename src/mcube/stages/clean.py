"""Component cleanup and degenerate-face repair.

Components are found on the vertex graph (:func:`mcube.mesh.topology.face_components`)
and measured in C passes over the faces (signed volume about each
component's centroid, bounding box, largest face; src/mcube/native/clean.c). A
component with negative signed volume is the inner wall of a hollow object -
the marrow cavity of a bone, a sinus inside the skull: its triangles face
into the cavity. It is never judged on its own: it is grouped with the
innermost outward shell that encloses it (ray parity of one of its points
against the candidate shells), and an *object* is an outer shell plus the
cavity walls inside it. ``keep_largest`` and ``min_volume_mm3`` act on
objects, by their net (material) volume, so keeping the largest bone keeps
its marrow wall and removing specks never fills a cavity.
"""
from __future__ import annotations

import ctypes
import logging

import numpy as np

from ..errors import UsageError
from ..model import Mesh
from ..native import F64, I64, i64, kernel
from ..mesh.topology import face_components, largest_span

log = logging.getLogger("mcube")


# ----------------------------------------------------------------------------
# Components
# ----------------------------------------------------------------------------


def component_volumes(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Signed enclosed volume (mm³) of each face component.

    Each component's triple products are taken about its own centroid, so a
    small speck far from the origin keeps its digits (and an open component's
    value does not depend on where the patient origin happens to be). One C
    pass for the centroids, one for the volumes: a few ms for 848 k faces,
    where the vectorised version took 0.2 s and 60 MB of temporaries.
    """
    n = int(n)
    vol = np.empty(n, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if _volumes(np.ascontiguousarray(vertices, dtype=np.float64), f, f.shape[0],
                np.ascontiguousarray(labels, dtype=np.int64), n, vol):
        raise MemoryError("component volumes: out of memory")
    return vol


_volumes = kernel("clean_component_volumes", [F64, I64, i64, I64, i64, F64], ctypes.c_int)
_parity = kernel("clean_ray_parity", [F64, i64, I64, F64, F64, I64, i64, i64, I64])


def ray_crossings(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, axis: int) -> np.ndarray:
    """Crossings of the ray from each point along +``axis`` with the triangles ``faces``.

    Triangles are projected on the plane normal to ``axis``; a point strictly
    inside a projection counts a crossing when the triangle lies ahead of it
    (edge-on triangles count nothing: their neighbours carry the crossing).
    The queries are sorted by their first in-plane coordinate so each
    triangle only visits the queries within its extent (C kernel).
    """
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    axis = int(axis)
    order = np.argsort(P[:, (axis + 1) % 3], kind="stable")
    qu = np.ascontiguousarray(P[order, (axis + 1) % 3])
    count = np.zeros(P.shape[0], dtype=np.int64)
    _parity(P, P.shape[0], order, qu, V, F, F.shape[0], axis, count)
    return count


def points_inside(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Whether each point lies inside the closed surface ``(vertices, faces)``.

    Ray parity along +x, +y and +z, decided by majority, so a ray grazing an
    edge (possible on the axis-aligned geometry of marching cubes) cannot
    flip the answer on its own.
    """
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if P.shape[0] == 0 or faces.shape[0] == 0:
        return np.zeros(P.shape[0], dtype=bool)
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    votes = sum((ray_crossings(P, V, F, ax) & 1) for ax in range(3))
    return votes >= 2


def _shell_stats(vertices, faces, labels, n):
    """Per component: bounding box (lo, hi) and its face of largest area (ties: the lowest index)."""
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    first = np.full(n, -1, dtype=np.int64)
    best = np.zeros(n)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    _shell_stats_c(np.ascontiguousarray(vertices, dtype=np.float64), f, f.shape[0],
                   np.ascontiguousarray(labels, dtype=np.int64), lo, hi, first, best)
    return lo, hi, first


_shell_stats_c = kernel("clean_shell_stats", [F64, I64, i64, I64, F64, F64, I64, F64])


def shell_parents(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, volumes: np.ndarray) -> np.ndarray:
    """For each component, the outward shell it is a cavity of (or -1).

    Positive components are outer shells (parent -1). A negative component is
    assigned to the smallest positive shell that contains one of its points
    and whose bounding box contains its own; with none it stays -1 (an
    inside-out or open piece, judged on its own).
    """
    n = volumes.size
    parent = np.full(n, -1, dtype=np.int64)
    neg = np.flatnonzero(volumes < 0)
    pos = np.flatnonzero(volumes > 0)
    if neg.size == 0 or pos.size == 0:
        return parent
    # One query point per cavity: the centroid of its largest face (on the
    # cavity wall, strictly inside the enclosing shell).
    lo, hi, first = _shell_stats(vertices, faces, labels, n)
    q_all = vertices[faces[first]].mean(axis=1)
    # Candidate pairs: positive shell whose box holds the cavity's box and is bigger.
    face_order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[face_order], np.arange(n + 1))
    for p in pos[np.argsort(volumes[pos])]:  # smallest first: the innermost wins
        fits = neg[(parent[neg] < 0)
                   & np.all(lo[neg] >= lo[p], axis=1) & np.all(hi[neg] <= hi[p], axis=1)
                   & (-volumes[neg] < volumes[p])]
        if fits.size == 0:
            continue
        shell = faces[face_order[starts[p]:starts[p + 1]]]
        inside = points_inside(q_all[fits], vertices, shell)
        parent[fits[inside]] = p
    return parent


def components(mesh: Mesh) -> dict:
    """Per-component and per-object figures (for cleanup and for the report).

    Returns
    -------
    dict with
        ``labels`` (face -> component), ``volumes`` (signed, mm³),
        ``parent`` (cavity -> its outer shell, else -1), ``object`` (component
        -> object id: its own id, or its parent's), ``object_volume`` (net
        volume per object id, 0 for cavities).
    """
    v, f = mesh.vertices, mesh.faces
    n, labels = face_components(f, mesh.n_vertices)
    vols = component_volumes(v, f, labels, n)
    parent = shell_parents(v, f, labels, vols)
    obj = np.where(parent >= 0, parent, np.arange(n))
    net = np.bincount(obj, weights=vols, minlength=n)
    net[parent >= 0] = 0.0
    return {"n": n, "labels": labels, "volumes": vols, "parent": parent, "object": obj, "object_volume": net}


def remove_components(mesh: Mesh, *, keep_largest: bool = False, min_volume_mm3: float = 0.0) -> Mesh:
    """Drop disconnected pieces: all but the largest object, and/or the small ones.

    Parameters
    ----------
    mesh : Mesh
    keep_largest : bool
        Keep only the object of largest |net volume| (outer shell minus its
        cavities), together with its cavity walls.
    min_volume_mm3 : float
        Drop objects whose |net volume| is below this (specks, noise).

    Returns
    -------
    Mesh
        The kept faces, unused vertices removed; label, name, colour and
        space carried over. Empty when nothing passes ``min_volume_mm3``.
    """
    if not np.isfinite(min_volume_mm3) or min_volume_mm3 < 0:
        raise UsageError(f"--min-volume must be a volume >= 0 in mm³, got {min_volume_mm3}")
    if mesh.is_empty or (not keep_largest and min_volume_mm3 <= 0):
        return mesh
    c = components(mesh)
    obj, net = c["object"], c["object_volume"]
    roots = np.flatnonzero(c["parent"] < 0)
    keep_obj = np.zeros(c["n"], dtype=bool)
    size = np.abs(net[roots])
    ok = size >= min_volume_mm3
    if keep_largest:
        if ok.any():
            keep_obj[roots[ok][np.argmax(size[ok])]] = True
    else:
        keep_obj[roots[ok]] = True
    keep_face = keep_obj[obj[c["labels"]]]
    n_drop = int(np.count_nonzero(keep_obj[roots] == 0))
    if n_drop:
        log.debug("components: kept %d of %d objects", roots.size - n_drop, roots.size)
    return _subset(mesh, keep_face)


def _subset(mesh: Mesh, keep_face: np.ndarray) -> Mesh:
    f = mesh.faces[keep_face]
    used = np.zeros(mesh.n_vertices, dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    normals = None if mesh.normals is None else mesh.normals[used]
    return mesh.copy_with(vertices=mesh.vertices[used], faces=remap[f], normals=normals)


# ----------------------------------------------------------------------------
# Degenerate faces
# ----------------------------------------------------------------------------


def drop_degenerate(mesh: Mesh, *, rel_eps: float = 1e-12) -> Mesh:
    """Repair zero-area triangles without opening the surface.

    Plain deletion of a zero-area triangle leaves a hole (its three edges
    lose a face), so each kind is repaired the way that keeps a closed mesh
    closed:

    * zero-length edges (needles): the two endpoints are merged - only
      vertices joined by an edge, never merely coincident ones, which would
      glue touching components into bow-ties; the triangles that become
      index-degenerate go with it;
    * caps (three distinct, collinear vertices): the long edge is flipped
      with its neighbouring triangle;
    * duplicated triangles: an opposite-wound pair (an internal double wall)
      cancels, same-wound copies are reduced to one.

    Parameters
    ----------
    mesh : Mesh
    rel_eps : float
        Zero length/area tolerance relative to the mesh's extent.

    Returns
    -------
    Mesh
    """
    V, F = mesh.vertices, mesh.faces.copy()
    if F.size == 0:
        return mesh
    scale = largest_span(V) or 1.0
    eps = rel_eps * scale
    F = _merge_zero_edges(V, F, eps)
    F = F[_distinct(F)]
    for _ in range(8):
        # same zero-area test as mcube.mesh.topology.degenerate_faces
        F, flipped = _flip_caps(V, F, rel_eps * scale * scale)
        if not flipped:
            break
    F = _cancel_duplicates(F)
    used = np.zeros(V.shape[0], dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    normals = None if mesh.normals is None else mesh.normals[used]
    return mesh.copy_with(vertices=V[used], faces=remap[F], normals=normals)


def _distinct(F):
    return (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])


def _merge_zero_edges(V, F, eps):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    d = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    z = e[(d <= eps) & (e[:, 0] != e[:, 1])]
    if z.size == 0:
        return F
    n = V.shape[0]
    g = coo_matrix((np.ones(len(z), np.int8), (z[:, 0], z[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    # representative: the smallest vertex id of each merged group
    rep = np.full(lab.max() + 1, n, dtype=np.int64)
    np.minimum.at(rep, lab, np.arange(n))
    return rep[lab][F]


def _flip_caps(V, F, area_eps):
    """Flip the long edge of each collinear triangle with its neighbour (independent ones per pass)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    area2 = np.einsum("ij,ij->i", cr, cr)
    caps = np.flatnonzero(area2 <= area_eps * area_eps)
    if caps.size == 0:
        return F, False
    # the long edge is opposite the vertex lying between the other two
    L = np.stack([np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1), np.linalg.norm(b - a, axis=1)], 1)
    opp = np.argmax(L[caps], axis=1)  # vertex index k: long edge is (k+1, k+2)
    k0 = F[caps, opp]
    k1 = F[caps, (opp + 1) % 3]
    k2 = F[caps, (opp + 2) % 3]
    # neighbour face holding the directed twin k2 -> k1
    nv = np.int64(V.shape[0])
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    he_face = np.tile(np.arange(F.shape[0]), 3)
    he_next = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])  # third vertex of that face
    keys = he[:, 0] * nv + he[:, 1]
    order = np.argsort(keys)
    sk = keys[order]
    want = k2 * nv + k1
    pos = np.searchsorted(sk, want)
    pos = np.minimum(pos, sk.size - 1)
    found = sk[pos] == want
    # a twin must be unique (manifold edge) and not itself a cap being flipped
    if found.any():
        nxt = np.minimum(pos + 1, sk.size - 1)
        found &= ~((sk[nxt] == want) & (nxt != pos))
    nb = np.where(found, he_face[order[pos]], -1)
    d = np.where(found, he_next[order[pos]], -1)
    sel = found & (d != k0)
    # independent flips only: no face touched twice in one pass
    touched = np.concatenate([caps[sel], nb[sel]])
    uniq, cnt = np.unique(touched, return_counts=True)
    clash = set(uniq[cnt > 1].tolist())
    sel_idx = [i for i in np.flatnonzero(sel) if caps[i] not in clash and nb[i] not in clash]
    if not sel_idx:
        return F, False
    s = np.asarray(sel_idx)
    F = F.copy()
    # cap (k0, k1, k2) with k0 on segment k1-k2... flip edge k1-k2 to k0-d
    F[caps[s]] = np.stack([k0[s], k1[s], d[s]], 1)
    F[nb[s]] = np.stack([k0[s], d[s], k2[s]], 1)
    return F, True


def _cancel_duplicates(F):
    """Opposite-wound copies of a triangle cancel; same-wound copies collapse to one."""
    s = np.sort(F, axis=1)
    # orientation parity of each face relative to its sorted order
    rot = np.argmin(F, axis=1)
    g = np.take_along_axis(F, (rot[:, None] + np.arange(3)) % 3, axis=1)  # smallest first, cyclic
    sign = np.where(g[:, 1] < g[:, 2], 1, -1)
    uniq, inv = np.unique(s, axis=0, return_inverse=True)
    inv = inv.ravel()
    if uniq.shape[0] == F.shape[0]:
        return F
    net = np.bincount(inv, weights=sign, minlength=uniq.shape[0])
    first = np.full(uniq.shape[0], -1, dtype=np.int64)
    # keep the first face of the winning orientation for each group
    for want in (1, -1):
        m = (sign == want)
        idx = np.flatnonzero(m)
        g_of = inv[idx]
        _, pos = np.unique(g_of, return_index=True)
        pick = idx[pos]
        grp = inv[pick]
        win = (np.sign(net[grp]) == want)
        first[grp[win]] = pick[win]
    keep = first[first >= 0]
    return F[np.sort(keep)]
