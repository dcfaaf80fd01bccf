/* Multi-label surface nets: every selected label's closed surface from one
 * sweep over a label map, adjacent labels sharing their boundary exactly.
 *
 * Terms (index space: voxel centres at integer coordinates):
 *  - a *cell* is a 2x2x2 block of voxels; cell (j0, j1, j2) has its lowest
 *    voxel at (j0-1, j1-1, j2-1) (cells run over the volume padded by one
 *    voxel of label 0 on every side, so every surface is closed);
 *  - a cell's 8 voxels are its *octants* o = d0 + 2 d1 + 4 d2;
 *  - its 12 *faces* f = 4a + sb + 2sc are the voxel edges inside the block
 *    (axis a, the other two axes b < c at sides sb, sc); a face separating
 *    two labels becomes one quad of the mesh, whose four corners are the
 *    four cells around that voxel edge;
 *  - its 6 *half-axes* h = 2 axis + side are the mesh edges from the cell to
 *    its face neighbours; the four voxels around a half-axis form a
 *    *square*, and the faces between them are the quads meeting there.
 *
 * Topology. Around each half-axis the quads of one label pair up: two faces
 * per label, except on a square whose diagonal holds one label twice and the
 * other diagonal either the same other label (a checkerboard: the higher
 * label id connects) or two different labels (the repeated label connects).
 * Each pairing is a *group* (a vertex of the cell's link graph); a connected
 * set of groups is one vertex *copy*. A cell is manifold for every label when
 * no copy touches two separate pieces of one label (`f1`). Where one does, or
 * where a two-group square would give two sheets the same end vertices on
 * both sides (`two_same`), the cell is made *fat*: its vertex is replaced by
 * one vertex per group (on the way to the neighbour), a small closed
 * polyhedron whose inside belongs to one label Z and whose faces ("caps") are
 * the interfaces of every other piece with Z. That construction is manifold
 * for every label in every configuration where each non-Z piece meets the
 * cell in a disk (always, for cells that need it: checked exhaustively over
 * all 2x2x2 configurations of up to five labels, tests/test_surface_nets.py).
 *
 * Geometry. Vertices start at cell centres (the cuberille: volumes exact),
 * copies nudged toward their own faces, then lambda|mu smoothing constrained
 * per label (a vertex on one interface averages all its neighbours, a
 * junction vertex only its neighbours along the junction curve, a vertex
 * where junction curves meet stays) and to its cell's box. Quads are split
 * along their shorter diagonal; the same triangles serve both labels (one
 * outward-wound, the other reversed).
 *
 * Threads: the passes take ranges (cell layers, vertices, quads) and are run
 * on disjoint ranges by mcube.native.parallel; results do not depend on the
 * split.
 */
#include "mcube_native.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef uint16_t u16;

/* ---- cell-local tables ------------------------------------------------- */
static const u8 FACE_O0[12] = {0, 2, 4, 6, 0, 1, 4, 5, 0, 1, 2, 3};
static const u8 FACE_O1[12] = {1, 3, 5, 7, 2, 3, 6, 7, 4, 5, 6, 7};
static const u8 FACE_HB[12] = {2, 3, 2, 3, 0, 1, 0, 1, 0, 1, 0, 1};
/* (the other half-axis of face f is 2c + sc) */
static const u8 SQ_OCT[6][4] = {{0, 2, 6, 4}, {1, 3, 7, 5}, {0, 1, 5, 4}, {2, 3, 7, 6}, {0, 1, 3, 2}, {4, 5, 7, 6}};
static const u8 SQ_FACE[6][4] = {{4, 10, 6, 8}, {5, 11, 7, 9}, {0, 9, 2, 8}, {1, 11, 3, 10}, {0, 5, 1, 4}, {2, 7, 3, 6}};
/* Corner faces of the quad owned by a cell, per axis, in the stored cyclic
 * order (normal +e_a, outward for the label of the lower voxel). */
static const u8 QUAD_FACE[3][4] = {{0, 1, 3, 2}, {4, 6, 7, 5}, {8, 9, 11, 10}};
/* Corner cell offsets (d0, d1, d2) of those quads, subtracted from the owner. */
static const u8 QUAD_OFF[3][4][3] = {{{0, 0, 0}, {0, 1, 0}, {0, 1, 1}, {0, 0, 1}},
                                     {{0, 0, 0}, {0, 0, 1}, {1, 0, 1}, {1, 0, 0}},
                                     {{0, 0, 0}, {1, 0, 0}, {1, 1, 0}, {0, 1, 0}}};

#define NONE 255

/* Which side of face f (0: its FACE_HB half-axis, 1: FACE_HC) leads to the
 * next corner of its quad in the stored order. */
static inline int next_side(int f)
{
    int a = f >> 2, sb = f & 1, sc = (f >> 1) & 1;
    int nb = (sb == sc) ? 0 : 1;
    return a == 1 ? 1 - nb : nb;
}

/* ---- the configuration of one cell --------------------------------------- */
typedef struct {
    u16 crossed;     /* bit f: face f separates two labels */
    u8 nface, ngroup, ncomp, f1, two_same;
    u8 gof[12][2];   /* group of face f at its FACE_HB / FACE_HC half-axis */
    u8 gh[12];       /* half-axis of each group */
    u8 gsep[12];     /* octant wrapped by a group of a two-group half-axis, else NONE */
    u8 gface[12][4]; /* faces of each group */
    u8 gn[12];
    u8 comp[12];     /* copy of each group, numbered in face order */
    u8 piece[8];     /* piece (root octant) of each octant */
    /* fat cells: the label Z filling a small octahedron about the cell's
     * centre; its vertices (the groups first, then one for each half-axis
     * without group); its faces toward octants not labelled Z, each a
     * cyclic vertex list outward for its octant's label */
    u8 zoct, nextra, nquarter;
    u8 fc[6];
    u8 qlen[8], qoct[8], qv[8][6];
} cfg_t;

static inline int uf_find(u8 *p, int x)
{
    while (p[x] != x) {
        p[x] = p[p[x]];
        x = p[x];
    }
    return x;
}

static inline void uf_unite(u8 *p, int a, int b)
{
    a = uf_find(p, a);
    b = uf_find(p, b);
    if (a != b)
        p[a] = (u8)b;
}

static void add_group(cfg_t *c, int h, int fa, int fb, int sep, int fcount, const u8 *fl)
{
    int g = c->ngroup++;
    c->gh[g] = (u8)h;
    c->gsep[g] = (u8)sep;
    c->gn[g] = (u8)fcount;
    for (int i = 0; i < fcount; i++) {
        int f = fcount == 2 && fl == NULL ? (i == 0 ? fa : fb) : fl[i];
        c->gface[g][i] = (u8)f;
        c->gof[f][FACE_HB[f] == h ? 0 : 1] = (u8)g;
    }
}

/* Groups, copies, pieces and the f1 test of the cell with octant labels L. */
static void cell_config(const u16 *L, cfg_t *c)
{
    u8 po[8], pg[12];
    c->crossed = 0;
    c->nface = 0;
    c->ngroup = 0;
    c->two_same = 0;
    c->f1 = 0;
    c->nquarter = 0;
    memset(c->gof, NONE, sizeof c->gof);
    for (int o = 0; o < 8; o++)
        po[o] = (u8)o;
    for (int f = 0; f < 12; f++) {
        if (L[FACE_O0[f]] != L[FACE_O1[f]]) {
            c->crossed |= (u16)(1u << f);
            c->nface++;
        } else {
            uf_unite(po, FACE_O0[f], FACE_O1[f]);
        }
    }
    u8 hfirst[6];
    for (int h = 0; h < 6; h++) {
        const u8 *q = SQ_OCT[h], *g = SQ_FACE[h];
        u16 l0 = L[q[0]], l1 = L[q[1]], l2 = L[q[2]], l3 = L[q[3]];
        int mode = 0; /* 1: q0q2 connect (groups around q1, q3); 2: q1q3 connect */
        if (l0 == l2 && l1 == l3 && l0 != l1)
            mode = l0 > l1 ? 1 : 2;
        else if (l0 == l2 && l1 != l0 && l3 != l0 && l1 != l3)
            mode = 1;
        else if (l1 == l3 && l0 != l1 && l2 != l1 && l0 != l2)
            mode = 2;
        hfirst[h] = c->ngroup;
        if (mode == 1) {
            add_group(c, h, g[0], g[1], q[1], 2, NULL);
            add_group(c, h, g[2], g[3], q[3], 2, NULL);
            uf_unite(po, q[0], q[2]);
        } else if (mode == 2) {
            add_group(c, h, g[3], g[0], q[0], 2, NULL);
            add_group(c, h, g[1], g[2], q[2], 2, NULL);
            uf_unite(po, q[1], q[3]);
        } else {
            u8 fl[4];
            int n = 0;
            for (int i = 0; i < 4; i++)
                if (L[q[i]] != L[q[(i + 1) & 3]])
                    fl[n++] = g[i];
            if (n)
                add_group(c, h, 0, 0, NONE, n, fl);
        }
    }
    for (int o = 0; o < 8; o++)
        c->piece[o] = (u8)uf_find(po, o);
    for (int g = 0; g < c->ngroup; g++)
        pg[g] = (u8)g;
    for (int f = 0; f < 12; f++)
        if (c->crossed >> f & 1)
            uf_unite(pg, c->gof[f][0], c->gof[f][1]);
    /* number the copies in face order */
    u8 num[12];
    memset(num, NONE, sizeof num);
    c->ncomp = 0;
    for (int f = 0; f < 12; f++) {
        if (!(c->crossed >> f & 1))
            continue;
        int r = uf_find(pg, c->gof[f][0]);
        if (num[r] == NONE)
            num[r] = c->ncomp++;
    }
    for (int g = 0; g < c->ngroup; g++)
        c->comp[g] = num[uf_find(pg, g)];
    for (int h = 0; h < 6; h++) {
        int g0 = hfirst[h];
        if ((h < 5 ? hfirst[h + 1] : c->ngroup) - g0 == 2 && c->comp[g0] == c->comp[g0 + 1])
            c->two_same |= (u8)(1u << h);
    }
    /* f1: a copy touching two pieces of one label */
    u8 lslot[8], rep[12][8];
    for (int o = 0; o < 8; o++) {
        int s = o;
        for (int p = 0; p < o; p++)
            if (L[p] == L[o]) {
                s = p;
                break;
            }
        lslot[o] = (u8)s;
    }
    memset(rep, NONE, sizeof rep);
    for (int f = 0; f < 12 && !c->f1; f++) {
        if (!(c->crossed >> f & 1))
            continue;
        int k = c->comp[c->gof[f][0]];
        int os[2] = {FACE_O0[f], FACE_O1[f]};
        for (int i = 0; i < 2; i++) {
            int s = lslot[os[i]], p = c->piece[os[i]];
            if (rep[k][s] == NONE)
                rep[k][s] = (u8)p;
            else if (rep[k][s] != p)
                c->f1 = 1;
        }
    }
}

/* Offset (in units of the octahedron's radius, index space) of extra vertex x of a fat cell. */
static void extra_offset(const cfg_t *c, int x, double *off)
{
    off[0] = off[1] = off[2] = 0;
    if (x < c->ngroup) {
        int h = c->gh[x], a = h >> 1;
        off[a] = 2 * (h & 1) - 1;
        if (c->gsep[x] != NONE)
            for (int d = 0; d < 3; d++)
                if (d != a)
                    off[d] = 0.3 * (2 * ((c->gsep[x] >> d) & 1) - 1);
    } else {
        for (int h = 0; h < 6; h++)
            if (c->fc[h] == x)
                off[h >> 1] = 2 * (h & 1) - 1;
    }
}

/* The fat construction of a cell: a small octahedron about its centre
 * (vertices on the six half-axes) is given to Z (the label of most of its
 * octants, then the highest id); each other octant's interface with Z is the
 * octahedron face it looks at, and every quad of the cell loses the corner
 * inside the octahedron (cut along the octahedron edge in its plane). This is
 * the surface of a partition (the octants minus the octahedron, plus the
 * octahedron), so every label is manifold there whatever the configuration;
 * a checkerboard square keeps its two groups apart (two vertices on that
 * half-axis, offset toward the octants they wrap, joined by an edge of the
 * connecting octants' faces). */
static void cell_fat(const u16 *L, cfg_t *c)
{
    int zo = 0, zn = 0;
    for (int o = 0; o < 8; o++) {
        int n = 0;
        for (int p = 0; p < 8; p++)
            n += L[p] == L[o];
        if (n > zn || (n == zn && L[o] > L[zo])) {
            zo = o;
            zn = n;
        }
    }
    c->zoct = (u8)zo;
    int k = c->ngroup;
    u8 hv[6];
    for (int h = 0; h < 6; h++) {
        int g1 = NONE;
        for (int g = 0; g < c->ngroup; g++)
            if (c->gh[g] == h && g1 == NONE)
                g1 = g;
        c->fc[h] = g1 == NONE ? (u8)k++ : NONE;
        hv[h] = g1 == NONE ? c->fc[h] : (u8)g1; /* the vertex of an uncrossed face at h */
    }
    c->nextra = (u8)k;
    c->nquarter = 0;
    for (int o = 0; o < 8; o++) {
        if (L[o] == L[zo])
            continue;
        int q = c->nquarter++, n = 0;
        c->qoct[q] = (u8)o;
        for (int a = 0; a < 3; a++) {
            /* the vertices at o's half-axis on axis a: entering from the face
             * shared with the previous axis, leaving by the face shared with the next */
            int h = 2 * a + ((o >> a) & 1);
            int vs[2];
            for (int side = 0; side < 2; side++) {
                int other = (a + (side ? 1 : 2)) % 3; /* previous axis, then next axis */
                int ax = 3 - a - other;               /* the face's own axis: the third one */
                int f = 0;
                for (f = 0; f < 12; f++)
                    if ((f >> 2) == ax && (FACE_O0[f] == (o & ~(1 << ax)) ))
                        break;
                int g = c->gof[f][FACE_HB[f] == h ? 0 : 1];
                vs[side] = g == NONE ? hv[h] : g;
            }
            c->qv[q][n++] = (u8)vs[0];
            if (vs[1] != vs[0])
                c->qv[q][n++] = (u8)vs[1];
        }
        c->qlen[q] = (u8)n;
        /* outward for the octant's label: toward the centre */
        double nrm[3] = {0, 0, 0}, P[6][3], dot = 0;
        for (int j = 0; j < n; j++)
            extra_offset(c, c->qv[q][j], P[j]);
        for (int j = 0; j < n; j++) {
            const double *u = P[j], *w = P[(j + 1) % n];
            nrm[0] += (u[1] - w[1]) * (u[2] + w[2]);
            nrm[1] += (u[2] - w[2]) * (u[0] + w[0]);
            nrm[2] += (u[0] - w[0]) * (u[1] + w[1]);
        }
        for (int d = 0; d < 3; d++)
            dot += nrm[d] * (2 * ((o >> d) & 1) - 1);
        if (dot > 0)
            for (int x = 0, y = n - 1; x < y; x++, y--) {
                u8 t = c->qv[q][x];
                c->qv[q][x] = c->qv[q][y];
                c->qv[q][y] = t;
            }
    }
}

/* ---- volume access ------------------------------------------------------- */
enum { DT_U8 = 0, DT_I8, DT_U16, DT_I16, DT_U32, DT_I32, DT_I64 };

typedef struct {
    const void *data;
    int dtype;
    i64 n0, n1, n2;
    const u16 *lut;
    i64 lut_min, lut_size;
} vol_t;

static inline u16 lut_of(const vol_t *v, i64 x)
{
    i64 k = x - v->lut_min;
    return (k >= 0 && k < v->lut_size) ? v->lut[k] : 0;
}

static u16 fetch_one(const vol_t *v, i64 i0, i64 i1, i64 i2)
{
    if (i0 < 0 || i1 < 0 || i2 < 0 || i0 >= v->n0 || i1 >= v->n1 || i2 >= v->n2)
        return 0;
    i64 off = (i0 * v->n1 + i1) * v->n2 + i2;
    switch (v->dtype) {
    case DT_U8: return lut_of(v, ((const uint8_t *)v->data)[off]);
    case DT_I8: return lut_of(v, ((const int8_t *)v->data)[off]);
    case DT_U16: return lut_of(v, ((const uint16_t *)v->data)[off]);
    case DT_I16: return lut_of(v, ((const int16_t *)v->data)[off]);
    case DT_U32: return lut_of(v, (i64)((const uint32_t *)v->data)[off]);
    case DT_I32: return lut_of(v, ((const int32_t *)v->data)[off]);
    default: return lut_of(v, ((const int64_t *)v->data)[off]);
    }
}

/* Octant labels of cell (j0, j1, j2). */
static void cell_labels(const vol_t *v, i64 j0, i64 j1, i64 j2, u16 *L)
{
    for (int o = 0; o < 8; o++)
        L[o] = fetch_one(v, j0 - 1 + (o & 1), j1 - 1 + ((o >> 1) & 1), j2 - 1 + ((o >> 2) & 1));
}

static inline size_t elem_size(int dt)
{
    return dt <= DT_I8 ? 1 : (dt <= DT_I16 ? 2 : (dt <= DT_I32 ? 4 : 8));
}

/* Voxel row (i0, i1) of the raw map, or the zero row outside the volume. */
static inline const void *raw_row(const vol_t *v, i64 i0, i64 i1, const void *zero)
{
    if (i0 < 0 || i1 < 0 || i0 >= v->n0 || i1 >= v->n1)
        return zero;
    return (const char *)v->data + (size_t)((i0 * v->n1 + i1) * v->n2) * elem_size(v->dtype);
}

static inline i64 raw_at(const void *p, int dt, i64 k)
{
    switch (dt) {
    case DT_U8: return ((const uint8_t *)p)[k];
    case DT_I8: return ((const int8_t *)p)[k];
    case DT_U16: return ((const uint16_t *)p)[k];
    case DT_I16: return ((const int16_t *)p)[k];
    case DT_U32: return (i64)((const uint32_t *)p)[k];
    case DT_I32: return ((const int32_t *)p)[k];
    default: return ((const int64_t *)p)[k];
    }
}

/* Candidate cells of one cell row from its four voxel rows A = (j0-1, j1-1),
 * B = (j0-1, j1), C = (j0, j1-1), D = (j0, j1): cand[j2] (j2 in [0, n]) is
 * zero where the cell's eight raw values are equal (so is its dense label;
 * the cells at both ends, beside the padding, are always candidates).
 * Two vectorisable loops over raw values: most cells of a label map are
 * uniform and never get further. vk: n bytes of scratch. */
#define CAND(T)                                                                                                        \
    static void cand_##T(const T *A, const T *B, const T *C, const T *D, i64 n, u8 *vk, u8 *cand)                     \
    {                                                                                                                  \
        for (i64 k = 0; k < n; k++)                                                                                    \
            vk[k] = (u8)((B[k] != A[k]) | (C[k] != A[k]) | (D[k] != A[k]));                                            \
        for (i64 j = 1; j < n; j++)                                                                                    \
            cand[j] = (u8)(vk[j - 1] | vk[j] | (A[j - 1] != A[j]));                                                    \
        cand[0] = cand[n] = 1;                                                                                         \
    }
CAND(uint8_t)
CAND(int8_t)
CAND(uint16_t)
CAND(int16_t)
CAND(uint32_t)
CAND(int32_t)
CAND(int64_t)
#undef CAND

static void row_candidates(const vol_t *v, const void *const *r, u8 *vk, u8 *cand)
{
    i64 n = v->n2;
    switch (v->dtype) {
    case DT_U8: cand_uint8_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    case DT_I8: cand_int8_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    case DT_U16: cand_uint16_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    case DT_I16: cand_int16_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    case DT_U32: cand_uint32_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    case DT_I32: cand_int32_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    default: cand_int64_t(r[0], r[1], r[2], r[3], n, vk, cand); break;
    }
}

/* The four voxel rows of cell row (j0, j1). */
static inline void cell_rows(const vol_t *v, i64 j0, i64 j1, const void *zero, const void **r)
{
    r[0] = raw_row(v, j0 - 1, j1 - 1, zero);
    r[1] = raw_row(v, j0 - 1, j1, zero);
    r[2] = raw_row(v, j0, j1 - 1, zero);
    r[3] = raw_row(v, j0, j1, zero);
}

/* Dense octant labels of cell j2 of the row with voxel rows r. */
static inline void cell_dense(const vol_t *v, const void *const *r, i64 j2, u16 *L)
{
    static const u8 ROW_OF[4] = {0, 2, 1, 3}; /* octant (d0, d1) -> row A, C, B, D */
    for (int d2 = 0; d2 < 2; d2++) {
        i64 k = j2 - 1 + d2;
        for (int q = 0; q < 4; q++)
            L[q + 4 * d2] = (k < 0 || k >= v->n2) ? 0 : lut_of(v, raw_at(r[ROW_OF[q]], v->dtype, k));
    }
}

/* Next j >= j0 with cand[j] != 0 (j1 if none below j1): eight bytes at a time over zero runs. */
static inline i64 next_nonzero(const u8 *cand, i64 j0, i64 j1)
{
    i64 j = j0;
    while (j + 8 <= j1) {
        uint64_t w;
        memcpy(&w, cand + j, 8);
        if (w)
            break;
        j += 8;
    }
    while (j < j1 && !cand[j])
        j++;
    return j;
}

/* ---- the cell decision (shared by every pass) ---------------------------- */

/* The configurations of cells with at most three labels, indexed by the
 * octants' label ranks (sum of rank(o) 3^o): TAB_ENTRY bytes each, namely
 * crossed (2 bytes), ncomp, two_same, f1, then the copy of each face (12,
 * NONE when uncrossed). Built once
 * (sn_build_table) and passed to the passes. */
#define TAB_SIZE 6561
#define TAB_ENTRY 20

MC_EXPORT void sn_build_table(u8 *tab)
{
    cfg_t c;
    u16 L[8];
    for (int idx = 0; idx < TAB_SIZE; idx++) {
        int x = idx;
        for (int o = 0; o < 8; o++) {
            L[o] = (u16)(x % 3);
            x /= 3;
        }
        cell_config(L, &c);
        u8 *e = tab + TAB_ENTRY * idx;
        e[0] = (u8)(c.crossed & 255);
        e[1] = (u8)(c.crossed >> 8);
        e[2] = c.ncomp;
        e[3] = c.two_same;
        e[4] = c.f1;
        for (int f = 0; f < 12; f++)
            e[5 + f] = (c.crossed >> f & 1) ? c.comp[c.gof[f][0]] : NONE;
    }
}

/* Table entry of a cell's labels, or NULL when it has four or more labels. */
static inline const u8 *tab_entry(const u8 *tab, const u16 *L)
{
    u16 a = L[0], b = L[0], c = L[0];
    int n = 1;
    for (int o = 1; o < 8; o++) {
        u16 l = L[o];
        if (l == a || (n > 1 && l == b) || (n > 2 && l == c))
            continue;
        if (n == 3)
            return NULL;
        if (n == 1)
            b = l;
        else
            c = l;
        n++;
    }
    /* ranks */
    u16 lo = a < b ? a : b, hi = a < b ? b : a, mid = 0;
    if (n == 3) {
        if (c < lo) {
            mid = lo;
            lo = c;
        } else if (c > hi) {
            mid = hi;
            hi = c;
        } else
            mid = c;
    }
    int idx = 0, p = 1;
    for (int o = 0; o < 8; o++, p *= 3)
        idx += p * (L[o] == lo ? 0 : (L[o] == hi ? (n == 3 ? 2 : 1) : 1));
    (void)mid;
    return tab + TAB_ENTRY * idx;
}

/* Would the square between cell u and its +axis neighbour w give two
 * sheets the same end vertices on both sides? (cu: u's configuration.) */
static int f2_square(const vol_t *v, const u8 *tab, i64 u0, i64 u1, i64 u2, int axis, int u_two_same)
{
    if (!(u_two_same >> (2 * axis + 1) & 1))
        return 0;
    u16 L[8];
    cell_labels(v, u0 + (axis == 0), u1 + (axis == 1), u2 + (axis == 2), L);
    const u8 *te = tab_entry(tab, L);
    if (te)
        return !te[4] && (te[3] >> (2 * axis) & 1);
    cfg_t cw;
    cell_config(L, &cw);
    return !cw.f1 && (cw.two_same >> (2 * axis) & 1);
}

/* Is a cell fat: f1, or the lower cell of an f2 square? */
static int cell_is_fat(const vol_t *v, const u8 *tab, i64 j0, i64 j1, i64 j2, int f1, int two_same)
{
    if (f1)
        return 1;
    for (int axis = 0; axis < 3; axis++)
        if (f2_square(v, tab, j0, j1, j2, axis, two_same))
            return 1;
    return 0;
}

static inline int popcount16(unsigned x)
{
    int n = 0;
    while (x) {
        x &= x - 1;
        n++;
    }
    return n;
}

static void vol_init(vol_t *v, const void *data, i64 dtype, i64 n0, i64 n1, i64 n2, const u16 *lut, i64 lut_min,
                     i64 lut_size)
{
    v->data = data;
    v->dtype = (int)dtype;
    v->n0 = n0;
    v->n1 = n1;
    v->n2 = n2;
    v->lut = lut;
    v->lut_min = lut_min;
    v->lut_size = lut_size;
}

/* ---- pass A: classify ------------------------------------------------------ */

/* Per cell of layers [j0a, j0b): the number of smoothing vertices (low 4 bits;
 * bit 4: needs its configuration recomputed, bit 5: fat) into cellbyte (which
 * arrives zeroed: uniform cells are not written); per
 * cell row (j0, j1) the vertices and the quads it owns; per layer j0:
 * stats[5 j0 ..] = fat cells, their extra vertices, their extra triangles,
 * the length of their quarter lists, split (multi-copy) cells. Returns 0, or
 * -1 when out of memory. */
MC_EXPORT i64 sn_classify(const void *data, i64 dtype, i64 n0, i64 n1, i64 n2, const u16 *lut, i64 lut_min,
                          i64 lut_size, const u8 *tab, i64 j0a, i64 j0b, u8 *cellbyte, i64 *row_nv, i64 *row_nq,
                          i64 *stats)
{
    vol_t v;
    vol_init(&v, data, dtype, n0, n1, n2, lut, lut_min, lut_size);
    i64 N1 = n1 + 1, N2 = n2 + 1;
    u8 *scratch = (u8 *)calloc((size_t)(2 * (n2 + 1) + 8 * n2 + 8), 1);
    if (!scratch)
        return -1;
    u8 *vk = scratch, *cand = scratch + (n2 + 1);
    const void *zero = scratch + 2 * (n2 + 1);
    for (i64 j0 = j0a; j0 < j0b; j0++) {
        i64 *st = stats + 5 * j0;
        st[0] = st[1] = st[2] = st[3] = st[4] = 0;
        for (i64 j1 = 0; j1 < N1; j1++) {
            const void *r[4];
            cell_rows(&v, j0, j1, zero, r);
            i64 nv = 0, nq = 0;
            if (r[0] == zero && r[1] == zero && r[2] == zero && r[3] == zero) {
                row_nv[j0 * N1 + j1] = row_nq[j0 * N1 + j1] = 0;
                continue;
            }
            row_candidates(&v, r, vk, cand);
            u8 *cb = cellbyte + (j0 * N1 + j1) * N2;
            for (i64 j2 = next_nonzero(cand, 0, N2); j2 < N2; j2 = next_nonzero(cand, j2 + 1, N2)) {
                u16 L[8];
                cell_dense(&v, r, j2, L);
                u16 l0 = L[0];
                if (L[1] == l0 && L[2] == l0 && L[3] == l0 && L[4] == l0 && L[5] == l0 && L[6] == l0 && L[7] == l0)
                    continue;
                int fat = 0, ncomp;
                u16 crossed;
                cfg_t c;
                const u8 *te = tab_entry(tab, L);
                int f1, two_same, have = 0;
                if (te) {
                    ncomp = te[2];
                    crossed = (u16)(te[0] | (te[1] << 8));
                    two_same = te[3];
                    f1 = te[4];
                } else {
                    cell_config(L, &c);
                    have = 1;
                    ncomp = c.ncomp;
                    crossed = c.crossed;
                    two_same = c.two_same;
                    f1 = c.f1;
                }
                if (f1 || two_same)
                    fat = cell_is_fat(&v, tab, j0, j1, j2, f1, two_same);
                if (fat) {
                    if (!have)
                        cell_config(L, &c);
                    cell_fat(L, &c);
                }
                int nvs = fat ? 1 : ncomp;
                cb[j2] = (u8)(nvs | ((ncomp > 1 || fat) ? 16 : 0) | (fat ? 32 : 0));
                nv += nvs;
                nq += (crossed & 1) + ((crossed >> 4) & 1) + ((crossed >> 8) & 1);
                st[4] += !fat && ncomp > 1;
                if (fat) {
                    int ql = 0, qt = 0;
                    for (int k = 0; k < c.nquarter; k++) {
                        ql += 2 + c.qlen[k];
                        qt += c.qlen[k] - 2;
                    }
                    st[0] += 1;
                    st[1] += c.nextra;
                    st[2] += c.nface + qt;
                    st[3] += 1 + ql;
                }
            }
            row_nv[j0 * N1 + j1] = nv;
            row_nq[j0 * N1 + j1] = nq;
        }
    }
    free(scratch);
    return 0;
}

/* ---- pass B: emit vertices, quads and the fat cells' records ------------- */

/* Vertex id of the first smoothing vertex of cell (j0, j1, j2) (a row scan: fat cells only). */
static i64 cell_vbase(const u8 *cellbyte, const i64 *row_vbase, i64 N1, i64 N2, i64 j0, i64 j1, i64 j2)
{
    const u8 *cb = cellbyte + (j0 * N1 + j1) * N2;
    i64 id = row_vbase[j0 * N1 + j1];
    for (i64 k = 0; k < j2; k++)
        id += cb[k] & 15;
    return id;
}

/* Copies of a split cell start this far (a fraction of the way to the mean
 * crossing point of their faces) from the cell's centre: enough to keep
 * distinct vertices apart (and the sheets from touching), small enough that
 * the unsmoothed surface keeps the voxel volume (0.25 lost up to 6 % on thin,
 * ragged atlas parcels; 0.02 loses under 0.1 %). */
#define NUDGE 0.02

/* Small per-thread cache of recomputed cell configurations. */
#define CACHE 16
typedef struct {
    i64 key[CACHE];
    cfg_t cfg[CACHE];
    int next;
} cache_t;

static const cfg_t *cached_cfg(cache_t *cc, const vol_t *v, const u8 *cellbyte, i64 N1, i64 N2, i64 j0, i64 j1,
                               i64 j2)
{
    i64 key = (j0 * N1 + j1) * N2 + j2;
    for (int i = 0; i < CACHE; i++)
        if (cc->key[i] == key)
            return &cc->cfg[i];
    int i = cc->next;
    cc->next = (cc->next + 1) % CACHE;
    u16 L[8];
    cell_labels(v, j0, j1, j2, L);
    cell_config(L, &cc->cfg[i]);
    if (cellbyte[key] & 32) /* the decision was made by the classify pass */
        cell_fat(L, &cc->cfg[i]);
    cc->key[i] = key;
    return &cc->cfg[i];
}

/* Smoothing vertex of cell (j0, j1, j2) carrying face f, given the cell's first vertex id. */
static i64 face_vertex(cache_t *cc, const vol_t *v, const u8 *tab, const u8 *cellbyte, i64 N1, i64 N2, i64 j0,
                       i64 j1, i64 j2, i64 base, int f)
{
    u8 b = cellbyte[(j0 * N1 + j1) * N2 + j2];
    if (!(b & 16) || (b & 32))
        return base;
    u16 L[8];
    cell_labels(v, j0, j1, j2, L);
    const u8 *te = tab_entry(tab, L);
    if (te)
        return base + te[5 + f];
    const cfg_t *c = cached_cfg(cc, v, cellbyte, N1, N2, j0, j1, j2);
    return base + c->comp[c->gof[f][0]];
}

/* For layers [j0a, j0b): initial vertex positions (index space), their cells,
 * vertex flags (1: a fat cell's centre, 2: one of a split cell's copies), the
 * quads owned by each cell (corner
 * vertex ids, front/back labels, flags: bits 0-3 fat corners, bits 4-5 axis),
 * and per fat cell: its cell index and centre vertex, per face the ids of its
 * extra vertices (group at the FACE_HB side, edge midpoint, group at the
 * other side), its extra vertices' anchor (the centre) and offset (index
 * units of the cube's half-size), its first extra triangle (fat_x) and its
 * quarters ([count, (length, front | back << 16, vertices...)...] at
 * fat_qoff). fat_base[4 j0 ..] = first fat index, first extra vertex, first
 * quarter-list slot, first extra triangle of layer j0. */
MC_EXPORT i64 sn_emit(const void *data, i64 dtype, i64 n0, i64 n1, i64 n2, const u16 *lut, i64 lut_min,
                      i64 lut_size, const u8 *tab, i64 j0a, i64 j0b, const u8 *cellbyte, const i64 *row_vbase, const i64 *row_qbase,
                      const i64 *fat_base, i64 nv_smooth, float *pos, int32_t *vcell, u8 *vflag, int32_t *quad,
                      u16 *qlab, u8 *qflag, i64 *fat_cell, i64 *fat_v, int32_t *fat_gof, int32_t *tv_anchor,
                      int32_t *tv_toward, double *tv_off, i64 *fat_qoff, int32_t *fat_q, i64 *fat_x)
{
    vol_t v;
    vol_init(&v, data, dtype, n0, n1, n2, lut, lut_min, lut_size);
    i64 N1 = n1 + 1, N2 = n2 + 1;
    cache_t *cc = (cache_t *)malloc(sizeof(cache_t));
    u8 *zero = (u8 *)calloc((size_t)(8 * n2 + 8), 1);
    if (!cc || !zero) {
        free(cc);
        free(zero);
        return -1;
    }
    for (int i = 0; i < CACHE; i++)
        cc->key[i] = -1;
    cc->next = 0;
    for (i64 j0 = j0a; j0 < j0b; j0++) {
        i64 kfat = fat_base[4 * j0], kt = fat_base[4 * j0 + 1], kcap = fat_base[4 * j0 + 2], kx = fat_base[4 * j0 + 3];
        for (i64 j1 = 0; j1 < N1; j1++) {
            i64 vid = row_vbase[j0 * N1 + j1], qid = row_qbase[j0 * N1 + j1];
            if (row_vbase[j0 * N1 + j1 + 1] == vid)
                continue; /* no surface in this cell row */
            const void *r[4];
            cell_rows(&v, j0, j1, zero, r);
            /* running vertex ids of cell rows (j0, j1), (j0, j1-1), (j0-1, j1), (j0-1, j1-1) */
            i64 rows[4][2] = {{j0, j1}, {j0, j1 - 1}, {j0 - 1, j1}, {j0 - 1, j1 - 1}};
            i64 acc[4], cur[4], prev[4], at = 0;
            const u8 *rb[4];
            for (int k = 0; k < 4; k++) {
                int ok = rows[k][0] >= 0 && rows[k][1] >= 0;
                rb[k] = ok ? cellbyte + (rows[k][0] * N1 + rows[k][1]) * N2 : NULL;
                acc[k] = ok ? row_vbase[rows[k][0] * N1 + rows[k][1]] : 0;
                cur[k] = prev[k] = -1;
            }
            const u8 *cb = cellbyte + (j0 * N1 + j1) * N2;
            for (i64 j2 = next_nonzero(cb, 0, N2); j2 < N2; j2 = next_nonzero(cb, j2 + 1, N2)) {
                /* advance the four rows' vertex counts to j2 */
                for (int k = 0; k < 4; k++) {
                    if (!rb[k])
                        continue;
                    i64 s_ = 0;
                    for (i64 x = at; x < j2 - 1; x++)
                        s_ += rb[k][x] & 15;
                    if (j2 - 1 >= at) {
                        acc[k] += s_;
                        prev[k] = acc[k];
                        acc[k] += rb[k][j2 - 1] & 15;
                    } else {
                        prev[k] = cur[k];
                    }
                    cur[k] = acc[k];
                    acc[k] += rb[k][j2] & 15;
                }
                at = j2 + 1;
                u8 b = cb[j2];
                u16 L[8];
                cell_dense(&v, r, j2, L);
                double cx = (double)j0 - 0.5, cy = (double)j1 - 0.5, cz = (double)j2 - 0.5;
                int nvs = b & 15;
                const cfg_t *c = NULL;
                u8 fcomp[12];
                if (b & 32)
                    c = cached_cfg(cc, &v, cellbyte, N1, N2, j0, j1, j2);
                if (!(b & 32) && (b & 16)) {
                    const u8 *te = tab_entry(tab, L);
                    if (te)
                        memcpy(fcomp, te + 5, 12);
                    else {
                        const cfg_t *cg = cached_cfg(cc, &v, cellbyte, N1, N2, j0, j1, j2);
                        for (int f = 0; f < 12; f++)
                            fcomp[f] = (cg->crossed >> f & 1) ? cg->comp[cg->gof[f][0]] : NONE;
                    }
                }
                for (int k = 0; k < nvs; k++) {
                    double px = cx, py = cy, pz = cz;
                    if ((b & 16) && !(b & 32)) {
                        /* a copy: nudged toward the crossing points of its own faces */
                        double sx = 0, sy = 0, sz = 0;
                        int n = 0;
                        for (int f = 0; f < 12; f++) {
                            if (fcomp[f] != k)
                                continue;
                            int o0 = FACE_O0[f], o1 = FACE_O1[f];
                            sx += 0.5 * ((o0 & 1) + (o1 & 1)) - 0.5;
                            sy += 0.5 * (((o0 >> 1) & 1) + ((o1 >> 1) & 1)) - 0.5;
                            sz += 0.5 * (((o0 >> 2) & 1) + ((o1 >> 2) & 1)) - 0.5;
                            n++;
                        }
                        px += NUDGE * sx / n;
                        py += NUDGE * sy / n;
                        pz += NUDGE * sz / n;
                    }
                    pos[3 * (vid + k)] = (float)px;
                    pos[3 * (vid + k) + 1] = (float)py;
                    pos[3 * (vid + k) + 2] = (float)pz;
                    vcell[3 * (vid + k)] = (int32_t)(j0 - 1);
                    vcell[3 * (vid + k) + 1] = (int32_t)(j1 - 1);
                    vcell[3 * (vid + k) + 2] = (int32_t)(j2 - 1);
                    vflag[vid + k] = (b & 32) ? 1 : (nvs > 1 ? 2 : 0);
                }
                if (b & 32) {
                    /* a fat cell: its cube's vertices and quarters */
                    fat_cell[kfat] = (j0 * N1 + j1) * N2 + j2;
                    fat_v[kfat] = vid;
                    int32_t *gm = fat_gof + 24 * kfat;
                    for (int f = 0; f < 12; f++) {
                        int cr = c->crossed >> f & 1;
                        gm[2 * f] = cr ? (int32_t)(nv_smooth + kt + c->gof[f][0]) : -1;
                        gm[2 * f + 1] = cr ? (int32_t)(nv_smooth + kt + c->gof[f][1]) : -1;
                    }
                    for (int x = 0; x < c->nextra; x++) {
                        tv_anchor[kt + x] = (int32_t)vid;
                        tv_toward[kt + x] = -1;
                        extra_offset(c, x, tv_off + 3 * (kt + x));
                        if (x >= c->ngroup)
                            continue;
                        /* a group's vertex goes on the mesh edge to the neighbour across its half-axis */
                        int h = c->gh[x], ax = h >> 1, side = h & 1;
                        i64 w0 = j0 + (ax == 0 ? (side ? 1 : -1) : 0);
                        i64 w1 = j1 + (ax == 1 ? (side ? 1 : -1) : 0);
                        i64 w2 = j2 + (ax == 2 ? (side ? 1 : -1) : 0);
                        int f = c->gface[x][0];
                        int f2 = (FACE_HB[f] >> 1) == ax ? (f ^ 1) : (f ^ 2);
                        i64 wb = cell_vbase(cellbyte, row_vbase, N1, N2, w0, w1, w2);
                        tv_toward[kt + x] = (int32_t)face_vertex(cc, &v, tab, cellbyte, N1, N2, w0, w1, w2, wb, f2);
                        double *o = tv_off + 3 * (kt + x);
                        o[ax] = 0; /* keep only the sideways offset of a split half-axis */
                    }
                    fat_qoff[kfat] = kcap;
                    fat_x[kfat] = kx;
                    kx += c->nface;
                    fat_q[kcap++] = c->nquarter;
                    u16 zl = L[c->zoct];
                    for (int q = 0; q < c->nquarter; q++) {
                        fat_q[kcap++] = c->qlen[q];
                        fat_q[kcap++] = (int32_t)L[c->qoct[q]] | ((int32_t)zl << 16);
                        for (int i = 0; i < c->qlen[q]; i++)
                            fat_q[kcap++] = (int32_t)(nv_smooth + kt + c->qv[q][i]);
                        kx += c->qlen[q] - 2;
                    }
                    kt += c->nextra;
                    kfat++;
                }
                /* the quads this cell owns: its faces 0, 4, 8 */
                for (int a = 0; a < 3; a++) {
                    int o1 = a == 0 ? 1 : (a == 1 ? 2 : 4);
                    if (L[0] == L[o1])
                        continue;
                    u8 fl = (u8)(a << 4);
                    for (int i = 0; i < 4; i++) {
                        const u8 *off = QUAD_OFF[a][i];
                        i64 k0 = j0 - off[0], k1 = j1 - off[1], k2 = j2 - off[2];
                        int r = (off[0] ? 2 : 0) + (off[1] ? 1 : 0);
                        i64 base = off[2] ? prev[r] : cur[r];
                        u8 bb = rb[r][k2];
                        if (bb & 32)
                            fl |= (u8)(1u << i);
                        quad[4 * qid + i] = (int32_t)face_vertex(cc, &v, tab, cellbyte, N1, N2, k0, k1, k2, base,
                                                                 QUAD_FACE[a][i]);
                    }
                    qlab[2 * qid] = L[0];
                    qlab[2 * qid + 1] = L[o1];
                    qflag[qid] = fl;
                    qid++;
                }
                vid += nvs;
            }
        }
    }
    free(cc);
    free(zero);
    return 0;
}

/* ---- pass C: incidence and smoothing stencils ---------------------------- */

/* Vertex -> quad-corner incidence (CSR; entries 4 * quad + corner, in quad order). */
MC_EXPORT void sn_incidence(const int32_t *quad, i64 nq, i64 nv, i64 *start, int32_t *inc)
{
    memset(start, 0, (size_t)(nv + 1) * sizeof(i64));
    for (i64 i = 0; i < 4 * nq; i++)
        start[quad[i] + 1]++;
    for (i64 v = 0; v < nv; v++)
        start[v + 1] += start[v];
    i64 *fill = (i64 *)malloc((size_t)nv * sizeof(i64));
    if (!fill)
        return;
    memcpy(fill, start, (size_t)nv * sizeof(i64));
    for (i64 i = 0; i < 4 * nq; i++)
        inc[fill[quad[i]]++] = (int32_t)i;
    free(fill);
}

static inline uint32_t pair_key(u16 a, u16 b) { return a < b ? ((uint32_t)a << 16) | b : ((uint32_t)b << 16) | a; }

/* Stencil slots per vertex in the smoothing passes: pack[SW v + j] is the
 * j-th neighbour of v for j < count[v], else v itself (so the sum over all
 * SW slots less SW x_v is the sum of (x_j - x_v) over the stencil, without a
 * branch on its size); a vertex with more neighbours has them in nb only. */
#define SW 6

/* Smoothing stencil of vertices [v0, v1): a vertex on one interface averages
 * all its neighbours; a junction vertex (quads of several label pairs) only
 * the neighbours along junction edges (edges whose quads have several label
 * pairs), when it has exactly two; otherwise it stays. The neighbours go to
 * pack (up to SW of them) or nb[start[v] ..] (more: room for one per
 * incident quad, exactly what a manifold fan has; a fat cell's centre, whose
 * quads do not form one fan, keeps the first ones), their number to
 * count[v]; junction vertices get bit 4 in vflag. general: no shortcut for
 * vertices on one interface (the same neighbours, in another order; tests). */
MC_EXPORT void sn_stencil(const int32_t *quad, const u16 *qlab, const i64 *start, const int32_t *inc, i64 v0, i64 v1,
                          i64 general, u8 *count, int32_t *pack, int32_t *nb, u8 *vflag)
{
    for (i64 v = v0; v < v1; v++) {
        const i64 e0 = start[v], e1 = start[v + 1];
        if (!general && e1 > e0 && e1 - e0 <= SW && (vflag[v] & 3) != 1) {
            /* A vertex on one interface (all its quads between the same two
             * labels) lies on one fan of each of its two labels' closed,
             * vertex-manifold meshes: going round the fan, each neighbour is
             * the corner after v in exactly one quad (orientation taken for
             * the pair's first label). Checked here (distinct, and the
             * corners before v the same vertices); else the general search
             * below. */
            u16 a0 = qlab[2 * (inc[e0] >> 2)], b0 = qlab[2 * (inc[e0] >> 2) + 1];
            int32_t *o = pack + SW * v;
            int k = 0, one = 1;
            i64 sum_next = 0, sum_prev = 0, xor_next = 0, xor_prev = 0;
            for (i64 e = e0; e < e1 && one; e++) {
                i64 q = inc[e] >> 2;
                int i = inc[e] & 3;
                u16 fr = qlab[2 * q], bk = qlab[2 * q + 1];
                one = (fr == a0 && bk == b0) || (fr == b0 && bk == a0);
                int ahead = fr == a0 ? 1 : 3;
                int32_t nx = quad[4 * q + ((i + ahead) & 3)], pv = quad[4 * q + ((i + 4 - ahead) & 3)];
                o[k++] = nx;
                sum_next += nx;
                sum_prev += pv;
                xor_next ^= nx;
                xor_prev ^= pv;
            }
            int dup = 0; /* (a degenerate quad can make one vertex the next corner twice) */
            for (int x = 1; x < k; x++)
                for (int y = 0; y < x; y++)
                    dup |= o[x] == o[y];
            if (one && !dup && sum_next == sum_prev && xor_next == xor_prev) {
                for (; k < SW; k++)
                    o[k] = (int32_t)v;
                count[v] = (u8)(e1 - e0);
                continue;
            }
        }
        int32_t un[64];
        uint32_t uk[64];
        u8 ujunc[64];
        int nu = 0, junction = 0;
        uint32_t key0 = 0;
        for (i64 e = start[v]; e < start[v + 1]; e++) {
            i64 q = inc[e] >> 2;
            int i = inc[e] & 3;
            uint32_t key = pair_key(qlab[2 * q], qlab[2 * q + 1]);
            if (e == start[v])
                key0 = key;
            else if (key != key0)
                junction = 1;
            int32_t ends[2] = {quad[4 * q + ((i + 1) & 3)], quad[4 * q + ((i + 3) & 3)]};
            for (int s = 0; s < 2; s++) {
                int j;
                for (j = 0; j < nu; j++)
                    if (un[j] == ends[s])
                        break;
                if (j == nu) {
                    if (nu == 64)
                        continue;
                    un[nu] = ends[s];
                    uk[nu] = key;
                    ujunc[nu] = 0;
                    nu++;
                } else if (uk[j] != key) {
                    ujunc[j] = 1;
                }
            }
        }
        int32_t o[64];
        int n = 0, cap = (int)(start[v + 1] - start[v]);
        if (!junction) {
            for (int j = 0; j < nu && n < cap; j++)
                o[n++] = un[j];
        } else {
            for (int j = 0; j < nu; j++)
                if (ujunc[j] && n < 2)
                    o[n++] = un[j];
            int nj = 0;
            for (int j = 0; j < nu; j++)
                nj += ujunc[j];
            if (nj != 2)
                n = 0;
            vflag[v] |= 4;
        }
        count[v] = (u8)n;
        if (n <= SW) {
            for (int j = 0; j < SW; j++)
                pack[SW * v + j] = j < n ? o[j] : (int32_t)v;
        } else {
            memcpy(nb + start[v], o, (size_t)n * sizeof(int32_t));
        }
    }
}

/* ---- pass D: one smoothing pass ---------------------------------------- */

/* A fat cell's centre stays this close to the cell's centre (index units),
 * so its cube (half-size tau) stays clear of the neighbouring vertices. */
#define FAT_BOX 0.15
/* Junction vertices and copies: a tighter box (folds start there). */
#define JBOX 0.25

/* xout[v] = xin[v] + w (mean of its stencil - xin[v]), kept inside the box
 * [cell, cell + 1] of its cell (index space; a fat centre: FAT_BOX about the
 * cell's centre), for v in [v0, v1). Positions are 4 floats per vertex (the
 * 4th unused): with GCC/Clang vector types one load per
 * neighbour and the four lanes at once (the same IEEE single-precision
 * operations as the scalar form below, lane by lane). */
#if defined(__GNUC__) && !defined(MCUBE_SCALAR_SMOOTH) /* (the test suite builds the other form too) */
#define MCUBE_VECTOR_SMOOTH 1
typedef float v4f __attribute__((vector_size(16)));
typedef int32_t v4i __attribute__((vector_size(16)));
/* (loads and stores of any alignment: numpy promises less than 16 bytes) */
typedef float v4f_any __attribute__((vector_size(16), aligned(4)));
#define V4_LOAD(p) ((v4f)(*(const v4f_any *)(p)))
/* lane-wise a ? b : c for a lane mask a (C has no vector ?:) */
#define V4_SELECT(a, b, c) ((v4f)(((v4i)(b) & (a)) | ((v4i)(c) & ~(a))))
#else
#define MCUBE_VECTOR_SMOOTH 0
#endif

MC_EXPORT void sn_smooth_pass(const float *restrict xin, float *restrict xout, const int32_t *restrict pack,
                              const i64 *restrict start, const u8 *restrict count, const int32_t *restrict nb,
                              const int32_t *restrict vcell, const u8 *restrict vflag, double w, double box, i64 v0,
                              i64 v1)
{
    const float wf = (float)w;
    /* box half-width by flag: plain, fat centre, copy, fat+junction, junction, ... */
    float halfw[8], rcp[SW + 1];
    for (int f = 0; f < 8; f++)
        halfw[f] = (float)((f & 3) == 1 ? FAT_BOX : ((f & 6) ? JBOX : box));
    rcp[0] = 0;
    for (int k = 1; k <= SW; k++)
        rcp[k] = wf / (float)k;
    for (i64 v = v0; v < v1; v++) {
        const int n = count[v];
        const float half = halfw[vflag[v] & 7];
        const int32_t *c = vcell + 3 * v;
        float t;
#if MCUBE_VECTOR_SMOOTH
        const v4f x = V4_LOAD(xin + 4 * v);
        v4f m;
        if (n <= SW) {
            const int32_t *k = pack + SW * v;
            m = ((V4_LOAD(xin + 4 * (i64)k[0]) + V4_LOAD(xin + 4 * (i64)k[1])) +
                 (V4_LOAD(xin + 4 * (i64)k[2]) + V4_LOAD(xin + 4 * (i64)k[3]))) +
                ((V4_LOAD(xin + 4 * (i64)k[4]) + V4_LOAD(xin + 4 * (i64)k[5])) - 6.0f * x);
            t = rcp[n];
        } else { /* rare: a wider stencil */
            const int32_t *k = nb + start[v];
            m = x - x;
            for (int j = 0; j < n; j++)
                m += V4_LOAD(xin + 4 * (i64)k[j]) - x;
            t = wf / (float)n;
        }
        const v4f cc = {(float)c[0] + 0.5f, (float)c[1] + 0.5f, (float)c[2] + 0.5f, 0.0f};
        const v4f lo = cc - half, hi = cc + half;
        v4f q = x + t * m;
        q = V4_SELECT(q < lo, lo, q);
        q = V4_SELECT(q > hi, hi, q);
        *(v4f_any *)(xout + 4 * v) = q;
#else
        const float *x = xin + 4 * v;
        float m[4];
        if (n <= SW) {
            const int32_t *k = pack + SW * v;
            const float *a = xin + 4 * (i64)k[0], *b = xin + 4 * (i64)k[1], *c2 = xin + 4 * (i64)k[2],
                        *d = xin + 4 * (i64)k[3], *e = xin + 4 * (i64)k[4], *f = xin + 4 * (i64)k[5];
            for (int l = 0; l < 4; l++)
                m[l] = ((a[l] + b[l]) + (c2[l] + d[l])) + ((e[l] + f[l]) - 6.0f * x[l]);
            t = rcp[n];
        } else {
            const int32_t *k = nb + start[v];
            for (int l = 0; l < 4; l++)
                m[l] = 0;
            for (int j = 0; j < n; j++)
                for (int l = 0; l < 4; l++)
                    m[l] += xin[4 * (i64)k[j] + l] - x[l];
            t = wf / (float)n;
        }
        const float cc[4] = {(float)c[0] + 0.5f, (float)c[1] + 0.5f, (float)c[2] + 0.5f, 0.0f};
        for (int l = 0; l < 4; l++) {
            float q = x[l] + t * m[l], lo = cc[l] - half, hi = cc[l] + half;
            q = q < lo ? lo : q;
            xout[4 * v + l] = q > hi ? hi : q;
        }
#endif
    }
}


/* ---- world transform, extra vertices ----------------------------------- */

static inline double dist2(const double *V, i64 a, i64 b)
{
    double dx = V[3 * a] - V[3 * b], dy = V[3 * a + 1] - V[3 * b + 1], dz = V[3 * a + 2] - V[3 * b + 2];
    return dx * dx + dy * dy + dz * dz;
}


/* X[v] = M x[v] + t for v in [v0, v1) (index space to world; x: stride
 * floats per vertex). */
MC_EXPORT void sn_transform(const float *x, i64 stride, double *X, const double *M, const double *t, i64 v0, i64 v1)
{
    for (i64 v = v0; v < v1; v++) {
        const float *p = x + stride * v;
        double *o = X + 3 * v;
        for (int d = 0; d < 3; d++)
            o[d] = M[3 * d] * p[0] + M[3 * d + 1] * p[1] + M[3 * d + 2] * p[2] + t[d];
    }
}

/* Extra vertices [t0, t1) of the fat cells (world space): a group's vertex
 * a fraction tau of the way along the mesh edge from the cell's centre to the
 * neighbour across its half-axis (plus, on a split half-axis, a sideways
 * offset of tau times its offset, index units mapped by M); a vertex on a
 * half-axis without mesh edge tau voxels along that axis. V holds all
 * vertices; the extra ones start at nv_smooth. */
MC_EXPORT void sn_place(double *V, i64 nv_smooth, const int32_t *anchor, const int32_t *toward, const double *off,
                        const double *M, double tau, i64 t0, i64 t1)
{
    for (i64 t = t0; t < t1; t++) {
        double *o = V + 3 * (nv_smooth + t);
        const double *a = V + 3 * (i64)anchor[t], *s = off + 3 * t;
        const double *b = toward[t] >= 0 ? V + 3 * (i64)toward[t] : NULL;
        for (int d = 0; d < 3; d++)
            o[d] = a[d] + (b ? tau * (b[d] - a[d]) : 0.0) +
                   tau * (M[3 * d] * s[0] + M[3 * d + 1] * s[1] + M[3 * d + 2] * s[2]);
    }
}

/* ---- pass F: triangles ----------------------------------------------- */

static i64 find_fat(const i64 *fat_v, i64 nfat, i64 v)
{
    i64 lo = 0, hi = nfat - 1;
    while (lo <= hi) {
        i64 mid = (lo + hi) >> 1;
        if (fat_v[mid] == v)
            return mid;
        if (fat_v[mid] < v)
            lo = mid + 1;
        else
            hi = mid - 1;
    }
    return -1;
}


/* Triangles of quads [q0, q1): two per quad at 2q, 2q+1, split along the
 * shorter diagonal; a quad with fat corners is a polygon (each fat corner
 * cut by its cell's two extra vertices), fanned from a plain corner, its
 * further triangles in the fat cells' extra slots (nq2 + fat_x[k] + rank of
 * the face among the cell's crossed faces). tlab: front, back label. */
MC_EXPORT void sn_triangulate(const double *V, const int32_t *quad, const u16 *qlab, const u8 *qflag, i64 nq,
                              const i64 *fat_v, i64 nfat, const int32_t *fat_gof, const i64 *fat_x, i64 q0, i64 q1,
                              int32_t *tri, u16 *tlab)
{
    for (i64 q = q0; q < q1; q++) {
        const int32_t *c = quad + 4 * q;
        u8 fl = qflag[q];
        u16 fr = qlab[2 * q], bk = qlab[2 * q + 1];
        if (!(fl & 15)) {
            int d02 = dist2(V, c[0], c[2]) <= dist2(V, c[1], c[3]);
            int32_t *t = tri + 6 * q;
            if (d02) {
                t[0] = c[0], t[1] = c[1], t[2] = c[2], t[3] = c[0], t[4] = c[2], t[5] = c[3];
            } else {
                t[0] = c[1], t[1] = c[2], t[2] = c[3], t[3] = c[1], t[4] = c[3], t[5] = c[0];
            }
            tlab[4 * q] = tlab[4 * q + 2] = fr;
            tlab[4 * q + 1] = tlab[4 * q + 3] = bk;
            continue;
        }
        /* A quad with cut corners: each fat corner is replaced by the edge
         * (t_in, t_out) where the octahedron meets the quad's plane, which
         * leaves a convex polygon (unsmoothed), fanned from one vertex. Every
         * diagonal joins vertices of two different cells of this quad, which
         * no other face joins. */
        int a = (fl >> 4) & 3;
        int32_t P[8];
        i64 slot[6];
        int np = 0, ns = 0;
        slot[ns++] = 2 * q;
        slot[ns++] = 2 * q + 1;
        for (int i = 0; i < 4; i++) {
            if (fl >> i & 1) {
                i64 k = find_fat(fat_v, nfat, c[i]);
                int f = QUAD_FACE[a][i], nx = next_side(f);
                const int32_t *gm = fat_gof + 24 * k;
                P[np++] = gm[2 * f + 1 - nx];
                P[np++] = gm[2 * f + nx];
                int rank = 0;
                for (int f2 = 0; f2 < f; f2++)
                    rank += gm[2 * f2] >= 0;
                slot[ns++] = 2 * nq + fat_x[k] + rank;
            } else {
                P[np++] = c[i];
            }
        }
        /* fan from the vertex whose triangles all face the polygon's way
         * and have the best worst shape (unsmoothed, every fan would do) */
        double nrm[3] = {0, 0, 0};
        for (int i = 0; i < np; i++) {
            const double *u = V + 3 * (i64)P[i], *w = V + 3 * (i64)P[(i + 1) % np];
            nrm[0] += (u[1] - w[1]) * (u[2] + w[2]);
            nrm[1] += (u[2] - w[2]) * (u[0] + w[0]);
            nrm[2] += (u[0] - w[0]) * (u[1] + w[1]);
        }
        int best = 0;
        double bq = -1e300;
        for (int ap = 0; ap < np; ap++) {
            double worst = 1e300;
            const double *a = V + 3 * (i64)P[ap];
            for (int j = 1; j < np - 1; j++) {
                const double *b = V + 3 * (i64)P[(ap + j) % np], *c2 = V + 3 * (i64)P[(ap + j + 1) % np];
                double ux = b[0] - a[0], uy = b[1] - a[1], uz = b[2] - a[2];
                double wx = c2[0] - a[0], wy = c2[1] - a[1], wz = c2[2] - a[2];
                double cx = uy * wz - uz * wy, cy = uz * wx - ux * wz, cz = ux * wy - uy * wx;
                double along = cx * nrm[0] + cy * nrm[1] + cz * nrm[2];
                double l = ux * ux + uy * uy + uz * uz, l2 = wx * wx + wy * wy + wz * wz;
                double ex = c2[0] - b[0], ey = c2[1] - b[1], ez = c2[2] - b[2], l3 = ex * ex + ey * ey + ez * ez;
                double lm = l > l2 ? (l > l3 ? l : l3) : (l2 > l3 ? l2 : l3);
                double q = along / (lm > 0 ? lm : 1);
                if (q < worst)
                    worst = q;
            }
            if (worst > bq) {
                bq = worst;
                best = ap;
            }
        }
        for (int k = 0, j = 1; j < np - 1; j++, k++) {
            int32_t *t = tri + 3 * slot[k];
            t[0] = P[best];
            t[1] = P[(best + j) % np];
            t[2] = P[(best + j + 1) % np];
            tlab[2 * slot[k]] = fr;
            tlab[2 * slot[k] + 1] = bk;
        }
    }
}

/* Octahedron face triangles of fat cells [k0, k1) (each a fan of its convex
 * polygon), after the cell's corner slots (nq2 + fat_x[k] + crossed faces). */
MC_EXPORT void sn_quarters(const int32_t *fat_gof, const i64 *fat_x, const i64 *fat_qoff, const int32_t *fat_q,
                           i64 nq, i64 k0, i64 k1, int32_t *tri, u16 *tlab)
{
    for (i64 k = k0; k < k1; k++) {
        const int32_t *gm = fat_gof + 24 * k;
        i64 s = 2 * nq + fat_x[k];
        for (int f = 0; f < 12; f++)
            s += gm[2 * f] >= 0;
        const int32_t *cp = fat_q + fat_qoff[k];
        int nqr = cp[0];
        cp++;
        for (int r = 0; r < nqr; r++) {
            int len = cp[0];
            u16 fr = (u16)(cp[1] & 0xffff), bk = (u16)((cp[1] >> 16) & 0xffff);
            const int32_t *pv = cp + 2;
            for (int j = 1; j < len - 1; j++) {
                int32_t *t = tri + 3 * s;
                t[0] = pv[0];
                t[1] = pv[j];
                t[2] = pv[j + 1];
                tlab[2 * s] = fr;
                tlab[2 * s + 1] = bk;
                s++;
            }
            cp += 2 + len;
        }
    }
}

/* ---- volume correction ------------------------------------------------ */

/* Per label: six times the signed volume of its triangles [t0, t1) (the
 * front label counts a triangle as is, the back label reversed),
 * coordinates taken relative to o. out: nlab + 1 entries, added to. */
MC_EXPORT void sn_label_volumes(const double *V, const int32_t *tri, const u16 *tlab, const double *o, i64 t0, i64 t1,
                                double *out)
{
    for (i64 t = t0; t < t1; t++) {
        const double *a = V + 3 * (i64)tri[3 * t], *b = V + 3 * (i64)tri[3 * t + 1], *c = V + 3 * (i64)tri[3 * t + 2];
        double ax = a[0] - o[0], ay = a[1] - o[1], az = a[2] - o[2];
        double bx = b[0] - o[0], by = b[1] - o[1], bz = b[2] - o[2];
        double cx = c[0] - o[0], cy = c[1] - o[1], cz = c[2] - o[2];
        double v6 = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx);
        out[tlab[2 * t]] += v6;
        out[tlab[2 * t + 1]] -= v6;
    }
}

/* N[q] = the vector area of quads [q0, q1) (half the cross product of
 * their diagonals), pointing from front to back. */
MC_EXPORT void sn_quad_areas(const double *X, const int32_t *quad, i64 q0, i64 q1, double *N)
{
    for (i64 q = q0; q < q1; q++) {
        const int32_t *c = quad + 4 * q;
        const double *p0 = X + 3 * (i64)c[0], *p1 = X + 3 * (i64)c[1], *p2 = X + 3 * (i64)c[2],
                     *p3 = X + 3 * (i64)c[3];
        double ux = p2[0] - p0[0], uy = p2[1] - p0[1], uz = p2[2] - p0[2];
        double wx = p3[0] - p1[0], wy = p3[1] - p1[1], wz = p3[2] - p1[2];
        N[3 * q] = 0.5 * (uy * wz - uz * wy);
        N[3 * q + 1] = 0.5 * (uz * wx - ux * wz);
        N[3 * q + 2] = 0.5 * (ux * wy - uy * wx);
    }
}

/* The offset of vertex v: the sum over its quads of (d[front] - d[back]) N_q
 * / sum |N_q| (N_q: the quad's vector area, pointing from front to back), a
 * label-pair offset along the surface normal that keeps every shared vertex
 * shared (it depends on N, not on the positions, so it is applied in
 * place). Vertices of split and fat cells stay (vflag). */
static inline void offset_of(const double *N, const u16 *qlab, const i64 *start, const int32_t *inc,
                             const u8 *vflag, const double *dl, i64 v, double *s)
{
    double wsum = 0;
    s[0] = s[1] = s[2] = 0;
    if (vflag[v] & 3) /* split and fat cells keep their sheets apart: not moved */
        return;
    for (i64 e = start[v]; e < start[v + 1]; e++) {
        i64 q = inc[e] >> 2;
        const double *n = N + 3 * q;
        double a = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
        double d = dl[qlab[2 * q]] - dl[qlab[2 * q + 1]];
        s[0] += d * n[0];
        s[1] += d * n[1];
        s[2] += d * n[2];
        wsum += a;
    }
    for (int k = 0; k < 3; k++)
        s[k] = wsum > 0 ? s[k] / wsum : 0.0;
}

/* X[v] += its offset, v in [v0, v1). */
MC_EXPORT void sn_offset(double *X, const double *N, const u16 *qlab, const i64 *start, const int32_t *inc,
                         const u8 *vflag, const double *dl, i64 v0, i64 v1)
{
    for (i64 v = v0; v < v1; v++) {
        double s[3];
        offset_of(N, qlab, start, inc, vflag, dl, v, s);
        for (int k = 0; k < 3; k++)
            X[3 * v + k] += s[k];
    }
}

/* The same offset, in place, for the vertices list[0..n) only (a later
 * Newton step that moves a few labels: the others' vertices stay). */
MC_EXPORT void sn_offset_some(double *X, const double *N, const u16 *qlab, const i64 *start, const int32_t *inc,
                              const u8 *vflag, const double *dl, const int32_t *list, i64 n)
{
    for (i64 i = 0; i < n; i++) {
        double s[3];
        i64 v = list[i];
        offset_of(N, qlab, start, inc, vflag, dl, v, s);
        for (int k = 0; k < 3; k++)
            X[3 * v + k] += s[k];
    }
}

/* The linear map from per-label offsets d to label volume changes for the
 * offset of sn_offset, over vertices [v0, v1): with S_L(v) the outward
 * vector area of label L's quads at v and W(v) the sum of their areas,
 * dV_M = sum_L K[M, L] d_L with K[M, L] = sum_v S_M(v).S_L(v) / (4 W(v))
 * (a quarter of each quad's area per corner). Labels 0 (background) and
 * vertices that do not move (vflag) are left out. Entries go to
 * (key[i] = M * (nlab + 1) + L with M <= L, val[i]), at most cap of them;
 * returns their number, or -1 when cap is too small. */
MC_EXPORT i64 sn_volume_matrix(const double *Nq, const u16 *qlab, const i64 *start,
                               const int32_t *inc, const u8 *vflag, i64 nlab, i64 v0, i64 v1, i64 *key, double *val,
                               i64 cap)
{
    /* open addressing over a table twice the capacity */
    i64 size = 16;
    while (size < 2 * cap)
        size <<= 1;
    i64 *slot = (i64 *)malloc((size_t)size * sizeof(i64));
    if (!slot)
        return -2;
    for (i64 i = 0; i < size; i++)
        slot[i] = -1;
    i64 n = 0;
    for (i64 v = v0; v < v1; v++) {
        if (vflag[v] & 3)
            continue;
        u16 lab[16];
        double S[16][3], W = 0;
        int nl = 0;
        for (i64 e = start[v]; e < start[v + 1]; e++) {
            i64 q = inc[e] >> 2;
            const double *N = Nq + 3 * q;
            W += sqrt(N[0] * N[0] + N[1] * N[1] + N[2] * N[2]);
            for (int side = 0; side < 2; side++) {
                u16 l = qlab[2 * q + side];
                if (!l)
                    continue;
                int j = 0;
                while (j < nl && lab[j] != l)
                    j++;
                if (j == nl) {
                    if (nl == 16)
                        continue;
                    lab[nl] = l;
                    S[nl][0] = S[nl][1] = S[nl][2] = 0;
                    nl++;
                }
                double sg = side ? -1.0 : 1.0;
                S[j][0] += sg * N[0];
                S[j][1] += sg * N[1];
                S[j][2] += sg * N[2];
            }
        }
        if (W <= 0)
            continue;
        for (int a = 0; a < nl; a++)
            for (int b = 0; b < nl; b++) {
                if (lab[a] > lab[b])
                    continue;
                double x = (S[a][0] * S[b][0] + S[a][1] * S[b][1] + S[a][2] * S[b][2]) / (4 * W);
                i64 k = (i64)lab[a] * (nlab + 1) + lab[b];
                uint64_t h = ((uint64_t)k * 0x9E3779B97F4A7C15ull) >> 20;
                i64 i = (i64)(h & (uint64_t)(size - 1));
                while (slot[i] >= 0 && key[slot[i]] != k)
                    i = (i + 1) & (size - 1);
                if (slot[i] < 0) {
                    if (n == cap) {
                        free(slot);
                        return -1;
                    }
                    slot[i] = n;
                    key[n] = k;
                    val[n] = 0;
                    n++;
                }
                val[slot[i]] += x;
            }
    }
    free(slot);
    return n;
}

/* ---- the guard: crossings near split and fat cells --------------------- */

/* Vertex -> triangle incidence (CSR, in triangle order) of the vertices v
 * with want[v] (the others get empty lists), into list (room for cap
 * entries). Returns the number of entries (more than cap: nothing written
 * to list, call again with that much room), -1 when out of memory. One scan
 * of the triangles appends the wanted corners without a branch (few of the
 * vertices are wanted, at random: a branch would mispredict on each), then
 * a counting sort of those. */
MC_EXPORT i64 sn_vertex_triangles(const int32_t *tri, i64 nt, i64 nv, const u8 *want, i64 *start, int32_t *list,
                                  i64 cap)
{
    if (cap < 1)
        cap = 1;
    uint64_t *buf = (uint64_t *)malloc((size_t)cap * sizeof(uint64_t));
    if (!buf)
        return -1;
    i64 n = 0;
    for (i64 i = 0; i < 3 * nt; i++) {
        int32_t v = tri[i];
        buf[n < cap ? n : cap - 1] = ((uint64_t)(uint32_t)v << 32) | (uint64_t)(i / 3);
        n += want[v];
    }
    if (n > cap) {
        free(buf);
        return n;
    }
    memset(start, 0, (size_t)(nv + 1) * sizeof(i64));
    for (i64 k = 0; k < n; k++)
        start[(buf[k] >> 32) + 1]++;
    for (i64 v = 0; v < nv; v++)
        start[v + 1] += start[v];
    i64 *fill = (i64 *)malloc((size_t)nv * sizeof(i64));
    if (!fill) {
        free(buf);
        return -1;
    }
    memcpy(fill, start, (size_t)nv * sizeof(i64));
    for (i64 k = 0; k < n; k++)
        list[fill[buf[k] >> 32]++] = (int32_t)(buf[k] & 0xffffffffu);
    free(fill);
    free(buf);
    return n;
}

static inline double orient(const double *a, const double *b, const double *c, const double *d)
{
    double bx = b[0] - a[0], by = b[1] - a[1], bz = b[2] - a[2];
    double cx = c[0] - a[0], cy = c[1] - a[1], cz = c[2] - a[2];
    double dx = d[0] - a[0], dy = d[1] - a[1], dz = d[2] - a[2];
    return bx * (cy * dz - cz * dy) + by * (cz * dx - cx * dz) + bz * (cx * dy - cy * dx);
}

/* Does segment (a, b) meet triangle (p, q, r)? (floating point, touching counts) */
static int seg_tri(const double *a, const double *b, const double *p, const double *q, const double *r, double eps)
{
    double da = orient(p, q, r, a), db = orient(p, q, r, b);
    if ((da > eps && db > eps) || (da < -eps && db < -eps))
        return 0;
    if (fabs(da) <= eps && fabs(db) <= eps)
        return 0; /* coplanar: left to the exact check */
    double s1 = orient(a, b, p, q), s2 = orient(a, b, q, r), s3 = orient(a, b, r, p);
    return (s1 >= -eps && s2 >= -eps && s3 >= -eps) || (s1 <= eps && s2 <= eps && s3 <= eps);
}

/* Do triangles ta and tb cross (beyond the vertices they share)? Shared
 * vertices are pulled a hair toward their triangle's centroid first. */
static int tri_cross(const double *V, const int32_t *ta, const int32_t *tb)
{
    double A[3][3], B[3][3];
    int shared = 0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            shared += ta[i] == tb[j];
    if (shared >= 2)
        return 0;
    double ca[3] = {0, 0, 0}, cb[3] = {0, 0, 0}, ext = 0;
    for (int i = 0; i < 3; i++)
        for (int d = 0; d < 3; d++) {
            A[i][d] = V[3 * (i64)ta[i] + d];
            B[i][d] = V[3 * (i64)tb[i] + d];
            ca[d] += A[i][d] / 3;
            cb[d] += B[i][d] / 3;
        }
    for (int i = 0; i < 3; i++)
        for (int d = 0; d < 3; d++) {
            double x = fabs(A[i][d] - ca[d]);
            if (x > ext)
                ext = x;
        }
    if (shared)
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                if (ta[i] == tb[j])
                    for (int d = 0; d < 3; d++) {
                        A[i][d] += 1e-6 * (ca[d] - A[i][d]);
                        B[j][d] += 1e-6 * (cb[d] - B[j][d]);
                    }
    double eps = 1e-12 * ext * ext * ext;
    for (int i = 0; i < 3; i++) {
        if (seg_tri(A[i], A[(i + 1) % 3], B[0], B[1], B[2], eps))
            return 1;
        if (seg_tri(B[i], B[(i + 1) % 3], A[0], A[1], A[2], eps))
            return 1;
    }
    return 0;
}

/* Bounding box (min xyz, max xyz) and plane (normal, offset, tolerance) of a triangle. */
static inline void tri_box_plane(const double *V, const int32_t *ta, double *box, double *pl)
{
    const double *a0 = V + 3 * (i64)ta[0], *a1 = V + 3 * (i64)ta[1], *a2 = V + 3 * (i64)ta[2];
    for (int d = 0; d < 3; d++) {
        double x0 = a0[d], x1 = a1[d], x2 = a2[d];
        box[d] = x0 < x1 ? (x0 < x2 ? x0 : x2) : (x1 < x2 ? x1 : x2);
        box[3 + d] = x0 > x1 ? (x0 > x2 ? x0 : x2) : (x1 > x2 ? x1 : x2);
    }
    double ux = a1[0] - a0[0], uy = a1[1] - a0[1], uz = a1[2] - a0[2];
    double wx = a2[0] - a0[0], wy = a2[1] - a0[1], wz = a2[2] - a0[2];
    double nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
    pl[0] = nx;
    pl[1] = ny;
    pl[2] = nz;
    pl[3] = nx * a0[0] + ny * a0[1] + nz * a0[2];
    pl[4] = 1e-9 * (fabs(nx) + fabs(ny) + fabs(nz)) * ((box[3] - box[0]) + (box[4] - box[1]) + (box[5] - box[2]));
}

/* Crossing triangle pairs among the triangles on each group [g0, g1) of
 * vertices (the copies of one split cell, or the extra vertices of one fat
 * cell; group g is gv[gs[g]..gs[g+1]]): the sheets that meet there. Writes
 * up to cap pairs (a < b, possibly repeated) to pairs and returns their
 * number (more than cap: call again with more room), -1 when out of memory. */
MC_EXPORT i64 sn_guard_pairs(const double *V, const int32_t *tri, i64 nt, i64 nvs, const i64 *vts,
                             const int32_t *vt, const i64 *gs, const int32_t *gv, i64 g0, i64 g1, int32_t *pairs,
                             i64 cap)
{
    enum { MAXL = 1024 };
    int32_t *loc = (int32_t *)malloc(MAXL * sizeof(int32_t));
    /* fan[i]: bit m set when triangle loc[i] is on the group's m-th vertex and
     * that vertex is a split cell's copy (m < 32) */
    uint32_t fan[MAXL];
    double(*box)[6] = malloc(MAXL * sizeof *box), (*pl)[5] = malloc(MAXL * sizeof *pl);
    /* membership stamps: tstamp[t] == g - g0 + 1 when triangle t is listed for group g */
    int32_t *tstamp = (int32_t *)calloc((size_t)nt, sizeof(int32_t));
    if (!tstamp || !loc || !box || !pl) {
        free(tstamp);
        free(loc);
        free(box);
        free(pl);
        return -1;
    }
    i64 n = 0;
    for (i64 g = g0; g < g1; g++) {
        int32_t mark = (int32_t)(g - g0 + 1);
        int nl = 0;
        for (i64 i = gs[g]; i < gs[g + 1]; i++) {
            uint32_t bit = (gv[i] < nvs && i - gs[g] < 32) ? 1u << (i - gs[g]) : 0;
            for (i64 e = vts[gv[i]]; e < vts[gv[i] + 1]; e++) {
                int32_t t = vt[e];
                if (tstamp[t] != mark) {
                    if (nl == MAXL)
                        continue;
                    tstamp[t] = mark;
                    tri_box_plane(V, tri + 3 * (i64)t, box[nl], pl[nl]);
                    fan[nl] = bit;
                    loc[nl++] = t;
                } else if (bit) {
                    for (int k = nl - 1; k >= 0; k--)
                        if (loc[k] == t) {
                            fan[k] |= bit;
                            break;
                        }
                }
            }
        }
        for (int i = 0; i < nl; i++) {
            const int32_t *ta = tri + 3 * (i64)loc[i];
            const double *bi = box[i];
            for (int j = i + 1; j < nl; j++) {
                if (fan[i] & fan[j]) /* one copy's own fan: a fold of one sheet, not sheets crossing */
                    continue;
                const double *bj = box[j];
                if ((bj[0] > bi[3]) | (bj[3] < bi[0]) | (bj[1] > bi[4]) | (bj[4] < bi[1]) | (bj[2] > bi[5]) |
                    (bj[5] < bi[2]))
                    continue;
                const int32_t *tb = tri + 3 * (i64)loc[j];
                int sh = (ta[0] == tb[0]) + (ta[0] == tb[1]) + (ta[0] == tb[2]) + (ta[1] == tb[0]) + (ta[1] == tb[1]) +
                         (ta[1] == tb[2]) + (ta[2] == tb[0]) + (ta[2] == tb[1]) + (ta[2] == tb[2]);
                if (sh >= 2)
                    continue;
                /* either triangle wholly on one side of the other's plane (shared vertices aside): no crossing */
                int side = 0;
                for (int pass = 0; pass < 2 && !side; pass++) {
                    const double *P = pass ? pl[j] : pl[i];
                    const int32_t *x = pass ? ta : tb, *y = pass ? tb : ta;
                    int pos = 0, neg = 0;
                    for (int k = 0; k < 3; k++) {
                        if (x[k] == y[0] || x[k] == y[1] || x[k] == y[2])
                            continue;
                        const double *q = V + 3 * (i64)x[k];
                        double d = P[0] * q[0] + P[1] * q[1] + P[2] * q[2] - P[3];
                        pos += d > P[4];
                        neg += d < -P[4];
                    }
                    side = (pos && !neg) || (neg && !pos);
                }
                if (side || !tri_cross(V, ta, tb))
                    continue;
                if (n < cap) {
                    pairs[2 * n] = loc[i] < loc[j] ? loc[i] : loc[j];
                    pairs[2 * n + 1] = loc[i] < loc[j] ? loc[j] : loc[i];
                }
                n++;
            }
        }
    }
    free(tstamp);
    free(loc);
    free(box);
    free(pl);
    return n;
}

/* ---- per-label face lists and meshes ------------------------------------ */

/* Counting sort of the triangles by label: entries[start[l]..start[l+1]]
 * = 2 t + (1 if label l is the triangle's back label). */
MC_EXPORT void sn_label_lists(const u16 *tlab, i64 nt, i64 nlab, i64 *start, i64 *entries)
{
    memset(start, 0, (size_t)(nlab + 2) * sizeof(i64));
    for (i64 i = 0; i < 2 * nt; i++)
        start[tlab[i] + 1]++;
    for (i64 l = 0; l <= nlab; l++)
        start[l + 1] += start[l];
    i64 *fill = (i64 *)malloc((size_t)(nlab + 1) * sizeof(i64));
    if (!fill)
        return;
    memcpy(fill, start, (size_t)(nlab + 1) * sizeof(i64));
    for (i64 t = 0; t < nt; t++) {
        entries[fill[tlab[2 * t]]++] = 2 * t;
        entries[fill[tlab[2 * t + 1]]++] = 2 * t + 1;
    }
    free(fill);
}

/* One label's compact mesh from entries [e0, e1): faces (oriented for the
 * label) with vertices renumbered in order of first use. map: n-vertex
 * scratch filled with -1 on entry and left so. Returns the vertex count. */
MC_EXPORT i64 sn_label_mesh(const double *V, const int32_t *tri, const i64 *entries, i64 e0, i64 e1, int32_t *map,
                            i64 *faces, double *verts)
{
    i64 n = 0;
    for (i64 e = e0; e < e1; e++) {
        i64 t = entries[e] >> 1;
        int rev = (int)(entries[e] & 1);
        int32_t ids[3] = {tri[3 * t], tri[3 * t + (rev ? 2 : 1)], tri[3 * t + (rev ? 1 : 2)]};
        for (int k = 0; k < 3; k++) {
            int32_t g = ids[k];
            if (map[g] < 0) {
                map[g] = (int32_t)n;
                verts[3 * n] = V[3 * (i64)g];
                verts[3 * n + 1] = V[3 * (i64)g + 1];
                verts[3 * n + 2] = V[3 * (i64)g + 2];
                n++;
            }
            faces[3 * (e - e0) + k] = map[g];
        }
    }
    for (i64 e = e0; e < e1; e++) {
        i64 t = entries[e] >> 1;
        map[tri[3 * t]] = map[tri[3 * t + 1]] = map[tri[3 * t + 2]] = -1;
    }
    return n;
}

/* Histogram of a volume's values (offset by vmin) over elements [a, b),
 * added to counts (nbin entries; values outside are not counted). Small
 * ranges count into four interleaved sub-histograms (no store-to-load
 * stall on runs of one value, which is what label maps are). */
MC_EXPORT i64 sn_histogram(const void *data, i64 dtype, i64 vmin, i64 nbin, i64 a, i64 b, i64 *counts)
{
    i64 *sub = nbin <= 65536 ? (i64 *)calloc((size_t)(4 * nbin), sizeof(i64)) : NULL;
#define HIST(T)                                                                                                        \
    do {                                                                                                               \
        const T *p = (const T *)data;                                                                                  \
        i64 i = a;                                                                                                     \
        if (sub) {                                                                                                     \
            for (; i + 4 <= b; i += 4) {                                                                               \
                i64 k0 = (i64)p[i] - vmin, k1 = (i64)p[i + 1] - vmin, k2 = (i64)p[i + 2] - vmin,                       \
                    k3 = (i64)p[i + 3] - vmin;                                                                         \
                if (k0 >= 0 && k0 < nbin)                                                                              \
                    sub[k0]++;                                                                                         \
                if (k1 >= 0 && k1 < nbin)                                                                              \
                    sub[nbin + k1]++;                                                                                  \
                if (k2 >= 0 && k2 < nbin)                                                                              \
                    sub[2 * nbin + k2]++;                                                                              \
                if (k3 >= 0 && k3 < nbin)                                                                              \
                    sub[3 * nbin + k3]++;                                                                              \
            }                                                                                                          \
        }                                                                                                              \
        for (; i < b; i++) {                                                                                           \
            i64 k = (i64)p[i] - vmin;                                                                                  \
            if (k >= 0 && k < nbin)                                                                                    \
                counts[k]++;                                                                                           \
        }                                                                                                              \
    } while (0)
    switch ((int)dtype) {
    case DT_U8: HIST(uint8_t); break;
    case DT_I8: HIST(int8_t); break;
    case DT_U16: HIST(uint16_t); break;
    case DT_I16: HIST(int16_t); break;
    case DT_U32: HIST(uint32_t); break;
    case DT_I32: HIST(int32_t); break;
    default: HIST(int64_t); break;
    }
#undef HIST
    if (sub) {
        for (i64 k = 0; k < nbin; k++)
            counts[k] += sub[k] + sub[nbin + k] + sub[2 * nbin + k] + sub[3 * nbin + k];
        free(sub);
    }
    return 0;
}

/* Smallest and largest value over elements [a, b) into out[0], out[1]. */
MC_EXPORT void sn_minmax(const void *data, i64 dtype, i64 a, i64 b, i64 *out)
{
    i64 lo = INT64_MAX, hi = INT64_MIN;
#define MM(T)                                                                                                          \
    do {                                                                                                               \
        const T *p = (const T *)data;                                                                                  \
        for (i64 i = a; i < b; i++) {                                                                                  \
            i64 x = (i64)p[i];                                                                                         \
            if (x < lo)                                                                                                \
                lo = x;                                                                                                \
            if (x > hi)                                                                                                \
                hi = x;                                                                                                \
        }                                                                                                              \
    } while (0)
    switch ((int)dtype) {
    case DT_U8: MM(uint8_t); break;
    case DT_I8: MM(int8_t); break;
    case DT_U16: MM(uint16_t); break;
    case DT_I16: MM(int16_t); break;
    case DT_U32: MM(uint32_t); break;
    case DT_I32: MM(int32_t); break;
    default: MM(int64_t); break;
    }
#undef MM
    out[0] = lo;
    out[1] = hi;
}
