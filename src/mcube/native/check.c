/* The print-readiness check's own passes (mcube.mesh.check): extents, per-face
 * volume/area/degeneracy, and the cavity test's ray-cast winding numbers. */
#include <math.h>

#include "mcube_native.h"
#include "mesh_geom.h"

/* Marks used[] (zeroed by the caller) with the finite vertices some face uses;
 * box = their bounding box (lo xyz, hi xyz; +-inf when none); *scale = the
 * largest side of all finite vertices' box (the degenerate-area scale, 0 when
 * none). Returns the number of used finite vertices. */
MC_EXPORT i64 chk_extents(const double *V, i64 n, const i64 *F, i64 m, const u8 *finite, u8 *used, double *box,
                          double *scale)
{
    for (i64 x = 0; x < 3 * m; x++)
        used[F[x]] = 1;
    double fin[6];
    for (int k = 0; k < 3; k++) {
        box[k] = fin[k] = INFINITY;
        box[3 + k] = fin[3 + k] = -INFINITY;
    }
    i64 n_used = 0;
    for (i64 x = 0; x < n; x++) {
        const double *p = V + 3 * x;
        if (!finite[x]) {
            used[x] = 0;
            continue;
        }
        for (int k = 0; k < 3; k++) {
            fin[k] = pymin(fin[k], p[k]);
            fin[3 + k] = pymax(fin[3 + k], p[k]);
        }
        if (used[x]) {
            n_used++;
            for (int k = 0; k < 3; k++) {
                box[k] = pymin(box[k], p[k]);
                box[3 + k] = pymax(box[3 + k], p[k]);
            }
        }
    }
    double s = 0.0;
    for (int k = 0; k < 3; k++)
        if (fin[3 + k] >= fin[k]) s = pymax(s, fin[3 + k] - fin[k]);
    *scale = s;
    return n_used;
}

/* For faces t0..t1-1: six times the signed volume of the tetrahedron (o, face),
 * twice the area (non-finite vertices taken at 0), and degenerate: a repeated
 * index or twice the area at most 1e-12 x scale^2. */
MC_EXPORT void chk_face_geometry(const double *V, const i64 *F, const u8 *finite, const double *o, double scale,
                                 i64 t0, i64 t1, double *vol6, double *area2, u8 *deg)
{
    double s = 1e-12 * scale * scale, thr = s * s;
    for (i64 t = t0; t < t1; t++) {
        i64 i = F[3 * t], j = F[3 * t + 1], k = F[3 * t + 2];
        double ax = (finite[i] ? V[3 * i] : 0.0) - o[0];
        double ay = (finite[i] ? V[3 * i + 1] : 0.0) - o[1];
        double az = (finite[i] ? V[3 * i + 2] : 0.0) - o[2];
        double bx = (finite[j] ? V[3 * j] : 0.0) - o[0];
        double by = (finite[j] ? V[3 * j + 1] : 0.0) - o[1];
        double bz = (finite[j] ? V[3 * j + 2] : 0.0) - o[2];
        double cx = (finite[k] ? V[3 * k] : 0.0) - o[0];
        double cy = (finite[k] ? V[3 * k + 1] : 0.0) - o[1];
        double cz = (finite[k] ? V[3 * k + 2] : 0.0) - o[2];
        vol6[t] = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx);
        double ux = bx - ax, uy = by - ay, uz = bz - az;
        double wx = cx - ax, wy = cy - ay, wz = cz - az;
        double nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
        double a2 = sqrt(nx * nx + ny * ny + nz * nz);
        area2[t] = a2;
        deg[t] = (u8)(i == j || j == k || i == k || a2 * a2 <= thr);
    }
}

/* best[s] = the largest face of each shell (ties: the last; NaN counts as
 * largest, as in a sort); best is filled with -1 by the caller. */
MC_EXPORT void chk_largest_face_per_shell(const double *area2, const i64 *shell, i64 m, i64 *best)
{
    for (i64 t = 0; t < m; t++) {
        i64 s = shell[t], b = best[s];
        if (b < 0 || isnan(area2[t]) || (!isnan(area2[b]) && area2[t] >= area2[b])) best[s] = t;
    }
}

/* Signed crossings of the ray p + t d (t > 0) with the faces not of shell own:
 * the winding number. F, NB: the tree-ordered faces and node boxes of a
 * TriangleBVH, shell[] in tree order. */
static i64 ray_winding(const double *V, const i64 *F, i64 m, const double *NB, i64 logp, const i64 *shell,
                       i64 own, const double *p, const double *d)
{
    i64 pp = (i64)1 << logp;
    i64 stack[2 * 64 + 4];
    stack[0] = 1;
    int top = 1;
    i64 w = 0;
    double inv[3];
    for (int k = 0; k < 3; k++)
        inv[k] = d[k] != 0 ? 1.0 / d[k] : INFINITY;
    while (top > 0) {
        i64 n = stack[--top];
        const double *nb = NB + 6 * n;
        /* An empty subtree (inverted box): the slab test below would pass it
         * (both slab ends swap to +-inf) and the ray would walk every empty leaf. */
        if (nb[0] > nb[3]) continue;
        /* Slab test of the ray against the node box (NaN slab ends are ignored). */
        double tmin = 0.0, tmax = INFINITY;
        for (int k = 0; k < 3; k++) {
            double t1 = (nb[k] - p[k]) * inv[k], t2 = (nb[k + 3] - p[k]) * inv[k];
            if (t1 > t2) {
                double tt = t1;
                t1 = t2;
                t2 = tt;
            }
            tmin = pymax(tmin, t1);
            tmax = pymin(tmax, t2);
        }
        if (!(tmin <= tmax)) continue;
        if (n < pp) {
            stack[top] = 2 * n;
            stack[top + 1] = 2 * n + 1;
            top += 2;
            continue;
        }
        i64 i0 = (n - pp) * LEAF, i1 = i0 + LEAF < m ? i0 + LEAF : m;
        for (i64 i = i0; i < i1; i++) {
            if (shell[i] == own) continue;
            const double *a = V + 3 * F[3 * i], *b = V + 3 * F[3 * i + 1], *c = V + 3 * F[3 * i + 2];
            /* Moller-Trumbore */
            double e1x = b[0] - a[0], e1y = b[1] - a[1], e1z = b[2] - a[2];
            double e2x = c[0] - a[0], e2y = c[1] - a[1], e2z = c[2] - a[2];
            double hx = d[1] * e2z - d[2] * e2y, hy = d[2] * e2x - d[0] * e2z, hz = d[0] * e2y - d[1] * e2x;
            double det = e1x * hx + e1y * hy + e1z * hz;
            if (det == 0.0) continue;
            double sx = p[0] - a[0], sy = p[1] - a[1], sz = p[2] - a[2];
            double u = (sx * hx + sy * hy + sz * hz) / det;
            if (u < 0.0 || u > 1.0) continue;
            double qx = sy * e1z - sz * e1y, qy = sz * e1x - sx * e1z, qz = sx * e1y - sy * e1x;
            double vv = (d[0] * qx + d[1] * qy + d[2] * qz) / det;
            if (vv < 0.0 || u + vv > 1.0) continue;
            if ((e2x * qx + e2y * qy + e2z * qz) / det <= 0.0) continue;
            /* Leaving an outward face (d . n > 0, i.e. det < 0) counts +1, entering -1. */
            w += det < 0 ? 1 : -1;
        }
    }
    return w;
}

/* out[q] for probes q0..q1-1: the median of three rays' winding numbers (dirs:
 * 3 x 3) around P[q], ignoring the faces of shell own[q]. The third ray is cast
 * only when the first two disagree (the median of three equals two that agree). */
MC_EXPORT void chk_winding(const double *V, const i64 *F, i64 m, const double *NB, i64 logp, const i64 *shell,
                           const i64 *own, const double *P, const double *dirs, i64 q0, i64 q1, i64 *out)
{
    for (i64 q = q0; q < q1; q++) {
        i64 w0 = ray_winding(V, F, m, NB, logp, shell, own[q], P + 3 * q, dirs);
        i64 w1 = ray_winding(V, F, m, NB, logp, shell, own[q], P + 3 * q, dirs + 3);
        if (w0 == w1) {
            out[q] = w0;
        } else {
            i64 w2 = ray_winding(V, F, m, NB, logp, shell, own[q], P + 3 * q, dirs + 6);
            i64 lo = w0 < w1 ? w0 : w1, hi = w0 < w1 ? w1 : w0, mid = hi < w2 ? hi : w2;
            out[q] = lo > mid ? lo : mid;
        }
    }
}
