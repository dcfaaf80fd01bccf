/* The one-pass helpers of decimation in slabs (mcube.stages.decimate_split):
 * cutting the faces into slabs, extracting a slab as a mesh of its own, the
 * seam's half-edges and the band of faces around the seam. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "mcube_native.h"

/* Python's and numba's min/max of two floats (the first unless the second is
 * strictly smaller / larger). */
static inline double pmin(double a, double b) { return b < a ? b : a; }
static inline double pmax(double a, double b) { return b > a ? b : a; }

/* c[f] = three times face f's centroid coordinate along the axis of V's
 * longest extent; out_axis[0] = that axis, out_span[0] = the largest extent
 * of a face along it. */
MC_EXPORT void dsp_centroid_sums(const double *V, i64 n, const i64 *F, i64 m, double *c, i64 *out_axis,
                                 double *out_span)
{
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (i64 i = 0; i < n; i++)
        for (int a = 0; a < 3; a++) {
            lo[a] = pmin(lo[a], V[3 * i + a]);
            hi[a] = pmax(hi[a], V[3 * i + a]);
        }
    int axis = 0;
    for (int a = 1; a < 3; a++)
        if (hi[a] - lo[a] > hi[axis] - lo[axis])
            axis = a;
    double span = 0.0;
    for (i64 f = 0; f < m; f++) {
        double x0 = V[3 * F[3 * f] + axis], x1 = V[3 * F[3 * f + 1] + axis], x2 = V[3 * F[3 * f + 2] + axis];
        c[f] = x0 + x1 + x2;
        span = pmax(span, pmax(pmax(x0, x1), x2) - pmin(pmin(x0, x1), x2));
    }
    out_axis[0] = axis;
    out_span[0] = span;
}

/* lab[f] = searchsorted(cuts, c[f], side="right") for a few sorted cuts. */
MC_EXPORT void dsp_slab_labels(const double *c, i64 m, const double *cuts, i64 k, i64 *lab)
{
    for (i64 f = 0; f < m; f++) {
        i64 r = 0;
        while (r < k && c[f] >= cuts[r])
            r++;
        lab[f] = r;
    }
}

/* vmask[v] (zeroed by the caller) |= one bit per slab whose faces use v. */
MC_EXPORT void dsp_vertex_slabs(const i64 *F, i64 m, const i64 *lab, uint32_t *vmask)
{
    for (i64 f = 0; f < m; f++) {
        uint32_t bit = (uint32_t)1 << (uint32_t)lab[f];
        for (int j = 0; j < 3; j++)
            vmask[F[3 * f + j]] |= bit;
    }
}

/* out[0]: vertices of slab r (bit r set in vmask), out[1]: its faces. */
MC_EXPORT void dsp_slab_sizes(const uint32_t *vmask, i64 n, const i64 *lab, i64 m, i64 r, i64 *out)
{
    uint32_t bit = (uint32_t)1 << (uint32_t)r;
    i64 k = 0, mr = 0;
    for (i64 v = 0; v < n; v++)
        k += (vmask[v] & bit) != 0;
    for (i64 f = 0; f < m; f++)
        mr += lab[f] == r;
    out[0] = k;
    out[1] = mr;
}

/* Slab r as a mesh of its own, sized by dsp_slab_sizes: its vertices' ids,
 * positions, locked flags (frozen, or on the seam: used by another slab too)
 * and, with with_q, quadrics; its faces relabelled. Returns -1 without memory. */
MC_EXPORT int dsp_slab(const double *V, i64 n, const i64 *F, i64 m, const i64 *lab, const uint32_t *vmask,
                       i64 r, const u8 *locked, const double *Q0, int with_q, i64 *ids, double *Vr, i64 *Fr,
                       u8 *lockr, double *Qr)
{
    uint32_t bit = (uint32_t)1 << (uint32_t)r;
    i64 *loc = malloc((size_t)(n ? n : 1) * sizeof(i64));
    if (!loc)
        return -1;
    i64 k = 0;
    for (i64 v = 0; v < n; v++) {
        if (vmask[v] & bit) {
            loc[v] = k;
            ids[k] = v;
            memcpy(Vr + 3 * k, V + 3 * v, 3 * sizeof(double));
            lockr[k] = locked[v] || vmask[v] != bit;
            if (with_q)
                memcpy(Qr + 10 * k, Q0 + 10 * v, 10 * sizeof(double));
            k++;
        } else {
            loc[v] = -1;
        }
    }
    i64 j = 0;
    for (i64 f = 0; f < m; f++)
        if (lab[f] == r) {
            Fr[3 * j] = loc[F[3 * f]];
            Fr[3 * j + 1] = loc[F[3 * f + 1]];
            Fr[3 * j + 2] = loc[F[3 * f + 2]];
            j++;
        }
    free(loc);
    return 0;
}

/* The directed edges a -> b between two seam vertices, with the slab of
 * their face; with a == NULL only counted. Returns their number. */
static i64 seam_half_edges(const i64 *F, i64 m, const u8 *seam, const i64 *lab, i64 *a, i64 *b, i64 *r)
{
    i64 k = 0;
    for (i64 f = 0; f < m; f++)
        for (int j = 0; j < 3; j++) {
            i64 p = F[3 * f + j], q = F[3 * f + (j + 1) % 3];
            if (seam[p] && seam[q]) {
                if (a) {
                    a[k] = p;
                    b[k] = q;
                    r[k] = lab[f];
                }
                k++;
            }
        }
    return k;
}

MC_EXPORT i64 dsp_seam_count(const i64 *F, i64 m, const u8 *seam)
{
    return seam_half_edges(F, m, seam, NULL, NULL, NULL, NULL);
}

MC_EXPORT void dsp_seam_fill(const i64 *F, i64 m, const u8 *seam, const i64 *lab, i64 *a, i64 *b, i64 *r)
{
    seam_half_edges(F, m, seam, lab, a, b, r);
}

/* band[f]: face f lies within `rings` rings of the core vertices; rim[v]:
 * vertex v is also used by a face outside the band (it stays where it is,
 * so the band fits back into the rest). band and rim zeroed by the caller.
 * Returns -1 without memory. */
MC_EXPORT int dsp_band(const i64 *F, i64 m, const u8 *core, i64 n, i64 rings, u8 *band, u8 *rim)
{
    u8 *near = malloc((size_t)(n ? n : 1));
    if (!near)
        return -1;
    memcpy(near, core, (size_t)n);
    for (i64 it = 0; it < rings; it++) {
        for (i64 f = 0; f < m; f++)
            if (near[F[3 * f]] || near[F[3 * f + 1]] || near[F[3 * f + 2]])
                band[f] = 1;
        for (i64 f = 0; f < m; f++)
            if (band[f]) {
                near[F[3 * f]] = 1;
                near[F[3 * f + 1]] = 1;
                near[F[3 * f + 2]] = 1;
            }
    }
    for (i64 f = 0; f < m; f++)
        if (!band[f]) {
            rim[F[3 * f]] = 1;
            rim[F[3 * f + 1]] = 1;
            rim[F[3 * f + 2]] = 1;
        }
    free(near);
    return 0;
}
