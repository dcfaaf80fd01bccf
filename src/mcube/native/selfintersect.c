/* Self-intersection test of mcube.mesh.selfintersect: the narrow phase
 * (orientation predicates with a static error filter and plane/line
 * tolerances relative to the pair's longest edge, see the Python module's
 * docstring for what counts and why), the dual-tree and per-face searches
 * over the triangle BVH, their set-up, and the flat-fan (star) test.
 *
 * Keep the operation order of every expression: with FMA contraction off
 * (setup.py) the verdicts are reproducible bit for bit, and the tolerances
 * were tuned on exactly these roundings. */
#include <math.h>
#include <stdlib.h>

#include "mcube_native.h"
#include "mesh_geom.h"

/* A vertex within this fraction of the pair's longest edge from a face's plane is on it. */
#define REL_TOL 1e-9
/* Shewchuk's o3derrboundA = (7 + 56 eps) eps, eps = 2^-53, rounded up
 * (7.771561172376103e-16 * 1.0000001 in double arithmetic). */
#define O3D_ERR 7.77156194953222e-16
/* Work items are dealt to this many strided chunks, so each thread gets a fair
 * share of the few expensive items (they come in tree order). */
#define CHUNKS 64
/* Flat fans: sine limit of a sector or of a direction test, and the largest fan tested. */
#define STAR_SIN 1e-6
#define STAR_MAX 64

/* Everything the narrow phase and the searches read, in tree order with
 * locality-ordered vertices (see mcube.mesh.selfintersect._Prepared). */
typedef struct {
    const double *V;   /* (n, 3) vertices */
    const i64 *F;      /* (m, 3) faces in tree order */
    const i64 *CF;     /* (m, 3) canonical (welded) vertex ids of F */
    const double *NRM; /* (m, 4) unit normal and twice the area */
    const double *TOL; /* (m) plane tolerance: REL_TOL x longest edge */
    const u8 *STAR;    /* per canonical vertex: flat fan (pairs sharing only it need no test) */
    const u8 *skip;    /* (m) faces without a usable plane */
    const double *TB;  /* (m, 6) triangle boxes */
    const double *NB;  /* (2P, 6) node boxes */
    i64 logp, m;
    /* per 9-bit mask of vertex equalities (bit 3i+j: vertex i of f == vertex j of g):
     * number shared, last shared i, last shared j, first unshared i, first unshared j */
    signed char lut[512][5];
} Ctx;

static void shared_table(signed char lut[512][5])
{
    for (int mask = 0; mask < 512; mask++) {
        int n = 0, last = -1, fi = -1, fj = -1;
        for (int b = 0; b < 9; b++)
            if (mask >> b & 1) {
                n++;
                last = b;
            }
        for (int i = 2; i >= 0; i--)
            if (!(mask >> (3 * i) & 7)) fi = i;
        for (int j = 2; j >= 0; j--)
            if (!(mask & (0x49 << j))) fj = j; /* bits j, 3+j, 6+j */
        lut[mask][0] = (signed char)n;
        lut[mask][1] = (signed char)(n ? last / 3 : -1);
        lut[mask][2] = (signed char)(n ? last % 3 : -1);
        lut[mask][3] = (signed char)fi;
        lut[mask][4] = (signed char)fj;
    }
}

static inline int sgn(double x, double tol)
{
    if (x > tol) return 1;
    if (x < -tol) return -1;
    return 0;
}

#define VX(p, k) (V[3 * (p) + (k)])

/* Sign of det[a-d, b-d, c-d] with Shewchuk's static filter; 0 = zero or uncertain. */
static inline int orient3d(const double *V, i64 a, i64 b, i64 c, i64 d)
{
    double adx = VX(a, 0) - VX(d, 0), ady = VX(a, 1) - VX(d, 1), adz = VX(a, 2) - VX(d, 2);
    double bdx = VX(b, 0) - VX(d, 0), bdy = VX(b, 1) - VX(d, 1), bdz = VX(b, 2) - VX(d, 2);
    double cdx = VX(c, 0) - VX(d, 0), cdy = VX(c, 1) - VX(d, 1), cdz = VX(c, 2) - VX(d, 2);
    double bc = bdx * cdy - cdx * bdy;
    double ca = cdx * ady - adx * cdy;
    double ab = adx * bdy - bdx * ady;
    double det = adz * bc + bdz * ca + cdz * ab;
    double perm = (fabs(bdx * cdy) + fabs(cdx * bdy)) * fabs(adz) + (fabs(cdx * ady) + fabs(adx * cdy)) * fabs(bdz)
                  + (fabs(adx * bdy) + fabs(bdx * ady)) * fabs(cdz);
    return sgn(det, O3D_ERR * perm);
}

static inline int drop_axis(double nx, double ny, double nz)
{
    double ax = fabs(nx), ay = fabs(ny), az = fabs(nz);
    if (ax >= ay && ax >= az) return 0;
    if (ay >= az) return 1;
    return 2;
}

/* Side of c w.r.t. line ab in the plane dropping axis ax; 0 when c is within
 * distance tol of the line. A distance (not an area) tolerance keeps the signs
 * of nearly collinear segments mutually consistent. */
static inline int o2d(const double *V, int ax, i64 a, i64 b, i64 c, double tol)
{
    int i = ax == 0 ? 1 : 0, j = ax == 2 ? 1 : 2;
    double ux = VX(b, i) - VX(a, i), uy = VX(b, j) - VX(a, j);
    double v = ux * (VX(c, j) - VX(a, j)) - uy * (VX(c, i) - VX(a, i));
    return sgn(v, tol * sqrt(ux * ux + uy * uy));
}

static int seg_seg_2d(const double *V, int ax, i64 a, i64 b, i64 c, i64 d, double tol)
{
    int s1 = o2d(V, ax, a, b, c, tol), s2 = o2d(V, ax, a, b, d, tol);
    if (s1 * s2 > 0) return 0;
    int s3 = o2d(V, ax, c, d, a, tol), s4 = o2d(V, ax, c, d, b, tol);
    if (s3 * s4 > 0) return 0;
    if ((s1 == 0 && s2 == 0) || (s3 == 0 && s4 == 0)) {
        /* (Nearly) collinear - one segment has both ends on the other's line.
         * With tolerances the four signs need not agree then, so decide by the
         * overlap of the projections on the longest axis. */
        int k = 0;
        double best = -1.0;
        for (int q = 0; q < 3; q++) {
            if (q == ax) continue;
            double e = fabs(VX(b, q) - VX(a, q)) + fabs(VX(d, q) - VX(c, q));
            if (e > best) {
                best = e;
                k = q;
            }
        }
        double lo1 = pymin(VX(a, k), VX(b, k)), hi1 = pymax(VX(a, k), VX(b, k));
        double lo2 = pymin(VX(c, k), VX(d, k)), hi2 = pymax(VX(c, k), VX(d, k));
        return lo1 <= hi2 && lo2 <= hi1;
    }
    return 1;
}

static inline int point_in_tri_2d(const double *V, int ax, i64 p, i64 t0, i64 t1, i64 t2, double tol)
{
    int s0 = o2d(V, ax, t0, t1, p, tol), s1 = o2d(V, ax, t1, t2, p, tol), s2 = o2d(V, ax, t2, t0, p, tol);
    int has_pos = s0 > 0 || s1 > 0 || s2 > 0, has_neg = s0 < 0 || s1 < 0 || s2 < 0;
    return !(has_pos && has_neg);
}

/* Signed distance of vertex p from the plane of face t (unit normal NRM[t]). */
static inline double dist(const Ctx *c, i64 p, i64 t)
{
    const double *V = c->V, *n = c->NRM + 4 * t;
    i64 t0 = c->F[3 * t];
    return (VX(p, 0) - VX(t0, 0)) * n[0] + (VX(p, 1) - VX(t0, 1)) * n[1] + (VX(p, 2) - VX(t0, 2)) * n[2];
}

static inline int one_side(double d0, double d1, double d2, double tol)
{
    return ((d0 > tol) & (d1 > tol) & (d2 > tol)) | ((d0 < -tol) & (d1 < -tol) & (d2 < -tol));
}

/* Segment pq against face t in its plane's projection: both ends on the plane
 * (coplanar segment), or just one (the segment meets the plane there). */
static int seg_tri_2d(const Ctx *c, i64 p, i64 q, int p_on, int q_on, i64 t, double tol)
{
    const double *V = c->V, *n = c->NRM + 4 * t;
    i64 t0 = c->F[3 * t], t1 = c->F[3 * t + 1], t2 = c->F[3 * t + 2];
    int ax = drop_axis(n[0], n[1], n[2]);
    if (p_on && point_in_tri_2d(V, ax, p, t0, t1, t2, tol)) return 1;
    if (q_on && point_in_tri_2d(V, ax, q, t0, t1, t2, tol)) return 1;
    if (!(p_on && q_on)) return 0;
    return seg_seg_2d(V, ax, p, q, t0, t1, tol) || seg_seg_2d(V, ax, p, q, t1, t2, tol)
           || seg_seg_2d(V, ax, p, q, t2, t0, tol);
}

/* Closed segment pq against closed face t; dp, dq: signed distances of p, q from its plane. */
static int seg_tri_d(const Ctx *c, i64 p, i64 q, double dp, double dq, i64 t, double tol)
{
    int sp = sgn(dp, tol), sq = sgn(dq, tol);
    if (sp * sq > 0) return 0;
    if (sp == 0 || sq == 0)
        /* In the plane, or touching it at one end: decided in 2-D (the 3-D line
         * test is degenerate for a segment lying nearly in the plane). */
        return seg_tri_2d(c, p, q, sp == 0, sq == 0, t, tol);
    /* The segment crosses the plane at an angle: does the line pass through the face? */
    const double *V = c->V;
    i64 t0 = c->F[3 * t], t1 = c->F[3 * t + 1], t2 = c->F[3 * t + 2];
    int o1 = orient3d(V, p, q, t0, t1), o2 = orient3d(V, p, q, t1, t2);
    if (o1 * o2 < 0) return 0;
    int o3 = orient3d(V, p, q, t2, t0);
    int has_pos = o1 > 0 || o2 > 0 || o3 > 0, has_neg = o1 < 0 || o2 < 0 || o3 < 0;
    return !(has_pos && has_neg);
}

static inline int seg_tri(const Ctx *c, i64 p, i64 q, i64 t, double tol)
{
    return seg_tri_d(c, p, q, dist(c, p, t), dist(c, q, t), t, tol);
}

/* The narrow phase for faces f and g (tree positions), see the Python module docs. */
static int tri_tri(const Ctx *c, i64 f, i64 g)
{
    const i64 *F = c->F, *CF = c->CF;
    int mask = 0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            mask |= (CF[3 * f + i] == CF[3 * g + j]) << (3 * i + j);
    const signed char *lut = c->lut[mask];
    int shared = lut[0];
    double tol = pymax(c->TOL[f], c->TOL[g]);
    if (shared == 1) {
        /* One vertex v in common: a common point other than v exists iff the edge
         * opposite v in one face meets the other face - impossible when v's fan
         * projects to a plane without overlap (STAR). */
        int sf = lut[1], sg = lut[2];
        if (c->STAR[CF[3 * f + sf]]) return 0;
        i64 a = F[3 * f + (sf + 1) % 3], b = F[3 * f + (sf + 2) % 3];
        i64 cc = F[3 * g + (sg + 1) % 3], d = F[3 * g + (sg + 2) % 3];
        double da = dist(c, a, g), db = dist(c, b, g), dc = dist(c, cc, f), dd = dist(c, d, f);
        return seg_tri_d(c, a, b, da, db, g, tol) || seg_tri_d(c, cc, d, dc, dd, f, tol);
    }
    if (shared == 2) {
        /* Edge neighbours: non-coplanar faces meet only along the shared edge;
         * a coplanar fold-over (third vertices on the same side) overlaps. */
        int k = lut[3];
        i64 d = F[3 * g + lut[4]];
        if (fabs(dist(c, d, f)) > tol) return 0;
        i64 cc = F[3 * f + k], a = F[3 * f + (k + 1) % 3], b = F[3 * f + (k + 2) % 3];
        const double *n = c->NRM + 4 * f;
        int ax = drop_axis(n[0], n[1], n[2]);
        return o2d(c->V, ax, a, b, cc, tol) * o2d(c->V, ax, a, b, d, tol) > 0;
    }
    if (shared >= 3) return 0;
    /* Disjoint: quick rejection on each other's plane, then the six edges. */
    if (one_side(dist(c, F[3 * f], g), dist(c, F[3 * f + 1], g), dist(c, F[3 * f + 2], g), tol)) return 0;
    if (one_side(dist(c, F[3 * g], f), dist(c, F[3 * g + 1], f), dist(c, F[3 * g + 2], f), tol)) return 0;
    for (int i = 0; i < 3; i++)
        if (seg_tri(c, F[3 * f + i], F[3 * f + (i + 1) % 3], g, tol)) return 1;
    for (int i = 0; i < 3; i++)
        if (seg_tri(c, F[3 * g + i], F[3 * g + (i + 1) % 3], f, tol)) return 1;
    return 0;
}

/* Do boxes A[i] and B[j] (lo xyz, hi xyz) overlap? Non-short-circuit '&': no
 * unpredictable branches in the hottest test. */
static inline int overlap(const double *A, i64 i, const double *B, i64 j)
{
    const double *a = A + 6 * i, *b = B + 6 * j;
    return (a[0] <= b[3]) & (b[0] <= a[3]) & (a[1] <= b[4]) & (b[1] <= a[4]) & (a[2] <= b[5]) & (b[2] <= a[5]);
}

/* Self-collision of the tree below the node pair (a0, b0); (a, a) means
 * "within a". Both nodes of a pair sit at the same depth of the complete tree,
 * so they reach the leaves together. Writes pair k found as out[n_out + k]
 * while n_out + k < cap; returns the number of intersecting pairs. */
static i64 traverse(const Ctx *c, i64 a0, i64 b0, i64 *out, i64 cap, i64 n_out)
{
    const double *NB = c->NB, *TB = c->TB;
    const u8 *skip = c->skip;
    i64 p = (i64)1 << c->logp, m = c->m;
    i64 stack[4 * (64 + 2)][2];
    stack[0][0] = a0;
    stack[0][1] = b0;
    int top = 1;
    i64 count = 0;
    while (top > 0) {
        top--;
        i64 a = stack[top][0], b = stack[top][1];
        if (a == b) {
            if (NB[6 * a] > NB[6 * a + 3]) continue; /* an empty subtree (inverted box) */
            if (a < p) {
                stack[top][0] = 2 * a;
                stack[top][1] = 2 * a;
                stack[top + 1][0] = 2 * a + 1;
                stack[top + 1][1] = 2 * a + 1;
                stack[top + 2][0] = 2 * a;
                stack[top + 2][1] = 2 * a + 1;
                top += 3;
                continue;
            }
            if ((a - p) * LEAF >= m) continue;
        } else {
            if (!overlap(NB, a, NB, b)) continue;
            if (a < p) {
                for (i64 ca = 2 * a; ca <= 2 * a + 1; ca++)
                    for (i64 cb = 2 * b; cb <= 2 * b + 1; cb++) {
                        stack[top][0] = ca;
                        stack[top][1] = cb;
                        top++;
                    }
                continue;
            }
        }
        /* Leaf pair (or one leaf with itself). */
        i64 i0 = (a - p) * LEAF, i1 = i0 + LEAF < m ? i0 + LEAF : m;
        i64 j0 = (b - p) * LEAF, j1 = j0 + LEAF < m ? j0 + LEAF : m;
        for (i64 i = i0; i < i1; i++) {
            if (skip[i] || (a != b && !overlap(TB, i, NB, b))) continue;
            for (i64 j = a == b ? i + 1 : j0; j < j1; j++) {
                if (skip[j] || !overlap(TB, i, TB, j)) continue;
                if (tri_tri(c, i, j)) {
                    if (n_out + count < cap) {
                        out[2 * (n_out + count)] = i;
                        out[2 * (n_out + count) + 1] = j;
                    }
                    count++;
                }
            }
        }
    }
    return count;
}

static void init_ctx(Ctx *c, const double *V, const i64 *F, const i64 *CF, const double *NRM, const double *TOL,
                     const u8 *STAR, const u8 *skip, const double *TB, const double *NB, i64 logp, i64 m)
{
    c->V = V;
    c->F = F;
    c->CF = CF;
    c->NRM = NRM;
    c->TOL = TOL;
    c->STAR = STAR;
    c->skip = skip;
    c->TB = TB;
    c->NB = NB;
    c->logp = logp;
    c->m = m;
    shared_table(c->lut);
}

/* Intersecting pairs per work item (node pairs (a, b), items (n_items, 2)) of
 * chunks ch0..ch1-1 of CHUNKS (item w belongs to chunk w % CHUNKS): counts[w].
 * Pairs (tree positions) go to out (out_rows rows): with slot > 0, item w's
 * first ``slot`` pairs at row w * slot (one pass both counts and lists when no
 * item finds more); else, with out_rows > 0, all of them from row offsets[w]
 * (the second pass, once the counts are known); else nowhere. */
MC_EXPORT void si_run(const double *V, const i64 *F, const i64 *CF, const double *NRM, const double *TOL,
                      const u8 *STAR, const u8 *skip, const double *TB, const double *NB, i64 logp, i64 m,
                      const i64 *items, i64 n_items, const i64 *offsets, i64 *out, i64 out_rows, i64 slot, i64 ch0,
                      i64 ch1, i64 *counts)
{
    Ctx c;
    init_ctx(&c, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, m);
    for (i64 ch = ch0; ch < ch1; ch++)
        for (i64 w = ch; w < n_items; w += CHUNKS) {
            i64 a = items[2 * w], b = items[2 * w + 1];
            counts[w] = 0;
            if (a != b && !overlap(NB, a, NB, b)) continue;
            if (slot > 0) counts[w] = traverse(&c, a, b, out + 2 * w * slot, slot, 0);
            else if (out_rows > 0) counts[w] = traverse(&c, a, b, out, out_rows, offsets[w]);
            else counts[w] = traverse(&c, a, b, out, 0, 0);
        }
}

/* Pairs of face i (tree position) with every face whose box overlaps its box;
 * a partner j also in the subset is taken only when j > i, so each pair is
 * found once. Writes (min, max) pairs like traverse; returns their number. */
static i64 query(const Ctx *c, i64 i, const u8 *in_sub, i64 *out, i64 cap, i64 n_out)
{
    const double *NB = c->NB, *TB = c->TB;
    i64 p = (i64)1 << c->logp, m = c->m;
    i64 stack[2 * (64 + 2)];
    stack[0] = 1;
    int top = 1;
    i64 count = 0;
    while (top > 0) {
        i64 n = stack[--top];
        if (!overlap(TB, i, NB, n)) continue;
        if (n < p) {
            stack[top] = 2 * n;
            stack[top + 1] = 2 * n + 1;
            top += 2;
            continue;
        }
        i64 j0 = (n - p) * LEAF, j1 = j0 + LEAF < m ? j0 + LEAF : m;
        for (i64 j = j0; j < j1; j++) {
            if (j == i || c->skip[j] || (in_sub[j] && j < i) || !overlap(TB, i, TB, j)) continue;
            /* Same argument order as the full traversal (lower tree position
             * first): the narrow phase is not bit-for-bit symmetric. */
            if (i < j ? tri_tri(c, i, j) : tri_tri(c, j, i)) {
                if (n_out + count < cap) {
                    out[2 * (n_out + count)] = i < j ? i : j;
                    out[2 * (n_out + count) + 1] = i < j ? j : i;
                }
                count++;
            }
        }
    }
    return count;
}

/* query() for each subset face sub[s] (tree positions; in_sub marks them) of
 * chunks ch0..ch1-1 of CHUNKS (s belongs to chunk s % CHUNKS): counts[s], and
 * with out_rows > 0 the pairs from row offsets[s]. */
MC_EXPORT void si_run_subset(const double *V, const i64 *F, const i64 *CF, const double *NRM, const double *TOL,
                             const u8 *STAR, const u8 *skip, const double *TB, const double *NB, i64 logp, i64 m,
                             const i64 *sub, i64 n_sub, const u8 *in_sub, const i64 *offsets, i64 *out,
                             i64 out_rows, i64 ch0, i64 ch1, i64 *counts)
{
    Ctx c;
    init_ctx(&c, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, m);
    for (i64 ch = ch0; ch < ch1; ch++)
        for (i64 s = ch; s < n_sub; s += CHUNKS) {
            i64 i = sub[s];
            counts[s] = skip[i] ? 0 : query(&c, i, in_sub, out, out_rows, out_rows > 0 ? offsets[s] : 0);
        }
}

/* The narrow phase for one pair (rows f and g of the arrays). */
MC_EXPORT i64 si_tri_tri(const double *V, const i64 *F, const i64 *CF, const double *NRM, const double *TOL,
                         const u8 *STAR, i64 f, i64 g)
{
    Ctx c;
    init_ctx(&c, V, F, CF, NRM, TOL, STAR, NULL, NULL, NULL, 0, 0);
    return tri_tri(&c, f, g);
}

/* Per face t0..t1-1: unit normal and twice the area (nx, ny, nz, |n|), and the
 * plane tolerance REL_TOL x the longest edge. */
MC_EXPORT void si_face_geometry(const double *V, const i64 *F, i64 t0, i64 t1, double *nrm, double *tol)
{
    for (i64 t = t0; t < t1; t++) {
        i64 a = F[3 * t], b = F[3 * t + 1], c = F[3 * t + 2];
        double ux = VX(b, 0) - VX(a, 0), uy = VX(b, 1) - VX(a, 1), uz = VX(b, 2) - VX(a, 2);
        double wx = VX(c, 0) - VX(a, 0), wy = VX(c, 1) - VX(a, 1), wz = VX(c, 2) - VX(a, 2);
        double nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
        double nlen = sqrt(nx * nx + ny * ny + nz * nz);
        double inv = nlen > 0 ? 1.0 / nlen : 0.0;
        nrm[4 * t] = nx * inv;
        nrm[4 * t + 1] = ny * inv;
        nrm[4 * t + 2] = nz * inv;
        nrm[4 * t + 3] = nlen;
        i64 xs[3] = {a, b, c}, ys[3] = {b, c, a};
        double e = 0.0;
        for (int q = 0; q < 3; q++) {
            double dx = VX(xs[q], 0) - VX(ys[q], 0), dy = VX(xs[q], 1) - VX(ys[q], 1);
            double dz = VX(xs[q], 2) - VX(ys[q], 2);
            e = pymax(e, dx * dx + dy * dy + dz * dz);
        }
        tol[t] = REL_TOL * sqrt(e);
    }
}

/* Vertex ids in order of first use by the (tree-ordered) faces FS, for memory
 * locality (unused vertices last), and the largest side of the finite
 * vertices' box (the degenerate-area scale; 0 without finite vertices). */
MC_EXPORT double si_renumber(const double *V, i64 n, const i64 *FS, i64 m, i64 *new_id)
{
    for (i64 x = 0; x < n; x++)
        new_id[x] = -1;
    i64 nxt = 0;
    for (i64 x = 0; x < 3 * m; x++)
        if (new_id[FS[x]] < 0) new_id[FS[x]] = nxt++;
    for (i64 x = 0; x < n; x++)
        if (new_id[x] < 0) new_id[x] = nxt++;
    double lo0 = INFINITY, lo1 = INFINITY, lo2 = INFINITY, hi0 = -INFINITY, hi1 = -INFINITY, hi2 = -INFINITY;
    int any = 0;
    for (i64 x = 0; x < n; x++) {
        const double *p = V + 3 * x;
        if (isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2])) {
            any = 1;
            lo0 = pymin(lo0, p[0]);
            hi0 = pymax(hi0, p[0]);
            lo1 = pymin(lo1, p[1]);
            hi1 = pymax(hi1, p[1]);
            lo2 = pymin(lo2, p[2]);
            hi2 = pymax(hi2, p[2]);
        }
    }
    return any ? pymax(hi0 - lo0, pymax(hi1 - lo1, hi2 - lo2)) : 0.0;
}

/* Vertices x0..x1-1 to their new ids: Vn[new[x]] = V[x], and without welding
 * the star mask renumbered alike (with welding it stays in the canonical ids). */
MC_EXPORT void si_prepare_vertices(const double *V, const i64 *new_id, const u8 *star, i64 weld, i64 x0, i64 x1,
                                   double *Vn, u8 *STAR)
{
    for (i64 x = x0; x < x1; x++) {
        i64 y = new_id[x];
        Vn[3 * y] = V[3 * x];
        Vn[3 * y + 1] = V[3 * x + 1];
        Vn[3 * y + 2] = V[3 * x + 2];
        if (!weld) STAR[y] = star[x];
    }
}

/* Faces t0..t1-1 (tree order): renumbered Fn, canonical CF (with weld; else CF
 * is Fn and not written), face geometry on Vn, and the skip mask: a repeated
 * canonical index, a non-finite box or twice the area at most
 * 1e-12 x scale^2 (the criterion of mcube.mesh.topology.degenerate_faces). */
MC_EXPORT void si_prepare_faces(const double *Vn, const i64 *FS, const i64 *new_id, const i64 *canon, i64 weld,
                                const double *TB, double scale, i64 t0, i64 t1, i64 *Fn, i64 *CF, double *nrm,
                                double *tol, u8 *skip)
{
    double s = 1e-12 * scale * scale, thr = s * s;
    for (i64 t = t0; t < t1; t++)
        for (int k = 0; k < 3; k++) {
            Fn[3 * t + k] = new_id[FS[3 * t + k]];
            if (weld) CF[3 * t + k] = canon[FS[3 * t + k]];
        }
    si_face_geometry(Vn, Fn, t0, t1, nrm, tol);
    const i64 *C = weld ? CF : Fn;
    for (i64 t = t0; t < t1; t++) {
        i64 a = C[3 * t], b = C[3 * t + 1], c = C[3 * t + 2];
        int bad = a == b || b == c || a == c || !(nrm[4 * t + 3] * nrm[4 * t + 3] > thr);
        for (int k = 0; k < 6; k++)
            if (!isfinite(TB[6 * t + k])) bad = 1;
        skip[t] = (u8)bad;
    }
}

/* star[v] for v = todo[q0..q1-1]: does v's fan project onto a plane without
 * overlap? (an interior manifold vertex whose faces, projected along the
 * normalised sum of their normals, are all counter-clockwise and wind around v
 * exactly once; see mcube.mesh.selfintersect.star_vertices). The rest of star
 * is left as it is. */
MC_EXPORT void si_star(const double *V, const i64 *start, const i64 *nxt, const i64 *prv, const i64 *todo, i64 q0,
                       i64 q1, u8 *star)
{
    for (i64 q = q0; q < q1; q++) {
        i64 v = todo[q], s = start[v], e = start[v + 1];
        star[v] = 0;
        if (e - s < 3 || e - s > STAR_MAX) continue;
        int ok = 1;
        for (i64 i = s; i < e && ok; i++) { /* a closed fan: each neighbour once as next, once as previous corner */
            i64 a = nxt[i], n_next = 0, n_prev = 0;
            for (i64 j = s; j < e; j++) {
                n_next += nxt[j] == a;
                n_prev += prv[j] == a;
            }
            if (n_next != 1 || n_prev != 1 || a == v || prv[i] == v) ok = 0;
        }
        if (!ok) continue;
        double px = VX(v, 0), py = VX(v, 1), pz = VX(v, 2);
        double nx = 0.0, ny = 0.0, nz = 0.0;
        for (i64 i = s; i < e; i++) {
            double ux = VX(nxt[i], 0) - px, uy = VX(nxt[i], 1) - py, uz = VX(nxt[i], 2) - pz;
            double wx = VX(prv[i], 0) - px, wy = VX(prv[i], 1) - py, wz = VX(prv[i], 2) - pz;
            nx += uy * wz - uz * wy;
            ny += uz * wx - ux * wz;
            nz += ux * wy - uy * wx;
        }
        double nn = sqrt(nx * nx + ny * ny + nz * nz);
        if (!(nn > 0.0)) continue; /* (zero or NaN) */
        nx /= nn;
        ny /= nn;
        nz /= nn;
        i64 r0 = nxt[s];
        double rx = VX(r0, 0) - px, ry = VX(r0, 1) - py, rz = VX(r0, 2) - pz;
        double rl = sqrt(rx * rx + ry * ry + rz * rz);
        int covering = 0; /* sectors that contain the direction r (half-open: a sector's start edge is in it) */
        for (i64 i = s; i < e; i++) {
            double ux = VX(nxt[i], 0) - px, uy = VX(nxt[i], 1) - py, uz = VX(nxt[i], 2) - pz;
            double wx = VX(prv[i], 0) - px, wy = VX(prv[i], 1) - py, wz = VX(prv[i], 2) - pz;
            double ul = sqrt(ux * ux + uy * uy + uz * uz), wl = sqrt(wx * wx + wy * wy + wz * wz);
            double area = nx * (uy * wz - uz * wy) + ny * (uz * wx - ux * wz) + nz * (ux * wy - uy * wx);
            if (!(area > STAR_SIN * ul * wl)) {
                ok = 0;
                break;
            }
            if (nxt[i] == r0) {
                covering++;
                continue;
            }
            if (prv[i] == r0) continue;
            double c1 = nx * (uy * rz - uz * ry) + ny * (uz * rx - ux * rz) + nz * (ux * ry - uy * rx);
            double c2 = nx * (ry * wz - rz * wy) + ny * (rz * wx - rx * wz) + nz * (rx * wy - ry * wx);
            if (fabs(c1) <= STAR_SIN * ul * rl || fabs(c2) <= STAR_SIN * rl * wl) {
                ok = 0;
                break;
            }
            if (c1 > 0.0 && c2 > 0.0) covering++;
        }
        star[v] = (u8)(ok && covering == 1);
    }
}
