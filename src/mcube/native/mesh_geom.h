/* Small helpers shared by the mesh kernels (bvh.c, selfintersect.c, check.c). */
#ifndef MCUBE_MESH_GEOM_H
#define MCUBE_MESH_GEOM_H

/* Triangles per leaf of the triangle BVH (mcube.mesh.bvh.LEAF). */
#define LEAF 4

/* Python's min(a, b) and max(a, b), which the ported kernels used: the first
 * argument unless the second compares smaller (larger), so a NaN second
 * argument is ignored and a NaN first one kept. */
static inline double pymin(double a, double b) { return b < a ? b : a; }
static inline double pymax(double a, double b) { return b > a ? b : a; }

#endif
