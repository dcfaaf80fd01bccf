/* Whole-mesh sums in one pass: signed volume and area-weighted vertex normals. */
#include <math.h>

#include "mcube_native.h"

/* Six times the signed volume enclosed by triangles F (nf x 3) over vertices V,
 * with coordinates taken relative to o (the centroid: patient-space meshes sit
 * hundreds of mm from the origin, and the triple products would lose digits). */
MC_EXPORT double six_volume(const double *V, const i64 *F, i64 nf, const double *o)
{
    double acc = 0.0;
    for (i64 t = 0; t < nf; t++) {
        const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *c = V + 3 * F[3 * t + 2];
        double ax = a[0] - o[0], ay = a[1] - o[1], az = a[2] - o[2];
        double bx = b[0] - o[0], by = b[1] - o[1], bz = b[2] - o[2];
        double cx = c[0] - o[0], cy = c[1] - o[1], cz = c[2] - o[2];
        acc += ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx);
    }
    return acc;
}

/* out[v] += (twice the area times the unit normal) of every face at v, in face order. */
MC_EXPORT void area_weighted_normals(const double *V, const i64 *F, i64 nf, double *out)
{
    for (i64 t = 0; t < nf; t++) {
        const i64 *f = F + 3 * t;
        const double *a = V + 3 * f[0], *b = V + 3 * f[1], *c = V + 3 * f[2];
        double ux = b[0] - a[0], uy = b[1] - a[1], uz = b[2] - a[2];
        double wx = c[0] - a[0], wy = c[1] - a[1], wz = c[2] - a[2];
        double nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
        for (int q = 0; q < 3; q++) {
            double *o = out + 3 * f[q];
            o[0] += nx;
            o[1] += ny;
            o[2] += nz;
        }
    }
}

/* Scale each row of v (n x 3) to unit length, in place: v / sqrt((x*x + y*y) + z*z),
 * numpy.linalg.norm's sum order; a row whose length is not positive (zero, or
 * NaN) becomes the zero vector. */
MC_EXPORT void unit_rows(double *v, i64 n)
{
    for (i64 i = 0; i < n; i++) {
        double *r = v + 3 * i;
        double ln = sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
        if (ln > 0) {
            r[0] = r[0] / ln;
            r[1] = r[1] / ln;
            r[2] = r[2] / ln;
        } else {
            r[0] = r[1] = r[2] = 0.0;
        }
    }
}
