"""The collapse core of mcube's decimation: one mesh's safe edge collapses, sweep by sweep.

:mod:`mcube.stages.decimate` runs one :class:`Collapse` to its target
(:func:`_run`); :mod:`mcube.stages.decimate_split` sweeps several at once,
one per slab and thread, with the same thresholds in step. Both build on
this module, which knows nothing of either.

The work is done by the C kernels of ``native/decimate.c`` (``dec_init``,
``dec_sweep``): the state they update lives in NumPy arrays allocated here
and described to C by one :class:`_State` structure, so a sweep is a single
foreign call (20-40 per decimation) that releases the GIL, and any number of
states can be swept on different threads. The kernels compute quadrics,
errors and positions with fast-simplification's formulas in its operation
order: when no collapse is refused, the result is fast-simplification's,
vertex for vertex.
"""
from __future__ import annotations

import ctypes
import logging
import math
from dataclasses import dataclass

import numpy as np

from ..mesh.topology import largest_span
from ..native import F64, I64, i64, kernel

log = logging.getLogger("mcube")

#: Threshold sweeps at most (fast-simplification's limit).
MAX_SWEEPS = 100
#: No collapse may turn a moved face by more than this (degrees) ...
MAX_TURN_DEG = 60.0
#: ... nor leave it turned by more than this from its original normal
#: (fast-simplification allows 78.5). Measured on the smoothed pancreas bone
#: at 90 %: crossing face pairs 510 with neither test, 424 with the turn
#: test, 283 with both (input: 36). Stricter pairs cross less (45/46
#: degrees: 187) but cost volume on small noisy shapes (tests/test_decimate.py).
MAX_FOLD_DEG = 52.0


class _State(ctypes.Structure):
    """``DecState`` of ``native/decimate.c``: sizes and the addresses of the state's arrays (same order)."""

    _fields_ = [("n", ctypes.c_int64), ("m", ctypes.c_int64), ("cap", ctypes.c_int64)] + [
        (name, ctypes.c_void_p) for name in (
            "V", "F", "Q", "err", "falive", "vstart", "vcount", "refs", "border", "locked", "dirty", "reasons",
            "mark", "emark", "ebuf", "act", "stuck", "vtime", "rtime", "head", "tail", "nxt0", "st")]


_STATE = ctypes.POINTER(_State)
_dec_init = kernel("dec_init", [_STATE, ctypes.c_int, I64], ctypes.c_int)
_dec_sweep = kernel("dec_sweep", [_STATE, i64, ctypes.c_double, i64, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                                  ctypes.c_double], ctypes.c_int)
_dec_cluster_rep = kernel("dec_cluster_rep", [I64, I64, i64, I64, i64, I64])
_dec_cluster_quadrics = kernel("dec_cluster_quadrics", [F64, I64, i64, I64, F64])

#: dtype of each array of the state (flags are one byte: bool)
_DTYPES = {
    "V": np.float64, "F": np.int32, "Q": np.float64, "err": np.float64, "falive": np.bool_,
    "vstart": np.int32, "vcount": np.int32, "refs": np.int32, "border": np.bool_, "locked": np.bool_,
    "dirty": np.bool_, "reasons": np.int64, "mark": np.int32, "emark": np.int32, "ebuf": np.float64,
    "act": np.int32, "stuck": np.bool_, "vtime": np.int32, "rtime": np.int32, "head": np.int64,
    "tail": np.int64, "nxt0": np.int64, "st": np.int64,
}


def plane_quadrics(V: np.ndarray, F: np.ndarray, vmap: np.ndarray, n_out: int) -> np.ndarray:
    """Each face's plane quadric added to the images ``vmap`` (-1: none) of its corners, in face order.

    The collapse kernel's own plane and summation order, so with the
    identity map these are the quadrics it starts from, bit for bit.
    ``V`` float64 (N, 3), ``F`` int64 (M, 3), ``vmap`` int64 (N,).
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64).reshape(-1, 3)
    vmap = np.ascontiguousarray(vmap, dtype=np.int64)
    Q = np.zeros((int(n_out), 10))
    _dec_cluster_quadrics(V, F, F.shape[0], vmap, Q)
    return Q


@dataclass
class _Run:
    """One decimation: the compacted mesh and which input vertices each vertex carries.

    ``oid``: a vertex's id in the (compacted) input (for a merged vertex,
    one of its cluster's); ``single``: the vertex absorbed nothing (it has
    not moved); ``rep``: input vertex -> output vertex.
    """

    V: np.ndarray
    F: np.ndarray
    oid: np.ndarray
    single: np.ndarray
    rep: np.ndarray
    defects_in: "_Defects"
    sweeps: int = 0
    skipped: int = 0

    @classmethod
    def identity(cls, V0, F0, defects_in) -> "_Run":
        ids = np.arange(V0.shape[0], dtype=np.int64)
        return cls(V0, F0, ids, np.ones(V0.shape[0], dtype=bool), ids, defects_in)


@dataclass(frozen=True)
class _Defects:
    boundary: int
    nonmanifold_edges: int
    misoriented: int
    nonmanifold_vertices: int

    def not_worse_than(self, other: "_Defects") -> bool:
        return (
            self.boundary <= other.boundary
            and self.nonmanifold_edges <= other.nonmanifold_edges
            and self.misoriented <= other.misoriented
            and self.nonmanifold_vertices <= other.nonmanifold_vertices
        )


def _defects(F: np.ndarray, nv: int) -> _Defects:
    """The counts of :func:`mcube.mesh.check.topology_counts`: open, non-manifold and
    misoriented edges, non-manifold vertices."""
    if F.size == 0:
        return _Defects(0, 0, 0, 0)
    from ..mesh.check import topology_counts

    c = topology_counts(F, int(nv))
    return _Defects(c.boundary_edges, c.nonmanifold_edges, c.misoriented_edges, c.nonmanifold_vertices)


def min_face_n2(V0: np.ndarray) -> float:
    """The kernel's ``min_n2`` for a mesh: 1000 times the area below which
    :func:`mcube.mesh.topology.degenerate_faces` calls a face degenerate, squared twice."""
    scale = largest_span(V0) if V0.shape[0] else 1.0
    return (1e-9 * scale * scale) ** 2


def _angles() -> tuple[float, float]:
    return math.cos(math.radians(MAX_FOLD_DEG)) ** 2, math.cos(math.radians(MAX_TURN_DEG)) ** 2


def _run(V0, F0, frozen, target, agg, Q0=None, min_n2=None, max_err2=0.0) -> _Run:
    """Decimate copies of the (compacted, centred) input to ``target`` faces.

    ``defects_in`` of the result: the input's edge defects (non-manifold
    vertices not counted). ``max_err2`` > 0: no collapse whose quadric error
    exceeds it (the run may then stop short of the target).
    """
    c = Collapse(V0, F0, frozen, agg, Q0, min_n2, max_err2=max_err2)
    for it in range(MAX_SWEEPS):
        if c.alive <= target or not c.sweep(it, target):
            break
    return c.finish()


class Collapse:
    """One mesh's collapse state, swept one threshold at a time.

    :func:`_run` sweeps one to its target; :mod:`mcube.stages.decimate_split`
    drives several in step, each on its own thread (a sweep is one C call,
    which releases the GIL).

    ``V0`` (N, 3) float64 and ``F0`` (M, 3) int64: the compacted, centred
    mesh (worked on in place with ``copy=False``); ``frozen``: per vertex,
    never moves nor merges; ``Q0``: per-vertex quadrics to start from
    (default: the faces' planes); ``min_n2``: see :func:`min_face_n2`.
    ``counts``: the input's open, non-manifold and misoriented edges (and a 0).
    """

    def __init__(self, V0, F0, frozen, agg, Q0=None, min_n2=None, copy=True, max_err2=0.0):
        n, m = V0.shape[0], F0.shape[0]
        self.max_err2 = float(max_err2)
        if copy:
            V0, F0 = np.array(V0, dtype=np.float64, order="C"), np.array(F0, dtype=np.int64, order="C")
        self.V = np.ascontiguousarray(V0, dtype=np.float64)  # worked on in place
        self._F64 = np.ascontiguousarray(F0, dtype=np.int64)
        self.agg = float(agg)
        self.min_n2 = min_face_n2(self.V) if min_n2 is None else float(min_n2)
        # the reference array grows as collapses append the merged vertex's
        # faces; compacted when full
        cap = 2 * 3 * m + 1024
        a = {
            "V": self.V, "F": self._F64.astype(np.int32),
            "Q": np.empty((n, 10)) if Q0 is None else np.array(Q0, dtype=np.float64, order="C"),
            "err": np.empty((m, 8)), "falive": np.empty(m, np.bool_),
            "vstart": np.empty(n, np.int32), "vcount": np.empty(n, np.int32), "refs": np.empty(cap, np.int32),
            "border": np.empty(n, np.bool_), "locked": np.array(frozen, dtype=np.bool_, order="C"),
            "dirty": np.zeros(m, np.bool_), "reasons": np.zeros(7, np.int64),
            "mark": np.zeros(n, np.int32), "emark": np.zeros(n, np.int32), "ebuf": np.empty(n),
            # faces still worth visiting, in face order (the order of the sweeps)
            "act": np.arange(m, dtype=np.int32), "stuck": np.zeros(m, np.bool_),
            "vtime": np.zeros(n, np.int32), "rtime": np.zeros((m, 3), np.int32),
            "head": np.arange(n, dtype=np.int64), "tail": np.arange(n, dtype=np.int64),
            "nxt0": np.full(n, -1, dtype=np.int64),
            # used references, the two stamps, faces alive, faces still visited, the clock, the capacity
            "st": np.array([0, 0, 0, m, m, 1, cap, 0], dtype=np.int64),
        }
        shapes = {"V": (n, 3), "F": (m, 3), "Q": (n, 10), "locked": (n,)}
        for name, arr in a.items():  # the C side trusts these
            if arr.dtype != _DTYPES[name] or not arr.flags.c_contiguous or arr.shape != shapes.get(name, arr.shape):
                raise ValueError(f"decimation state: {name} has the wrong shape or type")
        self.arrays = a
        self.state = _State(n, m, cap, **{name: arr.ctypes.data for name, arr in a.items()})
        self.counts = np.zeros(4, np.int64)
        if _dec_init(ctypes.byref(self.state), int(Q0 is not None), self.counts):
            raise MemoryError("decimation: out of memory")
        self.F = a["F"]
        self.sweeps = 0

    @property
    def alive(self) -> int:
        """Faces left."""
        return int(self.arrays["st"][3])

    def sweep(self, it: int, stop_at: int) -> bool:
        """Threshold sweep ``it``, stopping once ``stop_at`` faces are left; False: nothing more to do."""
        self.sweeps = it + 1
        return bool(_dec_sweep(ctypes.byref(self.state), int(it), self.agg, int(stop_at), *_angles(), self.min_n2,
                               self.max_err2))

    def finish(self) -> _Run:
        """The result; the state is let go (a third of the input's size in memory, per face)."""
        a = self.arrays
        self._F64[:, :] = a["F"]
        run = _finish(self.V, self._F64, a["falive"], a["reasons"], self.sweeps, self.counts, a["head"], a["tail"],
                      a["nxt0"])
        self.V = self.F = self._F64 = self.arrays = self.state = None
        return run


def _finish(V, F, falive, reasons, sweeps, counts, head, tail, nxt0) -> _Run:
    """The :class:`_Run` of a finished collapse state (working copies ``V``, ``F``)."""
    n0 = V.shape[0]
    d_in = _Defects(*[int(c) for c in counts])
    if reasons[1:].any():
        log.debug("decimation refusals: locked %d, edge %d, link %d, border %d, turn %d, nan %d",
                  *[int(x) for x in reasons[:6]])
    Fk = F[falive]
    used = np.zeros(n0, dtype=bool)
    used[Fk.ravel()] = True
    remap = np.cumsum(used) - 1
    oid = np.flatnonzero(used)
    h, t = np.ascontiguousarray(head[used]), np.ascontiguousarray(tail[used])
    rep = np.empty(n0, dtype=np.int64)
    _dec_cluster_rep(h, t, h.shape[0], nxt0, n0, rep)
    return _Run(V[used], remap[Fk], oid, h == t, rep, d_in, int(sweeps), int(reasons.sum()))
