"""After the surface-nets pass: volume matching and the crossing guard.

* **Volume matching.** Smoothing moves each label's volume a little (lambda|mu
  keeps low frequencies, but specks, thin parts and ragged boundaries lose
  or gain). Each selected label L gets an offset d_L along its surface
  normals: a vertex moves by the area-weighted sum over its quads of
  ``(d_front - d_back) N_q / sum |N_q|`` (background and unselected labels
  have d = 0), so every shared vertex stays shared and two labels' common
  boundary moves as one. The offsets solve the linear system ``K d =
  voxel volume - mesh volume`` (K from the vertices' label area vectors,
  conjugate gradients in plain numpy). The first Newton step moves every
  label; the later ones (VOLUME_STEPS in all) only the labels still more
  than VOLUME_RTOL off, which after the first are a few small ones, so they
  solve only those labels' block of K and move only the vertices on their
  quads. Steps stop when every label of at least MIN_MATCHED_VOXELS voxels
  is within VOLUME_RTOL (specks smaller than that keep what smoothing made
  of them).
* **Crossing guard.** Split and fat cells are where sheets meet at a point
  or an edge; smoothing moves each sheet on its own and, rarely, through
  another (a label one voxel thick pinched between two others). The
  triangles on each such cell are tested against each other (except pairs
  on one copy's own fan, which can only fold that one sheet, as anywhere
  else on the mesh, and which the full check of every written mesh sees);
  around a crossing the extracted positions come back, a ring wider each
  round, until nothing crosses. The unsmoothed surface needs only this local test
  (see :meth:`mcube.stages.surface_nets.LabelSurfaces.check`).
"""
from __future__ import annotations

import numpy as np

from ..native import F64, I32, I64, U8, i64, kernel, parallel
from numpy.ctypeslib import ndpointer

U16 = ndpointer(dtype=np.uint16, flags="C_CONTIGUOUS")

#: Volume matching stops when every matched label is within this relative error.
VOLUME_RTOL = 5e-3
VOLUME_STEPS = 3
#: Labels smaller than this (voxels) are not offset: specks that smoothing shrinks stay so.
MIN_MATCHED_VOXELS = 64
#: Rounds of the crossing guard (each puts back one ring more).
GUARD_ROUNDS = 6
#: Sums over the mesh are split into this many chunks whatever the thread count
#: (the same floating-point result on any machine).
_CHUNKS = 8
#: Up to this many labels the volume system is a dense matrix (else scipy.sparse).
_DENSE_MAX = 2048

_label_volumes = kernel("sn_label_volumes", [F64, I32, U16, F64, i64, i64, F64])
_quad_areas = kernel("sn_quad_areas", [F64, I32, i64, i64, F64])
_volume_matrix = kernel("sn_volume_matrix", [F64, U16, I64, I32, U8, i64, i64, i64, I64, F64, i64], i64)
_offset = kernel("sn_offset", [F64, F64, U16, I64, I32, U8, F64, i64, i64])
_offset_some = kernel("sn_offset_some", [F64, F64, U16, I64, I32, U8, F64, I32, i64])
_vertex_triangles = kernel("sn_vertex_triangles", [I32, i64, i64, U8, I64, I32, i64], i64)
_guard_pairs = kernel("sn_guard_pairs", [F64, I32, i64, i64, I64, I32, I64, I32, i64, i64, I32, i64], i64)


def volumes(V, T, dense, nlab, o=None):
    """Per dense label (0 = other): signed volume of its triangles, triple
    products taken about o (default: a vertex; near the mesh keeps digits)."""
    if o is None:
        o = V[len(V) // 2] if len(V) else np.zeros(3)
    o = np.ascontiguousarray(o, dtype=np.float64)

    def part(a, b):
        out = np.zeros(nlab + 1)
        _label_volumes(V, T, dense, o, a, b, out)
        return out

    # fixed chunks, summed in order: the same result on any number of threads
    acc = np.zeros(nlab + 1)
    for p in parallel(part, len(T), min_items=1 << 16, chunks=_CHUNKS):
        acc += p
    return acc / 6.0


def _volume_matrix_of(N, qlab, start, inc, vflag, nvs, nlab):
    """The (nlab+1)^2 matrix K of sn_volume_matrix (dV = K d), symmetric: dense
    for up to _DENSE_MAX labels, else scipy.sparse."""

    def part(a, b):
        cap = 4 * (nlab + 1) + 1024
        while True:
            key = np.empty(cap, np.int64)
            val = np.empty(cap, np.float64)
            n = _volume_matrix(N, qlab, start, inc, vflag, nlab, a, b, key, val, cap)
            if n == -2:
                raise MemoryError("surface nets: out of memory")
            if n >= 0:
                return key[:n], val[:n]
            cap *= 4

    parts = parallel(part, nvs, min_items=1 << 15, chunks=_CHUNKS)
    key = np.concatenate([p[0] for p in parts])
    val = np.concatenate([p[1] for p in parts])
    m, l = key // (nlab + 1), key % (nlab + 1)
    off = m != l
    rows = np.concatenate([m, l[off]])
    cols = np.concatenate([l, m[off]])
    vals = np.concatenate([val, val[off]])
    if nlab + 1 <= _DENSE_MAX:
        K = np.bincount(rows * (nlab + 1) + cols, weights=vals, minlength=(nlab + 1) ** 2)
        return K.reshape(nlab + 1, nlab + 1)
    from scipy.sparse import coo_matrix

    return coo_matrix((vals, (rows, cols)), shape=(nlab + 1, nlab + 1)).tocsr()


def _solve_spd(K, b, rtol=1e-10, maxiter=None):
    """x with K x = b for a small symmetric positive (semi)definite K (dense
    or scipy.sparse): conjugate gradients with a Jacobi preconditioner, in
    elementwise numpy only (a BLAS call - dot, matmul, solve - leaves
    OpenBLAS threads spinning on the CPU for a while afterwards)."""
    dense = isinstance(K, np.ndarray)
    diag = np.diagonal(K) if dense else K.diagonal()
    inv = np.where(diag > 0, 1.0 / np.where(diag > 0, diag, 1.0), 0.0)

    def mul(p):
        return (K * p).sum(axis=1) if dense else K @ p

    x = np.zeros_like(b)
    r = b.copy()
    z = inv * r
    p = z.copy()
    rz = float((r * z).sum())
    stop = rtol * float(np.sqrt((b * b).sum()))
    for _ in range(maxiter or 4 * len(b) + 10):
        if np.sqrt(float((r * r).sum())) <= stop:
            break
        q = mul(p)
        pq = float((p * q).sum())
        if pq <= 0:
            break
        alpha = rz / pq
        x += alpha * p
        r -= alpha * q
        z = inv * r
        rz, rz_old = float((r * z).sum()), rz
        p = z + (rz / rz_old) * p
    return x


def match_volumes(V, T, tl, quad, qlab, start, inc, vflag, nvs, nlab, target, counts, sign, dmax, place):
    """Offsets per label (Newton steps on the linear map K, applied to V in
    place) until each label of at least MIN_MATCHED_VOXELS voxels has its
    voxel volume."""
    active = np.flatnonzero(counts >= MIN_MATCHED_VOXELS) + 1
    if not len(active):
        return V, 0
    nq = len(quad)
    N = np.empty((nq, 3))
    parallel(lambda a, b: _quad_areas(V, quad, a, b, N), nq, min_items=1 << 16)
    K = _volume_matrix_of(N, qlab, start, inc, vflag, nvs, nlab)
    K = K[np.ix_(active, active)] if isinstance(K, np.ndarray) else K[active][:, active].tocsr()
    steps = 0
    for steps in range(1, VOLUME_STEPS + 1):
        vol = volumes(V, T, tl, nlab)
        err = (target - vol)[active]
        miss = np.abs(err) > VOLUME_RTOL * target[active]
        if not miss.any():
            steps -= 1
            break
        d = np.zeros(nlab + 1)
        if steps == 1:  # every matched label moves
            d[active] = sign * np.clip(_solve_spd(K, err), -dmax, dmax)
            parallel(lambda a, b: _offset(V, N, qlab, start, inc, vflag, d, a, b), nvs, min_items=1 << 15)
        else:
            # Later steps move only the labels still off (after the first
            # step, a few small ones), along the same normals: their block of
            # K, and only the vertices on their quads.
            sub = np.flatnonzero(miss)
            Ks = K[np.ix_(sub, sub)] if isinstance(K, np.ndarray) else K[sub][:, sub].tocsr()
            d[active[sub]] = sign * np.clip(_solve_spd(Ks, err[sub]), -dmax, dmax)
            moving = np.zeros(nlab + 1, bool)
            moving[active[sub]] = True
            on = moving[qlab[:, 0]] | moving[qlab[:, 1]]
            verts = np.unique(quad[on]).astype(np.int32)
            _offset_some(V, N, qlab, start, inc, vflag, d, verts, len(verts))
        place(V)
    return V, steps


def crossings(V, T, vts, vt, gs, gv, nvs=0):
    """Crossing triangle pairs (K, 2) around the vertex groups (gs, gv).

    With ``nvs`` (vertices below it are smoothed ones, so a group's vertex
    below it is a split cell's copy), pairs on one copy's own fan are left
    out: they can only fold that sheet, as anywhere else on the mesh (which
    the full check of every written mesh sees), while the guard is for sheets
    crossing each other. Without it every pair is tested (the unsmoothed
    surface's verdict).
    """
    ng = len(gs) - 1
    if ng <= 0:
        return np.zeros((0, 2), np.int32)

    def part(a, b):
        cap = 64
        while True:
            out = np.empty((cap, 2), np.int32)
            n = _guard_pairs(V, T, len(T), nvs, vts, vt, gs, gv, a, b, out, cap)
            if n < 0:
                raise MemoryError("surface nets: out of memory")
            if n <= cap:
                return out[:n]
            cap = n

    pairs = np.concatenate(parallel(part, ng, min_items=1 << 10))
    return np.unique(pairs, axis=0) if len(pairs) else pairs


def _groups(keys: np.ndarray, verts: np.ndarray):
    """CSR (starts, vertices) of vertices grouped by equal consecutive keys."""
    if not len(verts):
        return np.zeros(1, np.int64), np.zeros(0, np.int32)
    cut = np.flatnonzero(np.diff(keys)) + 1
    gs = np.concatenate([[0], cut, [len(verts)]]).astype(np.int64)
    return gs, np.ascontiguousarray(verts, dtype=np.int32)


def cell_groups(nvs, nv, tv_anchor, vflag, vcell):
    """The copies of each split cell and the extra vertices of each fat cell,
    grouped per cell: (CSR starts, vertex ids)."""
    copies = np.flatnonzero((vflag & 3) == 2)
    verts = np.concatenate([copies, np.arange(nvs, nv)])
    cells = vcell[np.concatenate([copies, tv_anchor]).astype(np.int64)].astype(np.int64)
    keys = (cells[:, 0] * (1 << 21) + cells[:, 1]) * (1 << 21) + cells[:, 2]
    order = np.argsort(keys, kind="stable")
    return _groups(keys[order], verts[order])


def _gather(starts, values, keys):
    """values[starts[k]:starts[k + 1]] for every k of keys, concatenated (CSR lists)."""
    lo, hi = starts[keys], starts[keys + 1]
    n = hi - lo
    total = int(n.sum())
    if not total:
        return values[:0]
    first = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
    return values[first + np.arange(total)]


def guard(V, T, nvs, tv_anchor, groups, raw_pos, M, tvec, place, quad, start, inc):
    """Put back the unsmoothed positions where smoothing made sheets cross.

    Split and fat cells are where sheets meet at a point or an edge;
    smoothing moves each on its own and, rarely, through another. The
    triangles on each split cell's copies, and on each fat cell's extra
    vertices, are tested against each other; the vertices of crossing
    triangles, and a ring around them growing each round, go back to their
    extracted positions (which cannot cross: every 2x2x2 configuration is
    checked), until none cross. Rings grow through the quads (start, inc:
    vertex -> quad corner incidence; an extra vertex counts as its fat cell's
    centre, whose quads carry every triangle of the cell), so only the
    groups' vertices need their triangles listed. Returns (V, rounds,
    vertices put back).
    """
    gs, gv = groups
    if len(gs) <= 1:
        return V, 0, 0
    vts, vt = incidence(V, T, gv)

    def smoothing_ids(verts):
        """Vertices as smoothed ones: an extra vertex is its fat cell's centre."""
        return np.where(verts >= nvs, tv_anchor[np.maximum(verts - nvs, 0)], verts)

    def quad_ring(verts):
        """The corners of the quads on any of the given smoothed vertices."""
        return np.unique(quad[_gather(start, inc, verts) >> 2].ravel())

    back = np.zeros(nvs, bool)
    rounds = 0
    for rounds in range(1, GUARD_ROUNDS + 1):
        pairs = crossings(V, T, vts, vt, gs, gv, nvs)
        if not len(pairs):
            return V, rounds - 1, int(back.sum())
        hit = np.unique(smoothing_ids(T[pairs.ravel()].ravel()))
        for _ in range(rounds):  # grow: one ring more each round
            hit = np.union1d(hit, quad_ring(hit))
        new = hit[~back[hit]]
        back[hit] = True
        p = raw_pos[new].astype(np.float64)
        V[new] = p[:, :1] * M[:, 0] + p[:, 1:2] * M[:, 1] + p[:, 2:] * M[:, 2] + tvec  # (no BLAS call)
        place(V)
        # check again around the groups that touch a put-back vertex or its ring
        near = np.zeros(nvs, bool)
        near[new] = True
        near[quad_ring(new)] = True
        sel = np.flatnonzero(np.add.reduceat(near[smoothing_ids(gv)].astype(np.int64), gs[:-1]) > 0)
        gv = np.ascontiguousarray(_gather(gs, gv, sel), dtype=np.int32)
        gs = np.concatenate([[0], np.cumsum(gs[sel + 1] - gs[sel])]).astype(np.int64)
        if len(gs) <= 1:
            break
    return V, rounds, int(back.sum())


def incidence(V, T, verts):
    """Vertex -> triangle incidence (CSR starts over all vertices, triangle
    ids) of the given vertices (the others get empty lists)."""
    want = np.zeros(len(V), np.uint8)
    want[verts] = 1
    vts = np.empty(len(V) + 1, np.int64)
    cap = 12 * len(verts) + 64
    while True:
        vt = np.empty(cap, np.int32)
        n = _vertex_triangles(T, len(T), len(V), want, vts, vt, cap)
        if n < 0:
            raise MemoryError("surface nets: out of memory")
        if n <= cap:
            return vts, vt[:n]
        cap = n
