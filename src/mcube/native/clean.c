/* Component cleanup (stages/clean.py): per-component volumes and ray parity. */
#include <stdlib.h>

#include "mcube_native.h"

/* Signed enclosed volume of each of the n face components (lab: face -> component)
 * of triangles F (nf x 3) over V, into vol (n). Each component's triple products
 * are taken about its own centroid (mean of its face corners), so a small speck
 * far from the origin keeps its digits. Returns 0, or -1 without scratch memory. */
MC_EXPORT int clean_component_volumes(const double *V, const i64 *F, i64 nf, const i64 *lab, i64 n, double *vol)
{
    double *c = (double *)calloc((size_t)(4 * n + 1), sizeof(double));
    if (!c)
        return -1;
    double *w = c + 3 * n;
    for (i64 t = 0; t < nf; t++) {
        i64 q = lab[t];
        const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *d = V + 3 * F[3 * t + 2];
        w[q] += 3.0;
        for (int k = 0; k < 3; k++)
            c[3 * q + k] += a[k] + b[k] + d[k];
    }
    for (i64 q = 0; q < n; q++) {
        if (w[q] > 0)
            for (int k = 0; k < 3; k++)
                c[3 * q + k] /= w[q];
        vol[q] = 0.0;
    }
    for (i64 t = 0; t < nf; t++) {
        i64 q = lab[t];
        const double *o = c + 3 * q;
        const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *d = V + 3 * F[3 * t + 2];
        double ax = a[0] - o[0], ay = a[1] - o[1], az = a[2] - o[2];
        double bx = b[0] - o[0], by = b[1] - o[1], bz = b[2] - o[2];
        double dx = d[0] - o[0], dy = d[1] - o[1], dz = d[2] - o[2];
        vol[q] += ax * (by * dz - bz * dy) + ay * (bz * dx - bx * dz) + az * (bx * dy - by * dx);
    }
    for (i64 q = 0; q < n; q++)
        vol[q] /= 6.0;
    free(c);
    return 0;
}

/* Python's min/max of two floats (as numba compiles them): the first argument
 * unless the second compares smaller/greater, so NaN placement matters. */
static inline double fmin2(double a, double b) { return b < a ? b : a; }
static inline double fmax2(double a, double b) { return b > a ? b : a; }

/* First index of sorted a[0:n] with a[i] >= x (right: a[i] > x), as numpy's searchsorted. */
static i64 search_left(const double *a, i64 n, double x)
{
    i64 lo = 0, hi = n;
    while (lo < hi) {
        i64 mid = lo + (hi - lo) / 2;
        if (a[mid] < x)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

static i64 search_right(const double *a, i64 n, double x)
{
    i64 lo = 0, hi = n;
    while (lo < hi) {
        i64 mid = lo + (hi - lo) / 2;
        if (a[mid] <= x)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

/* Crossings of the ray from each query point Q[q] (nq x 3) along +axis with triangles F.
 *
 * Triangles are projected on the plane normal to axis; a point strictly inside a
 * projection counts a crossing (count[q] += 1) when the triangle lies ahead of it.
 * `order` sorts the queries by their first in-plane coordinate ((axis + 1) % 3)
 * and qu holds those sorted coordinates, so each triangle only visits the queries
 * within its extent. count (nq) must be zeroed by the caller. */
MC_EXPORT void clean_ray_parity(const double *Q, i64 nq, const i64 *order, const double *qu, const double *V,
                                const i64 *F, i64 nf, i64 axis, i64 *count)
{
    int u_ax = (int)((axis + 1) % 3), v_ax = (int)((axis + 2) % 3), w_ax = (int)axis;
    for (i64 f = 0; f < nf; f++) {
        const double *A = V + 3 * F[3 * f], *B = V + 3 * F[3 * f + 1], *C = V + 3 * F[3 * f + 2];
        double au = A[u_ax], av = A[v_ax], aw = A[w_ax];
        double bu = B[u_ax], bv = B[v_ax], bw = B[w_ax];
        double cu = C[u_ax], cv = C[v_ax], cw = C[w_ax];
        double area = (bu - au) * (cv - av) - (bv - av) * (cu - au);
        if (area == 0.0)
            continue; /* edge-on: the neighbours carry the crossing */
        double umin = fmin2(au, fmin2(bu, cu)), umax = fmax2(au, fmax2(bu, cu));
        double vmin = fmin2(av, fmin2(bv, cv)), vmax = fmax2(av, fmax2(bv, cv));
        i64 lo = search_left(qu, nq, umin), hi = search_right(qu, nq, umax);
        for (i64 r = lo; r < hi; r++) {
            i64 q = order[r];
            const double *P = Q + 3 * q;
            double pv = P[v_ax];
            if (pv < vmin || pv > vmax)
                continue;
            double pu = P[u_ax];
            double e0 = (bu - au) * (pv - av) - (bv - av) * (pu - au);
            double e1 = (cu - bu) * (pv - bv) - (cv - bv) * (pu - bu);
            double e2 = (au - cu) * (pv - cv) - (av - cv) * (pu - cu);
            if ((e0 > 0 && e1 > 0 && e2 > 0) || (e0 < 0 && e1 < 0 && e2 < 0)) {
                /* barycentric weights: e1 for a, e2 for b, e0 for c */
                double w = (e1 * aw + e2 * bw + e0 * cw) / area;
                if (w > P[w_ax])
                    count[q] += 1;
            }
        }
    }
}

/* NumPy's minimum/maximum: NaN wins. */
static inline double nan_min(double a, double b) { return (a < b || a != a) ? a : b; }
static inline double nan_max(double a, double b) { return (a > b || a != a) ? a : b; }

/* Per component q (lab: face -> component, n components) of triangles F over V:
 * its bounding box lo/hi (n x 3; the caller fills them with +inf / -inf), and
 * first[q], its face of largest squared doubled area (the cross product of
 * the edges from corner 0, as numpy.cross computes it), the lowest face index
 * among equals; a NaN area loses to any other. best[q] holds that face's value
 * (the caller fills first with -1; best's start value is not used). */
MC_EXPORT void clean_shell_stats(const double *V, const i64 *F, i64 nf, const i64 *lab, double *lo, double *hi,
                                 i64 *first, double *best)
{
    for (i64 t = 0; t < nf; t++) {
        i64 q = lab[t];
        const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *c = V + 3 * F[3 * t + 2];
        for (int k = 0; k < 3; k++) {
            lo[3 * q + k] = nan_min(lo[3 * q + k], nan_min(nan_min(a[k], b[k]), c[k]));
            hi[3 * q + k] = nan_max(hi[3 * q + k], nan_max(nan_max(a[k], b[k]), c[k]));
        }
        double ux = b[0] - a[0], uy = b[1] - a[1], uz = b[2] - a[2];
        double wx = c[0] - a[0], wy = c[1] - a[1], wz = c[2] - a[2];
        double nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
        double area = nx * nx + ny * ny + nz * nz;
        double cur = best[q];
        if (first[q] < 0 || area > cur || (cur != cur && area == area)) {
            first[q] = t;
            best[q] = area;
        }
    }
}
