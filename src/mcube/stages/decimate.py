"""Quadric decimation that never tears a closed, manifold surface.

The scheme is Sven Forstmann's Fast-Quadric-Mesh-Simplification (the engine
inside fast-simplification): per-vertex plane quadrics, for every edge the
error at its optimal position (endpoint or midpoint when the quadric is
singular or both ends are on a border), and sweeps with a growing error
threshold ``1e-9 * (it + 3) ** aggressiveness`` that collapse every edge
under it in face order, a collapse making its neighbourhood wait for the
next sweep. It is fast, but it contracts edges whose endpoints share a third
neighbour, which pinches the surface into non-manifold edges and "pillows".
Measured on the 847 k-face bone surface of ../shared/data/ct-pancreas at iso
300 (closed and manifold going in): 438 non-manifold edges at 50 %
reduction, 1775 at 90 %.

Here the same sweeps run in numba kernels on our own connectivity, and
every collapse must pass, besides fast-simplification's fold and sliver
tests (each moved face within ~78 degrees of its original normal, no angle
at the new vertex under ~2.6 degrees):

* the link condition (the endpoints share exactly the neighbours opposite the
  edge) - this is what keeps the surface 2-manifold;
* border rules: no interior edge joining two border vertices, no vertex left
  with fewer than three neighbours (a tetrahedron would become a pillow);
* turn tests: no moved face turns by more than 60 degrees in one collapse,
  nor ends up more than 52 degrees from its original normal
  (fast-simplification allows 78 from the original, in any number of steps;
  such swings are what make thin bone cross itself);
* frozen vertices (and the ends of non-manifold input edges) never move.

When nothing is refused the result is fast-simplification's, vertex for
vertex (on one thread: large meshes differ along the seam of their slabs,
see below). Refused collapses simply wait for a later sweep (the threshold keeps
growing), so the target is met unless no legal collapse is left; a refused
edge is not tried again until a collapse changes something around it (the
outcome would be the same). Tetrahedral specks are set aside for good. The output
topology is checked; a mesh with more defects than the input is never
returned (the input is, with a warning).

Meshes of :data:`~mcube.stages.decimate_split.MIN_FACES` faces and more are
decimated in two slabs at once, with the same sweeps in step, then the band
along their seam (:mod:`mcube.stages.decimate_split`): on the smoothed
pancreas bone (848 k faces, 2 cores) 0.79 -> 0.62 s at 50 % and 1.27 ->
0.82 s at 90 %, the same maximum deviation and the mean within 1 % of the
serial run's. Smaller meshes take the serial kernel alone.

``max_error_mm`` bisects on the face count (the collapse order does not
depend on the target), measuring each candidate exactly and two-sided -
certified from input to output face by face, on dense samples from output
to input - and keeps the largest reduction within the bound (see
:func:`_bounded_run`; a per-collapse tolerance test was tried first and
took 40-150 s per attempt on CT bone).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..model import Mesh
from ..mesh.bounds import BoundedDeviation as _Deviation, vertex_face_csr as _vertex_face_csr
from ..mesh.topology import all_corners, largest_span

log = logging.getLogger("mcube")

#: Largest reduction tried when only ``max_error_mm`` is given.
MAX_AUTO_REDUCTION = 0.99
#: Threshold sweeps at most (fast-simplification's limit).
MAX_SWEEPS = 100
#: No collapse may turn a moved face by more than this (degrees) ...
MAX_TURN_DEG = 60.0
#: ... nor leave it turned by more than this from its original normal
#: (fast-simplification allows 78.5). Measured on the smoothed pancreas bone
#: at 90 %: crossing face pairs 510 with neither test, 424 with the turn
#: test, 283 with both (input: 36). Stricter pairs cross less (45/46
#: degrees: 187) but cost volume on small noisy shapes (tests/test_decimate.py).
MAX_FOLD_DEG = 52.0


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
        Threshold sweeps run (of the last attempt, with ``max_error_mm``).
    skipped_collapses : int
        Collapse attempts that fast-simplification's own tests allow and the
        safety tests (link condition, border rules, turn, frozen)
        refused; an edge refused in several sweeps counts each time.
    warnings : list of str
        One-line, user-facing notes (target not reached, input not manifold).
    vertex_map : ndarray of int64
        For each input vertex, the output vertex it was merged into; -1 for
        input vertices no face uses.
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
    vertex_map: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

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
# The collapse driver (compiled with numba on first use, cached on disk).
# ----------------------------------------------------------------------------


def _edge_error(Q, V, border, a, b):  # pragma: no cover - compiled
    """Quadric error of collapsing edge (a, b) and the position, ``(err, x, y, z)``.

    fast-simplification's ``calculate_error``, bit for bit (``-1/det*d`` is
    ``-(1/det)*d`` exactly, so one division serves the three coordinates),
    so vertices land exactly where it puts them.
    """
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
    if det != 0.0 and not (border[a] and border[b]):
        # cofactor determinants exactly as SymetricMatrix::det(...)
        d1 = q1 * q5 * q8 + q3 * q4 * q7 + q2 * q6 * q5 - q3 * q5 * q5 - q1 * q6 * q7 - q2 * q4 * q8
        d2 = q0 * q5 * q8 + q3 * q1 * q7 + q2 * q6 * q2 - q3 * q5 * q2 - q0 * q6 * q7 - q2 * q1 * q8
        d3 = q0 * q4 * q8 + q3 * q1 * q5 + q1 * q6 * q2 - q3 * q4 * q2 - q0 * q6 * q5 - q1 * q1 * q8
        inv = 1.0 / det
        x = -inv * d1
        y = inv * d2
        z = -inv * d3
        e = (q0 * x * x + 2 * q1 * x * y + 2 * q2 * x * z + 2 * q3 * x + q4 * y * y
             + 2 * q5 * y * z + 2 * q6 * y + q7 * z * z + 2 * q8 * z + q9)
        return e, x, y, z
    best, bx, by, bz = np.inf, 0.0, 0.0, 0.0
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
        if c == 0 or e <= best:  # ties: the later candidate wins, as there
            best, bx, by, bz = e, x, y, z
    return best, bx, by, bz


def _plane(V, F, f):  # pragma: no cover - compiled
    """Unit normal and offset ``(a, b, c, d)`` of face ``f``'s plane, as fast-simplification computes it."""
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
    return a, b, c, -(a * V[i, 0] + b * V[i, 1] + c * V[i, 2])


def _add_plane(Q, v, a, b, c, d):  # pragma: no cover - compiled
    """Add the plane ``ax + by + cz + d = 0``'s quadric to vertex ``v``'s (fast-simplification's term order)."""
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


def _cluster_quadrics_kernel(V, F, vmap, n_out):  # pragma: no cover - compiled
    """Each face's plane quadric added to the images ``vmap`` of its corners, in face order."""
    Q = np.zeros((n_out, 10))
    for f in range(F.shape[0]):
        if vmap[F[f, 0]] < 0 and vmap[F[f, 1]] < 0 and vmap[F[f, 2]] < 0:
            continue  # a face no output vertex takes part of (e.g. outside a band, see decimate_split)
        a, b, c, d = _plane_jit(V, F, f)
        for q in range(3):
            v = vmap[F[f, q]]
            if v < 0:
                continue
            _add_plane_jit(Q, v, a, b, c, d)
    return Q


def _init_kernel(V, F, frozen, cap, Q0):  # pragma: no cover - compiled
    """Vertex -> face lists, topology flags, quadrics, edge errors and face normals.

    ``Q0``: per-vertex quadrics to start from (one row per vertex), or an
    empty array to sum them from the faces.

    ``locked`` (returned) is ``frozen`` plus the vertices the topology pass
    says to keep; ``counts`` are the input's defect counts.

    The quadrics are fast-simplification's unweighted plane quadrics, summed
    per vertex in face order as it does (so bit-identical).
    """
    n = V.shape[0]
    m = F.shape[0]
    falive = np.ones(m, np.bool_)
    vstart = np.zeros(n, np.int32)
    vcount = np.zeros(n, np.int32)
    refs = np.empty(cap, np.int32)
    used = _build_refs_jit(F, falive, vstart, vcount, refs)
    border = np.zeros(n, np.bool_)
    locked = frozen.copy()
    counts = np.zeros(4, np.int64)
    counts[0], counts[1], counts[2], counts[3] = _ring_topology_jit(F, vstart, vcount, refs, border, locked, False)
    # One 64-byte row per face: the three edge errors, their minimum and the
    # face's original unit normal - what a visit to a face reads.
    err = np.zeros((m, 8))
    D = np.empty(m)
    for f in range(m):
        err[f, 4], err[f, 5], err[f, 6], D[f] = _plane_jit(V, F, f)
    Q = np.zeros((n, 10))
    for v in range(n if Q0.shape[0] != n else 0):
        for r in range(vstart[v], vstart[v] + vcount[v]):
            f = refs[r] >> 2
            a, b, c, d = err[f, 4], err[f, 5], err[f, 6], D[f]
            _add_plane_jit(Q, v, a, b, c, d)
    if Q0.shape[0] == n:
        Q[:, :] = Q0
    # Edge errors, each edge computed once (at its lower end, where both of
    # its faces are seen) for both faces holding it.
    emark = np.full(n, -1, np.int64)
    ebuf = np.empty(n)
    for v in range(n):
        for r in range(vstart[v], vstart[v] + vcount[v]):
            f = refs[r] >> 2
            k = refs[r] & 3
            for side in range(2):
                w = F[f, (k + 1) % 3] if side == 0 else F[f, (k + 2) % 3]
                if w < v:
                    continue
                if emark[w] != v:
                    emark[w] = v
                    ebuf[w] = _edge_error_jit(Q, V, border, v, w)[0]
                err[f, k if side == 0 else (k + 2) % 3] = ebuf[w]
    for f in range(m):
        err[f, 3] = min(err[f, 0], min(err[f, 1], err[f, 2]))
    return Q, err, falive, vstart, vcount, refs, used, border, locked, counts


def _build_refs(F, falive, vstart, vcount, refs):  # pragma: no cover - compiled
    """Vertex -> live faces, as contiguous slices of ``refs``; returns the used length.

    Each reference is ``4 * face + corner`` (the vertex's place in the face),
    which saves looking it up on every visit; relabelling keeps the corner.
    """
    vcount[:] = 0
    for f in range(F.shape[0]):
        if falive[f]:
            for j in range(3):
                vcount[F[f, j]] += 1
    s = 0
    for v in range(vstart.shape[0]):
        vstart[v] = s
        s += vcount[v]
    vcount[:] = 0
    for f in range(F.shape[0]):
        if falive[f]:
            for j in range(3):
                v = F[f, j]
                refs[vstart[v] + vcount[v]] = 4 * f + j
                vcount[v] += 1
    return s


def _collapse_start(V, F64, frozen, Q0):  # pragma: no cover - compiled
    """The state the sweeps work on: ``(F, S, st, counts)``.

    ``F``: int32 working copy of the faces; ``S``: the arrays the sweeps
    update (see :func:`_collapse_sweep`); ``st``: its counters (references
    used, the two stamps, faces alive, faces still visited, the clock, the
    reference capacity); ``counts``: the input's defect counts.
    """
    # 32-bit vertex and face references inside: half the memory traffic of
    # the int64 arrays mcube passes around (2^29 faces at most)
    F = F64.astype(np.int32)
    n = V.shape[0]
    m = F.shape[0]
    # the reference array grows as collapses append the merged vertex's
    # faces; compacted when full
    cap = 2 * 3 * m + 1024
    Q, err, falive, vstart, vcount, refs, used, border, locked, counts = _init_kernel_jit(V, F, frozen, cap, Q0)
    p = np.zeros(3)
    dirty = np.zeros(m, np.bool_)
    reasons = np.zeros(7, np.int64)
    mark = np.zeros(n, np.int32)
    stamp = 0
    emark = np.zeros(n, np.int32)
    ebuf = np.empty(n)
    estamp = 0
    n_alive = m
    # Faces still worth visiting, in face order (the order of the sweeps),
    # without the dead ones and without tetrahedra, which never lose a face.
    act = np.arange(m).astype(np.int32)
    n_act = m
    stuck = np.zeros(m, np.bool_)
    # An attempt depends only on the faces around its two ends (their
    # positions, quadrics, neighbours), which change only when a collapse
    # merges into one of them or into one of their neighbours: ``vtime``
    # stamps those vertices with the collapse count, ``rtime`` the edge
    # slots of faces with the count at which they were refused. A repeat
    # would be refused again, so it is skipped - the result is unchanged.
    clock = 1
    vtime = np.zeros(n, np.int32)
    rtime = np.zeros((m, 3), np.int32)
    st = np.zeros(8, np.int64)
    st[0], st[1], st[2], st[3], st[4], st[5], st[6] = used, stamp, estamp, n_alive, n_act, clock, cap
    S = (Q, err, falive, vstart, vcount, refs, border, locked, dirty, reasons, mark, emark, ebuf, act, stuck,
         vtime, rtime, p)
    return F, S, st, counts


def _collapse_sweep(it, agg, stop_at, V, F, S, st, cos2_fold, cos2_turn, min_n2, head, tail,
                    nxt0):  # pragma: no cover - compiled
    """Threshold sweep ``it`` of safe edge collapses over the state of :func:`_collapse_start`, in place.

    Stops early once ``stop_at`` faces are left. Returns False when it
    collapsed nothing and no edge was waiting for a higher threshold (later
    sweeps would repeat this one).

    ``V`` (positions) and ``F`` (faces, relabelled) are working copies;
    frozen vertices never take part in a collapse, nor do the ends of
    non-manifold or misoriented edges; vertices on open edges are border
    vertices. ``cos2_fold`` and ``cos2_turn``: squared cosines of the
    largest angle between a moved face's normal and its original normal, and
    the normal it has before this collapse (both angles under 78 degrees);
    ``min_n2``: no new face may have a squared doubled area this small.
    Every current vertex stands for a cluster of input vertices: a linked
    list ``head[v] -> nxt0[...] -> ... -> tail[v]`` (updated in place).
    ``S[9]`` counts the attempts the safety tests refused although
    fast-simplification's would pass: locked, not a 2-face edge, link
    condition, border/valence, turn, non-finite position (and a seventh
    slot, unused).
    """
    (Q, err, falive, vstart, vcount, refs, border, locked, dirty, reasons, mark, emark, ebuf, act, stuck,
     vtime, rtime, p) = S
    used, stamp, estamp, n_alive, n_act, clock, cap = st[0], st[1], st[2], st[3], st[4], st[5], st[6]
    if it > 0 and it % 5 == 0:
        used = _build_refs_jit(F, falive, vstart, vcount, refs)
    dirty[:] = False
    thr = 1e-9 * (it + 3.0) ** agg
    n_coll = 0
    waiting = False
    k = 0
    for ii in range(n_act):
        i = act[ii]
        if not falive[i] or stuck[i]:
            continue
        act[k] = i  # compacting as we go (faces only die behind the scan or at it)
        k += 1
        if dirty[i]:
            continue
        if err[i, 3] > thr:
            waiting = True
            continue
        for j in range(3):
            if not err[i, j] < thr:
                waiting = True
                continue
            a = F[i, j]
            b = F[i, (j + 1) % 3]
            if rtime[i, j] > 0 and vtime[a] <= rtime[i, j] and vtime[b] <= rtime[i, j]:
                continue  # refused before, and nothing around a or b has changed since
            if border[a] != border[b]:
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue  # fast-simplification's rule
            if locked[a] or locked[b]:
                reasons[0] += 1
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            _, p[0], p[1], p[2] = _edge_error_jit(Q, V, border, a, b)
            if not (np.isfinite(p[0]) and np.isfinite(p[1]) and np.isfinite(p[2])):
                reasons[5] += 1
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            # One pass over both endpoints' faces: neighbours for the link
            # condition, and the fold/sliver/turn tests on the faces that
            # survive and move.
            stamp += 3
            open_fan = border[a] or border[b]
            n_a = 0
            n_shared = 0
            n_common = 0
            n_only_b = 0
            fs_bad = False
            turn_bad = False
            for side in range(2):
                u = a if side == 0 else b
                o = b if side == 0 else a
                ux, uy, uz = V[u, 0], V[u, 1], V[u, 2]
                for r in range(vstart[u], vstart[u] + vcount[u]):
                    f = refs[r] >> 2
                    if not falive[f]:
                        continue
                    k0 = refs[r] & 3
                    i1 = F[f, (k0 + 1) % 3]
                    i2 = F[f, (k0 + 2) % 3]
                    shared = i1 == o or i2 == o
                    # Neighbours: inside a closed fan each one follows the
                    # vertex in exactly one face, on a border fan one does not.
                    for q in range(2 if open_fan else 1):
                        w = i1 if q == 0 else i2
                        if w == o:
                            continue
                        if side == 0:
                            if mark[w] != stamp:
                                mark[w] = stamp
                                n_a += 1
                        elif mark[w] == stamp:
                            mark[w] = stamp + 1
                            n_common += 1
                        elif mark[w] != stamp + 1 and mark[w] != stamp + 2:
                            mark[w] = stamp + 2
                            n_only_b += 1
                    if shared and side == 0:
                        n_shared += 1
                    if shared:
                        continue
                    # fast-simplification's tests on unit edge vectors, written
                    # with squared lengths instead of divisions and roots (the
                    # same up to rounding): |cos| of the angle at p above 0.999
                    # is a sliver, a normal under 0.2 of its original a fold.
                    e1x, e1y, e1z = V[i1, 0] - p[0], V[i1, 1] - p[1], V[i1, 2] - p[2]
                    e2x, e2y, e2z = V[i2, 0] - p[0], V[i2, 1] - p[1], V[i2, 2] - p[2]
                    l12 = (e1x * e1x + e1y * e1y + e1z * e1z) * (e2x * e2x + e2y * e2y + e2z * e2z)
                    d12 = e1x * e2x + e1y * e2y + e1z * e2z
                    if l12 == 0.0 or d12 * d12 > 0.998001 * l12:
                        fs_bad = True
                        break
                    nx = e1y * e2z - e1z * e2y
                    ny = e1z * e2x - e1x * e2z
                    nz = e1x * e2y - e1y * e2x
                    ln2 = nx * nx + ny * ny + nz * nz
                    if ln2 <= min_n2:
                        turn_bad = True  # ours: a speck of a face (mcube.mesh.topology.degenerate_faces)
                    f0, f1, f2 = err[f, 4], err[f, 5], err[f, 6]
                    dn = nx * f0 + ny * f1 + nz * f2
                    if f0 * f0 + f1 * f1 + f2 * f2 > 0.0:
                        if dn < 0.0 or dn * dn < 0.04 * ln2:
                            fs_bad = True
                            break
                        if dn * dn < cos2_fold * ln2:
                            turn_bad = True  # ours, stricter: keep going (see above)
                    if not turn_bad:
                        # the face as it is now, u still in place
                        g1x, g1y, g1z = V[i1, 0] - ux, V[i1, 1] - uy, V[i1, 2] - uz
                        g2x, g2y, g2z = V[i2, 0] - ux, V[i2, 1] - uy, V[i2, 2] - uz
                        mx = g1y * g2z - g1z * g2y
                        my = g1z * g2x - g1x * g2z
                        mz = g1x * g2y - g1y * g2x
                        lm2 = mx * mx + my * my + mz * mz
                        dm = nx * mx + ny * my + nz * mz
                        if lm2 > 0.0 and (dm < 0.0 or dm * dm < cos2_turn * ln2 * lm2):
                            turn_bad = True  # keep going: the fold test may refuse it anyway
                if fs_bad:
                    break
            if fs_bad:
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            # Link condition for an edge: the common neighbours are exactly
            # the vertices opposite the edge (two inside, one on a border).
            if n_shared == 0 or n_shared > 2:
                reasons[1] += 1
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            if n_common != n_shared:
                reasons[2] += 1
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            if n_shared == 2 and border[a] and border[b]:
                reasons[3] += 1
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            if n_a + n_only_b < (2 if (border[a] or border[b]) else 3):
                reasons[3] += 1
                if n_a + n_only_b == 2 and not (border[a] or border[b]):
                    # a closed tetrahedron: no vertex outside it, so it never changes
                    for r in range(vstart[a], vstart[a] + vcount[a]):
                        stuck[refs[r] >> 2] = True
                    for r in range(vstart[b], vstart[b] + vcount[b]):
                        stuck[refs[r] >> 2] = True
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            if turn_bad:
                reasons[4] += 1
                rtime[i, j] = clock  # refused: the same again until something nearby changes
                continue
            # Apply: a absorbs b.
            if used + vcount[a] + vcount[b] > cap:
                used = _build_refs_jit(F, falive, vstart, vcount, refs)
            start = used
            for r in range(vstart[a], vstart[a] + vcount[a]):
                f = refs[r] >> 2
                if falive[f] and not (F[f, 0] == b or F[f, 1] == b or F[f, 2] == b):
                    refs[used] = refs[r]
                    used += 1
            for r in range(vstart[b], vstart[b] + vcount[b]):
                f = refs[r] >> 2
                if not falive[f]:
                    continue
                if F[f, 0] == a or F[f, 1] == a or F[f, 2] == a:
                    falive[f] = False
                    n_alive -= 1
                    continue
                F[f, refs[r] & 3] = a
                refs[used] = refs[r]
                used += 1
            cnt = used - start
            if cnt <= vcount[a]:  # fits where a's list was: no growth
                for r in range(cnt):
                    refs[vstart[a] + r] = refs[start + r]
                used = start
            else:
                vstart[a] = start
            vcount[a] = cnt
            vcount[b] = 0
            border[a] = border[a] or border[b]
            V[a, 0], V[a, 1], V[a, 2] = p[0], p[1], p[2]
            for c in range(10):
                Q[a, c] += Q[b, c]
            nxt0[tail[a]] = head[b]
            tail[a] = tail[b]
            # New errors for the edges at a, each computed once for its two
            # faces (the edge opposite a keeps its error).
            estamp += 1
            clock += 1
            for r in range(vstart[a], vstart[a] + vcount[a]):
                f = refs[r] >> 2
                k0 = refs[r] & 3
                dirty[f] = True
                vtime[F[f, 0]] = clock
                vtime[F[f, 1]] = clock
                vtime[F[f, 2]] = clock
                for side in range(2):
                    w = F[f, (k0 + 1) % 3] if side == 0 else F[f, (k0 + 2) % 3]
                    if emark[w] != estamp:
                        emark[w] = estamp
                        ebuf[w] = _edge_error_jit(Q, V, border, a, w)[0]
                    err[f, k0 if side == 0 else (k0 + 2) % 3] = ebuf[w]
                err[f, 3] = min(err[f, 0], min(err[f, 1], err[f, 2]))
            n_coll += 1
            break
        if n_alive <= stop_at:
            for jj in range(ii + 1, n_act):  # the rest, unvisited
                act[k] = act[jj]
                k += 1
            break
    n_act = k
    st[0], st[1], st[2], st[3], st[4], st[5] = used, stamp, estamp, n_alive, n_act, clock
    return n_coll > 0 or waiting


def _ring_topology(F, vstart, vcount, refs, border, keep, with_fans):  # pragma: no cover - compiled
    """Edge and vertex topology in one pass over the vertex rings (``refs``).

    The counts of :func:`mcube.mesh.topology.edge_stats` and
    :func:`mcube.mesh.topology.nonmanifold_vertices`: each undirected edge is
    counted at its lower vertex, where every face using it is seen, and a
    vertex is non-manifold when its faces, linked across the edges through
    it, form more than one fan. Flags (in place) the vertices on open edges
    (``border``) and on edges that are not manifold and consistently
    oriented (``keep``: the decimation leaves those alone).

    Returns ``(n_open, n_nonmanifold, n_misoriented, n_nonmanifold_vertices)``;
    the fans (half the work) are only counted ``with_fans``, else the last
    count is 0.
    """
    nv = vstart.shape[0]
    uf = np.empty(refs.shape[0], np.int64)  # union-find over each vertex's own slice
    seen = np.full(nv, -1, np.int64)  # the vertex whose ring last met w ...
    firstc = np.empty(nv, np.int64)  # ... at this slot
    cnt = np.zeros(nv, np.int64)
    fwd = np.zeros(nv, np.int64)
    n_open = 0
    n_nm = 0
    n_mis = 0
    n_nmv = 0
    for v in range(nv):
        s0 = vstart[v]
        s1 = s0 + vcount[v]
        fans = s1 - s0
        for x in range(s0, s1):
            uf[x] = x
        for x in range(s0, s1):
            f = refs[x] >> 2
            k = refs[x] & 3
            for side in range(2):
                w = F[f, (k + 1) % 3] if side == 0 else F[f, (k + 2) % 3]
                if seen[w] != v:
                    seen[w] = v
                    firstc[w] = x
                    cnt[w] = 0
                    fwd[w] = 0
                elif with_fans:
                    # x's face shares the edge (v, w) with an earlier one: same fan
                    rx = x
                    while uf[rx] != rx:
                        rx = uf[rx]
                    ry = firstc[w]
                    while uf[ry] != ry:
                        ry = uf[ry]
                    if rx != ry:
                        uf[rx] = ry
                        fans -= 1
                cnt[w] += 1
                if side == 0:
                    fwd[w] += 1  # v -> w runs low -> high when w > v
        for x in range(s0, s1):
            f = refs[x] >> 2
            k = refs[x] & 3
            for side in range(2):
                w = F[f, (k + 1) % 3] if side == 0 else F[f, (k + 2) % 3]
                if w <= v or cnt[w] == 0:
                    continue
                if cnt[w] == 1:
                    n_open += 1
                    border[v] = True
                    border[w] = True
                elif cnt[w] > 2:
                    n_nm += 1
                    keep[v] = True
                    keep[w] = True
                elif fwd[w] != 1:
                    n_mis += 1
                    keep[v] = True
                    keep[w] = True
                cnt[w] = 0  # counted once
        if with_fans and fans > 1:
            n_nmv += 1
    return n_open, n_nm, n_mis, n_nmv


def _topology_kernel(F, nv):  # pragma: no cover - compiled
    """:func:`_ring_topology` of a face array: ``(border, keep, counts)``.

    Faces with a repeated index are left out (they have no fan to speak of).
    """
    m = F.shape[0]
    ok = np.ones(m, np.bool_)
    for f in range(m):
        ok[f] = F[f, 0] != F[f, 1] and F[f, 1] != F[f, 2] and F[f, 0] != F[f, 2]
    vstart = np.zeros(nv, np.int32)
    vcount = np.zeros(nv, np.int32)
    refs = np.empty(3 * m, np.int32)
    _build_refs_jit(F, ok, vstart, vcount, refs)
    border = np.zeros(nv, np.bool_)
    keep = np.zeros(nv, np.bool_)
    counts = np.zeros(4, np.int64)
    counts[0], counts[1], counts[2], counts[3] = _ring_topology_jit(F, vstart, vcount, refs, border, keep, True)
    return border, keep, counts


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


_COMPILED: dict = {}


def _jit(fn):
    """numba-compile ``fn`` on first use (cached on disk after the first build)."""
    if fn.__name__ not in _COMPILED:
        from .._numba import numba

        _bind_helpers()
        _COMPILED[fn.__name__] = numba.njit(cache=True, nogil=True)(fn)
    return _COMPILED[fn.__name__]


#: Compiled helpers. numba resolves globals when it compiles a kernel, so
#: these are bound (by :func:`_jit`) before any kernel is built.
_plane_jit = None
_add_plane_jit = None
_edge_error_jit = None
_build_refs_jit = None
_init_kernel_jit = None
_ring_topology_jit = None
_collapse_start_jit = None
_collapse_sweep_jit = None


def _bind_helpers():
    global _plane_jit, _add_plane_jit, _edge_error_jit, _build_refs_jit, _init_kernel_jit
    global _ring_topology_jit
    global _collapse_start_jit, _collapse_sweep_jit
    if _edge_error_jit is None:
        from .._numba import numba

        _plane_jit = numba.njit(cache=True, inline="always")(_plane)
        _add_plane_jit = numba.njit(cache=True, inline="always")(_add_plane)
        _edge_error_jit = numba.njit(cache=True, inline="always")(_edge_error)
        _build_refs_jit = numba.njit(cache=True)(_build_refs)
        _ring_topology_jit = numba.njit(cache=True)(_ring_topology)
        _init_kernel_jit = numba.njit(cache=True)(_init_kernel)
        # nogil: decimate_split calls these two from its threads
        _collapse_start_jit = numba.njit(cache=True, nogil=True)(_collapse_start)
        _collapse_sweep_jit = numba.njit(cache=True, nogil=True)(_collapse_sweep)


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
    frozen: np.ndarray | None = None,
    quadrics: np.ndarray | None = None,
    verify: bool = True,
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
    frozen : array of bool, optional
        One flag per input vertex: flagged vertices neither move nor merge,
        so faces whose three corners are all frozen come out unchanged.
    quadrics : ndarray (N, 10), optional
        Per-vertex error quadrics to start from instead of the input's own
        planes, from :func:`cluster_quadrics`: decimating an already
        decimated mesh further then still measures against the original
        surface (fresh quadrics forget it and shave off thin protrusions).
    verify : bool, default True
        Count the output's edge defects and return the input instead if it
        has more than the input had (never seen: every collapse is checked).
        ``False`` is for callers that check the result anyway, like
        :func:`mcube.stages.guard.smooth_and_decimate`, whose print-readiness
        check would find such a mesh and replace it (0.05 s on 424 k faces).

    Returns
    -------
    DecimationResult
        ``.mesh`` (label, name, colour and space carried over), the achieved
        reduction, warnings and ``.vertex_map``. The mesh is never torn: when
        the input is closed and manifold, so is the output; otherwise no
        defect count (open, non-manifold or misoriented edges, non-manifold
        vertices) grows.

    Raises
    ------
    UsageError
        Reduction outside ``[0, 1)``, non-positive ``target_faces`` or
        ``max_error_mm``, a ``frozen`` mask of the wrong length.
    """
    if not (0.0 <= float(reduction) < 1.0) or not math.isfinite(float(reduction)):
        raise UsageError(f"--decimate must be in [0, 1) (fraction of faces removed), got {reduction}")
    if target_faces is not None and int(target_faces) < 4:
        raise UsageError(f"--target-faces must be at least 4, got {target_faces}")
    if max_error_mm is not None and not (float(max_error_mm) > 0 and math.isfinite(float(max_error_mm))):
        raise UsageError(f"--max-error must be a positive distance in mm, got {max_error_mm}")
    if frozen is not None:
        frozen = np.asarray(frozen, dtype=bool).ravel()
        if frozen.shape[0] != mesh.n_vertices:
            raise UsageError(f"frozen mask has {frozen.shape[0]} entries for {mesh.n_vertices} vertices")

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
    center = mesh.vertices.mean(axis=0) if mesh.n_vertices else np.zeros(3)

    def result(V, F, vmap, sweeps=0, skipped=0, err=None, run=None):
        V = V + center
        if run is not None:
            # vertices that absorbed nothing have not moved: bit for bit
            V[run.single] = mesh.vertices[kept[run.oid[run.single]]]
        out = mesh.copy_with(vertices=V, faces=F, normals=_normals_like(mesh, V, F))
        red = 1.0 - F.shape[0] / n_in if n_in else 0.0
        return DecimationResult(out, n_in, int(F.shape[0]), int(target), red, err, sweeps, skipped, warnings, vmap)

    if n_in == 0 or target >= n_in:
        return result(mesh.vertices - center, mesh.faces, np.arange(mesh.n_vertices, dtype=np.int64))

    # Centred coordinates: patient-space meshes sit hundreds of mm from the
    # origin, and the quadrics' d^2 terms would eat the digits otherwise.
    V0 = np.ascontiguousarray(mesh.vertices - center, dtype=np.float64)
    F0 = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    V0, F0, kept = _compact(V0, F0)  # unused vertices would only cost time
    n0 = V0.shape[0]
    locked = np.zeros(n0, dtype=bool) if frozen is None else np.ascontiguousarray(frozen[kept])

    def vertex_map(run):
        vm = np.full(mesh.n_vertices, -1, dtype=np.int64)
        vm[kept] = run.rep
        return vm

    err = None
    Q0 = None
    if quadrics is not None:
        quadrics = np.asarray(quadrics, dtype=np.float64)
        if quadrics.shape != (mesh.n_vertices, 10):
            raise UsageError(f"quadrics must have shape ({mesh.n_vertices}, 10), got {quadrics.shape}")
        Q0 = np.ascontiguousarray(quadrics[kept])
    split = _split()
    if max_error_mm is None and F0.shape[0] >= split.MIN_FACES and split.REGIONS > 1:
        run = split.split_run(V0, F0, locked, target, float(aggressiveness), Q0, _run, _defects)
    elif max_error_mm is None:
        run = _run(V0, F0, locked, target, float(aggressiveness), Q0)
    else:
        # Output samples about one input edge apart (a voxel or so): as dense
        # as the input surface itself.
        spacing = float(np.median(np.linalg.norm(V0[F0[:, 1]] - V0[F0[:, 0]], axis=1)))
        dev = _Deviation(V0, F0, spacing, *_vertex_face_csr(F0, n0))
        run, err = _bounded_run(V0, F0, locked, target, n_in, float(aggressiveness), float(max_error_mm), dev, Q0)
        if run is None:
            warnings.insert(0, f"decimation could not stay within {max_error_mm:g} mm; the mesh was left undecimated")
            run, err = _Run.identity(V0, F0, _defects(F0, n0)), 0.0
        elif run.F.shape[0] > target * 1.01 + 2:
            warnings.insert(0, f"decimation stopped at {1 - run.F.shape[0] / n_in:.1%} reduction to stay within "
                               f"{max_error_mm:g} mm of its input")
    d_in = run.defects_in  # (its non-manifold vertices are not counted: see below)
    if d_in.boundary or d_in.nonmanifold_edges or d_in.misoriented:
        warnings.insert(0, f"decimation input is not closed, manifold and oriented ({d_in.boundary} open, "
                           f"{d_in.nonmanifold_edges} non-manifold, {d_in.misoriented} misoriented edges); "
                           "those edges are kept as they are")
    d_out = _defects(run.F, run.V.shape[0]) if run.sweeps and verify else _Defects(0, 0, 0, 0)
    torn = d_out != _Defects(0, 0, 0, 0) and not d_out.not_worse_than(_defects(F0, n0))
    if torn:
        # Never expected (every collapse is checked), never returned either.
        log.debug("decimation result failed its topology check: %s", d_out)
        run = _Run.identity(V0, F0, d_in)
    V, F = run.V, run.F
    if F.shape[0] > target * 1.01 + 2 and (max_error_mm is None or torn):
        reached = 1.0 - F.shape[0] / n_in
        asked = 1.0 - target / n_in
        msg = f"decimation stopped at {reached:.1%} reduction (asked {asked:.1%}) to keep the surface closed and manifold"
        # A closed component cannot go below a tetrahedron without vanishing.
        if F.shape[0]:
            from ..mesh.topology import face_components

            _, lab = face_components(F, V.shape[0])
            n_tet = int(np.count_nonzero(np.bincount(lab) == 4))
            if n_tet:
                msg += f"; {n_tet} specks are down to 4 faces (remove them with --min-volume)"
        warnings.append(msg)
    for w in warnings:  # the caller reports them (an attempt the guard discards must not)
        log.debug("decimation: %s", w)
    return result(V, F, vertex_map(run), run.sweeps, run.skipped, err, run)


def _split():
    from . import decimate_split

    return decimate_split


def cluster_quadrics(source: Mesh, vertex_map: np.ndarray, mesh: Mesh) -> np.ndarray:
    """The plane quadrics of ``source`` summed per vertex of ``mesh`` (for :func:`decimate`'s ``quadrics``).

    ``vertex_map``: source vertex -> ``mesh`` vertex (``DecimationResult.vertex_map``,
    or a composition of them); every source face adds its unit plane to its
    three corners' images, with the collapse kernel's own plane and in its
    order (so with the identity map these are its quadrics, bit for bit).
    Expressed about ``mesh.vertices.mean(axis=0)``, the frame :func:`decimate` works in.
    """
    center = mesh.vertices.mean(axis=0) if mesh.n_vertices else np.zeros(3)
    V = np.ascontiguousarray(source.vertices - center, dtype=np.float64)
    F = np.ascontiguousarray(source.faces, dtype=np.int64)
    vm = np.ascontiguousarray(vertex_map, dtype=np.int64)
    return _jit(_cluster_quadrics_kernel)(V, F, vm, mesh.n_vertices)


@dataclass
class _Run:
    """One decimation: the compacted mesh and which input vertices each vertex carries.

    ``oid``: a vertex's id in the (compacted) input (for a merged vertex,
    one of its cluster's); ``single``: the vertex absorbed nothing (it has
    not moved); ``rep``: input vertex -> output vertex.
    """

    V: np.ndarray
    F: np.ndarray
    oid: np.ndarray
    single: np.ndarray
    rep: np.ndarray
    defects_in: "_Defects"
    sweeps: int = 0
    skipped: int = 0

    @classmethod
    def identity(cls, V0, F0, defects_in) -> "_Run":
        ids = np.arange(V0.shape[0], dtype=np.int64)
        return cls(V0, F0, ids, np.ones(V0.shape[0], dtype=bool), ids, defects_in)


def _bounded_run(V0, F0, locked, target, n_in, agg, max_error, dev, Q0=None):
    """The smallest face count >= ``target`` whose decimation stays within ``max_error``.

    The collapse order does not depend on the target (a larger target stops
    the same sequence earlier), so the error grows with the reduction and a
    bisection on the face count (geometric, to within 5 %) finds the largest
    reduction the bound allows. Each candidate is measured exactly and
    two-sided against the input (:class:`_Deviation`). (The kernel's own
    per-collapse tolerance test took 40-150 s per attempt on the 848 k-face CT
    bone and then missed the bound; it is not used.) Returns ``(run, error)``,
    or ``(None, None)`` when even the smallest step exceeds the bound.
    """
    n0 = V0.shape[0]

    def attempt(faces):
        run = _run(V0, F0, locked, faces, agg, Q0)
        a_faces, b_faces = _changed_faces(run, F0, n0)
        return run, dev(run.V, run.F, max_error, a_faces, b_faces, run.rep)

    run, err = attempt(target)
    if err <= max_error:
        return run, err
    best, ok_faces, bad_faces = (None, None), n_in, target
    while ok_faces > 1.05 * bad_faces:
        mid = int(round(math.sqrt(ok_faces * bad_faces)))
        if mid >= ok_faces or mid <= bad_faces:
            break
        run, err = attempt(mid)
        log.debug("decimation to %d faces: %.4f mm (bound %.4f mm)", mid, err, max_error)
        if err <= max_error:
            best, ok_faces = (run, err), mid
        else:
            bad_faces = mid
    return best


def min_face_n2(V0: np.ndarray) -> float:
    """The kernel's ``min_n2`` for a mesh: 1000 times the area below which
    :func:`mcube.mesh.topology.degenerate_faces` calls a face degenerate, squared twice."""
    scale = largest_span(V0) if V0.shape[0] else 1.0
    return (1e-9 * scale * scale) ** 2


def _angles() -> tuple[float, float]:
    return math.cos(math.radians(MAX_FOLD_DEG)) ** 2, math.cos(math.radians(MAX_TURN_DEG)) ** 2


def _run(V0, F0, frozen, target, agg, Q0=None, min_n2=None) -> _Run:
    """Decimate copies of the (compacted, centred) input to ``target`` faces.

    ``defects_in`` of the result: the input's edge defects (non-manifold
    vertices not counted).
    """
    c = Collapse(V0, F0, frozen, agg, Q0, min_n2)
    for it in range(MAX_SWEEPS):
        if c.alive <= target or not c.sweep(it, target):
            break
    return c.finish()


def _finish(V, F, falive, reasons, sweeps, counts, head, tail, nxt0) -> _Run:
    """The :class:`_Run` of a finished collapse state (working copies ``V``, ``F``)."""
    n0 = V.shape[0]
    d_in = _Defects(*[int(c) for c in counts])
    if reasons[1:].any():
        log.debug("decimation refusals: locked %d, edge %d, link %d, border %d, turn %d, nan %d",
                  *[int(x) for x in reasons[:6]])
    Fk = F[falive]
    used = np.zeros(n0, dtype=bool)
    used[Fk.ravel()] = True
    remap = np.cumsum(used) - 1
    oid = np.flatnonzero(used)
    h, t = head[used], tail[used]
    rep = _jit(_cluster_rep_kernel)(h, t, nxt0, n0)
    return _Run(V[used], remap[Fk], oid, h == t, rep, d_in, int(sweeps), int(reasons.sum()))


class Collapse:
    """One mesh's collapse state, swept one threshold at a time.

    :func:`_run` sweeps one to its target; :mod:`mcube.stages.decimate_split`
    drives several in step, each on its own thread (the sweeps release the
    GIL). A sweep is one compiled call: 20-40 per decimation, so driving
    them from Python costs well under a millisecond.
    """

    def __init__(self, V0, F0, frozen, agg, Q0=None, min_n2=None, copy=True):
        _bind_helpers()
        n0 = V0.shape[0]
        self.V, self._F64 = (V0.copy(), F0.copy()) if copy else (V0, F0)  # worked on in place
        self.head = np.arange(n0, dtype=np.int64)
        self.tail = self.head.copy()
        self.nxt0 = np.full(n0, -1, dtype=np.int64)
        self.agg = float(agg)
        self.min_n2 = min_face_n2(V0) if min_n2 is None else float(min_n2)
        self.F, self.S, self.st, self.counts = _collapse_start_jit(
            self.V, self._F64, frozen, np.zeros((0, 10)) if Q0 is None else Q0)
        self.sweeps = 0

    @property
    def alive(self) -> int:
        """Faces left."""
        return int(self.st[3])

    def sweep(self, it: int, stop_at: int) -> bool:
        """Threshold sweep ``it``, stopping once ``stop_at`` faces are left; False: nothing more to do."""
        self.sweeps = it + 1
        return bool(_collapse_sweep_jit(it, self.agg, int(stop_at), self.V, self.F, self.S, self.st, *_angles(),
                                        self.min_n2, self.head, self.tail, self.nxt0))

    def finish(self) -> _Run:
        """The result; the state is let go (a third of the input's size in memory, per face)."""
        self._F64[:, :] = self.F
        run = _finish(self.V, self._F64, self.S[2], self.S[9], self.sweeps, self.counts, self.head, self.tail,
                      self.nxt0)
        self.V = self.F = self._F64 = self.S = self.head = self.tail = self.nxt0 = None
        return run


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
    """The counts :mod:`mcube.mesh.topology` reports, from the compiled one-pass kernel."""
    if F.size == 0:
        return _Defects(0, 0, 0, 0)
    counts = _jit(_topology_kernel)(np.ascontiguousarray(F, dtype=np.int64), int(nv))[2]
    return _Defects(*[int(c) for c in counts])


def _compact(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop unused vertices; also returns the kept vertices' input ids."""
    used = np.zeros(V.shape[0], dtype=bool)
    used[F.ravel()] = True
    if used.all():
        return V, F, np.arange(V.shape[0])
    remap = np.cumsum(used) - 1
    return V[used], remap[F], np.flatnonzero(used)


def _changed_faces(run: _Run, F0, n0):
    """Masks of the input faces and output faces that are not shared unchanged."""
    single = run.single  # vertices that absorbed nothing
    untouched = np.zeros(n0, dtype=bool)
    untouched[run.oid[single]] = True
    a_faces = ~all_corners(untouched, F0)
    b_faces = ~all_corners(single, run.F)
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
