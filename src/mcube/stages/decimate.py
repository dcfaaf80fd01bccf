"""Quadric decimation that never tears a closed, manifold surface.

fast-simplification (Sven Forstmann's quadric simplifier) is fast but has no
link-condition check: it contracts edges whose endpoints share a third
neighbour, which pinches the surface into non-manifold edges and "pillows"
(two faces on the same three vertices). Measured on the 847 k-face bone
surface of ../shared/data/ct-pancreas at iso 300 (closed and manifold going
in): 438 non-manifold edges at 50 % reduction, 1775 at 90 %, plus duplicate
faces where small specks collapse completely.

The fix here keeps fast-simplification's choice and order of collapses (its
quadric error and threshold sweeps) but *replays* them on our own
connectivity, applying a collapse only when it is safe:

* the link condition (the endpoints share exactly the neighbours opposite the
  edge) - this is what preserves the 2-manifold topology;
* no collapse of an interior edge joining two boundary vertices, no vertex
  left with fewer than three neighbours (a tetrahedron would become a pillow);
* fast-simplification's own fold test (every moved face keeps its normal
  within ~78 degrees of its original normal, and is not a sliver).

Skipped collapses leave the mesh above its target, so the replay is followed
by another fast-simplification round on the (valid) result, replayed the same
way, until the target is met or no progress is made. Each round's result is
checked with :mod:`mcube.topology`; a mesh that fails the check is never
returned - the last valid one is, with a warning saying how far it got.

Every prefix of the accepted collapse sequence is itself a valid mesh, which
is how ``max_error_mm`` works: a bisection over that sequence with an exact
two-sided point-to-triangle distance on dense samples of both surfaces.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..model import Mesh
from ..topology import edge_stats, face_components, nonmanifold_vertices

log = logging.getLogger("mcube")

#: Collapses per round are capped at this many: more rounds are cheap (each
#: works on the already-reduced mesh) and the result is the same.
MAX_ROUNDS = 6
#: Largest reduction tried when only ``max_error_mm`` is given.
MAX_AUTO_REDUCTION = 0.99


@dataclass
class DecimationResult:
    """What :func:`decimate` did.

    Attributes
    ----------
    mesh : Mesh
        The decimated mesh (closed and manifold whenever the input was).
    faces_in, faces_out, target_faces : int
    reduction : float
        Achieved fraction of faces removed, ``1 - faces_out / faces_in``.
    max_error_mm : float or None
        Two-sided distance between input and output measured on dense
        samples, when ``max_error_mm`` was asked for.
    rounds : int
        fast-simplification rounds run.
    skipped_collapses : int
        Collapses proposed by fast-simplification and refused by the
        topology/fold checks.
    warnings : list of str
        One-line, user-facing notes (target not reached, input not manifold).
    """

    mesh: Mesh
    faces_in: int
    faces_out: int
    target_faces: int
    reduction: float
    max_error_mm: float | None = None
    rounds: int = 0
    skipped_collapses: int = 0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        """Report-ready summary (no mesh)."""
        return {
            "faces_in": self.faces_in,
            "faces_out": self.faces_out,
            "target_faces": self.target_faces,
            "reduction": round(self.reduction, 6),
            "max_error_mm": None if self.max_error_mm is None else round(self.max_error_mm, 6),
            "rounds": self.rounds,
            "skipped_collapses": self.skipped_collapses,
            "warnings": list(self.warnings),
        }


# ----------------------------------------------------------------------------
# The validated replay kernel (compiled with numba on first use).
# ----------------------------------------------------------------------------


def _replay_kernel(V, F, Q, coll, frozen, border0, target, fn0,
                   tol, spacing, V0, F0, rptr0, ridx0, head, tail, nxt0):  # pragma: no cover - compiled
    """Apply fast-simplification's collapses in order, skipping unsafe ones.

    Works on copies made by the caller: ``V`` (positions, updated), ``F``
    (faces, relabelled), ``Q`` (per-vertex quadrics, 10 coefficients).

    Every current vertex stands for a cluster of vertices of the original
    input ``(V0, F0)``: a linked list ``head[v] -> nxt0[...] -> ... ->
    tail[v]`` of original ids, merged on each collapse (updated in place).
    With a finite ``tol`` a collapse is also refused when it would move the
    surface farther than ``tol`` from the input (see :func:`_tol_check`;
    ``rptr0``/``ridx0``: input vertex -> faces).

    Returns ``(alive_faces, applied_mask, skip_reasons, border)``;
    ``skip_reasons`` counts refusals: stale (vertex already gone or frozen),
    not a manifold edge, link condition, boundary/valence, fold, non-finite,
    tolerance.
    """
    n = V.shape[0]
    m = F.shape[0]
    K = coll.shape[0]
    valive = np.ones(n, np.bool_)
    falive = np.ones(m, np.bool_)
    border = border0.copy()
    applied = np.zeros(K, np.bool_)
    reasons = np.zeros(7, np.int64)
    check_tol = tol < np.inf
    tol2 = tol * tol
    FAN = 256
    fan = np.empty((FAN, 3, 3))
    fanv = np.empty((FAN, 3), np.int64)
    # vertex -> incident faces, as slices of a growing reference array
    deg = np.zeros(n, np.int64)
    for f in range(m):
        for j in range(3):
            deg[F[f, j]] += 1
    vstart = np.zeros(n, np.int64)
    s = 0
    for v in range(n):
        vstart[v] = s
        s += deg[v]
    cap = 4 * 3 * m + 64
    refs = np.empty(cap, np.int64)
    vcount = np.zeros(n, np.int64)
    for f in range(m):
        for j in range(3):
            v = F[f, j]
            refs[vstart[v] + vcount[v]] = f
            vcount[v] += 1
    used = 3 * m
    mark = np.zeros(n, np.int64)
    stamp = 0
    n_alive = m
    p = np.zeros(3)
    for k in range(K):
        if n_alive <= target:
            break
        a = coll[k, 0]
        b = coll[k, 1]
        if a == b or not valive[a] or not valive[b] or frozen[a] or frozen[b]:
            reasons[0] += 1
            continue
        stamp += 3
        # Neighbours of a (without b), and the faces a and b share.
        n_a = 0
        n_shared = 0
        for r in range(vstart[a], vstart[a] + vcount[a]):
            f = refs[r]
            if not falive[f]:
                continue
            has_b = F[f, 0] == b or F[f, 1] == b or F[f, 2] == b
            if has_b:
                n_shared += 1
            for j in range(3):
                w = F[f, j]
                if w != a and w != b and mark[w] != stamp:
                    mark[w] = stamp
                    n_a += 1
        if n_shared == 0 or n_shared > 2:
            reasons[1] += 1
            continue
        n_common = 0
        n_only_b = 0
        for r in range(vstart[b], vstart[b] + vcount[b]):
            f = refs[r]
            if not falive[f]:
                continue
            for j in range(3):
                w = F[f, j]
                if w == a or w == b:
                    continue
                if mark[w] == stamp:
                    mark[w] = stamp + 1
                    n_common += 1
                elif mark[w] != stamp + 1 and mark[w] != stamp + 2:
                    mark[w] = stamp + 2
                    n_only_b += 1
        # Link condition for an edge: the common neighbours are exactly the
        # vertices opposite the edge (two inside, one on a boundary edge).
        if n_common != n_shared:
            reasons[2] += 1
            continue
        if n_shared == 2 and border[a] and border[b]:
            reasons[3] += 1
            continue
        union = n_a + n_only_b
        if union < (2 if (border[a] or border[b]) else 3):
            reasons[3] += 1
            continue
        # Target position: fast-simplification's calculate_error, verbatim.
        q0 = Q[a, 0] + Q[b, 0]
        q1 = Q[a, 1] + Q[b, 1]
        q2 = Q[a, 2] + Q[b, 2]
        q3 = Q[a, 3] + Q[b, 3]
        q4 = Q[a, 4] + Q[b, 4]
        q5 = Q[a, 5] + Q[b, 5]
        q6 = Q[a, 6] + Q[b, 6]
        q7 = Q[a, 7] + Q[b, 7]
        q8 = Q[a, 8] + Q[b, 8]
        q9 = Q[a, 9] + Q[b, 9]
        det = q0 * q4 * q7 + q2 * q1 * q5 + q1 * q5 * q2 - q2 * q4 * q2 - q0 * q5 * q5 - q1 * q1 * q7
        if det != 0.0 and not (border0[a] and border0[b]):
            # cofactor determinants exactly as SymetricMatrix::det(...)
            d1 = q1 * q5 * q8 + q3 * q4 * q7 + q2 * q6 * q5 - q3 * q5 * q5 - q1 * q6 * q7 - q2 * q4 * q8
            d2 = q0 * q5 * q8 + q3 * q1 * q7 + q2 * q6 * q2 - q3 * q5 * q2 - q0 * q6 * q7 - q2 * q1 * q8
            d3 = q0 * q4 * q8 + q3 * q1 * q5 + q1 * q6 * q2 - q3 * q4 * q2 - q0 * q6 * q5 - q1 * q1 * q8
            p[0] = -1.0 / det * d1
            p[1] = 1.0 / det * d2
            p[2] = -1.0 / det * d3
        else:
            best = np.inf
            for c in range(3):
                if c == 0:
                    x, y, z = V[a, 0], V[a, 1], V[a, 2]
                elif c == 1:
                    x, y, z = V[b, 0], V[b, 1], V[b, 2]
                else:
                    x = 0.5 * (V[a, 0] + V[b, 0])
                    y = 0.5 * (V[a, 1] + V[b, 1])
                    z = 0.5 * (V[a, 2] + V[b, 2])
                e = (q0 * x * x + 2 * q1 * x * y + 2 * q2 * x * z + 2 * q3 * x + q4 * y * y
                     + 2 * q5 * y * z + 2 * q6 * y + q7 * z * z + 2 * q8 * z + q9)
                if e <= best:
                    best = e
                    p[0], p[1], p[2] = x, y, z
        if not (np.isfinite(p[0]) and np.isfinite(p[1]) and np.isfinite(p[2])):
            reasons[5] += 1
            continue
        # Fold test on every face that survives the collapse and moves.
        bad = False
        for side in range(2):
            u = a if side == 0 else b
            o = b if side == 0 else a
            for r in range(vstart[u], vstart[u] + vcount[u]):
                f = refs[r]
                if not falive[f]:
                    continue
                if F[f, 0] == o or F[f, 1] == o or F[f, 2] == o:
                    continue
                j = 0
                if F[f, 1] == u:
                    j = 1
                elif F[f, 2] == u:
                    j = 2
                i1 = F[f, (j + 1) % 3]
                i2 = F[f, (j + 2) % 3]
                e1x, e1y, e1z = V[i1, 0] - p[0], V[i1, 1] - p[1], V[i1, 2] - p[2]
                e2x, e2y, e2z = V[i2, 0] - p[0], V[i2, 1] - p[1], V[i2, 2] - p[2]
                l1 = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
                l2 = math.sqrt(e2x * e2x + e2y * e2y + e2z * e2z)
                if l1 == 0.0 or l2 == 0.0:
                    bad = True
                    break
                e1x, e1y, e1z = e1x / l1, e1y / l1, e1z / l1
                e2x, e2y, e2z = e2x / l2, e2y / l2, e2z / l2
                if abs(e1x * e2x + e1y * e2y + e1z * e2z) > 0.999:
                    bad = True
                    break
                nx = e1y * e2z - e1z * e2y
                ny = e1z * e2x - e1x * e2z
                nz = e1x * e2y - e1y * e2x
                ln = math.sqrt(nx * nx + ny * ny + nz * nz)
                ref2 = fn0[f, 0] * fn0[f, 0] + fn0[f, 1] * fn0[f, 1] + fn0[f, 2] * fn0[f, 2]
                if ref2 > 0.0 and (nx * fn0[f, 0] + ny * fn0[f, 1] + nz * fn0[f, 2]) < 0.2 * ln:
                    bad = True
                    break
            if bad:
                break
        if bad:
            reasons[4] += 1
            continue
        if check_tol:
            # The faces around the merged vertex after the collapse, p in place of a/b.
            nf = 0
            for side in range(2):
                u = a if side == 0 else b
                o = b if side == 0 else a
                for r in range(vstart[u], vstart[u] + vcount[u]):
                    f = refs[r]
                    if not falive[f] or F[f, 0] == o or F[f, 1] == o or F[f, 2] == o:
                        continue
                    if nf == FAN:
                        bad = True
                        break
                    for j in range(3):
                        w = F[f, j]
                        fanv[nf, j] = -1 if w == u else w
                        for c in range(3):
                            fan[nf, j, c] = p[c] if w == u else V[w, c]
                    nf += 1
            if not bad:
                bad = not _tol_check_jit(a, b, p, fan, fanv, nf, V, F, falive, refs, vstart, vcount,
                                         V0, F0, rptr0, ridx0, head, nxt0, tol2, spacing)
            if bad:
                reasons[6] += 1
                continue
        # Apply: a absorbs b.
        if used + vcount[a] + vcount[b] > cap:
            # Compact the reference array down to live faces.
            vcount[:] = 0
            for f in range(m):
                if falive[f]:
                    for j in range(3):
                        vcount[F[f, j]] += 1
            s = 0
            for v in range(n):
                vstart[v] = s
                s += vcount[v]
            vcount[:] = 0
            for f in range(m):
                if falive[f]:
                    for j in range(3):
                        v = F[f, j]
                        refs[vstart[v] + vcount[v]] = f
                        vcount[v] += 1
            used = s
        start = used
        for r in range(vstart[a], vstart[a] + vcount[a]):
            f = refs[r]
            if not falive[f]:
                continue
            if F[f, 0] == b or F[f, 1] == b or F[f, 2] == b:
                continue
            refs[used] = f
            used += 1
        for r in range(vstart[b], vstart[b] + vcount[b]):
            f = refs[r]
            if not falive[f]:
                continue
            if F[f, 0] == a or F[f, 1] == a or F[f, 2] == a:
                falive[f] = False
                n_alive -= 1
                continue
            for j in range(3):
                if F[f, j] == b:
                    F[f, j] = a
            refs[used] = f
            used += 1
        vstart[a] = start
        vcount[a] = used - start
        vcount[b] = 0
        valive[b] = False
        border[a] = border[a] or border[b]
        V[a, 0], V[a, 1], V[a, 2] = p[0], p[1], p[2]
        for c in range(10):
            Q[a, c] += Q[b, c]
        nxt0[tail[a]] = head[b]
        tail[a] = tail[b]
        applied[k] = True
    return falive, applied, reasons, border


def _quadric_kernel(V, F):  # pragma: no cover - compiled
    """Per-vertex sums of face-plane quadrics and unit face normals.

    The same unweighted plane quadrics fast-simplification builds, so the
    replay puts vertices exactly where it would.
    """
    n = V.shape[0]
    m = F.shape[0]
    Q = np.zeros((n, 10))
    N = np.zeros((m, 3))
    for f in range(m):
        i, j, k = F[f, 0], F[f, 1], F[f, 2]
        ux, uy, uz = V[j, 0] - V[i, 0], V[j, 1] - V[i, 1], V[j, 2] - V[i, 2]
        vx, vy, vz = V[k, 0] - V[i, 0], V[k, 1] - V[i, 1], V[k, 2] - V[i, 2]
        a = uy * vz - uz * vy
        b = uz * vx - ux * vz
        c = ux * vy - uy * vx
        ln = math.sqrt(a * a + b * b + c * c)
        if ln > 0.0:
            a, b, c = a / ln, b / ln, c / ln
        else:
            # fast-simplification gets NaN here; zero keeps the quadric finite
            a, b, c = 0.0, 0.0, 0.0
        N[f, 0], N[f, 1], N[f, 2] = a, b, c
        d = -(a * V[i, 0] + b * V[i, 1] + c * V[i, 2])
        for v in (i, j, k):
            Q[v, 0] += a * a
            Q[v, 1] += a * b
            Q[v, 2] += a * c
            Q[v, 3] += a * d
            Q[v, 4] += b * b
            Q[v, 5] += b * c
            Q[v, 6] += b * d
            Q[v, 7] += c * c
            Q[v, 8] += c * d
            Q[v, 9] += d * d
    return Q, N


_COMPILED: dict = {}


def _jit(fn):
    """numba-compile ``fn`` on first use (cached on disk after the first build)."""
    if fn.__name__ not in _COMPILED:
        import numba

        _tri()

        _COMPILED[fn.__name__] = numba.njit(cache=True, nogil=True)(fn)
    return _COMPILED[fn.__name__]


# ----------------------------------------------------------------------------
# Helpers (vectorised NumPy)
# ----------------------------------------------------------------------------


def _edge_flags(F: np.ndarray, nv: int):
    """Boundary vertices, vertices on non-manifold edges, and the two edge counts.

    Edge use counts come from a sparse matrix of half-edges plus its
    transpose (summing duplicates is a counting sort, cheaper than sorting
    all edge keys).
    """
    from scipy.sparse import csr_matrix

    a = F.ravel()
    b = F[:, [1, 2, 0]].ravel()
    H = csr_matrix((np.ones(a.size, dtype=np.int32), (a, b)), shape=(nv, nv))
    C = (H + H.T).tocoo()
    upper = C.row < C.col  # each undirected edge once
    r, c, n = C.row[upper], C.col[upper], C.data[upper]
    border = np.zeros(nv, dtype=bool)
    border[r[n == 1]] = True
    border[c[n == 1]] = True
    nm = np.zeros(nv, dtype=bool)
    nm[r[n > 2]] = True
    nm[c[n > 2]] = True
    return border, nm, int(np.count_nonzero(n == 1)), int(np.count_nonzero(n > 2))


@dataclass(frozen=True)
class _Defects:
    boundary: int
    nonmanifold_edges: int
    misoriented: int
    nonmanifold_vertices: int

    def not_worse_than(self, other: "_Defects") -> bool:
        return (
            self.boundary <= other.boundary
            and self.nonmanifold_edges <= other.nonmanifold_edges
            and self.misoriented <= other.misoriented
            and self.nonmanifold_vertices <= other.nonmanifold_vertices
        )


def _defects(F: np.ndarray, nv: int) -> _Defects:
    es = edge_stats(F, nv)
    return _Defects(es.boundary_edges, es.nonmanifold_edges, es.misoriented_edges, nonmanifold_vertices(F, nv))


def _compact(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.zeros(V.shape[0], dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return V[used], remap[F]


@dataclass
class _State:
    """A valid mesh during decimation, with what each vertex carries.

    ``oid``: its id in the (compacted) input; ``head``/``tail``: the linked
    list (through the shared ``nxt0``) of input vertices merged into it.
    """

    V: np.ndarray
    F: np.ndarray
    frozen: np.ndarray
    border: np.ndarray
    oid: np.ndarray
    head: np.ndarray
    tail: np.ndarray
    nxt0: np.ndarray | None = None  # the shared cluster links (set by _rounds)


def _one_round(st: _State, target, agg, overshoot, tol, spacing, ref):
    """fast-simplification proposes, the replay kernel disposes.

    ``overshoot`` faces are asked of fast-simplification beyond ``target``:
    it believes its refused collapses happened, so without the margin it stops
    short; the replay stops at ``target`` anyway. ``ref`` is the input
    ``(V0, F0, rptr0, ridx0, nxt0)``; ``nxt0`` is updated in place.
    """
    import fast_simplification

    V, F = st.V, st.F
    fs_target = max(4, int(target) - int(overshoot))
    _, _, coll = fast_simplification.simplify(V, F, target_count=fs_target, agg=agg, return_collapses=True)
    coll = np.ascontiguousarray(coll, dtype=np.int64).reshape(-1, 2)
    Q, fn0 = _jit(_quadric_kernel)(V, F)
    Vw, Fw = V.copy(), F.copy()
    head, tail = st.head.copy(), st.tail.copy()
    V0, F0, rptr0, ridx0, nxt0 = ref
    falive, applied, reasons, border_w = _jit(_replay_kernel)(
        Vw, Fw, Q, coll, st.frozen, st.border, int(target), fn0,
        float(tol), float(spacing), V0, F0, rptr0, ridx0, head, tail, nxt0,
    )
    Fk = Fw[falive]
    used = np.zeros(V.shape[0], dtype=bool)
    used[Fk.ravel()] = True
    remap = np.cumsum(used) - 1
    out = _State(Vw[used], remap[Fk], st.frozen[used], border_w[used], st.oid[used], head[used], tail[used])
    return out, reasons


# ----------------------------------------------------------------------------
# Distances for max_error_mm
# ----------------------------------------------------------------------------


def _tri_dist2_xyz(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):  # pragma: no cover - compiled
    """Squared distance from point p to triangle (a, b, c); Ericson, Real-Time Collision Detection 5.1.5."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - bx, py - by, pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - cx, py - cy, pz - cz
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = bx, by, bz
        elif d6 >= 0.0 and d5 <= d6:
            qx, qy, qz = cx, cy, cz
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            t = d1 / (d1 - d3)
            qx, qy, qz = ax + t * abx, ay + t * aby, az + t * abz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            t = d2 / (d2 - d6)
            qx, qy, qz = ax + t * acx, ay + t * acy, az + t * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            qx = bx + t * (cx - bx)
            qy = by + t * (cy - by)
            qz = bz + t * (cz - bz)
        else:
            den = va + vb + vc
            if den == 0.0:  # a zero-area triangle: its vertices are the best we have
                qx, qy, qz = ax, ay, az
            else:
                v = vb / den
                w = vc / den
                qx = ax + abx * v + acx * w
                qy = ay + aby * v + acy * w
                qz = az + abz * v + acz * w
    dx, dy, dz = px - qx, py - qy, pz - qz
    return dx * dx + dy * dy + dz * dz


def _tri_dist2(px, py, pz, V, i, j, k):  # pragma: no cover - compiled
    """Squared distance from a point to triangle (V[i], V[j], V[k])."""
    return _tri_dist2_xyz_jit(px, py, pz, V[i, 0], V[i, 1], V[i, 2],
                              V[j, 0], V[j, 1], V[j, 2], V[k, 0], V[k, 1], V[k, 2])


def _cluster_dist2(qx, qy, qz, o, nxt0, rptr0, ridx0, V0, F0, stop2):  # pragma: no cover - compiled
    """Squared distance from q to the input faces around the input vertices o, nxt0[o], ...

    Stops as soon as one is within ``sqrt(stop2)``.
    """
    best = np.inf
    while o != -1:
        for r in range(rptr0[o], rptr0[o + 1]):
            g = ridx0[r]
            d = _tri_dist2_jit(qx, qy, qz, V0, F0[g, 0], F0[g, 1], F0[g, 2])
            if d < best:
                best = d
                if best <= stop2:
                    return best
        o = nxt0[o]
    return best


def _tol_check(a, b, p, fan, fanv, nf, V, F, falive, refs, vstart, vcount,
               V0, F0, rptr0, ridx0, head, nxt0, tol2, spacing):  # pragma: no cover - compiled
    """Would collapsing b into a (at p) keep the surface within the tolerance of the input?

    ``fan[:nf]`` are the faces around the merged vertex after the collapse
    (coordinates, p substituted; ``fanv`` their other vertex ids, -1 at p).
    Upper bounds only (exact distances to particular faces), so a pass is
    safe and a refusal may be conservative:

    * input -> output: every input vertex merged into a, b or a vertex of the
      fan is within ``tol`` of a face around its representative, and so are
      the centroids and edge midpoints of the input faces around a and b's;
    * output -> input: lattice points of every new face (no more than
      ``spacing`` apart, as the final check samples them) are within ``tol``
      of an input face around the clusters of that face's corners.
    """
    # clusters of a and b: their input vertices, and the centroids and edge
    # midpoints of the input faces around them (long slivers from thick slices
    # bulge away between their corners), against the fan
    for side in range(2):
        o = head[a] if side == 0 else head[b]
        while o != -1:
            for r in range(rptr0[o], rptr0[o + 1] + 1):
                if r == rptr0[o + 1]:
                    qx, qy, qz = V0[o, 0], V0[o, 1], V0[o, 2]
                else:
                    g = ridx0[r]
                    k0 = 0 if F0[g, 0] == o else (1 if F0[g, 1] == o else 2)
                    k1 = F0[g, (k0 + 1) % 3]
                    k2 = F0[g, (k0 + 2) % 3]
                    # alternate: the centroid, then the midpoint of the edge leaving o
                    qx = (V0[o, 0] + V0[k1, 0] + V0[k2, 0]) / 3.0
                    qy = (V0[o, 1] + V0[k1, 1] + V0[k2, 1]) / 3.0
                    qz = (V0[o, 2] + V0[k1, 2] + V0[k2, 2]) / 3.0
                for rep_ in range(2):
                    if rep_ == 1:
                        if r == rptr0[o + 1]:
                            break
                        qx = 0.5 * (V0[o, 0] + V0[k1, 0])
                        qy = 0.5 * (V0[o, 1] + V0[k1, 1])
                        qz = 0.5 * (V0[o, 2] + V0[k1, 2])
                    best = np.inf
                    for t in range(nf):
                        d = _tri_dist2_xyz_jit(qx, qy, qz,
                                               fan[t, 0, 0], fan[t, 0, 1], fan[t, 0, 2],
                                               fan[t, 1, 0], fan[t, 1, 1], fan[t, 1, 2],
                                               fan[t, 2, 0], fan[t, 2, 1], fan[t, 2, 2])
                        if d < best:
                            best = d
                            if best <= tol2:
                                break
                    if best > tol2:
                        # not near the fan: maybe near the faces around a ring vertex
                        for t0 in range(nf):
                            for j0 in range(3):
                                w = fanv[t0, j0]
                                if w < 0 or best <= tol2:
                                    continue
                                for rr in range(vstart[w], vstart[w] + vcount[w]):
                                    f = refs[rr]
                                    if not falive[f] or F[f, 0] == a or F[f, 1] == a or F[f, 2] == a \
                                            or F[f, 0] == b or F[f, 1] == b or F[f, 2] == b:
                                        continue
                                    d = _tri_dist2_jit(qx, qy, qz, V, F[f, 0], F[f, 1], F[f, 2])
                                    if d < best:
                                        best = d
                                        if best <= tol2:
                                            break
                    if best > tol2:
                        return False
            o = nxt0[o]
    # clusters of the ring vertices: against their fan faces and their untouched faces
    for t0 in range(nf):
        for j0 in range(3):
            w = fanv[t0, j0]
            if w < 0:
                continue
            seen = False
            for t1 in range(t0):
                if fanv[t1, 0] == w or fanv[t1, 1] == w or fanv[t1, 2] == w:
                    seen = True
                    break
            if seen:
                continue
            o = head[w]
            while o != -1:
                px, py, pz = V0[o, 0], V0[o, 1], V0[o, 2]
                best = np.inf
                for t in range(nf):
                    if fanv[t, 0] != w and fanv[t, 1] != w and fanv[t, 2] != w:
                        continue
                    d = _tri_dist2_xyz_jit(px, py, pz, fan[t, 0, 0], fan[t, 0, 1], fan[t, 0, 2],
                                           fan[t, 1, 0], fan[t, 1, 1], fan[t, 1, 2],
                                           fan[t, 2, 0], fan[t, 2, 1], fan[t, 2, 2])
                    if d < best:
                        best = d
                        if best <= tol2:
                            break
                if best > tol2:
                    for r in range(vstart[w], vstart[w] + vcount[w]):
                        f = refs[r]
                        if not falive[f]:
                            continue
                        if F[f, 0] == a or F[f, 1] == a or F[f, 2] == a or F[f, 0] == b or F[f, 1] == b or F[f, 2] == b:
                            continue
                        d = _tri_dist2_jit(px, py, pz, V, F[f, 0], F[f, 1], F[f, 2])
                        if d < best:
                            best = d
                            if best <= tol2:
                                break
                if best > tol2:
                    return False
                o = nxt0[o]
    # new faces: lattice points against the input near their corners' clusters
    for t in range(nf):
        L = 0.0
        for j in range(3):
            k = (j + 1) % 3
            dx = fan[t, j, 0] - fan[t, k, 0]
            dy = fan[t, j, 1] - fan[t, k, 1]
            dz = fan[t, j, 2] - fan[t, k, 2]
            L = max(L, math.sqrt(dx * dx + dy * dy + dz * dz))
        m = min(64, max(1, int(math.ceil(L / spacing))))
        for i in range(m + 1):
            for jj in range(m + 1 - i):
                u = i / m
                w_ = jj / m
                qx = fan[t, 0, 0] + (fan[t, 1, 0] - fan[t, 0, 0]) * u + (fan[t, 2, 0] - fan[t, 0, 0]) * w_
                qy = fan[t, 0, 1] + (fan[t, 1, 1] - fan[t, 0, 1]) * u + (fan[t, 2, 1] - fan[t, 0, 1]) * w_
                qz = fan[t, 0, 2] + (fan[t, 1, 2] - fan[t, 0, 2]) * u + (fan[t, 2, 2] - fan[t, 0, 2]) * w_
                best = _cluster_dist2_jit(qx, qy, qz, head[a], nxt0, rptr0, ridx0, V0, F0, tol2)
                if best > tol2:
                    best = min(best, _cluster_dist2_jit(qx, qy, qz, head[b], nxt0, rptr0, ridx0, V0, F0, tol2))
                j = 0
                while best > tol2 and j < 3:
                    w = fanv[t, j]
                    if w >= 0:
                        best = min(best, _cluster_dist2_jit(qx, qy, qz, head[w], nxt0, rptr0, ridx0, V0, F0, tol2))
                    j += 1
                if best > tol2:
                    return False
        # and the centroid, which the final check samples too
        qx = (fan[t, 0, 0] + fan[t, 1, 0] + fan[t, 2, 0]) / 3.0
        qy = (fan[t, 0, 1] + fan[t, 1, 1] + fan[t, 2, 1]) / 3.0
        qz = (fan[t, 0, 2] + fan[t, 1, 2] + fan[t, 2, 2]) / 3.0
        best = _cluster_dist2_jit(qx, qy, qz, head[a], nxt0, rptr0, ridx0, V0, F0, tol2)
        if best > tol2:
            best = min(best, _cluster_dist2_jit(qx, qy, qz, head[b], nxt0, rptr0, ridx0, V0, F0, tol2))
        for j in range(3):
            w = fanv[t, j]
            if best > tol2 and w >= 0:
                best = min(best, _cluster_dist2_jit(qx, qy, qz, head[w], nxt0, rptr0, ridx0, V0, F0, tol2))
        if best > tol2:
            return False
    return True


#: Compiled helpers. numba resolves globals when it compiles a kernel, so
#: these are bound (by :func:`_jit`) before any kernel is built.
_tri_dist2_xyz_jit = None
_tri_dist2_jit = None
_cluster_dist2_jit = None
_tol_check_jit = None


def _tri():
    global _tri_dist2_jit, _tri_dist2_xyz_jit, _cluster_dist2_jit, _tol_check_jit
    if _tri_dist2_jit is None:
        import numba

        _tri_dist2_xyz_jit = numba.njit(cache=True, inline="always")(_tri_dist2_xyz)
        _tri_dist2_jit = numba.njit(cache=True, inline="always")(_tri_dist2)
        _cluster_dist2_jit = numba.njit(cache=True)(_cluster_dist2)
        _tol_check_jit = numba.njit(cache=True)(_tol_check)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Points covering a triangle mesh: a barycentric lattice on each face.

    Each face is cut into ``m x m`` similar sub-triangles with
    ``m = ceil(longest edge / spacing)`` (at most 64); the lattice points and
    the face centroids are returned with the index of the face they lie on.

    Returns
    -------
    points : ndarray (P, 3)
    owner : ndarray (P,) int64
    cover : float
        Every point of the surface lies within ``cover`` mm of a sample: a
        point of a triangle with longest edge ``l`` is within ``l / sqrt(3)``
        of one of its corners, and sub-triangle edges are ``<= l / m``.
    """
    V, F = vertices, faces
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    L = np.max(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                         np.linalg.norm(a - c, axis=1)]), axis=0)
    m = np.clip(np.ceil(L / spacing), 1, 64).astype(np.int64)
    cover = float(np.max(L / m) / math.sqrt(3.0)) if F.shape[0] else 0.0
    vf = np.full(V.shape[0], -1, np.int64)
    vf[F.ravel()] = np.repeat(np.arange(F.shape[0]), 3)
    vused = np.flatnonzero(vf >= 0)
    pts = [V[vused], (a + b + c) / 3.0]
    owner = [vf[vused], np.arange(F.shape[0])]
    for mm in np.unique(m):
        if mm == 1:
            continue
        sel = np.flatnonzero(m == mm)
        i, j = np.meshgrid(np.arange(mm + 1), np.arange(mm + 1), indexing="ij")
        corner = ((i == 0) & (j == 0)) | ((i == mm) & (j == 0)) | ((i == 0) & (j == mm))
        ok = (i + j <= mm) & ~corner
        u = (i[ok] / mm)[None, :, None]
        w = (j[ok] / mm)[None, :, None]
        A, B, C = a[sel][:, None, :], b[sel][:, None, :], c[sel][:, None, :]
        pts.append((A + (B - A) * u + (C - A) * w).reshape(-1, 3))
        owner.append(np.repeat(sel, int(ok.sum())))
    return np.concatenate(pts), np.concatenate(owner), cover


def _ring_bound_kernel(P, near, rptr, ridx, V, F):  # pragma: no cover - compiled
    """Distance from each point to the faces around its nearest mesh vertices.

    An exact distance to real faces, hence an upper bound on the distance to
    the surface (and equal to it whenever the nearest face is in those rings).
    """
    n = P.shape[0]
    out = np.empty(n)
    for i in range(n):
        best = np.inf
        for c in range(near.shape[1]):
            v = near[i, c]
            for r in range(rptr[v], rptr[v + 1]):
                f = ridx[r]
                d = _tri_dist2_jit(P[i, 0], P[i, 1], P[i, 2], V, F[f, 0], F[f, 1], F[f, 2])
                if d < best:
                    best = d
        out[i] = math.sqrt(best)
    return out


def _face_bound_kernel(VA, FA, cand, rep, VB, FB, rptr, ridx, cap, max_depth):  # pragma: no cover - compiled
    """Upper bound on the distance from every point of each face of A to surface B.

    The distance to one triangle is a convex function, so over a triangle of
    A it peaks at a corner: ``sup_{x in T} d(x, B) <= min_t max_corners
    d(corner, t)`` for any face ``t`` of B. A face of A straddling an edge of
    B is split 1-to-4 (up to ``max_depth`` times) until each piece is bounded
    by a single face of B - below ``cap``, or tight (within 10 %) when no cap
    is given. Candidate faces ``t``: the faces of B around the vertex each
    corner was merged into (``rep``, -1 if unknown) and the faces nearest to
    the corners (``cand``); when they do not suffice, every face around their
    vertices (B's vertex-face lists ``rptr``/``ridx``) joins them before any
    split.
    """
    m = FA.shape[0]
    k = cand.shape[1]
    out = np.empty(m)
    cf = np.empty(4096, np.int64)
    seen = np.full(FB.shape[0], -1, np.int64)
    Vt = np.empty((3, 3))
    stack = np.empty((4 * max_depth + 8, 9))
    sdepth = np.empty(4 * max_depth + 8, np.int64)
    for f in range(m):
        nc = 0
        for cj in range(3):
            r0 = rep[FA[f, cj]]
            if r0 >= 0:
                for r in range(rptr[r0], rptr[r0 + 1]):
                    t = ridx[r]
                    if seen[t] != f and nc < cf.shape[0]:
                        seen[t] = f
                        cf[nc] = t
                        nc += 1
            for ck in range(k):
                t = cand[FA[f, cj], ck]
                if seen[t] != f and nc < cf.shape[0]:
                    seen[t] = f
                    cf[nc] = t
                    nc += 1
        expanded = False
        for j in range(3):
            for c in range(3):
                stack[0, 3 * j + c] = VA[FA[f, j], c]
        sdepth[0] = 0
        top = 1
        worst_f = 0.0
        while top > 0:
            top -= 1
            for j in range(3):
                for c in range(3):
                    Vt[j, c] = stack[top, 3 * j + c]
            depth = sdepth[top]
            b = np.inf
            near0 = np.inf
            near1 = np.inf
            near2 = np.inf
            for ci in range(nc):
                t = cf[ci]
                d0 = _tri_dist2_jit(Vt[0, 0], Vt[0, 1], Vt[0, 2], VB, FB[t, 0], FB[t, 1], FB[t, 2])
                d1 = _tri_dist2_jit(Vt[1, 0], Vt[1, 1], Vt[1, 2], VB, FB[t, 0], FB[t, 1], FB[t, 2])
                d2 = _tri_dist2_jit(Vt[2, 0], Vt[2, 1], Vt[2, 2], VB, FB[t, 0], FB[t, 1], FB[t, 2])
                w = max(d0, max(d1, d2))
                if w < b:
                    b = w
                near0 = min(near0, d0)
                near1 = min(near1, d1)
                near2 = min(near2, d2)
            b = math.sqrt(b)
            lo = math.sqrt(max(near0, max(near1, near2)))  # what the corners themselves need
            if np.isfinite(cap):
                refine = b > cap
            else:
                refine = b > 1.1 * lo + 1e-4
            if refine and not expanded:
                expanded = True
                n0 = nc
                for ci in range(n0):
                    for j in range(3):
                        v = FB[cf[ci], j]
                        for r in range(rptr[v], rptr[v + 1]):
                            t = ridx[r]
                            if seen[t] != f and nc < cf.shape[0]:
                                seen[t] = f
                                cf[nc] = t
                                nc += 1
                if nc > n0:
                    top += 1  # evaluate this piece again with the wider set
                    continue
            if refine and depth < max_depth:
                # four children: corner triangles and the middle one
                for child in range(4):
                    for j in range(3):
                        # child vertex j as barycentric mix of parent corners
                        for c in range(3):
                            if child < 3:
                                if j == 0:
                                    val = Vt[child, c]
                                else:
                                    val = 0.5 * (Vt[child, c] + Vt[(child + j) % 3, c])
                            else:
                                val = 0.5 * (Vt[j, c] + Vt[(j + 1) % 3, c])
                            stack[top, 3 * j + c] = val
                    sdepth[top] = depth + 1
                    top += 1
            elif b > worst_f:
                worst_f = b
        out[f] = worst_f
    return out


def _vertex_face_csr(F: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(F.ravel(), kind="stable")
    counts = np.bincount(F.ravel(), minlength=nv)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return ptr, (order // 3).astype(np.int64)


class _Deviation:
    """Two-sided distance between a fixed input mesh A and candidate meshes B.

    * A to B is bounded with certainty, face by face (see
      :func:`_face_bound_kernel`): no point of A is farther from B.
    * B to A is measured at lattice samples of B no more than ``spacing``
      apart (about one input edge), each against the faces around its six
      nearest input vertices - exact point-to-triangle distances, so every
      value is an upper bound for its sample; between samples the true value
      can exceed the maximum by at most the lattice cover (``spacing/sqrt 3``).

    Faces known to be unchanged can be skipped (``a_faces``/``b_faces``
    masks): they lie on both surfaces.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, spacing: float, rptr=None, ridx=None):
        from scipy.spatial import cKDTree

        self.V, self.F, self.spacing = V, F, spacing
        self.vtree = cKDTree(V)
        if rptr is None:
            rptr, ridx = _vertex_face_csr(F, V.shape[0])
        self.rptr, self.ridx = rptr, ridx

    def __call__(self, V2: np.ndarray, F2: np.ndarray, cap: float = np.inf,
                 a_faces: np.ndarray | None = None, b_faces: np.ndarray | None = None,
                 rep: np.ndarray | None = None) -> float:
        """The larger of the two directions; stops early once it exceeds ``cap``.

        ``rep``: for each vertex of A, the vertex of B it was merged into (-1
        or None when unknown) - the first place to look for its nearest face.
        """
        from scipy.spatial import cKDTree

        FB = F2 if b_faces is None else F2[b_faces]
        FA = self.F if a_faces is None else self.F[a_faces]
        if FB.shape[0] == 0 or FA.shape[0] == 0:
            return 0.0
        S, _, _ = surface_samples(V2, FB, self.spacing)
        _, near = self.vtree.query(S, k=min(6, self.V.shape[0]), workers=2)
        near = np.asarray(near, np.int64).reshape(S.shape[0], -1)
        back = float(_jit(_ring_bound_kernel)(S, near, self.rptr, self.ridx, self.V, self.F).max())
        if back > cap:
            return back
        # Candidate faces of B for the corners of A's faces: owners of their nearest samples of B.
        S2, owner, _ = surface_samples(V2, F2, self.spacing)
        corners = np.unique(FA)
        _, ik = cKDTree(S2).query(self.V[corners], k=min(4, S2.shape[0]), workers=2)
        cand = np.zeros((self.V.shape[0], np.asarray(ik).reshape(len(corners), -1).shape[1]), np.int64)
        cand[corners] = owner[np.asarray(ik, np.int64).reshape(len(corners), -1)]
        rptr, ridx = _vertex_face_csr(F2, V2.shape[0])
        if rep is None:
            rep = np.full(self.V.shape[0], -1, dtype=np.int64)
        fwd = float(_jit(_face_bound_kernel)(self.V, np.ascontiguousarray(FA), cand, rep, V2, F2, rptr, ridx,
                                             float(cap), 4).max())
        return max(back, fwd)


def deviation_mm(vertices_a, faces_a, vertices_b, faces_b, spacing: float | None = None) -> float:
    """Two-sided distance (mm) between surface A and its simplification B.

    Every point of A is within the returned distance of B (certified, face by
    face); B is measured at samples ``spacing`` apart (default: A's median
    edge length). Meant for B close to A (a decimated or smoothed A).
    """
    Va, Fa = np.asarray(vertices_a, float), np.asarray(faces_a, np.int64)
    if spacing is None:
        spacing = float(np.median(np.linalg.norm(Va[Fa[:, 1]] - Va[Fa[:, 0]], axis=1)))
    return _Deviation(Va, Fa, spacing)(np.asarray(vertices_b, float), np.asarray(faces_b, np.int64))


# ----------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------


def decimate(
    mesh: Mesh,
    *,
    reduction: float = 0.0,
    target_faces: int | None = None,
    max_error_mm: float | None = None,
    aggressiveness: float = 7.0,
) -> DecimationResult:
    """Quadric edge-collapse decimation that keeps a closed mesh closed and manifold.

    Parameters
    ----------
    mesh : Mesh
    reduction : float, default 0.0
        Fraction of faces to remove, in ``[0, 1)`` (VTK's TargetReduction:
        0.9 leaves 10 % of the faces).
    target_faces : int, optional
        Number of faces to reduce to; takes precedence over ``reduction``.
    max_error_mm : float, optional
        Stop before the two-sided distance between input and output exceeds
        this (measured exactly on samples no further apart than about one
        input edge length). Alone, reduces as far as this tolerance allows (up
        to 99 %); with a face target, stops at whichever comes first.
    aggressiveness : float, default 7.0
        fast-simplification's ``agg``: lower is slower and more careful.

    Returns
    -------
    DecimationResult
        ``.mesh`` (label, name, colour and space carried over), the achieved
        reduction and warnings. The mesh is never torn: when the input is
        closed and manifold, so is the output; otherwise no defect count
        (open, non-manifold or misoriented edges, non-manifold vertices) grows.

    Raises
    ------
    UsageError
        Reduction outside ``[0, 1)``, non-positive ``target_faces`` or
        ``max_error_mm``.
    """
    if not (0.0 <= float(reduction) < 1.0) or not math.isfinite(float(reduction)):
        raise UsageError(f"--decimate must be in [0, 1) (fraction of faces removed), got {reduction}")
    if target_faces is not None and int(target_faces) < 4:
        raise UsageError(f"--target-faces must be at least 4, got {target_faces}")
    if max_error_mm is not None and not (float(max_error_mm) > 0 and math.isfinite(float(max_error_mm))):
        raise UsageError(f"--max-error must be a positive distance in mm, got {max_error_mm}")

    n_in = mesh.n_faces
    if target_faces is not None:
        target = min(int(target_faces), n_in)
    elif reduction > 0:
        target = int(round((1.0 - float(reduction)) * n_in))
    elif max_error_mm is not None:
        target = int(round((1.0 - MAX_AUTO_REDUCTION) * n_in))
    else:
        target = n_in
    target = max(target, 4)
    warnings: list[str] = []

    def result(V, F, rounds=0, skipped=0, err=None):
        V = V + center
        out = mesh.copy_with(vertices=V, faces=F, normals=_normals_like(mesh, V, F))
        red = 1.0 - F.shape[0] / n_in if n_in else 0.0
        return DecimationResult(out, n_in, int(F.shape[0]), int(target), red, err, rounds, skipped, warnings)

    center = mesh.vertices.mean(axis=0) if mesh.n_vertices else np.zeros(3)
    if n_in == 0 or target >= n_in:
        return result(mesh.vertices - center, mesh.faces)

    # Centred coordinates: patient-space meshes sit hundreds of mm from the
    # origin, and the quadrics' d^2 terms would eat the digits otherwise.
    V0 = np.ascontiguousarray(mesh.vertices - center)
    F0 = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    V0, F0 = _compact(V0, F0)  # unused vertices would shift fast-simplification's numbering
    border, frozen, n_open, n_nm = _edge_flags(F0, V0.shape[0])
    if n_open or n_nm:
        warnings.append(
            f"decimation input is not closed and manifold ({n_open} open, {n_nm} non-manifold edges); "
            "those edges are kept as they are"
        )

    n0 = V0.shape[0]
    if max_error_mm is None:  # the input's vertex-face lists serve the tolerance checks only
        rptr0, ridx0 = np.zeros(n0 + 1, np.int64), np.zeros(0, np.int64)
    else:
        rptr0, ridx0 = _vertex_face_csr(F0, n0)
    ids = np.arange(n0)
    start = _State(V0, F0, frozen, border, ids, ids.copy(), ids.copy())
    tol = np.inf if max_error_mm is None else float(max_error_mm)
    # Output samples about one input edge apart (a voxel or so): as dense as
    # the input surface itself.
    spacing = float(np.median(np.linalg.norm(V0[F0[:, 1]] - V0[F0[:, 0]], axis=1)))
    err = None
    if max_error_mm is None:
        states, skipped = _rounds(start, target, float(aggressiveness), tol, spacing, (V0, F0, rptr0, ridx0))
        st = _last_valid(states, F0, n0)
    else:
        # The replay keeps each collapse within the tolerance locally; the
        # whole result is then measured, and redone tighter if it exceeds it.
        dev = _Deviation(V0, F0, spacing, rptr0, ridx0)
        st, skipped = start, 0
        # A margin: the local checks look at the merged clusters closely and
        # at their neighbours' vertices only, so a few spots can end up
        # slightly beyond what they saw.
        tol *= 0.9
        for attempt in range(3):
            states, skipped = _rounds(start, target, float(aggressiveness), tol, spacing, (V0, F0, rptr0, ridx0))
            cand = _last_valid(states, F0, n0)
            a_faces, b_faces = _changed_faces(cand, F0, n0)
            rep = _jit(_cluster_rep_kernel)(cand.head, cand.tail, cand.nxt0, n0)
            err = dev(cand.V, cand.F, float(max_error_mm), a_faces, b_faces, rep)
            if err <= max_error_mm:
                st = cand
                break
            log.debug("decimation attempt %d: %.4f mm > %.4f mm, retrying tighter", attempt + 1, err, max_error_mm)
            tol *= 0.75
        else:
            err, states = 0.0, [start]
            warnings.append(f"decimation could not stay within {max_error_mm:g} mm; the mesh was left undecimated")
    V, F = st.V, st.F
    if F.shape[0] > target * 1.01 + 2 and max_error_mm is None:
        reached = 1.0 - F.shape[0] / n_in
        asked = 1.0 - target / n_in
        msg = f"decimation stopped at {reached:.1%} reduction (asked {asked:.1%}) to keep the surface closed and manifold"
        # A closed component cannot go below a tetrahedron without vanishing.
        if F.shape[0]:
            _, lab = face_components(F, V.shape[0])
            n_tet = int(np.count_nonzero(np.bincount(lab) == 4))
            if n_tet:
                msg += f"; {n_tet} specks are down to 4 faces (remove them with --min-volume)"
        warnings.append(msg)
    for w in warnings:
        log.warning(w)
    return result(V, F, len(states) - 1, skipped, err)


def _rounds(start: _State, target: int, agg: float, tol: float, spacing: float, ref) -> tuple[list[_State], int]:
    """Rounds of propose-and-replay until the target is met or progress stalls.

    Returns every state (the input first) and the number of refused collapses.
    """
    V0, F0, rptr0, ridx0 = ref
    nxt0 = np.full(V0.shape[0], -1, dtype=np.int64)
    states = [start]
    st = start
    n_in = start.F.shape[0]
    skipped = 0
    # First round: a margin of 3 % of the collapses for the ones the replay
    # will refuse (measured: 1-3 % on CT bone); later rounds learn it.
    overshoot = int(0.03 * (n_in - target))
    while len(states) <= MAX_ROUNDS and st.F.shape[0] > target:
        new, refused = _one_round(st, target, agg, overshoot, tol, spacing, (V0, F0, rptr0, ridx0, nxt0))
        if new.F.shape[0] >= st.F.shape[0]:
            break
        skipped += int(refused.sum())
        # Each refused collapse would have removed two faces.
        overshoot = min(overshoot + 2 * int(refused.sum()), target // 2)
        progress = st.F.shape[0] - new.F.shape[0]
        states.append(new)
        st = new
        if progress < 0.001 * n_in:
            break
    for s_ in states:
        s_.nxt0 = nxt0  # lists are walked from head to tail, so later merges do not disturb them
    return states, skipped


def _last_valid(states: list[_State], F0, n0) -> _State:
    """The last state no worse than the input (checked, not assumed); the input itself at worst."""
    st = states[-1]
    d_out = _defects(st.F, st.V.shape[0])
    if d_out == _Defects(0, 0, 0, 0):
        return st
    d_in = _defects(F0, n0)
    for st in reversed(states):
        if st is states[0] or _defects(st.F, st.V.shape[0]).not_worse_than(d_in):
            if st is not states[-1]:
                log.debug("decimation result failed its topology check: %s (input %s)", d_out, d_in)
            return st
    return states[0]


def _cluster_rep_kernel(head, tail, nxt0, n0):  # pragma: no cover - compiled
    """For each input vertex, the current vertex whose cluster holds it (-1 if none)."""
    rep = np.full(n0, -1, np.int64)
    for i in range(head.shape[0]):
        o = head[i]
        while o != -1:
            rep[o] = i
            if o == tail[i]:
                break
            o = nxt0[o]
    return rep


def _changed_faces(st: _State, F0, n0):
    """Masks of the input faces and output faces that are not shared unchanged."""
    single = st.head == st.tail  # vertices that absorbed nothing
    untouched = np.zeros(n0, dtype=bool)
    untouched[st.oid[single]] = True
    a_faces = ~untouched[F0].all(axis=1)
    b_faces = ~single[st.F].all(axis=1)
    return a_faces, b_faces


def _normals_like(mesh: Mesh, V: np.ndarray, F: np.ndarray):
    """Recompute per-vertex normals only when the input carried them."""
    if mesh.normals is None:
        return None
    return vertex_normals(V, F)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (outward for an outward mesh)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    idx = F.ravel()
    vn = np.stack([np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=V.shape[0]) for c in range(3)], 1)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)
