/* The triangle bounding-volume hierarchy of mcube.mesh.bvh: triangle boxes,
 * the kd ordering of the triangles (recursive median splits of centroids) and
 * the node boxes of the implicit complete binary tree over LEAF-triangle leaves. */
#include <math.h>

#include "mcube_native.h"
#include "mesh_geom.h"

/* Triangles per leaf (mcube.mesh.bvh.LEAF checks it against this). */
MC_EXPORT i64 bvh_leaf_size(void) { return LEAF; }

/* Triangle boxes tb0[t] = (lo xyz, hi xyz) and kd rows P[t] = (centroid xyz,
 * t) for faces t0..t1-1; a non-finite centroid coordinate becomes 0 (it would
 * break the selection's comparisons). */
MC_EXPORT void bvh_boxes(const double *V, const i64 *F, i64 t0, i64 t1, double *tb0, double *P)
{
    for (i64 t = t0; t < t1; t++) {
        const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *c = V + 3 * F[3 * t + 2];
        for (int k = 0; k < 3; k++) {
            tb0[6 * t + k] = pymin(a[k], pymin(b[k], c[k]));
            tb0[6 * t + 3 + k] = pymax(a[k], pymax(b[k], c[k]));
            double x = (a[k] + b[k] + c[k]) / 3.0;
            P[4 * t + k] = isfinite(x) ? x : 0.0;
        }
        P[4 * t + 3] = (double)t;
    }
}

/* Sample size for the selection's pivot on large ranges. */
#define SAMPLE 63

static inline void swap_rows(double *P, i64 i, i64 j)
{
    for (int q = 0; q < 4; q++) {
        double tmp = P[4 * i + q];
        P[4 * i + q] = P[4 * j + q];
        P[4 * j + q] = tmp;
    }
}

/* Reorder rows P[s:e] so the k smallest values of column ax come first (Hoare
 * quickselect; pivot: median of 3, or on large ranges the sample value at the
 * target's rank). Rows move with their keys: every pass reads memory in order. */
static void select_rows(double *P, i64 s, i64 e, i64 k, int ax)
{
    i64 lo = s, hi = e - 1, target = s + k;
    double sample[SAMPLE];
    while (hi > lo) {
        i64 n = hi - lo + 1;
        double pivot;
        if (n > 32 * SAMPLE) {
            /* An evenly spaced sample: one pass then leaves a few percent of the range. */
            for (i64 q = 0; q < SAMPLE; q++) {
                double x = P[4 * (lo + (q * (n - 1)) / (SAMPLE - 1)) + ax];
                i64 r = q - 1;
                while (r >= 0 && sample[r] > x) { /* insertion sort (no NaN here) */
                    sample[r + 1] = sample[r];
                    r--;
                }
                sample[r + 1] = x;
            }
            i64 rank = ((target - lo) * SAMPLE) / n;
            pivot = sample[rank < SAMPLE - 1 ? rank : SAMPLE - 1];
        } else {
            i64 mid = (lo + hi) / 2;
            double a = P[4 * lo + ax], b = P[4 * mid + ax], c = P[4 * hi + ax];
            pivot = pymax(pymin(a, b), pymin(pymax(a, b), c));
        }
        i64 i = lo, j = hi;
        while (i <= j) {
            while (P[4 * i + ax] < pivot)
                i++;
            while (P[4 * j + ax] > pivot)
                j--;
            if (i <= j) {
                swap_rows(P, i, j);
                i++;
                j--;
            }
        }
        if (target <= j) hi = j;
        else if (target >= i) lo = i;
        else break;
    }
}

/* One median split of the cell P[s:e] of capacity cap: the first min(e - s,
 * cap / 2) rows (the left child, filled first) get the smallest centroids
 * along the cell's widest centroid extent. Returns the split position. */
static i64 split_cell(double *P, i64 s, i64 e, i64 cap)
{
    i64 half = cap / 2, k = e - s < half ? e - s : half;
    if (k < e - s) {
        double x0 = INFINITY, y0 = INFINITY, z0 = INFINITY, x1 = -INFINITY, y1 = -INFINITY, z1 = -INFINITY;
        for (i64 i = s; i < e; i++) {
            const double *r = P + 4 * i;
            x0 = pymin(x0, r[0]);
            x1 = pymax(x1, r[0]);
            y0 = pymin(y0, r[1]);
            y1 = pymax(y1, r[1]);
            z0 = pymin(z0, r[2]);
            z1 = pymax(z1, r[2]);
        }
        int ax = 0;
        if (y1 - y0 > x1 - x0 && y1 - y0 >= z1 - z0) ax = 1;
        else if (z1 - z0 > x1 - x0 && z1 - z0 > y1 - y0) ax = 2;
        select_rows(P, s, e, k, ax);
    }
    return s + k;
}

static void split_down(double *P, i64 s, i64 e, i64 cap, i64 levels)
{
    /* Depth first: a cell's split depends only on its own rows, so this gives
     * the order a level-by-level pass gives, with the rows still in cache. */
    while (levels > 0 && cap > LEAF && e > s) {
        i64 mid = split_cell(P, s, e, cap);
        cap /= 2;
        levels--;
        split_down(P, s, mid, cap, levels);
        s = mid;
    }
}

/* Split each cell c (rows cells[3c] .. cells[3c+1]-1, capacity cells[3c+2])
 * whose first row lies in [r0, r1) ``levels`` levels deep (down to LEAF-row
 * cells). Cells are disjoint, so any set of them may run in parallel. */
MC_EXPORT void bvh_kd_cells(double *P, const i64 *cells, i64 n_cells, i64 r0, i64 r1, i64 levels)
{
    for (i64 c = 0; c < n_cells; c++) {
        i64 s = cells[3 * c];
        if (s >= r0 && s < r1) split_down(P, s, cells[3 * c + 1], cells[3 * c + 2], levels);
    }
}

/* Tree-ordered faces fs and boxes tb (rows order[i] of F and tb0) for
 * positions i0..i1-1, and order[i] = P[i]'s face id. */
MC_EXPORT void bvh_gather(const i64 *F, const double *tb0, const double *P, i64 i0, i64 i1, i64 *order, i64 *fs,
                          double *tb)
{
    for (i64 i = i0; i < i1; i++) {
        i64 t = (i64)P[4 * i + 3];
        order[i] = t;
        for (int k = 0; k < 3; k++)
            fs[3 * i + k] = F[3 * t + k];
        for (int k = 0; k < 6; k++)
            tb[6 * i + k] = tb0[6 * t + k];
    }
}

/* fs and tb for a given order (positions i0..i1-1). */
MC_EXPORT void bvh_gather_order(const i64 *F, const double *tb0, const i64 *order, i64 i0, i64 i1, i64 *fs,
                                double *tb)
{
    for (i64 i = i0; i < i1; i++) {
        i64 t = order[i];
        for (int k = 0; k < 3; k++)
            fs[3 * i + k] = F[3 * t + k];
        for (int k = 0; k < 6; k++)
            tb[6 * i + k] = tb0[6 * t + k];
    }
}

static inline void merge_box(double *nb, i64 n, const double *a, const double *b)
{
    for (int k = 0; k < 3; k++) {
        nb[6 * n + k] = pymin(a[k], b[k]);
        nb[6 * n + 3 + k] = pymax(a[3 + k], b[3 + k]);
    }
}

/* Node boxes nb (2P x 6) of the subtrees under nodes n0..n1-1 of level L
 * (nodes 2^L .. 2^(L+1)-1), leaves included: a leaf's box holds its LEAF
 * triangles' boxes (an empty leaf's is inverted: +inf, -inf), a node's its
 * children's. Subtrees are disjoint, so ranges of them may run in parallel. */
MC_EXPORT void bvh_nodes(const double *tb, i64 m, i64 logp, i64 L, i64 n0, i64 n1, double *nb)
{
    i64 p = (i64)1 << logp, sh = logp - L;
    for (i64 n = n0 << sh; n < (n1 << sh); n++) {
        double *box = nb + 6 * n;
        for (int k = 0; k < 3; k++) {
            box[k] = INFINITY;
            box[3 + k] = -INFINITY;
        }
        i64 i0 = (n - p) * LEAF, i1 = i0 + LEAF < m ? i0 + LEAF : m;
        for (i64 i = i0; i < i1; i++)
            for (int k = 0; k < 3; k++) {
                box[k] = pymin(box[k], tb[6 * i + k]);
                box[3 + k] = pymax(box[3 + k], tb[6 * i + 3 + k]);
            }
    }
    for (i64 j = sh - 1; j >= 0; j--) /* one level at a time, bottom-up */
        for (i64 n = n0 << j; n < (n1 << j); n++)
            merge_box(nb, n, nb + 12 * n, nb + 12 * n + 6);
}

/* The node boxes above level L (after bvh_nodes of all of level L), and node 0 (unused) inverted. */
MC_EXPORT void bvh_top(i64 L, double *nb)
{
    for (i64 lev = L - 1; lev >= 0; lev--)
        for (i64 n = (i64)1 << lev; n < ((i64)2 << lev); n++)
            merge_box(nb, n, nb + 12 * n, nb + 12 * n + 6);
    for (int k = 0; k < 3; k++) {
        nb[k] = INFINITY;
        nb[3 + k] = -INFINITY;
    }
}
