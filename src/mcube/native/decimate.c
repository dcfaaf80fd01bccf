/* Safe quadric edge collapses (mcube.stages.collapse, mcube.stages.decimate).
 *
 * Fast-Quadric-Mesh-Simplification's sweeps (the engine inside
 * fast-simplification) on our own connectivity, with the link condition,
 * border rules, turn tests and frozen vertices on top; see the Python
 * modules for the scheme. Quadrics, errors and optimal positions are
 * computed with fast-simplification's formulas in its operation order, so
 * when nothing is refused the collapses and the vertex positions are its
 * own, bit for bit.
 *
 * The collapse state lives in arrays the caller allocated, described by a
 * DecState (its Python twin is mcube.stages.collapse._State); a sweep is one
 * call, so several states (the slabs of mcube.stages.decimate_split) can be
 * swept at once on different threads.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "mcube_native.h"

/* One collapse state. Vertex and face references are 32-bit (half the memory
 * traffic; 2^29 faces at most). Flags are one byte each. */
typedef struct {
    i64 n, m, cap;      /* vertices, faces, capacity of refs */
    double *V;          /* n x 3 positions (working copy, updated) */
    i32 *F;             /* m x 3 faces (working copy, relabelled) */
    double *Q;          /* n x 10 quadrics */
    double *err;        /* m x 8: three edge errors, their minimum, the original unit normal */
    u8 *falive;         /* m */
    i32 *vstart;        /* n: vertex -> slice of refs */
    i32 *vcount;        /* n */
    i32 *refs;          /* cap: 4 * face + corner */
    u8 *border;         /* n: on an open edge */
    u8 *locked;         /* n: frozen, or on a non-manifold / misoriented edge */
    u8 *dirty;          /* m: changed in this sweep */
    i64 *reasons;       /* 7 refusal counts */
    i32 *mark;          /* n: neighbour stamps of the link test */
    i32 *emark;         /* n: edge-error stamps */
    double *ebuf;       /* n */
    i32 *act;           /* m: faces still visited, in face order */
    u8 *stuck;          /* m: faces of closed tetrahedra */
    i32 *vtime;         /* n: clock of the last change around a vertex */
    i32 *rtime;         /* m x 3: clock of an edge slot's last refusal */
    i64 *head, *tail, *nxt0;  /* clusters: head[v] -> nxt0[...] -> tail[v] */
    i64 *st;            /* used, stamp, estamp, n_alive, n_act, clock, cap, (spare) */
} DecState;

/* Python's and numba's min/max of two floats: the first unless the second is
 * strictly smaller (larger), which fixes what a NaN gives. */
static inline double pmin(double a, double b) { return b < a ? b : a; }
static inline double pmax(double a, double b) { return b > a ? b : a; }

/* Quadric error of collapsing edge (a, b), and the position (x, y, z).
 * fast-simplification's calculate_error bit for bit (-1/det*d is -(1/det)*d
 * exactly, so one division serves the three coordinates); without an inverse
 * (or with both ends on a border) the best of a, b and the midpoint, ties to
 * the later candidate, as there. */
static inline double edge_error(const double *Q, const double *V, const u8 *border, i64 a, i64 b,
                                double *px, double *py, double *pz)
{
    const double *qa = Q + 10 * a, *qb = Q + 10 * b;
    double q0 = qa[0] + qb[0], q1 = qa[1] + qb[1], q2 = qa[2] + qb[2], q3 = qa[3] + qb[3];
    double q4 = qa[4] + qb[4], q5 = qa[5] + qb[5], q6 = qa[6] + qb[6], q7 = qa[7] + qb[7];
    double q8 = qa[8] + qb[8], q9 = qa[9] + qb[9];
    double det = q0 * q4 * q7 + q2 * q1 * q5 + q1 * q5 * q2 - q2 * q4 * q2 - q0 * q5 * q5 - q1 * q1 * q7;
    if (det != 0.0 && !(border[a] && border[b])) {
        /* cofactor determinants exactly as SymetricMatrix::det(...) */
        double d1 = q1 * q5 * q8 + q3 * q4 * q7 + q2 * q6 * q5 - q3 * q5 * q5 - q1 * q6 * q7 - q2 * q4 * q8;
        double d2 = q0 * q5 * q8 + q3 * q1 * q7 + q2 * q6 * q2 - q3 * q5 * q2 - q0 * q6 * q7 - q2 * q1 * q8;
        double d3 = q0 * q4 * q8 + q3 * q1 * q5 + q1 * q6 * q2 - q3 * q4 * q2 - q0 * q6 * q5 - q1 * q1 * q8;
        double inv = 1.0 / det;
        double x = -inv * d1, y = inv * d2, z = -inv * d3;
        *px = x;
        *py = y;
        *pz = z;
        return q0 * x * x + 2 * q1 * x * y + 2 * q2 * x * z + 2 * q3 * x + q4 * y * y
               + 2 * q5 * y * z + 2 * q6 * y + q7 * z * z + 2 * q8 * z + q9;
    }
    const double *va = V + 3 * a, *vb = V + 3 * b;
    double best = INFINITY, bx = 0.0, by = 0.0, bz = 0.0;
    for (int c = 0; c < 3; c++) {
        double x, y, z;
        if (c == 0) {
            x = va[0]; y = va[1]; z = va[2];
        } else if (c == 1) {
            x = vb[0]; y = vb[1]; z = vb[2];
        } else {
            x = 0.5 * (va[0] + vb[0]);
            y = 0.5 * (va[1] + vb[1]);
            z = 0.5 * (va[2] + vb[2]);
        }
        double e = q0 * x * x + 2 * q1 * x * y + 2 * q2 * x * z + 2 * q3 * x + q4 * y * y
                   + 2 * q5 * y * z + 2 * q6 * y + q7 * z * z + 2 * q8 * z + q9;
        if (c == 0 || e <= best) {
            best = e; bx = x; by = y; bz = z;
        }
    }
    *px = bx;
    *py = by;
    *pz = bz;
    return best;
}

/* Unit normal and offset (a, b, c, d) of the plane of triangle (i, j, k), as
 * fast-simplification computes it (it gets NaN for a zero-area face; zero
 * keeps the quadric finite). */
static inline void plane(const double *V, i64 i, i64 j, i64 k, double *out)
{
    const double *vi = V + 3 * i, *vj = V + 3 * j, *vk = V + 3 * k;
    double ux = vj[0] - vi[0], uy = vj[1] - vi[1], uz = vj[2] - vi[2];
    double vx = vk[0] - vi[0], vy = vk[1] - vi[1], vz = vk[2] - vi[2];
    double a = uy * vz - uz * vy, b = uz * vx - ux * vz, c = ux * vy - uy * vx;
    double ln = sqrt(a * a + b * b + c * c);
    if (ln > 0.0) {
        a = a / ln;
        b = b / ln;
        c = c / ln;
    } else {
        a = 0.0;
        b = 0.0;
        c = 0.0;
    }
    out[0] = a;
    out[1] = b;
    out[2] = c;
    out[3] = -(a * vi[0] + b * vi[1] + c * vi[2]);
}

/* Add the quadric of plane ax + by + cz + d = 0 to q (fast-simplification's term order). */
static inline void add_plane(double *q, double a, double b, double c, double d)
{
    q[0] += a * a;
    q[1] += a * b;
    q[2] += a * c;
    q[3] += a * d;
    q[4] += b * b;
    q[5] += b * c;
    q[6] += b * d;
    q[7] += c * c;
    q[8] += c * d;
    q[9] += d * d;
}

/* Q (n_out x 10, zeroed by the caller) += each face's plane quadric at the
 * images vmap[] of its corners (-1: none), in face order. */
MC_EXPORT void dec_cluster_quadrics(const double *V, const i64 *F, i64 m, const i64 *vmap, double *Q)
{
    double pl[4];
    for (i64 f = 0; f < m; f++) {
        const i64 *t = F + 3 * f;
        if (vmap[t[0]] < 0 && vmap[t[1]] < 0 && vmap[t[2]] < 0)
            continue;  /* a face no output vertex takes part of (e.g. outside a band) */
        plane(V, t[0], t[1], t[2], pl);
        for (int q = 0; q < 3; q++) {
            i64 v = vmap[t[q]];
            if (v >= 0)
                add_plane(Q + 10 * v, pl[0], pl[1], pl[2], pl[3]);
        }
    }
}

/* Vertex -> live faces as contiguous slices of refs, faces ascending; each
 * reference is 4 * face + corner (the vertex's place in the face). Returns
 * the length used. */
static i64 build_refs(const i32 *F, i64 m, const u8 *falive, i64 n, i32 *vstart, i32 *vcount, i32 *refs)
{
    memset(vcount, 0, (size_t)n * sizeof(i32));
    for (i64 f = 0; f < m; f++)
        if (falive[f])
            for (int j = 0; j < 3; j++)
                vcount[F[3 * f + j]]++;
    i64 s = 0;
    for (i64 v = 0; v < n; v++) {
        vstart[v] = (i32)s;
        s += vcount[v];
    }
    memset(vcount, 0, (size_t)n * sizeof(i32));
    for (i64 f = 0; f < m; f++)
        if (falive[f])
            for (int j = 0; j < 3; j++) {
                i64 v = F[3 * f + j];
                refs[vstart[v] + vcount[v]] = (i32)(4 * f + j);
                vcount[v]++;
            }
    return s;
}

/* Edge topology in one pass over the vertex rings: each undirected edge is
 * counted at its lower vertex, where every face using it is seen. Flags the
 * vertices on open edges (border) and on edges that are not manifold and
 * consistently oriented (keep: the decimation leaves those alone). counts:
 * open, non-manifold, misoriented edges (and a 0 for the non-manifold
 * vertices, which the collapse does not need). Returns -1 without memory. */
static int ring_topology(const i32 *F, i64 n, const i32 *vstart, const i32 *vcount, const i32 *refs,
                         u8 *border, u8 *keep, i64 *counts)
{
    i64 *seen = malloc((size_t)(n ? n : 1) * sizeof(i64));
    i64 *cnt = malloc((size_t)(n ? n : 1) * sizeof(i64));
    i64 *fwd = malloc((size_t)(n ? n : 1) * sizeof(i64));
    if (!seen || !cnt || !fwd) {
        free(seen);
        free(cnt);
        free(fwd);
        return -1;
    }
    for (i64 v = 0; v < n; v++) {
        seen[v] = -1;
        cnt[v] = 0;
        fwd[v] = 0;
    }
    i64 n_open = 0, n_nm = 0, n_mis = 0;
    for (i64 v = 0; v < n; v++) {
        i64 s0 = vstart[v], s1 = s0 + vcount[v];
        for (i64 x = s0; x < s1; x++) {
            i64 f = refs[x] >> 2, k = refs[x] & 3;
            for (int side = 0; side < 2; side++) {
                i64 w = F[3 * f + (side == 0 ? (k + 1) % 3 : (k + 2) % 3)];
                if (seen[w] != v) {
                    seen[w] = v;
                    cnt[w] = 0;
                    fwd[w] = 0;
                }
                cnt[w]++;
                if (side == 0)
                    fwd[w]++;  /* v -> w runs low -> high when w > v */
            }
        }
        for (i64 x = s0; x < s1; x++) {
            i64 f = refs[x] >> 2, k = refs[x] & 3;
            for (int side = 0; side < 2; side++) {
                i64 w = F[3 * f + (side == 0 ? (k + 1) % 3 : (k + 2) % 3)];
                if (w <= v || cnt[w] == 0)
                    continue;
                if (cnt[w] == 1) {
                    n_open++;
                    border[v] = 1;
                    border[w] = 1;
                } else if (cnt[w] > 2) {
                    n_nm++;
                    keep[v] = 1;
                    keep[w] = 1;
                } else if (fwd[w] != 1) {
                    n_mis++;
                    keep[v] = 1;
                    keep[w] = 1;
                }
                cnt[w] = 0;  /* counted once */
            }
        }
    }
    free(seen);
    free(cnt);
    free(fwd);
    counts[0] = n_open;
    counts[1] = n_nm;
    counts[2] = n_mis;
    counts[3] = 0;
    return 0;
}

/* The start of a collapse: vertex -> face lists, topology flags, quadrics,
 * edge errors and face normals. On entry s->locked holds the frozen flags
 * (the vertices the topology pass says to keep are added); with have_q, s->Q
 * holds the quadrics to start from, else they are summed from the faces per
 * vertex in face order, as fast-simplification does (so bit-identical).
 * counts: the input's defect counts. Returns 0, or -1 without memory. */
MC_EXPORT int dec_init(DecState *s, int have_q, i64 *counts)
{
    i64 n = s->n, m = s->m;
    const i32 *F = s->F;
    const double *V = s->V;
    double *err = s->err, *Q = s->Q;
    for (i64 f = 0; f < m; f++)
        s->falive[f] = 1;
    i64 used = build_refs(F, m, s->falive, n, s->vstart, s->vcount, s->refs);
    memset(s->border, 0, (size_t)n);
    if (ring_topology(F, n, s->vstart, s->vcount, s->refs, s->border, s->locked, counts))
        return -1;
    double *D = malloc((size_t)(m ? m : 1) * sizeof(double));
    i64 *emark = malloc((size_t)(n ? n : 1) * sizeof(i64));
    double *ebuf = malloc((size_t)(n ? n : 1) * sizeof(double));
    if (!D || !emark || !ebuf) {
        free(D);
        free(emark);
        free(ebuf);
        return -1;
    }
    /* One 64-byte row per face: the three edge errors, their minimum and the
     * face's original unit normal - what a visit to a face reads. */
    for (i64 f = 0; f < m; f++) {
        double pl[4];
        plane(V, F[3 * f], F[3 * f + 1], F[3 * f + 2], pl);
        double *e = err + 8 * f;
        e[0] = e[1] = e[2] = e[3] = e[7] = 0.0;
        e[4] = pl[0];
        e[5] = pl[1];
        e[6] = pl[2];
        D[f] = pl[3];
    }
    if (!have_q) {
        memset(Q, 0, (size_t)n * 10 * sizeof(double));
        for (i64 v = 0; v < n; v++)
            for (i64 r = s->vstart[v]; r < s->vstart[v] + s->vcount[v]; r++) {
                i64 f = s->refs[r] >> 2;
                add_plane(Q + 10 * v, err[8 * f + 4], err[8 * f + 5], err[8 * f + 6], D[f]);
            }
    }
    /* Edge errors, each edge computed once (at its lower end, where both of
     * its faces are seen) for both faces holding it. */
    for (i64 v = 0; v < n; v++)
        emark[v] = -1;
    for (i64 v = 0; v < n; v++)
        for (i64 r = s->vstart[v]; r < s->vstart[v] + s->vcount[v]; r++) {
            i64 f = s->refs[r] >> 2, k = s->refs[r] & 3;
            for (int side = 0; side < 2; side++) {
                i64 w = F[3 * f + (side == 0 ? (k + 1) % 3 : (k + 2) % 3)];
                if (w < v)
                    continue;
                if (emark[w] != v) {
                    double x, y, z;
                    emark[w] = v;
                    ebuf[w] = edge_error(Q, V, s->border, v, w, &x, &y, &z);
                }
                err[8 * f + (side == 0 ? k : (k + 2) % 3)] = ebuf[w];
            }
        }
    for (i64 f = 0; f < m; f++) {
        double *e = err + 8 * f;
        e[3] = pmin(e[0], pmin(e[1], e[2]));
    }
    free(D);
    free(emark);
    free(ebuf);
    s->st[0] = used;
    return 0;
}

/* Threshold sweep `it` of safe edge collapses over the state, in place.
 *
 * Stops early once stop_at faces are left. Returns 0 when it collapsed
 * nothing and no edge was waiting for a higher threshold (later sweeps
 * would repeat this one), else 1.
 *
 * Frozen vertices never take part in a collapse, nor do the ends of
 * non-manifold or misoriented edges. cos2_fold and cos2_turn: squared
 * cosines of the largest angle between a moved face's normal and its
 * original normal, and the normal it has before this collapse; min_n2: no
 * new face may have a squared doubled area this small. reasons[] counts the
 * attempts the safety tests refused although fast-simplification's would
 * pass: locked, not a 2-face edge, link condition, border/valence, turn,
 * non-finite position.
 *
 * An attempt depends only on the faces around its two ends, which change
 * only when a collapse merges into one of them or into one of their
 * neighbours: vtime stamps those vertices with the collapse count, rtime the
 * edge slots of faces with the count at which they were refused, and a
 * repeat (which would be refused again) is skipped. */
MC_EXPORT int dec_sweep(DecState *s, i64 it, double agg, i64 stop_at, double cos2_fold, double cos2_turn,
                        double min_n2, double max_err2)
{
    double *V = s->V, *Q = s->Q, *err = s->err, *ebuf = s->ebuf;
    i32 *F = s->F, *vstart = s->vstart, *vcount = s->vcount, *refs = s->refs;
    u8 *falive = s->falive, *border = s->border, *locked = s->locked, *dirty = s->dirty, *stuck = s->stuck;
    i32 *mark = s->mark, *emark = s->emark, *act = s->act, *vtime = s->vtime, *rtime = s->rtime;
    i64 *reasons = s->reasons, *head = s->head, *tail = s->tail, *nxt0 = s->nxt0, *st = s->st;
    i64 n = s->n, m = s->m;
    i64 used = st[0], stamp = st[1], estamp = st[2], n_alive = st[3], n_act = st[4], clock = st[5];
    i64 cap = st[6];
    if (it > 0 && it % 5 == 0)
        used = build_refs(F, m, falive, n, vstart, vcount, refs);
    memset(dirty, 0, (size_t)m);
    double thr = 1e-9 * pow(it + 3.0, agg);
    /* max_err2 > 0: no collapse whose quadric error (the sum of squared
     * distances to the cluster's input planes) exceeds it - every input plane
     * of a cluster then passes within sqrt(max_err2) of its vertex. Once the
     * threshold is capped, a sweep that collapses nothing ends the run. */
    int capped = max_err2 > 0.0 && thr >= max_err2;
    if (capped)
        thr = max_err2;
    i64 n_coll = 0;
    int waiting = 0;
    i64 k = 0;
    for (i64 ii = 0; ii < n_act; ii++) {
        i64 i = act[ii];
        if (!falive[i] || stuck[i])
            continue;
        act[k++] = (i32)i;  /* compacting as we go (faces only die behind the scan or at it) */
        if (dirty[i])
            continue;
        double *ei = err + 8 * i;
        if (ei[3] > thr) {
            waiting = 1;
            continue;
        }
        for (int j = 0; j < 3; j++) {
            if (!(ei[j] < thr)) {
                waiting = 1;
                continue;
            }
            i64 a = F[3 * i + j], b = F[3 * i + (j + 1) % 3];
            i32 *rt = rtime + 3 * i + j;
            if (*rt > 0 && vtime[a] <= *rt && vtime[b] <= *rt)
                continue;  /* refused before, and nothing around a or b has changed since */
            if (border[a] != border[b]) {
                *rt = (i32)clock;  /* fast-simplification's rule */
                continue;
            }
            if (locked[a] || locked[b]) {
                reasons[0]++;
                *rt = (i32)clock;
                continue;
            }
            double px, py, pz;
            edge_error(Q, V, border, a, b, &px, &py, &pz);
            if (!(isfinite(px) && isfinite(py) && isfinite(pz))) {
                reasons[5]++;
                *rt = (i32)clock;
                continue;
            }
            /* One pass over both endpoints' faces: neighbours for the link
             * condition, and the fold/sliver/turn tests on the faces that
             * survive and move. */
            stamp += 3;
            int open_fan = border[a] || border[b];
            i64 n_a = 0, n_shared = 0, n_common = 0, n_only_b = 0;
            int fs_bad = 0, turn_bad = 0;
            for (int side = 0; side < 2 && !fs_bad; side++) {
                i64 u = side == 0 ? a : b, o = side == 0 ? b : a;
                double ux = V[3 * u], uy = V[3 * u + 1], uz = V[3 * u + 2];
                for (i64 r = vstart[u]; r < vstart[u] + vcount[u]; r++) {
                    i64 f = refs[r] >> 2;
                    if (!falive[f])
                        continue;
                    i64 k0 = refs[r] & 3;
                    i64 i1 = F[3 * f + (k0 + 1) % 3], i2 = F[3 * f + (k0 + 2) % 3];
                    int shared = i1 == o || i2 == o;
                    /* Neighbours: inside a closed fan each one follows the
                     * vertex in exactly one face, on a border fan one does not. */
                    for (int q = 0; q < (open_fan ? 2 : 1); q++) {
                        i64 w = q == 0 ? i1 : i2;
                        if (w == o)
                            continue;
                        i64 mw = mark[w];
                        if (side == 0) {
                            if (mw != stamp) {
                                mark[w] = (i32)stamp;
                                n_a++;
                            }
                        } else if (mw == stamp) {
                            mark[w] = (i32)(stamp + 1);
                            n_common++;
                        } else if (mw != stamp + 1 && mw != stamp + 2) {
                            mark[w] = (i32)(stamp + 2);
                            n_only_b++;
                        }
                    }
                    if (shared && side == 0)
                        n_shared++;
                    if (shared)
                        continue;
                    /* fast-simplification's tests on unit edge vectors, written
                     * with squared lengths instead of divisions and roots (the
                     * same up to rounding): |cos| of the angle at p above 0.999
                     * is a sliver, a normal under 0.2 of its original a fold. */
                    const double *v1 = V + 3 * i1, *v2 = V + 3 * i2;
                    double e1x = v1[0] - px, e1y = v1[1] - py, e1z = v1[2] - pz;
                    double e2x = v2[0] - px, e2y = v2[1] - py, e2z = v2[2] - pz;
                    double l12 = (e1x * e1x + e1y * e1y + e1z * e1z) * (e2x * e2x + e2y * e2y + e2z * e2z);
                    double d12 = e1x * e2x + e1y * e2y + e1z * e2z;
                    if (l12 == 0.0 || d12 * d12 > 0.998001 * l12) {
                        fs_bad = 1;
                        break;
                    }
                    double nx = e1y * e2z - e1z * e2y, ny = e1z * e2x - e1x * e2z, nz = e1x * e2y - e1y * e2x;
                    double ln2 = nx * nx + ny * ny + nz * nz;
                    if (ln2 <= min_n2)
                        turn_bad = 1;  /* ours: a speck of a face (mcube.mesh.topology.degenerate_faces) */
                    const double *ef = err + 8 * f;
                    double f0 = ef[4], f1 = ef[5], f2 = ef[6];
                    double dn = nx * f0 + ny * f1 + nz * f2;
                    if (f0 * f0 + f1 * f1 + f2 * f2 > 0.0) {
                        if (dn < 0.0 || dn * dn < 0.04 * ln2) {
                            fs_bad = 1;
                            break;
                        }
                        if (dn * dn < cos2_fold * ln2)
                            turn_bad = 1;  /* ours, stricter: keep going */
                    }
                    if (!turn_bad) {
                        /* the face as it is now, u still in place */
                        double g1x = v1[0] - ux, g1y = v1[1] - uy, g1z = v1[2] - uz;
                        double g2x = v2[0] - ux, g2y = v2[1] - uy, g2z = v2[2] - uz;
                        double mx = g1y * g2z - g1z * g2y, my = g1z * g2x - g1x * g2z, mz = g1x * g2y - g1y * g2x;
                        double lm2 = mx * mx + my * my + mz * mz;
                        double dm = nx * mx + ny * my + nz * mz;
                        if (lm2 > 0.0 && (dm < 0.0 || dm * dm < cos2_turn * ln2 * lm2))
                            turn_bad = 1;  /* keep going: the fold test may refuse it anyway */
                    }
                }
            }
            if (fs_bad) {
                *rt = (i32)clock;
                continue;
            }
            /* Link condition for an edge: the common neighbours are exactly
             * the vertices opposite the edge (two inside, one on a border). */
            if (n_shared == 0 || n_shared > 2) {
                reasons[1]++;
                *rt = (i32)clock;
                continue;
            }
            if (n_common != n_shared) {
                reasons[2]++;
                *rt = (i32)clock;
                continue;
            }
            if (n_shared == 2 && border[a] && border[b]) {
                reasons[3]++;
                *rt = (i32)clock;
                continue;
            }
            if (n_a + n_only_b < ((border[a] || border[b]) ? 2 : 3)) {
                reasons[3]++;
                if (n_a + n_only_b == 2 && !(border[a] || border[b])) {
                    /* a closed tetrahedron: no vertex outside it, so it never changes */
                    for (i64 r = vstart[a]; r < vstart[a] + vcount[a]; r++)
                        stuck[refs[r] >> 2] = 1;
                    for (i64 r = vstart[b]; r < vstart[b] + vcount[b]; r++)
                        stuck[refs[r] >> 2] = 1;
                }
                *rt = (i32)clock;
                continue;
            }
            if (turn_bad) {
                reasons[4]++;
                *rt = (i32)clock;
                continue;
            }
            /* Apply: a absorbs b. */
            if (used + vcount[a] + vcount[b] > cap)
                used = build_refs(F, m, falive, n, vstart, vcount, refs);
            i64 start = used;
            for (i64 r = vstart[a]; r < vstart[a] + vcount[a]; r++) {
                i64 f = refs[r] >> 2;
                const i32 *t = F + 3 * f;
                if (falive[f] && !(t[0] == b || t[1] == b || t[2] == b))
                    refs[used++] = refs[r];
            }
            for (i64 r = vstart[b]; r < vstart[b] + vcount[b]; r++) {
                i64 f = refs[r] >> 2;
                if (!falive[f])
                    continue;
                i32 *t = F + 3 * f;
                if (t[0] == a || t[1] == a || t[2] == a) {
                    falive[f] = 0;
                    n_alive--;
                    continue;
                }
                t[refs[r] & 3] = (i32)a;
                refs[used++] = refs[r];
            }
            i64 cnt = used - start;
            if (cnt <= vcount[a]) {  /* fits where a's list was: no growth */
                for (i64 r = 0; r < cnt; r++)
                    refs[vstart[a] + r] = refs[start + r];
                used = start;
            } else {
                vstart[a] = (i32)start;
            }
            vcount[a] = (i32)cnt;
            vcount[b] = 0;
            border[a] = border[a] || border[b];
            V[3 * a] = px;
            V[3 * a + 1] = py;
            V[3 * a + 2] = pz;
            for (int c = 0; c < 10; c++)
                Q[10 * a + c] += Q[10 * b + c];
            nxt0[tail[a]] = head[b];
            tail[a] = tail[b];
            /* New errors for the edges at a, each computed once for its two
             * faces (the edge opposite a keeps its error). */
            estamp++;
            clock++;
            for (i64 r = vstart[a]; r < vstart[a] + vcount[a]; r++) {
                i64 f = refs[r] >> 2, k0 = refs[r] & 3;
                const i32 *t = F + 3 * f;
                dirty[f] = 1;
                vtime[t[0]] = (i32)clock;
                vtime[t[1]] = (i32)clock;
                vtime[t[2]] = (i32)clock;
                double *ef = err + 8 * f;
                for (int side = 0; side < 2; side++) {
                    i64 w = t[side == 0 ? (k0 + 1) % 3 : (k0 + 2) % 3];
                    if (emark[w] != estamp) {
                        double x, y, z;
                        emark[w] = (i32)estamp;
                        ebuf[w] = edge_error(Q, V, border, a, w, &x, &y, &z);
                    }
                    ef[side == 0 ? k0 : (k0 + 2) % 3] = ebuf[w];
                }
                ef[3] = pmin(ef[0], pmin(ef[1], ef[2]));
            }
            n_coll++;
            break;
        }
        if (n_alive <= stop_at) {
            for (i64 jj = ii + 1; jj < n_act; jj++)  /* the rest, unvisited */
                act[k++] = act[jj];
            break;
        }
    }
    st[0] = used;
    st[1] = stamp;
    st[2] = estamp;
    st[3] = n_alive;
    st[4] = k;
    st[5] = clock;
    return n_coll > 0 || (waiting && !capped);
}

/* For each of the n0 input vertices, the current vertex (of nh) whose
 * cluster head[i] -> nxt0[...] -> tail[i] holds it; -1 if none. */
MC_EXPORT void dec_cluster_rep(const i64 *head, const i64 *tail, i64 nh, const i64 *nxt0, i64 n0, i64 *rep)
{
    for (i64 o = 0; o < n0; o++)
        rep[o] = -1;
    for (i64 i = 0; i < nh; i++) {
        i64 o = head[i];
        while (o != -1) {
            rep[o] = i;
            if (o == tail[i])
                break;
            o = nxt0[o];
        }
    }
}
