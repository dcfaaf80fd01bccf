/* Surface deviation (mesh/deviation.py) and the decimation's certified
 * distance bound (mesh/bounds.py): one exact point-to-triangle distance, one
 * face lattice, a uniform grid of triangles with an exact nearest-triangle
 * search, a BVH branch-and-bound for far points, Morton ordering.
 *
 * Comparisons keep numba's (= Python's) min/max semantics, `v > acc ? v : acc`
 * left to right, so NaNs of degenerate faces fall out the same way, and the
 * arithmetic keeps the Python source's operation order: results are
 * bit-identical to the numba kernels these replace. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "mcube_native.h"

/* The hot kernels are also compiled for AVX2 and picked at load time where
 * the toolchain can (GCC, x86-64, glibc's ifunc): built for the baseline
 * x86-64 target (SSE2) the grid search ran ~30 % slower than numba's code
 * for the host CPU, built with AVX as fast or faster. AVX2 without FMA (and
 * no contraction either way): the results are the same bit for bit. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__ELF__) && defined(__GLIBC__)
#define DEV_HOT __attribute__((target_clones("avx2", "default")))
#else
#define DEV_HOT
#endif

/* Python's max(acc, v) / min(acc, v) for doubles. */
static inline double max2(double acc, double v) { return v > acc ? v : acc; }
static inline double min2(double acc, double v) { return v < acc ? v : acc; }

/* Squared distance from p to triangle abc of V (Ericson, Real-Time Collision
 * Detection 5.1.5). A degenerate face falls back to its first corner in the
 * interior case; its edge cases can give NaN, which every caller's `d < best`
 * then ignores. */
static inline double closest_sq(double px, double py, double pz, const double *V, i64 a, i64 b, i64 c)
{
    const double *A = V + 3 * a, *B = V + 3 * b, *C = V + 3 * c;
    double ax = A[0], ay = A[1], az = A[2];
    double abx = B[0] - ax, aby = B[1] - ay, abz = B[2] - az;
    double acx = C[0] - ax, acy = C[1] - ay, acz = C[2] - az;
    double apx = px - ax, apy = py - ay, apz = pz - az;
    double d1 = abx * apx + aby * apy + abz * apz;
    double d2 = acx * apx + acy * apy + acz * apz;
    double qx, qy, qz;
    if (d1 <= 0.0 && d2 <= 0.0) {
        qx = ax; qy = ay; qz = az;
    } else {
        double bpx = px - B[0], bpy = py - B[1], bpz = pz - B[2];
        double d3 = abx * bpx + aby * bpy + abz * bpz;
        double d4 = acx * bpx + acy * bpy + acz * bpz;
        double cpx = px - C[0], cpy = py - C[1], cpz = pz - C[2];
        double d5 = abx * cpx + aby * cpy + abz * cpz;
        double d6 = acx * cpx + acy * cpy + acz * cpz;
        double vc = d1 * d4 - d3 * d2;
        double vb = d5 * d2 - d1 * d6;
        double va = d3 * d6 - d5 * d4;
        if (d3 >= 0.0 && d4 <= d3) {
            qx = B[0]; qy = B[1]; qz = B[2];
        } else if (d6 >= 0.0 && d5 <= d6) {
            qx = C[0]; qy = C[1]; qz = C[2];
        } else if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {
            double t = d1 / (d1 - d3);
            qx = ax + t * abx; qy = ay + t * aby; qz = az + t * abz;
        } else if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {
            double t = d2 / (d2 - d6);
            qx = ax + t * acx; qy = ay + t * acy; qz = az + t * acz;
        } else if (va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0) {
            double t = (d4 - d3) / ((d4 - d3) + (d5 - d6));
            qx = B[0] + t * (C[0] - B[0]);
            qy = B[1] + t * (C[1] - B[1]);
            qz = B[2] + t * (C[2] - B[2]);
        } else {
            double denom = va + vb + vc, s = 0.0, t = 0.0;
            if (denom > 0.0) {
                s = vb / denom;
                t = vc / denom;
            }
            qx = ax + s * abx + t * acx;
            qy = ay + s * aby + t * acy;
            qz = az + s * abz + t * acz;
        }
    }
    double dx = px - qx, dy = py - qy, dz = pz - qz;
    return dx * dx + dy * dy + dz * dz;
}

/* Squared distance from p to box n of NB (rows xmin, ymin, zmin, xmax, ymax, zmax). */
static inline double box_sq(double px, double py, double pz, const double *NB, i64 n)
{
    const double *b = NB + 6 * n;
    double dx = max2(max2(b[0] - px, 0.0), px - b[3]);
    double dy = max2(max2(b[1] - py, 0.0), py - b[4]);
    double dz = max2(max2(b[2] - pz, 0.0), pz - b[5]);
    return dx * dx + dy * dy + dz * dz;
}

/* ------------------------------------------------------------------------ */
/* Per-face figures, sampling budget, lattice, quadrature                    */
/* ------------------------------------------------------------------------ */

/* Longest edge, first-edge length and area of every face. */
MC_EXPORT DEV_HOT void dev_face_stats(const double *V, const i64 *F, i64 m, double *longest, double *first, double *area)
{
    for (i64 t = 0; t < m; t++) {
        const double *A = V + 3 * F[3 * t], *B = V + 3 * F[3 * t + 1], *C = V + 3 * F[3 * t + 2];
        double ux = B[0] - A[0], uy = B[1] - A[1], uz = B[2] - A[2];
        double wx = C[0] - A[0], wy = C[1] - A[1], wz = C[2] - A[2];
        double sx = C[0] - B[0], sy = C[1] - B[1], sz = C[2] - B[2];
        double e0 = ux * ux + uy * uy + uz * uz;
        double e1 = sx * sx + sy * sy + sz * sz;
        double e2 = wx * wx + wy * wy + wz * wz;
        longest[t] = sqrt(max2(max2(e0, e1), e2));
        first[t] = sqrt(e0);
        double nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
        area[t] = 0.5 * sqrt(nx * nx + ny * ny + nz * nz);
    }
}

/* Whether the lattice at spacing h has more than `budget` samples beyond the corners.
 * The count is a double: exact below 2^53, and it cannot wrap at absurd spacings. */
static int over_budget(const double *longest, i64 m, double h, double budget)
{
    double total = 0.0;
    for (i64 t = 0; t < m; t++) {
        double n = max2(1.0, ceil(longest[t] / h));
        total += (n + 1.0) * (n + 2.0) / 2.0 - 3.0;
        if (total > budget)
            return 1;
    }
    return 0;
}

/* Smallest lattice spacing (to 2 %) whose lattice stays within `budget` samples,
 * by geometric bisection; faces no longer than the lower end have one division
 * at every candidate spacing, so they are dropped from the count as it rises.
 * Returns -1 when scratch memory is short. */
MC_EXPORT DEV_HOT double dev_spacing_for_budget(const double *longest, i64 m, double budget)
{
    double lo = 1e-6, top = -INFINITY;
    for (i64 t = 0; t < m; t++) {
        if (isnan(longest[t])) {
            top = longest[t];
            break;
        }
        top = max2(top, longest[t]);
    }
    double hi = top + 1e-6; /* at hi: n = 1 everywhere, no lattice samples */
    if (!over_budget(longest, m, lo, budget))
        return lo;
    const double *cand = longest;
    double *buf = NULL; /* the faces still counted, once some are dropped */
    i64 nc = m;
    while (hi / lo > 1.02 && isfinite(hi)) {
        double mid = sqrt(lo * hi);
        if (!over_budget(cand, nc, mid, budget)) {
            hi = mid;
        } else {
            lo = mid;
            if (!buf && !(buf = malloc((size_t)(m > 0 ? m : 1) * sizeof(double))))
                return -1.0;
            i64 k = 0;
            for (i64 t = 0; t < nc; t++)
                if (cand[t] > lo)
                    buf[k++] = cand[t];
            cand = buf;
            nc = k;
        }
    }
    free(buf);
    return hi;
}

/* Barycentric lattice points (i/n, j/n) of every face with n[t] divisions,
 * corners excluded (they are the vertices, sampled once each), face by face,
 * with the owning face; the caller sized pts/owner by sum((n+1)(n+2)/2 - 3).
 * Faces [t0, t1) write from point index k0 on (ranges for parallel calls). */
MC_EXPORT DEV_HOT void dev_lattice(const double *V, const i64 *F, const i64 *n, i64 t0, i64 t1, i64 k0, double *pts,
                           i64 *owner)
{
    i64 k = k0;
    for (i64 t = t0; t < t1; t++) {
        i64 nt = n[t];
        const double *A = V + 3 * F[3 * t], *B = V + 3 * F[3 * t + 1], *C = V + 3 * F[3 * t + 2];
        for (i64 i = 0; i <= nt; i++) {
            for (i64 j = 0; j <= nt - i; j++) {
                if ((i == 0 && j == 0) || i == nt || j == nt)
                    continue;
                double u = (double)i / (double)nt, w = (double)j / (double)nt;
                double *p = pts + 3 * k;
                for (int q = 0; q < 3; q++)
                    p[q] = (1.0 - u - w) * A[q] + u * B[q] + w * C[q];
                owner[k] = t;
                k++;
            }
        }
    }
}

/* Area-weighted mean over faces of (mean distance over the face's lattice,
 * corners included); out = (sum of mean x area, sum of area, plain mean of the
 * face means). `owner` is sorted (lattice points come face by face). */
MC_EXPORT DEV_HOT void dev_quadrature(const i64 *F, i64 m, const i64 *n, const double *dist_v, const i64 *owner, i64 nl,
                              const double *dist_l, const double *area, double *out)
{
    double weighted = 0.0, total = 0.0, plain = 0.0;
    i64 k = 0;
    for (i64 t = 0; t < m; t++) {
        double s = dist_v[F[3 * t]] + dist_v[F[3 * t + 1]] + dist_v[F[3 * t + 2]];
        while (k < nl && owner[k] == t) {
            s += dist_l[k];
            k++;
        }
        s /= (double)((n[t] + 1) * (n[t] + 2) / 2);
        weighted += s * area[t];
        total += area[t];
        plain += s;
    }
    out[0] = weighted;
    out[1] = total;
    out[2] = plain / (double)m;
}

/* ------------------------------------------------------------------------ */
/* Uniform grid of triangles                                                 */
/* ------------------------------------------------------------------------ */

/* Per-triangle boxes (xmin, ymin, zmin, xmax, ymax, zmax) into TB and the box
 * of them all into lohi (NaN boxes are passed over). */
MC_EXPORT DEV_HOT void dev_triangle_boxes(const double *V, const i64 *F, i64 m, double *TB, double *lohi)
{
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (i64 t = 0; t < m; t++) {
        double *tb = TB + 6 * t;
        for (int k = 0; k < 3; k++) {
            double a = V[3 * F[3 * t] + k], b = V[3 * F[3 * t + 1] + k], c = V[3 * F[3 * t + 2] + k];
            tb[k] = min2(min2(a, b), c);
            tb[k + 3] = max2(max2(a, b), c);
        }
        for (int k = 0; k < 3; k++) {
            lo[k] = min2(lo[k], tb[k]);
            hi[k] = max2(hi[k], tb[k + 3]);
        }
    }
    for (int k = 0; k < 3; k++) {
        lohi[k] = lo[k];
        lohi[k + 3] = hi[k];
    }
}

/* Cell index of coordinate x along an axis: floor((x - o) / cell) clamped to
 * [0, dim - 1], NaN -> 0. Written with comparisons and a truncation (exact
 * for the quotient >= 1) rather than floor(): without SSE4.1 in the baseline
 * target, floor() is a library call, and this runs ~10 times per query. */
static inline i64 cell_index(double x, double o, double cell, i64 dim)
{
    double v = (x - o) / cell;
    if (!(v >= 1.0)) /* floor(v) > 0 iff v >= 1; also NaN */
        return 0;
    if (v >= (double)dim) /* floor(v) > dim - 1 iff v >= dim */
        return dim - 1;
    return (i64)v;
}

static inline i64 block_key(i64 ix, i64 iy, i64 iz, const i64 *dims)
{
    return ((ix >> 2) * ((dims[1] + 3) >> 2) + (iy >> 2)) * ((dims[2] + 3) >> 2) + (iz >> 2);
}

/* Bucket of cell (ix, iy, iz): the 64 cells of a 4x4x4 block are contiguous
 * (neighbouring cells' lists sit next to each other in memory: hashing single
 * cells cost a cache miss per visited cell). Empty blocks map to block 0,
 * whose buckets are all empty. */
static inline i64 bucket(i64 ix, i64 iy, i64 iz, const i64 *dims, const i32 *blockmap)
{
    return ((i64)blockmap[block_key(ix, iy, iz, dims)] << 6) | ((ix & 3) << 4) | ((iy & 3) << 2) | (iz & 3);
}

/* Cells r[0..5] = x0, x1, y0, y1, z0, z1 (inclusive) touched by box tb grown by eps. */
static inline void cell_range(const double *tb, const double *origin, double cell, const i64 *dims, double eps,
                              i64 *r)
{
    r[0] = cell_index(tb[0] - eps, origin[0], cell, dims[0]);
    r[1] = cell_index(tb[3] + eps, origin[0], cell, dims[0]);
    r[2] = cell_index(tb[1] - eps, origin[1], cell, dims[1]);
    r[3] = cell_index(tb[4] + eps, origin[1], cell, dims[1]);
    r[4] = cell_index(tb[2] - eps, origin[2], cell, dims[2]);
    r[5] = cell_index(tb[5] + eps, origin[2], cell, dims[2]);
}

/* Number of (cell, triangle) entries the grid would hold. Boxes grow by 1e-9
 * cells so that rounding in the cell arithmetic can only add a triangle to a
 * cell, never lose it. */
MC_EXPORT DEV_HOT i64 dev_item_count(const double *TB, i64 m, const double *origin, double cell, const i64 *dims)
{
    double eps = 1e-9 * cell;
    i64 total = 0, r[6];
    for (i64 t = 0; t < m; t++) {
        cell_range(TB + 6 * t, origin, cell, dims, eps, r);
        total += (r[1] - r[0] + 1) * (r[3] - r[2] + 1) * (r[5] - r[4] + 1);
    }
    return total;
}

/* First pass of the grid build: numbers the blocks (of 4x4x4 cells) that some
 * triangle touches 1, 2, ... in block order into the zeroed blockmap (0 =
 * empty) and writes the running item count before each triangle into count
 * (m + 1 entries: count[m] is the number of items); returns the number of
 * slots including the empty block 0. */
MC_EXPORT DEV_HOT i64 dev_grid_blocks(const double *TB, i64 m, const double *origin, double cell, const i64 *dims,
                              i32 *blockmap, i64 *count)
{
    double eps = 1e-9 * cell;
    i64 nblocks = ((dims[0] + 3) >> 2) * ((dims[1] + 3) >> 2) * ((dims[2] + 3) >> 2), r[6];
    count[0] = 0;
    for (i64 t = 0; t < m; t++) {
        cell_range(TB + 6 * t, origin, cell, dims, eps, r);
        count[t + 1] = count[t] + (r[1] - r[0] + 1) * (r[3] - r[2] + 1) * (r[5] - r[4] + 1);
        for (i64 bx = r[0] >> 2; bx <= r[1] >> 2; bx++)
            for (i64 by = r[2] >> 2; by <= r[3] >> 2; by++)
                for (i64 bz = r[4] >> 2; bz <= r[5] >> 2; bz++)
                    blockmap[block_key(bx << 2, by << 2, bz << 2, dims)] = 1;
    }
    i64 nslot = 1;
    for (i64 k = 0; k < nblocks; k++)
        if (blockmap[k])
            blockmap[k] = (i32)nslot++;
    return nslot;
}

/* Second pass: counting sort of the triangles into every bucket their box
 * touches, in triangle order within a bucket (count from dev_grid_blocks).
 * start has nb + 1 zeroed entries (nb = slots x 64), items count[m]. Returns
 * -1 when scratch memory is short. */
MC_EXPORT DEV_HOT int dev_grid_fill(const double *TB, i64 m, const double *origin, double cell, const i64 *dims,
                            const i32 *blockmap, const i64 *count, i64 nb, i64 *start, i32 *items)
{
    double eps = 1e-9 * cell;
    i64 r[6], total = count[m];
    i64 *ib = malloc((size_t)(total > 0 ? total : 1) * sizeof(i64));
    i64 *pos = malloc((size_t)(nb > 0 ? nb : 1) * sizeof(i64));
    if (!ib || !pos) {
        free(ib);
        free(pos);
        return -1;
    }
    for (i64 t = 0; t < m; t++) {
        cell_range(TB + 6 * t, origin, cell, dims, eps, r);
        i64 k = count[t];
        for (i64 ix = r[0]; ix <= r[1]; ix++)
            for (i64 iy = r[2]; iy <= r[3]; iy++)
                for (i64 iz = r[4]; iz <= r[5]; iz++)
                    ib[k++] = bucket(ix, iy, iz, dims, blockmap);
    }
    for (i64 k = 0; k < total; k++)
        start[ib[k] + 1]++;
    for (i64 b = 0; b < nb; b++)
        start[b + 1] += start[b];
    memcpy(pos, start, (size_t)nb * sizeof(i64));
    for (i64 t = 0; t < m; t++)
        for (i64 k = count[t]; k < count[t + 1]; k++)
            items[pos[ib[k]]++] = (i32)t;
    free(ib);
    free(pos);
    return 0;
}

/* ------------------------------------------------------------------------ */
/* Nearest-triangle search                                                   */
/* ------------------------------------------------------------------------ */

/* The grid and mesh one search reads. */
typedef struct {
    const double *V, *TB, *origin;
    const i64 *F, *dims, *start;
    const i32 *blockmap, *items;
    double cell;
} Grid;

#define SCRATCH 256 /* longest own-cell list sorted by box distance first */
#define RINGS 2     /* rings of cells searched for a start bound when the previous point's is poor */

/* Nearest of the bucket's triangles if nearer than *best (farther triangle boxes skipped). */
static inline void scan_bucket(double px, double py, double pz, const Grid *g, i64 s, i64 e, double *best, i64 *bt)
{
    for (i64 q = s; q < e; q++) {
        i64 t = g->items[q];
        if (box_sq(px, py, pz, g->TB, t) < *best) {
            const i64 *f = g->F + 3 * t;
            double d = closest_sq(px, py, pz, g->V, f[0], f[1], f[2]);
            if (d < *best) {
                *best = d;
                *bt = t;
            }
        }
    }
}

/* scan_bucket for the point's own cell, the triangle with the nearest box
 * first: the previous point's triangle is often a few triangles away, so a
 * plain scan runs exact tests on most triangles it passes; testing the
 * nearest box first lets the box test reject the rest. */
static inline void scan_own(double px, double py, double pz, const Grid *g, i64 s, i64 e, double *best, i64 *bt,
                            double *scratch)
{
    if (e - s > SCRATCH) {
        scan_bucket(px, py, pz, g, s, e, best, bt);
        return;
    }
    i64 qmin = -1;
    double dmin = *best;
    for (i64 q = s; q < e; q++) {
        double d = box_sq(px, py, pz, g->TB, g->items[q]);
        scratch[q - s] = d;
        if (d < dmin) {
            dmin = d;
            qmin = q;
        }
    }
    if (qmin < 0)
        return;
    i64 t = g->items[qmin];
    const i64 *f = g->F + 3 * t;
    double d = closest_sq(px, py, pz, g->V, f[0], f[1], f[2]);
    if (d < *best) {
        *best = d;
        *bt = t;
    }
    for (i64 q = s; q < e; q++) {
        if (scratch[q - s] < *best && q != qmin) {
            t = g->items[q];
            f = g->F + 3 * t;
            d = closest_sq(px, py, pz, g->V, f[0], f[1], f[2]);
            if (d < *best) {
                *best = d;
                *bt = t;
            }
        }
    }
}

static inline i64 imax(i64 a, i64 b) { return a > b ? a : b; }
static inline i64 imin(i64 a, i64 b) { return a < b ? a : b; }
static inline i64 iabs(i64 a) { return a < 0 ? -a : a; }

/* Scan the cells at Chebyshev distance k from cell (cx, cy, cz) that are nearer than *best. */
static void scan_ring(double px, double py, double pz, const Grid *g, i64 cx, i64 cy, i64 cz, i64 k, double *best,
                      i64 *bt)
{
    const double *o = g->origin;
    const i64 *dims = g->dims;
    double cell = g->cell;
    for (i64 ix = imax(cx - k, 0); ix <= imin(cx + k, dims[0] - 1); ix++) {
        double dx = max2(max2(o[0] + (double)ix * cell - px, 0.0), px - (o[0] + (double)(ix + 1) * cell));
        for (i64 iy = imax(cy - k, 0); iy <= imin(cy + k, dims[1] - 1); iy++) {
            double dy = max2(max2(o[1] + (double)iy * cell - py, 0.0), py - (o[1] + (double)(iy + 1) * cell));
            int edge = iabs(ix - cx) == k || iabs(iy - cy) == k;
            for (i64 iz = imax(cz - k, 0); iz <= imin(cz + k, dims[2] - 1); iz++) {
                if (!edge && iabs(iz - cz) != k)
                    continue; /* inside the ring */
                double dz = max2(max2(o[2] + (double)iz * cell - pz, 0.0), pz - (o[2] + (double)(iz + 1) * cell));
                if (dx * dx + dy * dy + dz * dz >= *best)
                    continue;
                i64 b = bucket(ix, iy, iz, dims, g->blockmap);
                scan_bucket(px, py, pz, g, g->start[b], g->start[b + 1], best, bt);
            }
        }
    }
}

/* Squared distance from each point to its nearest triangle (out) and whether
 * it is final (ok), for the points of chunks c0, c0 + cstep, ... of `nchunk`
 * chunks of ceil(n / nchunk) consecutive points (interleaved chunks balance
 * the threads where the work varies along the surface). Start bound: the
 * previous point's nearest triangle (carried within a chunk, so the result
 * does not depend on how chunks are spread over threads) and the point's own
 * cell, then up to
 * RINGS rings of cells; then every cell within the bound. Every triangle
 * nearer than the bound has a point, hence a binned cell, inside that range,
 * so the result is exact. Points whose range exceeds max_cells cells are left
 * unfinished (ok = 0) with the best squared distance found (an attained upper
 * bound, or inf). */
MC_EXPORT DEV_HOT void dev_grid_nearest(const double *P, i64 n, const double *V, const i64 *F, const double *TB,
                                const double *origin, double cell, const i64 *dims, const i32 *blockmap,
                                const i64 *start, const i32 *items, i64 max_cells, i64 nchunk, i64 c0, i64 cstep,
                                double *out, u8 *ok)
{
    Grid g = {V, TB, origin, F, dims, start, blockmap, items, cell};
    double eps = 1e-9 * cell, ox = origin[0], oy = origin[1], oz = origin[2];
    double scratch[SCRATCH];
    i64 step = (n + nchunk - 1) / nchunk;
    for (i64 ci = c0; ci < nchunk; ci += cstep) {
        i64 prev = -1;
        i64 end = imin((ci + 1) * step, n);
        for (i64 i = ci * step; i < end; i++) {
            double px = P[3 * i], py = P[3 * i + 1], pz = P[3 * i + 2];
            ok[i] = 1;
            if (!(isfinite(px) && isfinite(py) && isfinite(pz))) {
                out[i] = INFINITY;
                ok[i] = 0;
                continue;
            }
            double best = INFINITY;
            i64 bt = -1;
            if (prev >= 0) {
                const i64 *f = F + 3 * prev;
                double d = closest_sq(px, py, pz, V, f[0], f[1], f[2]);
                if (d < best) { /* False for the NaN of some degenerate faces */
                    best = d;
                    bt = prev;
                }
            }
            i64 cx = cell_index(px, ox, cell, dims[0]);
            i64 cy = cell_index(py, oy, cell, dims[1]);
            i64 cz = cell_index(pz, oz, cell, dims[2]);
            i64 b = bucket(cx, cy, cz, dims, blockmap);
            scan_own(px, py, pz, &g, start[b], start[b + 1], &best, &bt, scratch);
            /* The previous point's triangle can be far (a jump to another
             * shell): look for a nearer start in the next rings of cells. */
            for (i64 k = 1; k <= RINGS; k++) {
                if (best <= ((double)k * cell) * ((double)k * cell))
                    break;
                scan_ring(px, py, pz, &g, cx, cy, cz, k, &best, &bt);
            }
            if (bt < 0) { /* nothing nearby to bound the search */
                out[i] = INFINITY;
                ok[i] = 0;
                continue;
            }
            double r = sqrt(best) + eps;
            i64 x0 = cell_index(px - r, ox, cell, dims[0]), x1 = cell_index(px + r, ox, cell, dims[0]);
            i64 y0 = cell_index(py - r, oy, cell, dims[1]), y1 = cell_index(py + r, oy, cell, dims[1]);
            i64 z0 = cell_index(pz - r, oz, cell, dims[2]), z1 = cell_index(pz + r, oz, cell, dims[2]);
            if ((x1 - x0 + 1) * (y1 - y0 + 1) * (z1 - z0 + 1) > max_cells) {
                out[i] = best;
                ok[i] = 0;
                prev = bt;
                continue;
            }
            for (i64 ix = x0; ix <= x1; ix++) {
                double dx = max2(max2(ox + (double)ix * cell - eps - px, 0.0), px - (ox + (double)(ix + 1) * cell + eps));
                double dx2 = dx * dx;
                if (dx2 >= best)
                    continue;
                for (i64 iy = y0; iy <= y1; iy++) {
                    double dy = max2(max2(oy + (double)iy * cell - eps - py, 0.0),
                                     py - (oy + (double)(iy + 1) * cell + eps));
                    double dxy2 = dx2 + dy * dy;
                    if (dxy2 >= best)
                        continue;
                    for (i64 iz = z0; iz <= z1; iz++) {
                        if (ix == cx && iy == cy && iz == cz)
                            continue; /* scanned first */
                        double dz = max2(max2(oz + (double)iz * cell - eps - pz, 0.0),
                                         pz - (oz + (double)(iz + 1) * cell + eps));
                        if (dxy2 + dz * dz >= best)
                            continue;
                        i64 bb = bucket(ix, iy, iz, dims, blockmap);
                        scan_bucket(px, py, pz, &g, start[bb], start[bb + 1], &best, &bt);
                    }
                }
            }
            out[i] = best;
            prev = bt;
        }
    }
}

/* Squared distance from points [i0, i1) to the nearest triangle of a BVH
 * (mesh/selfintersect.py's TriangleBVH: implicit complete tree, node k has
 * children 2k and 2k+1, leaves P..2P-1 with `leaf` faces each): depth-first
 * branch-and-bound, nearer child first, pruning boxes farther than the best;
 * best0 is an attained squared distance to start from (or inf). */
MC_EXPORT DEV_HOT void dev_bvh_nearest(const double *P, const double *V, const i64 *F, i64 m, const double *NB, i64 logp,
                               i64 leaf, const double *best0, i64 i0, i64 i1, double *out)
{
    i64 p2 = (i64)1 << logp;
    i64 stack[2 * 64 + 4];
    for (i64 i = i0; i < i1; i++) {
        double px = P[3 * i], py = P[3 * i + 1], pz = P[3 * i + 2];
        double best = best0[i];
        stack[0] = 1;
        i64 top = 1;
        while (top > 0) {
            i64 node = stack[--top];
            if (box_sq(px, py, pz, NB, node) >= best)
                continue;
            if (node < p2) {
                i64 l = 2 * node, r = l + 1;
                if (box_sq(px, py, pz, NB, l) <= box_sq(px, py, pz, NB, r)) {
                    stack[top] = r;
                    stack[top + 1] = l;
                } else {
                    stack[top] = l;
                    stack[top + 1] = r;
                }
                top += 2;
                continue;
            }
            i64 t0 = (node - p2) * leaf, t1 = imin(t0 + leaf, m);
            for (i64 t = t0; t < t1; t++) {
                double d = closest_sq(px, py, pz, V, F[3 * t], F[3 * t + 1], F[3 * t + 2]);
                if (d < best)
                    best = d;
            }
        }
        out[i] = best;
    }
}

/* ------------------------------------------------------------------------ */
/* Morton order                                                              */
/* ------------------------------------------------------------------------ */

/* Bits of a 10-bit integer moved to every third position. */
static inline i64 spread10(i64 x)
{
    x &= 0x3FF;
    x = (x | (x << 16)) & 0x30000FF;
    x = (x | (x << 8)) & 0x300F00F;
    x = (x | (x << 4)) & 0x30C30C3;
    x = (x | (x << 2)) & 0x9249249;
    return x;
}

/* Origin (lo) and inverse cell size (returned) of a 1024^3 grid over the finite rows of V. */
MC_EXPORT double dev_morton_frame(const double *V, i64 n, double *lo)
{
    double l[3] = {INFINITY, INFINITY, INFINITY}, h[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (i64 i = 0; i < n; i++) {
        const double *p = V + 3 * i;
        if (isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2])) {
            for (int k = 0; k < 3; k++) {
                l[k] = min2(l[k], p[k]);
                h[k] = max2(h[k], p[k]);
            }
        }
    }
    if (!(l[0] <= h[0])) {
        lo[0] = lo[1] = lo[2] = 0.0;
        return 1.0;
    }
    for (int k = 0; k < 3; k++)
        lo[k] = l[k];
    double extent = max2(max2(h[0] - l[0], h[1] - l[1]), h[2] - l[2]);
    return extent > 0 ? 1023.0 / extent : 1.0;
}

/* 30-bit Morton code of each row's cell (non-finite rows get 0). */
MC_EXPORT DEV_HOT void dev_morton_keys(const double *X, i64 n, const double *lo, double inv_cell, i64 *keys)
{
    for (i64 i = 0; i < n; i++) {
        i64 k = 0;
        for (int a = 0; a < 3; a++) {
            double x = (X[3 * i + a] - lo[a]) * inv_cell;
            i64 c = 0;
            if (x > 0.0) /* also false for NaN */
                c = x >= 1023.0 ? 1023 : (i64)x;
            k |= spread10(c) << a;
        }
        keys[i] = k;
    }
}

/* Stable argsort of 30-bit keys into idx: three counting-sort passes of 10
 * bits, keys carried along. Returns -1 when scratch memory is short. */
MC_EXPORT int dev_radix_argsort(const i64 *keys, i64 n, i64 *idx)
{
    size_t sz = (size_t)(n > 0 ? n : 1) * sizeof(i64);
    i64 *key = malloc(sz), *idx2 = malloc(sz), *key2 = malloc(sz), *count = malloc(1025 * sizeof(i64));
    if (!key || !idx2 || !key2 || !count) {
        free(key);
        free(idx2);
        free(key2);
        free(count);
        return -1;
    }
    i64 *ia = idx, *ib = idx2, *ka = key, *kb = key2;
    for (i64 i = 0; i < n; i++) {
        ia[i] = i;
        ka[i] = keys[i];
    }
    for (int shift = 0; shift <= 20; shift += 10) {
        memset(count, 0, 1025 * sizeof(i64));
        for (i64 i = 0; i < n; i++)
            count[((ka[i] >> shift) & 0x3FF) + 1]++;
        for (int d = 0; d < 1024; d++)
            count[d + 1] += count[d];
        for (i64 i = 0; i < n; i++) {
            i64 d = (ka[i] >> shift) & 0x3FF, c = count[d]++;
            ib[c] = ia[i];
            kb[c] = ka[i];
        }
        i64 *t = ia;
        ia = ib;
        ib = t;
        t = ka;
        ka = kb;
        kb = t;
    }
    if (ia != idx) /* an odd number of passes ends in the scratch array */
        memcpy(idx, ia, (size_t)n * sizeof(i64));
    free(key);
    free(idx2);
    free(key2);
    free(count);
    return 0;
}

/* Vertices of V in `perm` order into V2, faces renumbered into F3 and sorted
 * (stably) by the Morton code of their centroid. Returns -1 when scratch
 * memory is short. */
MC_EXPORT DEV_HOT int dev_renumber(const double *V, i64 n, const i64 *F, i64 m, const i64 *perm, const double *lo,
                           double inv_cell, double *V2, i64 *F3)
{
    size_t sm = (size_t)(m > 0 ? m : 1);
    i64 *nw = malloc((size_t)(n > 0 ? n : 1) * sizeof(i64));
    i64 *F2 = malloc(sm * 3 * sizeof(i64)), *keys = malloc(sm * sizeof(i64)), *order = malloc(sm * sizeof(i64));
    double *C = calloc(sm * 3, sizeof(double)); /* (calloc: gcc cannot see that the loop below fills it) */
    int rc = -1;
    if (!nw || !F2 || !keys || !order || !C)
        goto done;
    for (i64 i = 0; i < n; i++) {
        nw[perm[i]] = i;
        for (int k = 0; k < 3; k++)
            V2[3 * i + k] = V[3 * perm[i] + k];
    }
    for (i64 t = 0; t < m; t++) {
        i64 a = nw[F[3 * t]], b = nw[F[3 * t + 1]], c = nw[F[3 * t + 2]];
        F2[3 * t] = a;
        F2[3 * t + 1] = b;
        F2[3 * t + 2] = c;
        for (int k = 0; k < 3; k++)
            C[3 * t + k] = (V2[3 * a + k] + V2[3 * b + k] + V2[3 * c + k]) / 3.0;
    }
    dev_morton_keys(C, m, lo, inv_cell, keys);
    if (dev_radix_argsort(keys, m, order) != 0)
        goto done;
    for (i64 t = 0; t < m; t++)
        for (int k = 0; k < 3; k++)
            F3[3 * t + k] = F2[3 * order[t] + k];
    rc = 0;
done:
    free(nw);
    free(F2);
    free(keys);
    free(order);
    free(C);
    return rc;
}

/* ------------------------------------------------------------------------ */
/* The decimation's bound (mesh/bounds.py)                                   */
/* ------------------------------------------------------------------------ */

/* Distance from points [i0, i1) to the faces around their `k` nearest mesh
 * vertices (near, row per point; vertex-face lists rptr/ridx): exact
 * distances to real faces, hence an upper bound on the distance to the
 * surface, equal to it whenever the nearest face is in those rings. */
MC_EXPORT DEV_HOT void dev_ring_bound(const double *P, const i64 *near, i64 k, const i64 *rptr, const i64 *ridx,
                              const double *V, const i64 *F, i64 i0, i64 i1, double *out)
{
    for (i64 i = i0; i < i1; i++) {
        double best = INFINITY;
        for (i64 c = 0; c < k; c++) {
            i64 v = near[i * k + c];
            for (i64 r = rptr[v]; r < rptr[v + 1]; r++) {
                const i64 *f = F + 3 * ridx[r];
                double d = closest_sq(P[3 * i], P[3 * i + 1], P[3 * i + 2], V, f[0], f[1], f[2]);
                if (d < best)
                    best = d;
            }
        }
        out[i] = sqrt(best);
    }
}

#define FACE_CANDIDATES 4096

/* Upper bound on the distance from every point of faces [f0, f1) of A to
 * surface B. The distance to one triangle is convex, so over a triangle of A
 * it peaks at a corner: sup_{x in T} d(x, B) <= min_t max_corners d(corner, t)
 * for any face t of B. A face of A straddling an edge of B is split 1-to-4 (up
 * to max_depth times) until each piece is bounded by a single face of B -
 * below cap, or tight (within 10 %) when cap is infinite. Candidate faces t:
 * the faces of B around the vertex each corner was merged into (rep, -1 if
 * unknown) and the faces nearest to the corners (cand, k per vertex of A);
 * when they do not suffice, every face around their vertices (B's vertex-face
 * lists rptr/ridx) joins them before any split. Faces are independent, so any
 * split of the range gives the same values. Returns -1 when scratch memory is
 * short. */
MC_EXPORT DEV_HOT int dev_face_bound(const double *VA, const i64 *FA, const i64 *cand, i64 k, const i64 *rep,
                             const double *VB, const i64 *FB, i64 mb, const i64 *rptr, const i64 *ridx, double cap,
                             i64 max_depth, i64 f0, i64 f1, double *out)
{
    i64 ns = 4 * max_depth + 8;
    i64 *cf = malloc(FACE_CANDIDATES * sizeof(i64));
    i64 *seen = malloc((size_t)(mb > 0 ? mb : 1) * sizeof(i64));
    double *stack = malloc((size_t)ns * 9 * sizeof(double));
    i64 *sdepth = malloc((size_t)ns * sizeof(i64));
    if (!cf || !seen || !stack || !sdepth) {
        free(cf);
        free(seen);
        free(stack);
        free(sdepth);
        return -1;
    }
    for (i64 t = 0; t < mb; t++)
        seen[t] = -1;
    double Vt[3][3];
    int capped = isfinite(cap);
    for (i64 f = f0; f < f1; f++) {
        i64 nc = 0;
        for (int cj = 0; cj < 3; cj++) {
            i64 va = FA[3 * f + cj], r0 = rep[va];
            if (r0 >= 0) {
                for (i64 r = rptr[r0]; r < rptr[r0 + 1]; r++) {
                    i64 t = ridx[r];
                    if (seen[t] != f && nc < FACE_CANDIDATES) {
                        seen[t] = f;
                        cf[nc++] = t;
                    }
                }
            }
            for (i64 ck = 0; ck < k; ck++) {
                i64 t = cand[va * k + ck];
                if (seen[t] != f && nc < FACE_CANDIDATES) {
                    seen[t] = f;
                    cf[nc++] = t;
                }
            }
        }
        int expanded = 0;
        for (int j = 0; j < 3; j++)
            for (int c = 0; c < 3; c++)
                stack[3 * j + c] = VA[3 * FA[3 * f + j] + c];
        sdepth[0] = 0;
        i64 top = 1;
        double worst_f = 0.0;
        while (top > 0) {
            top--;
            for (int j = 0; j < 3; j++)
                for (int c = 0; c < 3; c++)
                    Vt[j][c] = stack[9 * top + 3 * j + c];
            i64 depth = sdepth[top];
            double b = INFINITY, near0 = INFINITY, near1 = INFINITY, near2 = INFINITY;
            for (i64 ci = 0; ci < nc; ci++) {
                const i64 *tf = FB + 3 * cf[ci];
                double d0 = closest_sq(Vt[0][0], Vt[0][1], Vt[0][2], VB, tf[0], tf[1], tf[2]);
                double d1 = closest_sq(Vt[1][0], Vt[1][1], Vt[1][2], VB, tf[0], tf[1], tf[2]);
                double d2 = closest_sq(Vt[2][0], Vt[2][1], Vt[2][2], VB, tf[0], tf[1], tf[2]);
                double w = max2(d0, max2(d1, d2));
                if (w < b)
                    b = w;
                near0 = min2(near0, d0);
                near1 = min2(near1, d1);
                near2 = min2(near2, d2);
            }
            b = sqrt(b);
            double lo = sqrt(max2(near0, max2(near1, near2))); /* what the corners themselves need */
            int refine = capped ? b > cap : b > 1.1 * lo + 1e-4;
            if (refine && !expanded) {
                expanded = 1;
                i64 n0 = nc;
                for (i64 ci = 0; ci < n0; ci++) {
                    for (int j = 0; j < 3; j++) {
                        i64 v = FB[3 * cf[ci] + j];
                        for (i64 r = rptr[v]; r < rptr[v + 1]; r++) {
                            i64 t = ridx[r];
                            if (seen[t] != f && nc < FACE_CANDIDATES) {
                                seen[t] = f;
                                cf[nc++] = t;
                            }
                        }
                    }
                }
                if (nc > n0) {
                    top++; /* evaluate this piece again with the wider set */
                    continue;
                }
            }
            if (refine && depth < max_depth) {
                /* four children: the corner triangles and the middle one */
                for (int child = 0; child < 4; child++) {
                    double *s = stack + 9 * top;
                    for (int j = 0; j < 3; j++) {
                        for (int c = 0; c < 3; c++) {
                            double val;
                            if (child < 3)
                                val = j == 0 ? Vt[child][c] : 0.5 * (Vt[child][c] + Vt[(child + j) % 3][c]);
                            else
                                val = 0.5 * (Vt[j][c] + Vt[(j + 1) % 3][c]);
                            s[3 * j + c] = val;
                        }
                    }
                    sdepth[top] = depth + 1;
                    top++;
                }
            } else if (b > worst_f) {
                worst_f = b;
            }
        }
        out[f] = worst_f;
    }
    free(cf);
    free(seen);
    free(stack);
    free(sdepth);
    return 0;
}
