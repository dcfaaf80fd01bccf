/* Preview rasteriser (render/raster.py): z-buffered triangles and Phong shading. */
#include <math.h> /* fabs, sqrt */

#include "mcube_native.h"

/* Python's min/max of two floats: the first argument unless the second compares
 * smaller/greater (the order numba compiled; it matters only for NaN). */
static inline double fmin2(double a, double b) { return b < a ? b : a; }
static inline double fmax2(double a, double b) { return b > a ? b : a; }

/* double -> int64 truncation for the final colour sums: NaN (a NaN normal) and
 * values outside int64 give INT64_MIN, as x86-64's conversion (which the numba
 * kernels compiled to) does, instead of C's undefined behaviour. */
static inline i64 to_i64(double x)
{
    if (!(x > -9223372036854775808.0 && x < 9223372036854775808.0))
        return INT64_MIN;
    return (i64)x;
}

/* The pixel index range [lo, hi] covering the span [a, b] on an axis of n pixels,
 * i.e. [max(ceil(a), 0), min(floor(b), n - 1)]. The span is clamped to the image
 * before the conversion, so a far-off vertex (any finite coordinate) just clips
 * the triangle; ceil and floor are done on the truncated integer (exact, and no
 * libm call per triangle: baseline x86-64 has no rounding instruction). */
static inline void pixel_span(double a, double b, i64 n, i64 *lo, i64 *hi)
{
    double top = (double)n;
    a = a > -1.0 ? a : -1.0;
    a = a < top ? a : top;
    b = b < top ? b : top;
    b = b > -1.0 ? b : -1.0;
    i64 l = (i64)a, h = (i64)b;
    l += (double)l < a; /* ceil */
    h -= (double)h > b; /* floor */
    *lo = l > 0 ? l : 0;
    *hi = h < n - 1 ? h : n - 1;
}

/* Z-buffer the triangles F (nf x 3) onto the pixel centres (integer points) of an
 * h x w image. xy (N x 2) are vertex positions in pixels (col, row), depth (N)
 * grows toward the viewer. For each pixel k = row * w + col covered by a nearer
 * face than zbuf[k], writes zbuf[k], the face id fid[k] and the barycentric
 * weights bary[k] (3). Faces are drawn in order, so ties keep the first face. */
MC_EXPORT void raster_triangles(const double *xy, const double *depth, const i64 *F, i64 nf, i64 h, i64 w,
                                double *zbuf, i64 *fid, double *bary)
{
    const double eps = -1e-9; /* a centre exactly on a shared edge is never lost to rounding */
    for (i64 f = 0; f < nf; f++) {
        i64 a = F[3 * f], b = F[3 * f + 1], c = F[3 * f + 2];
        double x0 = xy[2 * a], y0 = xy[2 * a + 1], x1 = xy[2 * b], y1 = xy[2 * b + 1];
        double x2 = xy[2 * c], y2 = xy[2 * c + 1];
        double area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0);
        if (!(fabs(area) > 1e-12)) /* also true for NaN */
            continue;
        i64 cmin, cmax, rmin, rmax;
        pixel_span(fmin2(fmin2(x0, x1), x2), fmax2(fmax2(x0, x1), x2), w, &cmin, &cmax);
        pixel_span(fmin2(fmin2(y0, y1), y2), fmax2(fmax2(y0, y1), y2), h, &rmin, &rmax);
        if (cmin > cmax || rmin > rmax)
            continue; /* most faces of a big mesh cover no pixel centre */
        double inv = 1.0 / area;
        double z0 = depth[a], z1 = depth[b], z2 = depth[c];
        double ex1 = x1 - x0, ey1 = y1 - y0, ex2 = x2 - x0, ey2 = y2 - y0;
        for (i64 r = rmin; r <= rmax; r++) {
            double dy = (double)r - y0;
            double py2 = dy * ex2, py1 = dy * ex1; /* the row's terms of w1 and w2 */
            double *zrow = zbuf + r * w;
            for (i64 col = cmin; col <= cmax; col++) {
                double dx = (double)col - x0;
                double w1 = (dx * ey2 - py2) * inv;
                double w2 = (py1 - dx * ey1) * inv;
                double w0 = 1.0 - w1 - w2;
                if (w0 >= eps && w1 >= eps && w2 >= eps) {
                    double z = w0 * z0 + w1 * z1 + w2 * z2;
                    if (z > zrow[col]) {
                        i64 k = r * w + col;
                        zrow[col] = z;
                        fid[k] = f;
                        bary[3 * k] = w0;
                        bary[3 * k + 1] = w1;
                        bary[3 * k + 2] = w2;
                    }
                }
            }
        }
    }
}

/* x^40 by repeated squaring (the product order numba used for `x ** 40`). */
static inline double pow40(double x)
{
    double x2 = x * x, x4 = x2 * x2, x8 = x4 * x4, x16 = x8 * x8, x32 = x16 * x16;
    return x8 * x32;
}

/* Shade every sub-sample of the (h s) x (w s) buffers fid/bary and average each
 * s x s block into one pixel of out (h x w x 3, RGB) and cov (h x w, covered).
 *
 * Normals are the camera-space vertex normals ncam (N x 3) interpolated with
 * the barycentric weights; lighting is a headlight (`light`, `half` the
 * Blinn half vector), ambient 0.22, specular 60 * (n.half)^40, two-sided (a
 * normal facing away is flipped, so the inside of an open surface is lit like
 * its outside). Background sub-samples count as bg (3). A covered pixel never
 * comes out exactly bg: silhouettes are measured on it. */
MC_EXPORT void raster_shade(const i64 *fid, const double *bary, const i64 *F, const double *ncam,
                            const double *face_rgb, const double *light, const double *half, const i64 *bg,
                            i64 s, i64 h, i64 w, u8 *out, u8 *cov)
{
    i64 ws = w * s;
    for (i64 r = 0; r < h; r++) {
        for (i64 col = 0; col < w; col++) {
            double acc0 = 0.0, acc1 = 0.0, acc2 = 0.0;
            int hit = 0;
            for (i64 sr = 0; sr < s; sr++) {
                for (i64 sc = 0; sc < s; sc++) {
                    i64 k = (r * s + sr) * ws + col * s + sc;
                    i64 f = fid[k];
                    if (f < 0) {
                        acc0 += (double)bg[0];
                        acc1 += (double)bg[1];
                        acc2 += (double)bg[2];
                        continue;
                    }
                    hit = 1;
                    double nx = 0.0, ny = 0.0, nz = 0.0;
                    for (int v = 0; v < 3; v++) {
                        double wv = bary[3 * k + v];
                        const double *n = ncam + 3 * F[3 * f + v];
                        nx += wv * n[0];
                        ny += wv * n[1];
                        nz += wv * n[2];
                    }
                    double norm = sqrt(nx * nx + ny * ny + nz * nz);
                    if (norm < 1e-12) {
                        nx = 0.0;
                        ny = 0.0;
                        nz = 1.0;
                        norm = 1.0;
                    }
                    if (nz < 0)
                        norm = -norm;
                    nx = nx / norm;
                    ny = ny / norm;
                    nz = nz / norm;
                    double diffuse = fmax2(nx * light[0] + ny * light[1] + nz * light[2], 0.0);
                    double spec = pow40(fmax2(nx * half[0] + ny * half[1] + nz * half[2], 0.0));
                    double lit = 0.22 + 0.78 * diffuse;
                    const double *rgb = face_rgb + 3 * f;
                    acc0 += fmin2(rgb[0] * lit + 60.0 * spec, 255.0);
                    acc1 += fmin2(rgb[1] * lit + 60.0 * spec, 255.0);
                    acc2 += fmin2(rgb[2] * lit + 60.0 * spec, 255.0);
                }
            }
            double n = (double)(s * s);
            i64 c0 = to_i64(acc0 / n + 0.5), c1 = to_i64(acc1 / n + 0.5), c2 = to_i64(acc2 / n + 0.5);
            if (hit && c0 == bg[0] && c1 == bg[1] && c2 == bg[2])
                c0 += 1;
            u8 *o = out + 3 * (r * w + col);
            o[0] = (u8)c0;
            o[1] = (u8)c1;
            o[2] = (u8)c2;
            cov[r * w + col] = (u8)hit;
        }
    }
}
