/* Mesh topology in compiled passes (the kernels of mcube.mesh.topology):
 * the vertex -> corner incidence, the one-pass edge/vertex/face counts over
 * it, face components, corner masks and vertex welding. */
#include <stdlib.h>
#include <string.h>

#include "mcube_native.h"

/* Vertex -> corner incidence in CSR form, faces ascending per vertex: the
 * corners of vertex v are start[v] .. start[v+1]-1, each with its corner id
 * (3 t + q) and the next and previous vertex of face t (so per-vertex passes
 * never look F up again). start has nv + 1 entries; the rest 3 m. */
MC_EXPORT void topo_corner_csr(const i64 *F, i64 m, i64 nv, i64 *start, i64 *corner, i64 *nxt, i64 *prv)
{
    memset(start, 0, (size_t)(nv + 1) * sizeof(i64));
    for (i64 x = 0; x < 3 * m; x++)
        start[F[x] + 1]++;
    for (i64 v = 0; v < nv; v++)
        start[v + 1] += start[v];
    /* start[v] serves as v's fill cursor (it ends at start[v + 1]), then shifts back */
    for (i64 t = 0; t < m; t++) {
        i64 a = F[3 * t], b = F[3 * t + 1], c = F[3 * t + 2], i;
        i = start[a]++;
        corner[i] = 3 * t;
        nxt[i] = b;
        prv[i] = c;
        i = start[b]++;
        corner[i] = 3 * t + 1;
        nxt[i] = c;
        prv[i] = a;
        i = start[c]++;
        corner[i] = 3 * t + 2;
        nxt[i] = a;
        prv[i] = b;
    }
    for (i64 v = nv; v > 0; v--)
        start[v] = start[v - 1];
    start[0] = 0;
}

static inline void sift_down(i64 *key, i64 *val, i64 root, i64 end)
{
    for (;;) {
        i64 ch = 2 * root + 1;
        if (ch >= end) return;
        if (ch + 1 < end && key[ch + 1] > key[ch]) ch++;
        if (key[root] >= key[ch]) return;
        i64 tk = key[root], tv = val[root];
        key[root] = key[ch];
        val[root] = val[ch];
        key[ch] = tk;
        val[ch] = tv;
        root = ch;
    }
}

/* Sort (key, val) pairs by key: insertion sort for the usual ~6-12 entries, a
 * heap sort for big fans (cone apices). The callers only group equal keys, so
 * the order among equal keys does not matter. */
static void sort_pairs(i64 *key, i64 *val, i64 n)
{
    if (n <= 32) {
        for (i64 r = 1; r < n; r++) {
            i64 kv = key[r], vv = val[r], q = r - 1;
            while (q >= 0 && key[q] > kv) {
                key[q + 1] = key[q];
                val[q + 1] = val[q];
                q--;
            }
            key[q + 1] = kv;
            val[q + 1] = vv;
        }
        return;
    }
    for (i64 s = n / 2 - 1; s >= 0; s--)
        sift_down(key, val, s, n);
    for (i64 end = n - 1; end > 0; end--) {
        i64 tk = key[0], tv = val[0];
        key[0] = key[end];
        val[0] = val[end];
        key[end] = tk;
        val[end] = tv;
        sift_down(key, val, 0, end);
    }
}

static inline i64 find_root(i64 *parent, i64 x)
{
    while (parent[x] != x) {
        parent[x] = parent[parent[x]];
        x = parent[x];
    }
    return x;
}

/* The topology counts of vertices v0..v1-1, added to out[6] = (edges, boundary,
 * non-manifold and misoriented edges, non-manifold vertices, duplicate faces);
 * marks open_face[t] for the face of every boundary edge.
 *
 * At vertex v: the edges whose lower end is v (grouped by the other end: used
 * once = boundary, more than twice = non-manifold, twice in the same direction
 * = misoriented); the faces whose smallest index is v (grouped by the other
 * two: duplicates); the fan of non-degenerate faces, linked across edges
 * through v by a union-find (more than one group: a non-manifold vertex).
 * O(k log k) per vertex of degree k <= kmax. Returns 0, or -1 without memory. */
MC_EXPORT i64 topo_counts_block(i64 v0, i64 v1, i64 nv, const i64 *start, const i64 *corner, const i64 *nxt,
                                const i64 *prv, u8 *open_face, i64 kmax, i64 *out)
{
    i64 *buf = (i64 *)malloc((size_t)(11 * kmax + 11) * sizeof(i64));
    if (!buf) return -1;
    i64 *key = buf, *val = key + 2 * kmax + 2, *key2 = val + 2 * kmax + 2, *val2 = key2 + kmax + 1;
    i64 *fk = val2 + kmax + 1, *fv = fk + 2 * kmax + 2, *parent = fv + 2 * kmax + 2;
    i64 n_e = 0, n_b = 0, n_nm = 0, n_mis = 0, n_nmv = 0, n_dup = 0;
    for (i64 v = v0; v < v1; v++) {
        i64 s0 = start[v], k = start[v + 1] - s0;
        i64 ne = 0; /* edges with lower end v: (other end, 2 t + forward) */
        i64 nd = 0; /* faces whose smallest index is v: (sorted rest, t) */
        i64 nf = 0; /* non-degenerate faces of the fan: other ends per face */
        for (i64 x = s0; x < s0 + k; x++) {
            i64 c = corner[x], t = c / 3, w = nxt[x], u = prv[x];
            if (v <= w) { /* v -> w (a self-loop v -> v is counted here, once) */
                key[ne] = w;
                val[ne] = 2 * t + (v < w ? 1 : 0);
                ne++;
            }
            if (v < u) { /* u -> v, seen from the lower end: backward */
                key[ne] = u;
                val[ne] = 2 * t;
                ne++;
            }
            if (v != w && v != u && w != u) {
                fk[2 * nf] = w;
                fv[2 * nf] = nf;
                fk[2 * nf + 1] = u;
                fv[2 * nf + 1] = nf;
                parent[nf] = nf;
                nf++;
                if (v < w && v < u) {
                    key2[nd] = (w < u ? w : u) * nv + (w < u ? u : w);
                    val2[nd] = t;
                    nd++;
                }
            } else if (v <= w && v <= u) {
                /* A degenerate face with smallest index v: counted at one corner
                 * only (the first occurrence of v in the face). */
                i64 q = c - 3 * t;
                int first = (q == 0) || (q == 1 && u != v) || (q == 2 && u != v && w != v);
                if (first) {
                    key2[nd] = (w < u ? w : u) * nv + (w < u ? u : w);
                    val2[nd] = t;
                    nd++;
                }
            }
        }
        sort_pairs(key, val, ne);
        for (i64 r = 0; r < ne;) {
            i64 e = r + 1, fw = val[r] & 1;
            while (e < ne && key[e] == key[r]) {
                fw += val[e] & 1;
                e++;
            }
            i64 cnt = e - r;
            n_e++;
            if (cnt == 1) {
                n_b++;
                open_face[val[r] >> 1] = 1;
            } else if (cnt > 2) {
                n_nm++;
            } else if (fw != 1) {
                n_mis++;
            }
            r = e;
        }
        if (nd > 1) {
            sort_pairs(key2, val2, nd);
            for (i64 r = 1; r < nd; r++)
                n_dup += key2[r] == key2[r - 1];
        }
        if (nf > 1) {
            sort_pairs(fk, fv, 2 * nf);
            i64 groups = nf;
            for (i64 r = 1; r < 2 * nf; r++) {
                if (fk[r] != fk[r - 1]) continue;
                i64 x = find_root(parent, fv[r - 1]), y = find_root(parent, fv[r]);
                if (x != y) {
                    if (x < y) parent[y] = x;
                    else parent[x] = y;
                    groups--;
                }
            }
            n_nmv += groups > 1;
        }
    }
    out[0] += n_e;
    out[1] += n_b;
    out[2] += n_nm;
    out[3] += n_mis;
    out[4] += n_nmv;
    out[5] += n_dup;
    free(buf);
    return 0;
}

/* Components of faces sharing a vertex: union-find over vertices (the lower
 * root wins), labels numbered in order of each component's lowest vertex (the
 * order of scipy.sparse.csgraph's labels renumbered to the components holding
 * faces). Writes a label per face; returns the number of components, or -1
 * without memory. */
MC_EXPORT i64 topo_face_components(const i64 *F, i64 m, i64 nv, i64 *out)
{
    i64 *parent = (i64 *)malloc((size_t)(2 * nv + 1) * sizeof(i64));
    if (!parent) return -1;
    i64 *lab = parent + nv;
    for (i64 v = 0; v < nv; v++)
        parent[v] = v;
    for (i64 t = 0; t < m; t++) {
        for (int q = 0; q < 2; q++) {
            i64 x = find_root(parent, F[3 * t + q]), y = find_root(parent, F[3 * t + q + 1]);
            if (x < y) parent[y] = x;
            else if (y < x) parent[x] = y;
        }
    }
    for (i64 v = 0; v < nv; v++)
        lab[v] = -1;
    for (i64 t = 0; t < m; t++)
        lab[find_root(parent, F[3 * t])] = 0;
    i64 n = 0;
    for (i64 v = 0; v < nv; v++)
        if (lab[v] == 0) lab[v] = n++;
    for (i64 t = 0; t < m; t++)
        out[t] = lab[find_root(parent, F[3 * t])];
    free(parent);
    return n;
}

/* out[t] = mask at any of face t's corners, for faces t0..t1-1. */
MC_EXPORT void topo_any_corner(const u8 *mask, const i64 *F, i64 t0, i64 t1, u8 *out)
{
    for (i64 t = t0; t < t1; t++)
        out[t] = mask[F[3 * t]] | mask[F[3 * t + 1]] | mask[F[3 * t + 2]];
}

/* ``rings`` rings of vertices added to region (in place) through shared faces:
 * per ring, every face touching the region (as it was before the ring) adds
 * its corners. Returns 0, or -1 without memory. */
MC_EXPORT i64 topo_grow(u8 *region, const i64 *F, i64 m, i64 rings)
{
    u8 *touching = (u8 *)malloc((size_t)(m > 0 ? m : 1));
    if (!touching) return -1;
    for (i64 r = 0; r < rings; r++) {
        topo_any_corner(region, F, 0, m, touching);
        for (i64 t = 0; t < m; t++)
            if (touching[t]) region[F[3 * t]] = region[F[3 * t + 1]] = region[F[3 * t + 2]] = 1;
    }
    free(touching);
    return 0;
}

static inline uint64_t fmix64(uint64_t h)
{
    h ^= h >> 33;
    h *= 0xFF51AFD7ED558CCDULL;
    h ^= h >> 33;
    h *= 0xC4CEB9FE1A85EC53ULL;
    h ^= h >> 33;
    return h;
}

static inline uint64_t bits_of(double x)
{
    uint64_t u;
    x += 0.0; /* -0.0 becomes 0.0 */
    memcpy(&u, &x, sizeof u);
    return u;
}

/* out[i] = the smallest index of a vertex at exactly V[i]'s position: one pass
 * through an open-addressing hash table keyed by the coordinates' bits.
 * Candidates are compared exactly (a collision never merges distinct vertices);
 * -0.0 equals 0.0 and NaN matches nothing. Returns 0, or -1 without memory. */
MC_EXPORT i64 topo_canonical_ids(const double *V, i64 n, i64 *out)
{
    i64 cap = 1;
    while (cap < 2 * n)
        cap *= 2;
    i64 *table = (i64 *)malloc((size_t)cap * sizeof(i64));
    if (!table) return -1;
    for (i64 s = 0; s < cap; s++)
        table[s] = -1;
    const uint64_t mask = (uint64_t)(cap - 1);
    for (i64 i = 0; i < n; i++) {
        const double *p = V + 3 * i;
        /* Coordinates on a grid (voxel corners, float32 values) have long runs
         * of zero low bits; a multiply alone leaves the slot's low bits zero and
         * linear probing degrades to quadratic time on raw surface-nets meshes,
         * so each coordinate goes through MurmurHash3's 64-bit finaliser, which
         * makes every output bit depend on every input bit. */
        uint64_t h = fmix64(fmix64(fmix64(bits_of(p[0])) ^ bits_of(p[1])) ^ bits_of(p[2]));
        uint64_t slot = h & mask;
        i64 rep = i;
        for (;;) {
            i64 j = table[slot];
            if (j < 0) {
                table[slot] = i;
                break;
            }
            const double *q = V + 3 * j;
            if (q[0] == p[0] && q[1] == p[1] && q[2] == p[2]) {
                rep = j; /* the first inserted, so the smallest index */
                break;
            }
            slot = (slot + 1) & mask;
        }
        out[i] = rep;
    }
    free(table);
    return 0;
}
