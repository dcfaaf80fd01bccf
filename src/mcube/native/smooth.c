/* Taubin smoothing (stages/smooth.py): vertex adjacency lists and one umbrella pass. */
#include <stdlib.h>

#include "mcube_native.h"

static int cmp_i32(const void *a, const void *b)
{
    i32 x = *(const i32 *)a, y = *(const i32 *)b;
    return (x > y) - (x < y);
}

/* Ascending sort of a[0:n]: insertion sort for the usual ~12-long vertex rows,
 * qsort for the rare long ones (only the sorted values matter, not stability). */
static void sort_row(i32 *a, i64 n)
{
    if (n > 32) {
        qsort(a, (size_t)n, sizeof(i32), cmp_i32);
        return;
    }
    for (i64 i = 1; i < n; i++) {
        i32 x = a[i];
        i64 j = i - 1;
        while (j >= 0 && a[j] > x) {
            a[j + 1] = a[j];
            j--;
        }
        a[j + 1] = x;
    }
}

/* Neighbour CSR and boundary flags of n vertices from the faces F (m x 3).
 *
 * Every face edge a-b appends b to row a and a to row b (rows laid out in
 * `raw`, capacity 6 m, supplied by the caller), so after sorting a row the
 * run length of neighbour j is the number of faces using edge i-j: a run of
 * one marks an open-boundary vertex. Each row's distinct neighbours are then
 * compacted, in order, to the front of `raw`: on return raw[indptr[i] :
 * indptr[i + 1]] lists vertex i's neighbours, sorted, each once (a repeated
 * index in a degenerate face makes a vertex its own neighbour).
 * Returns 0, or -1 when scratch memory is exhausted. */
MC_EXPORT int smooth_csr(const i64 *F, i64 m, i64 n, i64 *indptr, i32 *raw, u8 *boundary)
{
    i64 *start = (i64 *)calloc((size_t)(n + 1), sizeof(i64));
    if (!start)
        return -1;
    for (i64 t = 0; t < m; t++)
        for (int k = 0; k < 3; k++)
            start[F[3 * t + k] + 1] += 2; /* each corner is on two of the face's edges */
    for (i64 i = 0; i < n; i++)
        start[i + 1] += start[i];
    /* indptr doubles as the fill position of each row */
    for (i64 i = 0; i < n; i++)
        indptr[i] = start[i];
    for (i64 t = 0; t < m; t++) {
        for (int k = 0; k < 3; k++) {
            i64 a = F[3 * t + k], b = F[3 * t + (k + 1) % 3];
            raw[indptr[a]++] = (i32)b;
            raw[indptr[b]++] = (i32)a;
        }
    }
    i64 w = 0; /* write position: rows move left, never past their own start */
    indptr[0] = 0;
    for (i64 i = 0; i < n; i++) {
        i64 s = start[i], e = start[i + 1];
        sort_row(raw + s, e - s);
        u8 open = 0;
        i64 j = s;
        while (j < e) {
            i64 r = j + 1;
            while (r < e && raw[r] == raw[j])
                r++;
            if (r - j == 1)
                open = 1;
            raw[w++] = raw[j];
            j = r;
        }
        boundary[i] = open;
        indptr[i + 1] = w;
    }
    free(start);
    return 0;
}

/* One umbrella pass over vertices [start, stop):
 * dst[i] = src[i] + step * (mean of src over i's neighbours - src[i]).
 * Fixed vertices and vertices without neighbours are not written (both
 * buffers hold their start value). Each vertex reads only src, so disjoint
 * ranges may run on different threads and give the same result. */
MC_EXPORT void smooth_pass(const double *src, double *dst, const i64 *indptr, const i32 *indices, const u8 *fixed,
                           double step, i64 start, i64 stop)
{
    for (i64 i = start; i < stop; i++) {
        i64 s = indptr[i], e = indptr[i + 1];
        if (fixed[i] || e <= s)
            continue;
        double sx = 0.0, sy = 0.0, sz = 0.0;
        for (i64 p = s; p < e; p++) {
            const double *q = src + 3 * (i64)indices[p];
            sx += q[0];
            sy += q[1];
            sz += q[2];
        }
        double inv = 1.0 / (double)(e - s);
        const double *v = src + 3 * i;
        double *o = dst + 3 * i;
        o[0] = v[0] + step * (sx * inv - v[0]);
        o[1] = v[1] + step * (sy * inv - v[1]);
        o[2] = v[2] + step * (sz * inv - v[2]);
    }
}
