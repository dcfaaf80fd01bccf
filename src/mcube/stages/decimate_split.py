"""Decimation of a large mesh on several cores: slabs at once, then the seams between them.

The collapse kernel (:mod:`mcube.stages.collapse`) is serial by nature:
every collapse changes what the next one sees. But a collapse only reads
and writes the faces around its two ends, so collapses far apart do not
interact. :func:`split_run` therefore

1. cuts the faces into :data:`REGIONS` slabs of equal face count across the
   mesh's longest axis (by face centroid); the vertices used by faces of
   two slabs are the *seam*;
2. sweeps the slabs on their own threads with the seam frozen, all with
   the same error thresholds in step (fast-simplification's growing
   threshold), until together they hold the target plus what the seam
   would lose at that reduction (two faces per seam vertex); only the sweep
   that gets there is shared out, in proportion to the faces each slab has
   left;
3. decimates a band around the seams (two rings of faces, everything
   outside it frozen) down to the target, starting from the input's
   quadrics summed per cluster (:func:`~mcube.stages.decimate.cluster_quadrics`),
   so the band pass still measures against the input surface.

Why the result is the serial decimation's, except along the seams: a slab
vertex that is not on the seam has all its faces in that slab, so its
collapses, their tests (link condition, folds, turns) and their error
updates see only that slab's faces, exactly as in a serial run of the
whole mesh with the seam frozen. No data is shared between threads and the
result does not depend on their timing (nor on the number of cores: the
slab count is fixed). The output is closed and manifold by the same
per-collapse tests, and :func:`~mcube.stages.decimate.decimate` checks
its topology as for any run.

Measured on the smoothed pancreas bone (848 k faces, the specks frozen as
the guard does, 2 cores; serial kernel -> slabs, one process each):

=========  ===============  =====================  ==================  ================
reduction  wall time        mean deviation (mm)    max deviation (mm)  crossing pairs
=========  ===============  =====================  ==================  ================
50 %       0.79 -> 0.62 s   0.01887 -> 0.01889     0.655 both          22 -> 22
80 %       1.06 -> 0.63 s   0.0705 -> 0.0708       1.92 both           44 -> 51
90 %       1.27 -> 0.82 s   0.1561 -> 0.1572       3.63 both           247 -> 219
95 %       1.95 -> 1.11 s   0.725 -> 0.716         16.3 both           1374 -> 1353
=========  ===============  =====================  ==================  ================

The slabs first stopped at their share of the target each: slabs with
more detail (or more specks, which stop at four faces) were then reduced
further than the serial run would, and at 90 % the maximum deviation went
from 3.6 to 9.7 mm. Sweeping in step fixed that. The band's share is what
the seam vertices would lose at the overall reduction (two faces per
vertex); the seam's input faces instead (three times as many) left the
band with more to remove than it had.
"""
from __future__ import annotations

import ctypes
import logging
import math

import numpy as np
from numpy.ctypeslib import ndpointer

from ..native import F64, I64, U8, i64, kernel, parallel, threads
from .collapse import MAX_SWEEPS, Collapse, _Defects, _Run, min_face_n2, plane_quadrics

log = logging.getLogger("mcube")

_U32 = ndpointer(dtype=np.uint32, flags="C_CONTIGUOUS")
_dsp_centroid_sums = kernel("dsp_centroid_sums", [F64, i64, I64, i64, F64, I64, F64])
_dsp_slab_labels = kernel("dsp_slab_labels", [F64, i64, F64, i64, I64])
_dsp_vertex_slabs = kernel("dsp_vertex_slabs", [I64, i64, I64, _U32])
_dsp_slab_sizes = kernel("dsp_slab_sizes", [_U32, i64, I64, i64, i64, I64])
_dsp_slab = kernel("dsp_slab", [F64, i64, I64, i64, I64, _U32, i64, U8, F64, ctypes.c_int, I64, F64, I64, U8, F64],
                   ctypes.c_int)
_dsp_seam_count = kernel("dsp_seam_count", [I64, i64, U8], i64)
_dsp_seam_fill = kernel("dsp_seam_fill", [I64, i64, U8, I64, I64, I64, I64])
_dsp_band = kernel("dsp_band", [I64, i64, U8, i64, i64, U8, U8], ctypes.c_int)

#: Slabs per decimation. Fixed, so the mesh is the same on any number of
#: cores. Two, not more: each seam is a band decimated last, and on the
#: smoothed pancreas bone at 90 % four slabs moved the mean deviation from
#: the serial run's 0.1435 mm to 0.1448 mm (two: 0.1442 mm) for no gain on
#: two cores (0.79 s either way, serial 1.27 s).
REGIONS = 2
#: Below this many faces the serial kernel is used. Measured at 50 %, 2 cores,
#: shells of the pancreas bone: 48 k faces 0.027 s serial, 0.029 s in slabs;
#: 97 k 0.064 -> 0.048 s; 690 k 0.59 -> 0.38 s.
MIN_FACES = 100_000
#: Rings of faces around the seam vertices that the band pass may decimate.
BAND_RINGS = 2


def split_run(V0, F0, locked, target, agg, Q0, run_one, defects, max_err2=0.0):
    """A :class:`~mcube.stages.collapse._Run` of ``V0``/``F0`` to ``target`` faces, slab by slab.

    ``run_one(V, F, locked, target, agg, Q0, min_n2, max_err2)`` is the serial
    run (:func:`mcube.stages.collapse._run`), ``defects(F, n)`` the input's
    topology counts; ``Q0`` is None or per-vertex quadrics; ``max_err2``: the
    quadric error no collapse may exceed (0: none).
    """
    n0, m = V0.shape[0], F0.shape[0]
    min_n2 = min_face_n2(V0)
    lab, centroids = _face_slabs_and_centroids(V0, F0, REGIONS)
    if np.bincount(lab, minlength=REGIONS).min() == 0:  # (centroids all on one side of a cut)
        return run_one(V0, F0, locked, target, agg, Q0, min_n2, max_err2)
    vmask = _vertex_slabs(F0, lab, n0)
    seam = _popcount_gt1(vmask)
    ratio = target / m
    n_seam = int(seam.sum())
    # The slabs stop short by what the seam would lose (a closed mesh has
    # two faces per vertex): the band pass takes those.
    goal = target + int(round(2 * n_seam * (1.0 - ratio)))
    Qin = Q0 if Q0 is not None else np.zeros((0, 10))

    def start(r):
        ids, Vr, Fr, lockr, Qr = _slab_kernel(V0, F0, lab, vmask, r, locked, Qin)
        return ids, Collapse(Vr, Fr, lockr, agg, Qr if Q0 is not None else None, min_n2, copy=False,
                             max_err2=max_err2)

    slabs = _each(start, list(range(REGIONS)))
    # The slabs sweep in step, with the same thresholds, so every part of
    # the surface is reduced to the same error level as in one serial run;
    # only the sweep that reaches the goal is shared out, in proportion to
    # the faces each slab has left.
    going = [True] * REGIONS
    for it in range(MAX_SWEEPS):
        alive = [c.alive for _, c in slabs]
        total = sum(alive)
        if total <= goal or not any(going):
            break
        stops = _shares(alive, total - goal)
        todo = [r for r in range(REGIONS) if going[r]]
        for r, more in zip(todo, _each(lambda r, it=it, stops=stops: slabs[r][1].sweep(it, stops[r]), todo)):
            going[r] = more
    counts = [c.counts for _, c in slabs]
    # (finishing lets go of the collapse states)
    runs = _each(lambda slab: (slab[0], slab[1].finish()), slabs)
    slabs = None
    d_in = _input_defects(F0, n0, lab, seam, counts, defects)

    # Merge: a seam vertex never moved nor merged, so it is one vertex in every slab's output.
    seam_id = np.cumsum(seam) - 1
    rep = np.full(n0, -1, dtype=np.int64)
    parts_v, parts_f = [], []
    next_id = n_seam
    sweeps = skipped = 0
    for ids, run in runs:
        g = np.full(run.V.shape[0], -1, dtype=np.int64)
        on_seam = seam[ids]
        out = run.rep[on_seam]
        ok = out >= 0
        g[out[ok]] = seam_id[ids[on_seam][ok]]
        new = g < 0
        g[new] = next_id + np.arange(int(new.sum()))
        next_id += int(new.sum())
        hit = run.rep >= 0
        rep[ids[hit]] = g[run.rep[hit]]
        rep[ids[on_seam]] = seam_id[ids[on_seam]]
        parts_v.append((g, run.V))
        parts_f.append(g[run.F])
        sweeps, skipped = max(sweeps, run.sweeps), skipped + run.skipped
    VM = np.empty((next_id, 3))
    VM[:n_seam] = V0[seam]
    for g, V in parts_v:
        VM[g] = V
    FM = np.concatenate(parts_f)

    excess = FM.shape[0] - target
    if excess > 0:
        core = np.zeros(next_id, dtype=bool)
        core[:n_seam] = True
        band_f, rim = _band_kernel(FM, core, next_id, BAND_RINGS)
        FB = FM[band_f]
        ids_b = np.flatnonzero(_used(FB, next_id))
        loc = np.full(next_id, -1, dtype=np.int64)
        loc[ids_b] = np.arange(ids_b.size)
        frozen_m = np.zeros(next_id, dtype=bool)
        frozen_m[rep[locked & (rep >= 0)]] = True
        lock_b = rim[ids_b] | frozen_m[ids_b]
        vmap_b = np.where(rep >= 0, loc[np.maximum(rep, 0)], -1)
        if Q0 is None:
            Qb = plane_quadrics(V0, F0[_near_band(V0, vmap_b, centroids)], vmap_b, ids_b.size)
        else:
            Qb = np.zeros((ids_b.size, 10))
            members = np.flatnonzero(vmap_b >= 0)
            np.add.at(Qb, vmap_b[members], Q0[members])
        band = run_one(VM[ids_b], loc[FB], lock_b, max(FB.shape[0] - excess, 4), agg, Qb, min_n2, max_err2)
        log.debug("decimation in %d slabs: %d faces, %d seam vertices; band of %d faces -> %d in %d sweeps",
                  REGIONS, FM.shape[0], n_seam, FB.shape[0], band.F.shape[0], band.sweeps)
        sweeps, skipped = sweeps + band.sweeps, skipped + band.skipped
        # Band output vertices: the frozen ones are the merged mesh's own, the rest new.
        gb = np.where(lock_b[band.oid] & band.single, ids_b[band.oid], -1)
        new = gb < 0
        gb[new] = next_id + np.arange(int(new.sum()))
        VM = np.concatenate([VM, band.V[new]])
        FM = np.concatenate([FM[~band_f], gb[band.F]])
        # merged vertex -> final vertex
        to_final = np.arange(next_id, dtype=np.int64)
        inner = ids_b[~lock_b]
        r = band.rep[loc[inner]]
        to_final[inner] = np.where(r >= 0, gb[np.maximum(r, 0)], -1)
        rep = np.where(rep >= 0, to_final[np.maximum(rep, 0)], -1)
    # compact: vertices the band pass merged away are unused now
    used = _used(FM, VM.shape[0])
    remap = np.where(used, np.cumsum(used) - 1, -1)
    V, F = VM[used], remap[FM]
    rep = np.where(rep >= 0, remap[np.maximum(rep, 0)], -1)
    size = np.bincount(rep[rep >= 0], minlength=V.shape[0])
    oid = np.full(V.shape[0], -1, dtype=np.int64)
    hit = np.flatnonzero(rep >= 0)
    oid[rep[hit]] = hit
    return _Run(V, F, oid, size == 1, rep, d_in, sweeps, skipped)


def _input_defects(F0, n0, lab, seam, slab_counts, defects):
    """The input's edge defects, from the slabs' own counts where that is exact.

    A slab sees every edge of the input once, except the edges cut by the
    seam: an edge between two seam vertices whose two faces lie in
    different slabs is open in both. So the input is closed, manifold and
    oriented exactly when no slab has a non-manifold or misoriented edge,
    every edge between seam vertices has one face each way round, and the
    slabs' open edges are twice the cut ones. Otherwise (rare: decimation
    inputs are mostly closed surfaces) the whole input is counted.
    """
    counts = np.sum(np.array(slab_counts, dtype=np.int64), axis=0)
    if counts[1] == 0 and counts[2] == 0:
        a, b, r = _seam_half_edges(F0, seam, lab)
        key = np.minimum(a, b) * np.int64(n0) + np.maximum(a, b)
        order = np.argsort(key, kind="stable")
        key, fwd, r = key[order], (a < b)[order], r[order]
        if key.size % 2 == 0 and (key[0::2] == key[1::2]).all() and (fwd[0::2] != fwd[1::2]).all() \
                and (key.size < 4 or (key[2::2] != key[1:-1:2]).all()):
            cut = int(np.count_nonzero(r[0::2] != r[1::2]))
            if counts[0] == 2 * cut:
                return _Defects(0, 0, 0, 0)
    return defects(F0, n0)


def _seam_half_edges(F, seam, lab):
    """The directed edges between two seam vertices, with the slab of their face: ``(a, b, slab)``."""
    F = np.ascontiguousarray(F, dtype=np.int64)
    seam8 = np.ascontiguousarray(seam, dtype=np.bool_).view(np.uint8)
    k = int(_dsp_seam_count(F, F.shape[0], seam8))
    a, b, r = (np.empty(k, np.int64) for _ in range(3))
    _dsp_seam_fill(F, F.shape[0], seam8, np.ascontiguousarray(lab, dtype=np.int64), a, b, r)
    return a, b, r


def _shares(alive: list[int], excess: int) -> list[int]:
    """Face counts to stop at, removing ``excess`` faces in proportion to ``alive`` (largest remainders)."""
    total = sum(alive)
    want = [excess * a / total for a in alive]
    take = [int(math.floor(w)) for w in want]
    for r in sorted(range(len(alive)), key=lambda r: take[r] - want[r])[:excess - sum(take)]:
        take[r] += 1
    return [a - t for a, t in zip(alive, take)]


def _workers() -> int:
    """Threads for the slabs: :func:`mcube.native.threads` (what a batch worker is given), at most one per slab."""
    return max(1, min(REGIONS, threads()))


def _each(fn, items: list) -> list:
    """``[fn(x) for x in items]``, the items spread over :func:`_workers` threads (the GIL is
    released in the kernels); the results do not depend on the number of threads."""
    parts = parallel(lambda a, b: [fn(x) for x in items[a:b]], len(items), chunks=_workers())
    return [y for part in parts for y in part]


def _face_slabs(V, F, k):
    """Slab of each face: ``k`` equal-count slabs of face centroids along the longest axis."""
    return _face_slabs_and_centroids(V, F, k)[0]


def _face_slabs_and_centroids(V, F, k):
    """:func:`_face_slabs`, and the :func:`_centroid_sums` (with axis and span) it cut by."""
    c, axis, span = _centroid_sums(V, F)
    # quantiles of a strided sample: balanced to a fraction of a percent, 20x cheaper than sorting all
    step = max(1, c.shape[0] // 65536)
    sample = np.sort(c[::step])
    cuts = sample[[int(math.floor(i * sample.size / k)) for i in range(1, k)]]
    return _slab_labels(c, cuts), (c, axis, span)


def _centroid_sums(V, F):
    """Three times each face's centroid coordinate along the axis of V's longest extent,
    that axis, and the largest extent of a face along it."""
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    c = np.empty(F.shape[0])
    axis, span = np.zeros(1, np.int64), np.zeros(1)
    _dsp_centroid_sums(V, V.shape[0], F, F.shape[0], c, axis, span)
    return c, int(axis[0]), float(span[0])


def _slab_labels(c, cuts):
    """``searchsorted(cuts, c, side="right")`` for a few sorted cuts."""
    c = np.ascontiguousarray(c, dtype=np.float64)
    cuts = np.ascontiguousarray(cuts, dtype=np.float64)
    lab = np.empty(c.shape[0], np.int64)
    _dsp_slab_labels(c, c.shape[0], cuts, cuts.shape[0], lab)
    return lab


def _near_band(V0, vmap_b, centroids):
    """Input faces that can have a corner in the band (ascending): those whose
    centroid lies within a face's extent of the band's input vertices along
    the cut axis. The band's cluster quadrics then sum the same faces in the
    same order as over all faces (17 -> 3 ms on the pancreas bone)."""
    c, axis, span = centroids
    x = V0[vmap_b >= 0, axis]
    if x.size == 0:
        return np.zeros(0, dtype=np.int64)
    slack = 2.0 * span + 1e-9 * (abs(float(x.min())) + abs(float(x.max())) + span)  # (rounding of the sums)
    return np.flatnonzero((c >= 3.0 * float(x.min()) - slack) & (c <= 3.0 * float(x.max()) + slack))


def _used(F, n):
    used = np.zeros(n, dtype=bool)
    used[F.ravel()] = True
    return used


def _popcount_gt1(vmask):
    """More than one slab bit set (the seam)."""
    return (vmask & (vmask - np.uint32(1))) != 0


def _vertex_slabs(F, lab, n):
    """Per vertex, one bit per slab using it (uint32)."""
    F = np.ascontiguousarray(F, dtype=np.int64)
    vmask = np.zeros(int(n), np.uint32)
    _dsp_vertex_slabs(F, F.shape[0], np.ascontiguousarray(lab, dtype=np.int64), vmask)
    return vmask


def _slab_kernel(V, F, lab, vmask, r, locked, Q0):
    """Slab ``r`` as a mesh of its own: ``(ids, V, F, locked, Q0)``, the seam locked.

    ``Q0``: per-vertex quadrics (one row per vertex of ``V``), or an empty
    array (the slab's is then empty too).
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    lab = np.ascontiguousarray(lab, dtype=np.int64)
    vmask = np.ascontiguousarray(vmask, dtype=np.uint32)
    n, m = V.shape[0], F.shape[0]
    sizes = np.zeros(2, np.int64)
    _dsp_slab_sizes(vmask, n, lab, m, int(r), sizes)
    k, mr = int(sizes[0]), int(sizes[1])
    with_q = Q0.shape[0] == n
    Q0 = np.ascontiguousarray(Q0, dtype=np.float64) if with_q else np.zeros((1, 10))
    ids, Vr, Fr = np.empty(k, np.int64), np.empty((k, 3)), np.empty((mr, 3), np.int64)
    lockr, Qr = np.empty(k, np.bool_), np.empty((k if with_q else 0, 10))
    if _dsp_slab(V, n, F, m, lab, vmask, int(r), np.ascontiguousarray(locked, dtype=np.bool_).view(np.uint8),
                 Q0, int(with_q), ids, Vr, Fr, lockr.view(np.uint8), Qr if with_q else np.zeros((1, 10))):
        raise MemoryError("decimation: out of memory")
    return ids, Vr, Fr, lockr, Qr


def _band_kernel(F, core, n, rings):
    """Faces within ``rings`` rings of the ``core`` vertices, and the band's rim.

    The rim is the band's vertices that a face outside the band also uses:
    they stay where they are, so the band fits back into the rest.
    """
    F = np.ascontiguousarray(F, dtype=np.int64)
    band, rim = np.zeros(F.shape[0], np.bool_), np.zeros(int(n), np.bool_)
    if _dsp_band(F, F.shape[0], np.ascontiguousarray(core, dtype=np.bool_).view(np.uint8), int(n), int(rings),
                 band.view(np.uint8), rim.view(np.uint8)):
        raise MemoryError("decimation: out of memory")
    return band, rim
