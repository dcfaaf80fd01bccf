/* Marching cubes (Lewiner's MC33 cases, Flying-Edges passes): the kernels of
 * mcube.stages.mc_engine, which holds the driver, the prefix sums and the
 * description of the three passes.
 *
 * The volume is a C-contiguous array (N0, N1, N2) of one of four dtypes
 * (code 0 uint8, 1 int16, 2 float32, 3 float64); a "row" is a[p, q, :].
 * ``geo`` = (o0, o1, o2, w0, w1, w2, b, N1, N2): the grid the kernels see is
 * the window [o0:o0+w0, o1:o1+w1, o2:o2+w2] surrounded by b (0 or 1) layers
 * of the value ``pad``, so it has n0 x n1 x n2 = (w0+2b) x (w1+2b) x (w2+2b)
 * points.
 *
 * The kernels number a cube's corners in this view's frame, the way Lewiner
 * would with x = r, y = q, z = p: the cube at (p, q, r) has corners
 * 0:(p,q,r) 1:(p,q,r+1) 2:(p,q+1,r+1) 3:(p,q+1,r) 4:(p+1,q,r) 5:(p+1,q,r+1)
 * 6:(p+1,q+1,r+1) 7:(p+1,q+1,r), and edges as in mc_tables.EDGE_CORNERS.
 * The tables (one int32 blob, see mc_engine._frame_tables) map this onto
 * Lewiner's frame on the data axes.
 *
 * bits[p, q, w] bit k is the inside state of point r = 64 w + k of row
 * (p, q). Vertices are numbered row by row (rows in C order); within row
 * (p, q) come its crossing edges along r, then those toward (p, q+1), then
 * those toward (p+1, q), each by increasing r. Vertices inside cubes follow
 * all edge vertices, again row by row.
 *
 * Each pass handles the slabs p = first, first + step, ... (the driver deals
 * them round-robin to its threads); slabs write disjoint parts of the
 * outputs, so the result does not depend on the number of threads.
 */
#include "mcube_native.h"

#include <float.h>
#include <math.h>
#include <string.h>

typedef uint64_t u64;

#define ALL_BITS (~(u64)0)
/* Lewiner's tolerance for tied tests (numpy.spacing(1.0), as scikit-image). */
#define EPS DBL_EPSILON
/* Edge vertices stay this fraction of an edge away from grid points. */
#define T_MIN 1e-6
/* How far a chord-split vertex moves from the chord's midpoint inwards. */
#define SPLIT_PULL 0.1
/* Most vertex labels a tiling may use (12 edges, the centre, chord splits);
 * the driver checks the tables against it. */
#define MAX_LABELS 32

/* Corners (A, B, C, D) of the six faces of Lewiner's face test. */
static const int FC[6][4] = {{0, 4, 5, 1}, {1, 5, 6, 2}, {2, 6, 7, 3}, {3, 7, 4, 0}, {0, 3, 2, 1}, {4, 7, 6, 5}};
/* The two corners of each cube edge. */
static const int EC[12][2] = {{0, 1}, {1, 2}, {2, 3}, {3, 0}, {4, 5}, {5, 6},
                              {6, 7}, {7, 4}, {0, 4}, {1, 5}, {2, 6}, {3, 7}};
/* Interior test along a reference edge: the edge's corners (a, b), whose iso
 * point fixes the plane, then the (B, C, D) corner pairs interpolated in it. */
static const int IE[12][8] = {
    {0, 1, 3, 2, 7, 6, 4, 5}, {1, 2, 0, 3, 4, 7, 5, 6}, {2, 3, 1, 0, 5, 4, 6, 7}, {3, 0, 2, 1, 6, 5, 7, 4},
    {4, 5, 7, 6, 3, 2, 0, 1}, {5, 6, 4, 7, 0, 3, 1, 2}, {6, 7, 5, 4, 1, 0, 2, 3}, {7, 4, 6, 5, 2, 1, 3, 0},
    {0, 4, 3, 7, 2, 6, 1, 5}, {1, 5, 0, 4, 3, 7, 2, 6}, {2, 6, 1, 5, 0, 4, 3, 7}, {3, 7, 2, 6, 1, 5, 0, 4},
};
/* Offsets (p, q, r) of the kernels' corners 0-7. */
static const double CPQR[8][3] = {{0, 0, 0}, {0, 0, 1}, {0, 1, 1}, {0, 1, 0},
                                  {1, 0, 0}, {1, 0, 1}, {1, 1, 1}, {1, 1, 0}};

/* The resolved tables (mc_tables.ResolvedTables in the view's frame), as
 * pointers into the int32 blob: its first 19 entries are the offsets of the
 * arrays, in this order. */
typedef struct {
    const i32 *needs, *n_faces, *faces, *entry_base, *kind, *edge, *s, *tile_a, *tile_b, *tile_off, *tile_n,
        *tile_extra, *tile_center, *tile_split_off, *tile_n_split, *tris, *splits, *idxmap, *cmap;
} Tables;

static void unpack_tables(const i32 *blob, Tables *t)
{
    const i32 **dst[19] = {&t->needs, &t->n_faces, &t->faces, &t->entry_base, &t->kind, &t->edge, &t->s,
                           &t->tile_a, &t->tile_b, &t->tile_off, &t->tile_n, &t->tile_extra, &t->tile_center,
                           &t->tile_split_off, &t->tile_n_split, &t->tris, &t->splits, &t->idxmap, &t->cmap};
    for (int i = 0; i < 19; i++)
        *dst[i] = blob + blob[i];
}

typedef struct {
    i64 o0, o1, o2, w0, w1, w2, b, N1, N2;
    i64 n0, n1, n2, n_words;
    double pad;
} Geo;

static Geo make_geo(const i64 *g, double pad)
{
    Geo G = {g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], 0, 0, 0, 0, pad};
    G.n0 = G.w0 + 2 * G.b;
    G.n1 = G.w1 + 2 * G.b;
    G.n2 = G.w2 + 2 * G.b;
    G.n_words = (G.n2 + 63) / 64;
    return G;
}

/* ---------------------------------------------------------------------------
 * Bit rows
 * ------------------------------------------------------------------------- */

#if defined(__GNUC__) || defined(__clang__)
static inline int popcount64(u64 x) { return __builtin_popcountll(x); }
static inline int ctz64(u64 x) { return __builtin_ctzll(x); }
#else
static inline int popcount64(u64 x)
{
    x = x - ((x >> 1) & 0x5555555555555555ULL);
    x = (x & 0x3333333333333333ULL) + ((x >> 2) & 0x3333333333333333ULL);
    x = (x + (x >> 4)) & 0x0F0F0F0F0F0F0F0FULL;
    return (int)((x * 0x0101010101010101ULL) >> 56);
}
static inline int ctz64(u64 x)
{
    int n = 0;
    while (!(x & 1)) {
        x >>= 1;
        n++;
    }
    return n;
}
#endif

/* Mask of the bits of word w that stand for positions < n_bits. */
static inline u64 valid(i64 w, i64 n_bits)
{
    i64 lo = w * 64;
    if (n_bits >= lo + 64)
        return ALL_BITS;
    if (n_bits <= lo)
        return 0;
    return ((u64)1 << (n_bits - lo)) - 1;
}

/* Word w of a row shifted by one point: bit k is the state at 64 w + k + 1. */
static inline u64 next_word(const u64 *row, i64 w, i64 n_words)
{
    u64 x = row[w] >> 1;
    if (w + 1 < n_words)
        x |= row[w + 1] << 63;
    return x;
}

static inline int bit(const u64 *row, i64 r) { return (int)((row[r >> 6] >> (r & 63)) & 1); }

/* ---------------------------------------------------------------------------
 * Pass 1: bit-packed states of every row and its number of crossings along r
 * ------------------------------------------------------------------------- */

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
#define GATHER_BYTES 0
#else
#define GATHER_BYTES 1
#endif
/* Multiplying 8 little-endian 0/1 bytes by this puts them, as bits, in the top byte. */
#define GATHER 0x0102040810204080ULL

/* pack_row_T: the inside states of n points of one row, 64 to a word, into
 * out[0..n_words). Whole words compare into bytes first (a loop the compiler
 * vectorises), then each 8 bytes of 0/1 become 8 bits with a multiplication. */
#define PACK_ROW(NAME, T)                                                                          \
    static void NAME(const T *row, i64 n, T thr, int below, u64 *out, i64 n_words)                 \
    {                                                                                              \
        for (i64 w = 0; w < n_words; w++) {                                                        \
            i64 m = n - 64 * w;                                                                    \
            u64 word = 0;                                                                          \
            if (m <= 0) { /* words beyond the row (room for the pad) */                            \
                out[w] = 0;                                                                        \
                continue;                                                                          \
            }                                                                                      \
            const T *x = row + 64 * w;                                                             \
            if (m >= 64 && GATHER_BYTES) {                                                         \
                u8 tmp[64];                                                                        \
                u64 t8[8];                                                                         \
                if (below)                                                                         \
                    for (int k = 0; k < 64; k++)                                                   \
                        tmp[k] = x[k] < thr;                                                       \
                else                                                                               \
                    for (int k = 0; k < 64; k++)                                                   \
                        tmp[k] = x[k] > thr;                                                       \
                memcpy(t8, tmp, 64);                                                               \
                for (int j = 0; j < 8; j++)                                                        \
                    word |= ((t8[j] * GATHER) >> 56) << (8 * j);                                   \
            } else {                                                                               \
                if (m > 64)                                                                        \
                    m = 64;                                                                        \
                for (i64 k = 0; k < m; k++)                                                        \
                    word |= (u64)(below ? x[k] < thr : x[k] > thr) << k;                           \
            }                                                                                      \
            out[w] = word;                                                                         \
        }                                                                                          \
    }
PACK_ROW(pack_row_u8, uint8_t)
PACK_ROW(pack_row_i16, int16_t)
PACK_ROW(pack_row_f32, float)
PACK_ROW(pack_row_f64, double)

/* Shift a packed row up by one point and put the pad state at both ends. */
static void shift_in_pad(u64 *row, i64 n_words, i64 n_bits, u64 pad_word)
{
    for (i64 w = n_words - 1; w >= 0; w--) {
        u64 x = row[w] << 1;
        if (w > 0)
            x |= row[w - 1] >> 63;
        row[w] = x;
    }
    row[0] |= pad_word & 1;
    i64 last = n_bits - 1;
    row[last >> 6] |= (pad_word & 1) << (last & 63);
}

static void scan_slab(const void *a, int code, const Geo *g, double thr, int below, u64 pad_word, i64 p,
                      u64 *bits, i32 *n_r)
{
    const i64 n1 = g->n1, n2 = g->n2, nw = g->n_words, b = g->b;
    u64 *slab_bits = bits + p * n1 * nw;
    if (p < b || p >= b + g->w0) { /* a pad slab */
        for (i64 q = 0; q < n1; q++) {
            for (i64 w = 0; w < nw; w++)
                slab_bits[q * nw + w] = pad_word & valid(w, n2);
            n_r[p * n1 + q] = 0;
        }
        return;
    }
    i64 first = ((g->o0 + p - b) * g->N1 + g->o1) * g->N2 + g->o2; /* element (p, 0, 0) of the window */
    for (i64 q = 0; q < g->w1; q++) {
        i64 e = first + q * g->N2;
        u64 *out = slab_bits + (b + q) * nw;
        switch (code) {
        case 0: pack_row_u8((const uint8_t *)a + e, g->w2, (uint8_t)thr, below, out, nw); break;
        case 1: pack_row_i16((const int16_t *)a + e, g->w2, (int16_t)thr, below, out, nw); break;
        case 2: pack_row_f32((const float *)a + e, g->w2, (float)thr, below, out, nw); break;
        default: pack_row_f64((const double *)a + e, g->w2, thr, below, out, nw); break;
        }
    }
    if (b) {
        for (i64 w = 0; w < nw; w++) {
            slab_bits[w] = pad_word & valid(w, n2);
            slab_bits[(n1 - 1) * nw + w] = pad_word & valid(w, n2);
        }
        for (i64 q = 1; q < n1 - 1; q++)
            shift_in_pad(slab_bits + q * nw, nw, n2, pad_word);
    }
    for (i64 q = 0; q < n1; q++) {
        const u64 *row = slab_bits + q * nw;
        i64 cnt = 0;
        for (i64 w = 0; w < nw; w++)
            cnt += popcount64((row[w] ^ next_word(row, w, nw)) & valid(w, n2 - 1));
        n_r[p * n1 + q] = (i32)cnt;
    }
}

/* Pass 1 over slabs first, first + step, ...: bits (n0, n1, n_words) and n_r
 * (n0, n1), the crossings along r of every row. ``thr`` is a value of the
 * data's type with ``x > thr`` == ``x > iso`` (``<`` when ``below``);
 * ``pad_inside`` says whether the pad value is inside. */
MC_EXPORT void mc_scan(const void *a, i64 code, const i64 *geo, double pad, double thr, i64 below,
                       i64 pad_inside, i64 first, i64 step, u64 *bits, i32 *n_r)
{
    Geo g = make_geo(geo, pad);
    u64 pad_word = pad_inside ? ALL_BITS : 0;
    for (i64 p = first; p < g.n0; p += step)
        scan_slab(a, (int)code, &g, thr, (int)below, pad_word, p, bits, n_r);
}

/* ---------------------------------------------------------------------------
 * Values and Lewiner's tests
 * ------------------------------------------------------------------------- */

/* The value at point (p, q, r) of the (virtually padded) grid, as a double. */
static inline double value_at(const void *a, int code, const Geo *g, i64 p, i64 q, i64 r)
{
    i64 i = p - g->b, j = q - g->b, k = r - g->b;
    if (i < 0 || j < 0 || k < 0 || i >= g->w0 || j >= g->w1 || k >= g->w2)
        return g->pad;
    i64 e = ((g->o0 + i) * g->N1 + g->o1 + j) * g->N2 + g->o2 + k;
    switch (code) {
    case 0: return (double)((const uint8_t *)a)[e];
    case 1: return (double)((const int16_t *)a)[e];
    case 2: return (double)((const float *)a)[e];
    default: return ((const double *)a)[e];
    }
}

/* sgn * (value - iso) at (p, q, r): positive inside. */
static inline double val(const void *a, int code, const Geo *g, i64 p, i64 q, i64 r, double iso, double sgn)
{
    return sgn * (value_at(a, code, g, p, q, r) - iso);
}

/* Corner values of the cube (p, q, r) in the kernels' corner order. */
static void cube_values(const void *a, int code, const Geo *g, i64 p, i64 q, i64 r, double iso, double sgn,
                        double *vv)
{
    vv[0] = val(a, code, g, p, q, r, iso, sgn);
    vv[1] = val(a, code, g, p, q, r + 1, iso, sgn);
    vv[3] = val(a, code, g, p, q + 1, r, iso, sgn);
    vv[2] = val(a, code, g, p, q + 1, r + 1, iso, sgn);
    vv[4] = val(a, code, g, p + 1, q, r, iso, sgn);
    vv[5] = val(a, code, g, p + 1, q, r + 1, iso, sgn);
    vv[7] = val(a, code, g, p + 1, q + 1, r, iso, sgn);
    vv[6] = val(a, code, g, p + 1, q + 1, r + 1, iso, sgn);
}

/* Python's max(a, b) and min(a, b) (the first argument wins ties and NaN). */
static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double py_min(double a, double b) { return b < a ? b : a; }

/* Where iso cuts an edge with (iso-shifted) end values v0, v1; NaN if not finite. */
static inline double edge_t(double v0, double v1)
{
    double t = v0 / (v0 - v1);
    if (!(t >= 0.0 && t <= 1.0))
        return NAN;
    return py_min(py_max(t, T_MIN), 1.0 - T_MIN);
}

/* Lewiner's face test: sign of the bilinear saddle, relative to the signed
 * face code. Both cubes sharing a face evaluate the same products of the same
 * four values, so they always agree (a tied saddle counts as joining the
 * inside corners, from either side). Lewiner multiplies by A itself; a value
 * tied with iso (A == 0) would then pass every face test, whichever side
 * asks, and crack the mesh; A's side gives the same answer otherwise. */
static int test_face(const double *vv, int face)
{
    int f = (face < 0 ? -face : face) - 1;
    double A = vv[FC[f][0]], B = vv[FC[f][1]], C = vv[FC[f][2]], D = vv[FC[f][3]];
    double acbd = A * C - B * D;
    if (acbd > -EPS && acbd < EPS)
        return face >= 0;
    return (double)face * (A > 0 ? 1.0 : -1.0) * acbd >= 0;
}

/* Lewiner's interior test (does the cube interior join two surface pieces).
 * His unresolved sub-cases 5 and 10 return False, as in scikit-image's port
 * (his C++ returns s < 0), so the two agree cube for cube. */
static int test_interior(const double *vv, int kind, int edge, int s)
{
    double t, at, bt, ct, dt;
    if (kind == 1) {
        double v0 = vv[0], v1 = vv[1], v2 = vv[2], v3 = vv[3], v4 = vv[4], v5 = vv[5], v6 = vv[6], v7 = vv[7];
        double aa = (v4 - v0) * (v6 - v2) - (v7 - v3) * (v5 - v1);
        double bb = v2 * (v4 - v0) + v0 * (v6 - v2) - v1 * (v7 - v3) - v3 * (v5 - v1);
        t = -bb / (2 * aa + EPS);
        if (t < 0 || t > 1)
            return s > 0;
        at = v0 + (v4 - v0) * t;
        bt = v3 + (v7 - v3) * t;
        ct = v2 + (v6 - v2) * t;
        dt = v1 + (v5 - v1) * t;
    } else {
        const int *ie = IE[edge];
        t = vv[ie[0]] / (vv[ie[0]] - vv[ie[1]] + EPS);
        at = 0.0;
        bt = vv[ie[2]] + (vv[ie[3]] - vv[ie[2]]) * t;
        ct = vv[ie[4]] + (vv[ie[5]] - vv[ie[4]]) * t;
        dt = vv[ie[6]] + (vv[ie[7]] - vv[ie[6]]) * t;
    }
    int test = (at >= 0) + 2 * (bt >= 0) + 4 * (ct >= 0) + 8 * (dt >= 0);
    if (test == 5)
        return at * ct - bt * dt < EPS ? s > 0 : 0;
    if (test == 10)
        return at * ct - bt * dt >= EPS ? s > 0 : 0;
    if (test == 7 || test == 11 || test == 13 || test == 14 || test == 15)
        return s < 0;
    return s > 0;
}

/* The tiling of Lewiner case index ``idx`` with corner values ``vv`` (his frame). */
static int resolve(const Tables *t, int idx, const double *vv)
{
    int key = 0;
    for (int i = 0; i < t->n_faces[idx]; i++)
        if (test_face(vv, t->faces[6 * idx + i]))
            key |= 1 << i;
    int e = t->entry_base[idx] + key;
    if (t->kind[e] == 0 || test_interior(vv, t->kind[e], t->edge[e], t->s[e]))
        return t->tile_a[e];
    return t->tile_b[e];
}

/* The tiling of the cut cube (p, q, r) with view-frame case index ``idx``;
 * ``vv`` gets its corner values when they were needed (*loaded set). */
static inline int cube_tile(const void *a, int code, const Geo *g, const Tables *t, i64 p, i64 q, i64 r, int idx,
                            double iso, double sgn, double *vv, int *loaded)
{
    int lidx = t->idxmap[idx];
    if (!t->needs[lidx]) {
        *loaded = 0;
        return t->tile_a[t->entry_base[lidx]];
    }
    double vl[8];
    cube_values(a, code, g, p, q, r, iso, sgn, vv);
    for (int n = 0; n < 8; n++)
        vl[n] = vv[t->cmap[n]];
    *loaded = 1;
    return resolve(t, lidx, vl);
}

/* Cube-local positions of a tiling's inner vertices (labels 12 and up) into
 * ``pos``, from the view-frame corner values ``vv`` of cube index ``idx``;
 * edge vertices (0-11) are placed there too when chord splits need them.
 * Returns nonzero when a position is not finite. */
static int inner_vertices(const Tables *t, int idx, const double *vv, int center, int split_off, int n_split,
                          double pos[][3])
{
    if (center) {
        /* Lewiner's centre vertex: corners weighted by closeness to iso. */
        double w_sum = 0.0, fp = 0.0, fq = 0.0, fr = 0.0;
        for (int j = 0; j < 8; j++) {
            double w = 1.0 / (EPS + fabs(vv[j]));
            w_sum += w;
            fp += w * CPQR[j][0];
            fq += w * CPQR[j][1];
            fr += w * CPQR[j][2];
        }
        pos[12][0] = py_min(py_max(fp / w_sum, T_MIN), 1.0 - T_MIN);
        pos[12][1] = py_min(py_max(fq / w_sum, T_MIN), 1.0 - T_MIN);
        pos[12][2] = py_min(py_max(fr / w_sum, T_MIN), 1.0 - T_MIN);
    }
    if (n_split) {
        for (int e = 0; e < 12; e++) {
            int i = EC[e][0], j = EC[e][1];
            if (((idx >> i) & 1) != ((idx >> j) & 1)) {
                double tt = edge_t(vv[i], vv[j]);
                for (int d = 0; d < 3; d++)
                    pos[e][d] = CPQR[i][d] + tt * (CPQR[j][d] - CPQR[i][d]);
            }
        }
        for (int k = 0; k < n_split; k++) {
            const i32 *sp = t->splits + 4 * (split_off + k);
            int m = 13 + k;
            for (int d = 0; d < 3; d++) {
                double mid = 0.5 * (pos[sp[0]][d] + pos[sp[1]][d]);
                double target = 0.25 * (pos[sp[2]][d] + pos[sp[3]][d]) + 0.25;
                pos[m][d] = mid + SPLIT_PULL * (target - mid);
            }
        }
    }
    int bad = 0;
    for (int m = center ? 12 : 13; m < 13 + n_split; m++)
        for (int d = 0; d < 3; d++)
            bad |= !isfinite(pos[m][d]);
    return bad;
}

/* ---------------------------------------------------------------------------
 * Pass 2: per row, crossings toward (p, q+1) and (p+1, q), and the triangles
 * and inner vertices of the cube row (p, q)
 * ------------------------------------------------------------------------- */

/* True when row (p, q) has no work: it and the rows after it are constant and equal. */
static inline int row_idle(const Geo *g, i64 p, i64 q, const u64 *bits, const i32 *n_r)
{
    const i64 n0 = g->n0, n1 = g->n1, nw = g->n_words;
    if (n_r[p * n1 + q] != 0)
        return 0;
    u64 s = bits[(p * n1 + q) * nw] & 1;
    if (q + 1 < n1 && (n_r[p * n1 + q + 1] != 0 || (bits[(p * n1 + q + 1) * nw] & 1) != s))
        return 0;
    if (p + 1 < n0) {
        if (n_r[(p + 1) * n1 + q] != 0 || (bits[((p + 1) * n1 + q) * nw] & 1) != s)
            return 0;
        if (q + 1 < n1 && (n_r[(p + 1) * n1 + q + 1] != 0 || (bits[((p + 1) * n1 + q + 1) * nw] & 1) != s))
            return 0;
    }
    return 1;
}

static inline i64 count_crossings(const u64 *s0, const u64 *s1, i64 nw, i64 n2)
{
    i64 cnt = 0;
    for (i64 w = 0; w < nw; w++)
        cnt += popcount64((s0[w] ^ s1[w]) & valid(w, n2));
    return cnt;
}

/* Bits of the cubes in word w whose 8 corners are not all on one side: the
 * four rows (p,q), (p,q+1), (p+1,q), (p+1,q+1) disagree at one of the cube's
 * two points, or row 0 changes between them. */
static inline u64 cut_cubes(const u64 *s0, const u64 *s1, const u64 *s2, const u64 *s3, i64 w, i64 nw, i64 n2)
{
    u64 a = s0[w], an = next_word(s0, w, nw);
    u64 x = (a ^ s1[w]) | (a ^ s2[w]) | (a ^ s3[w]);
    u64 xn = (an ^ next_word(s1, w, nw)) | (an ^ next_word(s2, w, nw)) | (an ^ next_word(s3, w, nw));
    return (x | xn | (a ^ an)) & valid(w, n2 - 1);
}

/* The case index of the cube at r (bit n = kernel corner n inside). */
static inline int cube_index(const u64 *s0, const u64 *s1, const u64 *s2, const u64 *s3, i64 r)
{
    return bit(s0, r) | (bit(s0, r + 1) << 1) | (bit(s1, r + 1) << 2) | (bit(s1, r) << 3) | (bit(s2, r) << 4) |
           (bit(s2, r + 1) << 5) | (bit(s3, r + 1) << 6) | (bit(s3, r) << 7);
}

static void count_slab(const void *a, int code, const Geo *g, double iso, double sgn, const Tables *t, i64 p,
                       const u64 *bits, const i32 *n_r, i32 *n_q, i32 *n_p, i32 *n_t, i32 *n_c)
{
    const i64 n0 = g->n0, n1 = g->n1, n2 = g->n2, nw = g->n_words;
    double vv[8];
    for (i64 q = 0; q < n1; q++) {
        i64 row = p * n1 + q;
        n_q[row] = n_p[row] = n_t[row] = n_c[row] = 0;
        if (row_idle(g, p, q, bits, n_r))
            continue;
        const u64 *s0 = bits + row * nw;
        if (q + 1 < n1)
            n_q[row] = (i32)count_crossings(s0, s0 + nw, nw, n2);
        if (p + 1 < n0)
            n_p[row] = (i32)count_crossings(s0, s0 + n1 * nw, nw, n2);
        if (p + 1 == n0 || q + 1 == n1)
            continue;
        const u64 *s1 = s0 + nw, *s2 = s0 + n1 * nw, *s3 = s2 + nw;
        i64 nt = 0, nc = 0;
        for (i64 w = 0; w < nw; w++) {
            u64 cut = cut_cubes(s0, s1, s2, s3, w, nw, n2);
            while (cut) {
                i64 r = w * 64 + ctz64(cut);
                int loaded;
                cut &= cut - 1;
                int tile = cube_tile(a, code, g, t, p, q, r, cube_index(s0, s1, s2, s3, r), iso, sgn, vv, &loaded);
                nt += t->tile_n[tile];
                nc += t->tile_extra[tile];
            }
        }
        n_t[row] = (i32)nt;
        n_c[row] = (i32)nc;
    }
}

/* Pass 2 over slabs first, first + step, ...: n_q, n_p, n_t, n_c (n0, n1). */
MC_EXPORT void mc_count(const void *a, i64 code, const i64 *geo, double pad, double iso, double sgn,
                        const i32 *tables, i64 first, i64 step, const u64 *bits, const i32 *n_r, i32 *n_q,
                        i32 *n_p, i32 *n_t, i32 *n_c)
{
    Geo g = make_geo(geo, pad);
    Tables t;
    unpack_tables(tables, &t);
    for (i64 p = first; p < g.n0; p += step)
        count_slab(a, (int)code, &g, iso, sgn, &t, p, bits, n_r, n_q, n_p, n_t, n_c);
}

/* ---------------------------------------------------------------------------
 * Pass 3: vertices and triangles at the offsets from the prefix sums
 * ------------------------------------------------------------------------- */

/* The output's coordinate mapping: data index x[d] = u[inv[d]] + xf[3][d] of
 * view coordinates u, then xf[:3, :3] @ x + xf[:3, 3], summed in data-axis
 * order like ``x @ A.T + t`` in NumPy. */
typedef struct {
    i64 inv[3];
    double xf[16];
} Mapping;

static inline void put(double *verts, i64 k, const Mapping *m, const double *u)
{
    const double *xf = m->xf;
    double x0 = u[m->inv[0]] + xf[12], x1 = u[m->inv[1]] + xf[13], x2 = u[m->inv[2]] + xf[14];
    for (int c = 0; c < 3; c++)
        verts[3 * k + c] = xf[4 * c] * x0 + xf[4 * c + 1] * x1 + xf[4 * c + 2] * x2 + xf[4 * c + 3];
}

/* Write the vertices on the crossing edges from row (p, q) to row (p+dp, q+dq)
 * (along r when dp = dq = 0), from vertex *k on; returns nonzero when a value
 * was not finite. */
static int edge_vertices(const void *a, int code, const Geo *g, i64 p, i64 q, int dp, int dq, const u64 *s0,
                         const u64 *s1, double iso, double sgn, const Mapping *m, double *verts, i64 *k)
{
    const i64 nw = g->n_words;
    const int along = dp == 0 && dq == 0;
    const i64 n_bits = along ? g->n2 - 1 : g->n2;
    int bad = 0;
    i64 kk = *k;
    double u[3];
    for (i64 w = 0; w < nw; w++) {
        u64 d = (s0[w] ^ (along ? next_word(s0, w, nw) : s1[w])) & valid(w, n_bits);
        while (d) {
            i64 r = w * 64 + ctz64(d);
            d &= d - 1;
            double v0 = val(a, code, g, p, q, r, iso, sgn);
            double v1 = along ? val(a, code, g, p, q, r + 1, iso, sgn) : val(a, code, g, p + dp, q + dq, r, iso, sgn);
            double t = edge_t(v0, v1);
            bad |= isnan(t) != 0;
            u[0] = (double)p + dp * t;
            u[1] = (double)q + dq * t;
            u[2] = (double)r + (along ? t : 0.0);
            put(verts, kk, m, u);
            kk++;
        }
    }
    *k = kk;
    return bad;
}

static u8 fill_slab(const void *a, int code, const Geo *g, double iso, double sgn, const Tables *t, i64 p,
                    const u64 *bits, const i32 *n_r, const i32 *n_q, const i32 *n_t, const i64 *voff,
                    const i64 *coff, const i64 *toff, const Mapping *m, int flip, double *verts, i64 *faces)
{
    const i64 n0 = g->n0, n1 = g->n1, n2 = g->n2, nw = g->n_words;
    /* The tables are wound outward in Lewiner's (x, y, z) frame, which is
     * the data's (axis 2, axis 1, axis 0): a mirror, so write them reversed
     * (unless the caller's affine mirrors once more: ``flip``, written as
     * the reversed triangle (t1, t2, t0) = reverse of (t0, t2, t1)). */
    const int j0 = flip ? 2 : 0, j1 = flip ? 0 : 2, j2 = 1;
    double vv[8], pos[MAX_LABELS][3], u[3];
    i64 ids[MAX_LABELS];
    u8 st = 0;
    memset(pos, 0, sizeof pos);
    for (i64 q = 0; q < n1; q++) {
        i64 row = p * n1 + q;
        if (row_idle(g, p, q, bits, n_r))
            continue;
        const u64 *s0 = bits + row * nw;
        i64 k = voff[row];
        st |= edge_vertices(a, code, g, p, q, 0, 0, s0, s0, iso, sgn, m, verts, &k);
        if (q + 1 < n1)
            st |= edge_vertices(a, code, g, p, q, 0, 1, s0, s0 + nw, iso, sgn, m, verts, &k);
        if (p + 1 < n0)
            st |= edge_vertices(a, code, g, p, q, 1, 0, s0, s0 + n1 * nw, iso, sgn, m, verts, &k);
        if (p + 1 == n0 || q + 1 == n1 || n_t[row] == 0)
            continue;
        const u64 *s1 = s0 + nw, *s2 = s0 + n1 * nw, *s3 = s2 + nw;
        /* Vertex numbers of the current cube's edges: each edge row's first
         * vertex plus the crossings met so far on that row. */
        const i64 base_r0 = voff[row], base_r1 = voff[row + 1], base_r2 = voff[row + n1],
                  base_r3 = voff[row + n1 + 1];
        const i64 base_q0 = base_r0 + n_r[row], base_q1 = base_r2 + n_r[row + n1];
        const i64 base_p0 = base_q0 + n_q[row], base_p1 = base_r1 + n_r[row + 1] + n_q[row + 1];
        i64 cr0 = 0, cr1 = 0, cr2 = 0, cr3 = 0, cq0 = 0, cq1 = 0, cp0 = 0, cp1 = 0;
        i64 cc = coff[row], tk = toff[row];
        for (i64 w = 0; w < nw; w++) {
            u64 cut = cut_cubes(s0, s1, s2, s3, w, nw, n2);
            while (cut) {
                i64 r = w * 64 + ctz64(cut);
                cut &= cut - 1;
                int idx = cube_index(s0, s1, s2, s3, r), loaded;
                int b0 = idx & 1, b1 = (idx >> 1) & 1, b2 = (idx >> 2) & 1, b3 = (idx >> 3) & 1;
                int b4 = (idx >> 4) & 1, b5 = (idx >> 5) & 1, b6 = (idx >> 6) & 1, b7 = (idx >> 7) & 1;
                int tile = cube_tile(a, code, g, t, p, q, r, idx, iso, sgn, vv, &loaded);
                ids[0] = base_r0 + cr0;
                ids[1] = base_q0 + cq0 + (b0 ^ b3);
                ids[2] = base_r1 + cr1;
                ids[3] = base_q0 + cq0;
                ids[4] = base_r2 + cr2;
                ids[5] = base_q1 + cq1 + (b4 ^ b7);
                ids[6] = base_r3 + cr3;
                ids[7] = base_q1 + cq1;
                ids[8] = base_p0 + cp0;
                ids[9] = base_p0 + cp0 + (b0 ^ b4);
                ids[10] = base_p1 + cp1 + (b3 ^ b7);
                ids[11] = base_p1 + cp1;
                if (t->tile_extra[tile] > 0) {
                    int center = t->tile_center[tile], n_split = t->tile_n_split[tile];
                    if (!loaded)
                        cube_values(a, code, g, p, q, r, iso, sgn, vv);
                    if (inner_vertices(t, idx, vv, center, t->tile_split_off[tile], n_split, pos))
                        st |= 1;
                    for (int j = center ? 12 : 13; j < 13 + n_split; j++) {
                        ids[j] = cc;
                        u[0] = (double)p + pos[j][0];
                        u[1] = (double)q + pos[j][1];
                        u[2] = (double)r + pos[j][2];
                        put(verts, cc, m, u);
                        cc++;
                    }
                }
                const i32 *tri = t->tris + 3 * t->tile_off[tile];
                for (int j = 0; j < t->tile_n[tile]; j++, tri += 3, tk++) {
                    faces[3 * tk + j0] = ids[tri[0]];
                    faces[3 * tk + j1] = ids[tri[1]];
                    faces[3 * tk + j2] = ids[tri[2]];
                }
                cr0 += b0 ^ b1;
                cr1 += b3 ^ b2;
                cr2 += b4 ^ b5;
                cr3 += b7 ^ b6;
                cq0 += b0 ^ b3;
                cq1 += b4 ^ b7;
                cp0 += b0 ^ b4;
                cp1 += b3 ^ b7;
            }
        }
        if (tk - toff[row] != n_t[row])
            st |= 2;
    }
    return st;
}

/* Pass 3 over slabs first, first + step, ...: vertices (n_verts, 3) and faces
 * (n_faces, 3) at the offsets voff (edge vertices), coff (inner vertices) and
 * toff (triangles) of each row. ``inv[d]`` is the view axis of data axis d;
 * ``xf`` (4, 4) holds the affine's rows 0-2 and, in row 3, an offset added to
 * the data indices first (identity and zeros: plain index coordinates).
 * status[p] bit 0: a non-finite value next to the surface; bit 1: a row
 * wrote another number of triangles than pass 2 counted (a bug). */
MC_EXPORT void mc_fill(const void *a, i64 code, const i64 *geo, double pad, double iso, double sgn,
                       const i32 *tables, i64 first, i64 step, const u64 *bits, const i32 *n_r, const i32 *n_q,
                       const i32 *n_t, const i64 *voff, const i64 *coff, const i64 *toff, const i64 *inv,
                       const double *xf, i64 flip, double *verts, i64 *faces, u8 *status)
{
    Geo g = make_geo(geo, pad);
    Tables t;
    Mapping m;
    unpack_tables(tables, &t);
    for (int d = 0; d < 3; d++)
        m.inv[d] = inv[d];
    memcpy(m.xf, xf, sizeof m.xf);
    for (i64 p = first; p < g.n0; p += step)
        status[p] = fill_slab(a, (int)code, &g, iso, sgn, &t, p, bits, n_r, n_q, n_t, voff, coff, toff, &m,
                              flip != 0, verts, faces);
}
