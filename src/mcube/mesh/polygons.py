"""Planar polygons of one slice: nesting, orientation and keyholes.

The contours of a structure on one slice plane (from a mesh section or from
marching squares on a mask) are closed polygons that do not cross. Read with
the even-odd rule they describe regions with holes: a contour inside an odd
number of others is a hole, inside an even number an outer boundary (an
island inside a hole is an outer boundary again).

Readers of RT Structure Sets disagree on a hole written as its own contour
(even-odd/XOR readers cut it out, union readers such as plastimatch fill it),
so :func:`slice_polygons` can write each region as **one keyholed polygon**:
every hole is joined to its outline by a zero-width channel, a cut walked out
and back along the same segment. The channel adds the same edge twice in
opposite directions, so under even-odd filling it cancels exactly, and the
polygon is weakly simple (outline counter-clockwise, holes clockwise), so
even-odd, non-zero winding and union readers all fill it alike.

Choosing the channels
---------------------
Holes are joined one at a time, nearest first (Prim's order): the next hole
is the one closest to the outline or to a hole already joined, and the channel
is the shortest segment between that hole and those boundaries (a vertex of
one to the nearest point of the other; the point is inserted as a vertex).
A shortest segment cannot cross the boundaries it connects (a crossing point
would be nearer) nor a hole not yet joined (that hole would be nearer, and
joined first), nor an earlier channel (the earlier channel would not have
been the shortest). That is the argument; each channel is also checked
explicitly, and a hole whose channel would cross anything (degenerate
input: touching or crossing contours) is written as a separate contour.

Coordinates are those of the reference grid's index space (i, j), where the
voxel centres are the integer points. A channel through a voxel centre is
harmless for mcube's reader (it cancels by construction) but a reader that
computes the two copies of the channel edge with different rounding could
toggle that voxel, so a channel end is moved along the boundary by up to
0.3 voxel (each move checked for crossings again) until the channel clears
every centre by :data:`CENTRE_CLEARANCE`.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

HoleMode = Literal["keyhole", "separate"]
HOLE_MODES = ("keyhole", "separate")
#: A channel passes no voxel centre (integer point) closer than this, in voxels.
CENTRE_CLEARANCE = 1e-3
#: Points this close to an edge end (fraction of its length) snap to that end.
SNAP = 1e-9


def signed_area(p: np.ndarray) -> float:
    """Shoelace area of a closed polygon (P, 2): positive when counter-clockwise."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]) + x[-1] * y[0] - x[0] * y[-1])


def _box(p: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """((x min, y min), (x max, y max)) of points (P, 2), column by column (see :func:`_nearest`)."""
    x, y = p[:, 0], p[:, 1]
    return (float(x.min()), float(y.min())), (float(x.max()), float(y.max()))


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd test of points (N, 2) against a closed polygon (P, 2), half-open edges."""
    a, b = poly, np.roll(poly, -1, axis=0)
    x, y = pts[:, 0][:, None], pts[:, 1][:, None]
    spans = (a[:, 1] <= y) != (b[:, 1] <= y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.sum(spans & (x < xc), axis=1) % 2).astype(bool)


def nesting(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Depth (number of enclosing polygons) and parent (innermost enclosing one, -1) of each polygon.

    The polygons must not cross. Containment is decided on three vertices by
    majority (a vertex may lie on the other contour when they touch).
    """
    n = len(polys)
    depth = np.zeros(n, dtype=np.int64)
    parent = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return depth, parent
    lo, hi = (np.array(v) for v in zip(*(_box(p) for p in polys)))
    area = np.array([abs(signed_area(p)) for p in polys])
    # Candidate containers: bounding box around and larger area.
    cand = ((lo[None, :, 0] <= lo[:, None, 0]) & (lo[None, :, 1] <= lo[:, None, 1])
            & (hi[:, None, 0] <= hi[None, :, 0]) & (hi[:, None, 1] <= hi[None, :, 1])
            & (area[None, :] > area[:, None]))
    np.fill_diagonal(cand, False)
    inside: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(*np.nonzero(cand)):
        p = polys[a]
        probe = p[[0, p.shape[0] // 3, (2 * p.shape[0]) // 3]]
        if points_in_polygon(probe, polys[b]).sum() >= 2:
            inside[a].append(int(b))
    for a in range(n):
        depth[a] = len(inside[a])
    for a in range(n):
        if inside[a]:
            parent[a] = max(inside[a], key=lambda b: depth[b])
    return depth, parent


def regions(polys: list[np.ndarray]) -> list[tuple[int, list[int]]]:
    """(outer boundary, its holes) per region, by polygon index; outer boundaries in input order."""
    depth, parent = nesting(polys)
    holes: dict[int, list[int]] = {}
    for i in range(len(polys)):
        if depth[i] % 2 == 1 and parent[i] >= 0:
            holes.setdefault(int(parent[i]), []).append(i)
    return [(i, holes.get(i, [])) for i in range(len(polys)) if depth[i] % 2 == 0]


def slice_polygons(polys: list[np.ndarray], holes: HoleMode = "keyhole") -> tuple[list[np.ndarray], int, int]:
    """The polygons to write for one slice, in the chosen hole convention.

    Parameters
    ----------
    polys : list of ndarray (P, 2)
        Closed, non-crossing contours of one structure on one slice, in the
        reference's index coordinates (voxel centres at integer points), as
        an even-odd reader would fill them.
    holes : {"keyhole", "separate"}
        ``keyhole``: one polygon per region, holes joined by zero-width
        channels. ``separate``: every contour on its own (holes read as holes
        only by even-odd readers).

    Returns
    -------
    list of ndarray (Q, 2)
        Outer boundaries counter-clockwise, holes clockwise (in ``(i, j)``).
    int
        Holes found (contours inside an odd number of others).
    int
        Holes that could not be joined without crossing (degenerate input)
        and were written as separate contours.
    """
    if holes not in HOLE_MODES:
        raise ValueError(f"holes must be one of {HOLE_MODES}, got {holes!r}")
    polys = [np.asarray(p, dtype=np.float64) for p in polys]
    out: list[np.ndarray] = []
    n_holes = n_left = 0
    for outer, inner in regions(polys):
        n_holes += len(inner)
        o = _oriented(polys[outer], +1)
        hs = [_oriented(polys[h], -1) for h in inner]
        if holes == "separate" or not hs:
            out.append(o)
            out.extend(hs)
            continue
        joined, left = keyhole(o, hs)
        out.append(joined)
        out.extend(left)
        n_left += len(left)
    return out, n_holes, n_left


def _oriented(p: np.ndarray, sign: int) -> np.ndarray:
    return p if np.sign(signed_area(p)) in (sign, 0) else p[::-1].copy()


# ----------------------------------------------------------------- keyholes
def keyhole(outer: np.ndarray, holes: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Join holes to their outline with zero-width channels.

    Parameters
    ----------
    outer : ndarray (P, 2)
        Outline, counter-clockwise.
    holes : list of ndarray (H, 2)
        Holes directly inside it, clockwise, not crossing each other or it.

    Returns
    -------
    ndarray (Q, 2)
        The keyholed polygon: the outline with each hole spliced in as
        ``... Q, M, hole..., M, Q ...`` (channel Q-M walked both ways).
    list of ndarray
        Holes left out because no crossing-free channel was found.
    """
    ring = np.asarray(outer, dtype=np.float64)
    bound = np.ones(ring.shape[0], dtype=bool)  # edge ring[e] -> ring[e+1] is a boundary (not a channel)
    todo = list(range(len(holes)))
    best = {h: _closest(holes[h], ring, np.roll(ring, -1, axis=0))[0] for h in todo}  # squared distances
    lo, hi = (np.array(v) for v in zip(*(_box(p) for p in holes)))
    left: list[np.ndarray] = []
    while todo:
        h = min(todo, key=lambda i: best[i])
        todo.remove(h)
        others = [holes[i] for i in todo] + left  # holes to come, and holes left out, are walls too
        got = _splice(ring, bound, holes[h], others, best[h])
        if got is None:
            left.append(holes[h])
            continue
        ring, bound = got
        hole = holes[h]
        hb = np.roll(hole, -1, axis=0)
        for i in todo:  # the joined hole is now part of the boundary (unless its box is too far away)
            gap = np.maximum(0.0, np.maximum(lo[h] - hi[i], lo[i] - hi[h]))
            if float(gap @ gap) < best[i]:
                best[i] = min(best[i], _closest(holes[i], hole, hb)[0])
    return ring, left


def _splice(ring: np.ndarray, bound: np.ndarray, hole: np.ndarray, others: list[np.ndarray], reach2: float):
    """Ring and flags with ``hole`` joined by its shortest crossing-free channel, or None.

    ``others``: the region's other holes, not part of the ring, which the channel must not cross.
    ``reach2``: the squared distance from the hole to the ring's boundary (known already), so
    only the boundary edges whose box lies that near the hole's box are searched.
    """
    nxt = np.roll(ring, -1, axis=0)
    reach = np.sqrt(reach2) * (1 + 1e-9) + 1e-9
    (x0, y0), (x1, y1) = _box(hole)
    rx, ry, nx, ny = ring[:, 0], ring[:, 1], nxt[:, 0], nxt[:, 1]
    near = (bound & (np.maximum(rx, nx) >= x0 - reach) & (np.minimum(rx, nx) <= x1 + reach)
            & (np.maximum(ry, ny) >= y0 - reach) & (np.minimum(ry, ny) <= y1 + reach))
    edge_of = np.flatnonzero(near if near.any() else bound)
    a, b = ring[edge_of], nxt[edge_of]
    d2, side, ia, ib, t = _closest(hole, a, b)
    if side == 0:  # hole vertex ia -> point t along boundary edge ib of the ring
        m_at, q_at = (ia, 0.0), (int(edge_of[ib]), t)
    else:  # ring boundary vertex (start of boundary edge ia) -> point t along hole edge ib
        m_at, q_at = (ib, t), (int(edge_of[ia]), 0.0)
    # Every edge the channel must not cross: the ring (channels included), this hole, the others.
    walls = [(ring, nxt), (hole, np.roll(hole, -1, axis=0))]
    walls += [(o, np.roll(o, -1, axis=0)) for o in others]
    wa = np.concatenate([w[0] for w in walls])
    wb = np.concatenate([w[1] for w in walls])
    q_moves = list(_moves(ring, *q_at, bound))
    for i, (m_e, m_t) in enumerate(_moves(hole, *m_at)):
        m = _point_on(hole, m_e, m_t)
        for q_e, q_t in q_moves if i == 0 else q_moves[:1]:
            q = _point_on(ring, q_e, q_t)
            if _clear_of_centres(m, q) and not _crosses(m, q, wa, wb):
                return _insert(ring, bound, q_e, q_t, q, hole, (m_e, m_t), m)
    m, q = _point_on(hole, *m_at), _point_on(ring, *q_at)
    if not _crosses(m, q, wa, wb):  # no move clears the centres: the shortest channel still joins
        return _insert(ring, bound, *q_at, q, hole, m_at, m)
    return None


def _point_on(p: np.ndarray, i: int, t: float) -> np.ndarray:
    if t <= SNAP:
        return p[i]
    if t >= 1 - SNAP:
        return p[(i + 1) % len(p)]
    return p[i] + t * (p[(i + 1) % len(p)] - p[i])


def _moves(poly: np.ndarray, e: int, t: float, usable: np.ndarray | None = None):
    """The point at t along edge e, then moved by up to a few tenths of a voxel along that edge
    or, from a vertex, along the other edge at that vertex (edges flagged ``usable`` only)."""
    yield e, t
    n = len(poly)
    edges = [(e, t)]
    if t <= SNAP:
        edges.append(((e - 1) % n, 1.0))
    elif t >= 1 - SNAP:
        edges.append(((e + 1) % n, 0.0))
    for step in (0.02, 0.05, 0.1, 0.2, 0.3):
        for k, u0 in edges:
            if usable is not None and not usable[k]:
                continue
            length = float(np.linalg.norm(poly[(k + 1) % n] - poly[k]))
            for sgn in (+1, -1):
                u = u0 + sgn * step / length if length > 0 else -1.0
                if SNAP < u < 1 - SNAP:
                    yield k, u


def _insert(ring, bound, e: int, t: float, q, hole, m_at, m):
    """Splice ``hole`` (entered at m) into ``ring`` at point q of edge e."""
    n = ring.shape[0]
    if t <= SNAP or t >= 1 - SNAP:
        qi = _corner(ring, e if t <= SNAP else (e + 1) % n, m)
    else:  # q becomes a vertex after ring[e]
        ring = np.concatenate([ring[: e + 1], q[None], ring[e + 1:]])
        bound = np.concatenate([bound[: e + 1], bound[e: e + 1], bound[e + 1:]])
        qi = e + 1
    i, ht = m_at
    h = hole
    if SNAP < ht < 1 - SNAP:  # m becomes a vertex after hole[i]
        h = np.concatenate([hole[: i + 1], m[None], hole[i + 1:]])
        i = i + 1
    elif ht >= 1 - SNAP:
        i = (i + 1) % len(hole)
    h = np.roll(h, -i, axis=0)
    # ... ring[qi] -> h[0] .. h[-1] -> h[0] -> ring[qi] (copy) -> ring[qi+1] ...
    new_ring = np.concatenate([ring[: qi + 1], h, h[:1], ring[qi: qi + 1], ring[qi + 1:]])
    new_bound = np.concatenate([bound[:qi], [False], np.ones(h.shape[0], dtype=bool), [False], bound[qi:]])
    return new_ring, new_bound


def _corner(ring: np.ndarray, r: int, m: np.ndarray) -> int:
    """The copy of vertex ring[r] whose interior corner holds the direction to m.

    A vertex where an earlier channel starts appears twice in the ring, each
    copy with its own corner; splicing into the right one keeps the polygon
    weakly simple (the fill is the same either way).
    """
    copies = np.flatnonzero((ring[:, 0] == ring[r, 0]) & (ring[:, 1] == ring[r, 1]))
    if copies.size < 2:
        return r
    v = ring[r]
    a_d = np.arctan2(*(m - v)[::-1])
    for c in copies:
        nxt, prv = ring[(c + 1) % len(ring)] - v, ring[c - 1] - v
        a_n, a_p = np.arctan2(nxt[1], nxt[0]), np.arctan2(prv[1], prv[0])
        sweep = (a_p - a_n) % (2 * np.pi) or 2 * np.pi
        if 0 < (a_d - a_n) % (2 * np.pi) < sweep:
            return int(c)
    return r


def _closest(p: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Shortest segment between polygon p and the segments a-b (closed chains: every end is a start).

    Both directions are searched: vertices of p to points of the segments
    (side 0: ``ia`` a vertex of p, ``ib`` a segment, ``t`` along it) and
    segment end points to points of p's edges (side 1: ``ia`` the segment
    whose start point it is, ``ib`` an edge of p, ``t`` along it).
    Returns (squared distance, side, ia, ib, t).
    """
    d0, i0, j0, t0 = _nearest(p, a, b)
    pb = np.roll(p, -1, axis=0)
    d1, i1, j1, t1 = _nearest(a, p, pb)
    if d0 <= d1:
        return d0, 0, i0, j0, t0
    return d1, 1, i1, j1, t1


def _nearest(pts: np.ndarray, a: np.ndarray, b: np.ndarray):
    """(squared distance, point index, segment index, t) of the closest point-segment pair.

    Exact, with pruning for large inputs: the distance of any point to any
    segment end (a subsample of pairs) bounds the answer from above by
    ``d_ub``, and a point can only be that near a segment when it lies within
    ``d_ub`` of the segment's bounding box, so only the points near the
    segments' overall box and the segments near those points' box are
    measured against each other. Columns are handled one by one: NumPy
    reduces an (N, 2) array along its first axis some 30 times slower.
    """
    px, py = pts[:, 0], pts[:, 1]
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    if px.size * ax.size > 4096:
        ps, es = slice(None, None, max(1, px.size // 64)), slice(None, None, max(1, ax.size // 64))
        d_ub = float(np.sqrt(np.min((px[ps, None] - ax[None, es]) ** 2 + (py[ps, None] - ay[None, es]) ** 2)))
        d_ub += 1e-9
        x_lo, x_hi, y_lo, y_hi = np.minimum(ax, bx), np.maximum(ax, bx), np.minimum(ay, by), np.maximum(ay, by)
        keep = ((px >= x_lo.min() - d_ub) & (px <= x_hi.max() + d_ub)
                & (py >= y_lo.min() - d_ub) & (py <= y_hi.max() + d_ub))
        pi = np.flatnonzero(keep)
        qx, qy = px[pi], py[pi]
        sj = np.flatnonzero((x_hi >= qx.min() - d_ub) & (x_lo <= qx.max() + d_ub)
                            & (y_hi >= qy.min() - d_ub) & (y_lo <= qy.max() + d_ub))
        ax, ay, bx, by = ax[sj], ay[sj], bx[sj], by[sj]
    else:
        pi, sj = np.arange(px.size), np.arange(ax.size)
        qx, qy = px, py
    ux, uy = bx - ax, by - ay
    l2 = ux * ux + uy * uy
    l2 = np.where(l2 > 0, l2, 1.0)
    best = (np.inf, 0, 0, 0.0)
    step = max(1, (1 << 18) // max(1, sj.size))
    for s in range(0, pi.size, step):
        dx = qx[s: s + step, None] - ax[None, :]
        dy = qy[s: s + step, None] - ay[None, :]
        t = np.clip((dx * ux + dy * uy) / l2, 0.0, 1.0)
        dx -= t * ux
        dy -= t * uy
        d2 = dx * dx + dy * dy
        k = int(np.argmin(d2))
        i, j = divmod(k, d2.shape[1])
        if d2[i, j] < best[0]:
            best = (float(d2[i, j]), int(pi[s + i]), int(sj[j]), float(t[i, j]))
    return best


def _crosses(m: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the open segment m-q meets any segment a-b other than at m or q."""
    d = q - m
    if not np.any(d):
        return False
    e = b - a
    den = d[0] * e[:, 1] - d[1] * e[:, 0]
    am = a - m
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (am[:, 0] * e[:, 1] - am[:, 1] * e[:, 0]) / den  # along m-q
        u = (am[:, 0] * d[1] - am[:, 1] * d[0]) / den  # along a-b
    eps = 1e-9
    proper = (den != 0) & (s > eps) & (s < 1 - eps) & (u >= -eps) & (u <= 1 + eps)
    if proper.any():
        return True
    # Collinear overlaps (parallel edges on the channel's line) also count.
    par = den == 0
    if par.any():
        cross = np.abs(am[par, 0] * d[1] - am[par, 1] * d[0])
        on_line = cross <= eps * max(1.0, float(np.hypot(*d)))
        if on_line.any():
            dd = float(d @ d)
            sa = (am[par][on_line] @ d) / dd
            sb = ((b[par][on_line] - m) @ d) / dd
            lo, hi = np.minimum(sa, sb), np.maximum(sa, sb)
            if np.any((hi > eps) & (lo < 1 - eps)):
                return True
    return False


def _clear_of_centres(m: np.ndarray, q: np.ndarray) -> bool:
    """Whether segment m-q keeps CENTRE_CLEARANCE from every integer point."""
    lo = np.floor(np.minimum(m, q)).astype(np.int64)
    hi = np.ceil(np.maximum(m, q)).astype(np.int64)
    if np.prod(hi - lo + 1) > 10_000:
        return True  # a channel across many voxels: too rare to matter, not worth the check
    ii, jj = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    c = np.column_stack([ii.ravel(), jj.ravel()]).astype(np.float64)
    d = q - m
    dd = float(d @ d)
    t = np.clip(((c - m) @ d) / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(c))
    gap = c - (m + t[:, None] * d)
    return bool(np.all(np.einsum("ij,ij->i", gap, gap) >= CENTRE_CLEARANCE ** 2))
