"""Quadric decimation that never tears a closed, manifold surface.

The scheme is Sven Forstmann's Fast-Quadric-Mesh-Simplification (the engine
inside fast-simplification): per-vertex plane quadrics, for every edge the
error at its optimal position (endpoint or midpoint when the quadric is
singular or both ends are on a border), and sweeps with a growing error
threshold ``1e-9 * (it + 3) ** aggressiveness`` that collapse every edge
under it in face order, a collapse making its neighbourhood wait for the
next sweep. It is fast, but it contracts edges whose endpoints share a third
neighbour, which pinches the surface into non-manifold edges and "pillows".
Measured on the 847 k-face bone surface of ../shared/data/ct-pancreas at iso
300 (closed and manifold going in): 438 non-manifold edges at 50 %
reduction, 1775 at 90 %.

Here the same sweeps run in C kernels on our own connectivity
(:mod:`mcube.stages.collapse`, ``native/decimate.c``), and
every collapse must pass, besides fast-simplification's fold and sliver
tests (each moved face within ~78 degrees of its original normal, no angle
at the new vertex under ~2.6 degrees):

* the link condition (the endpoints share exactly the neighbours opposite the
  edge) - this is what keeps the surface 2-manifold;
* border rules: no interior edge joining two border vertices, no vertex left
  with fewer than three neighbours (a tetrahedron would become a pillow);
* turn tests: no moved face turns by more than 60 degrees in one collapse,
  nor ends up more than 52 degrees from its original normal
  (fast-simplification allows 78 from the original, in any number of steps;
  such swings are what make thin bone cross itself);
* frozen vertices (and the ends of non-manifold input edges) never move.

When nothing is refused the result is fast-simplification's, vertex for
vertex (on one thread: large meshes differ along the seam of their slabs,
see below). Refused collapses simply wait for a later sweep (the threshold keeps
growing), so the target is met unless no legal collapse is left; a refused
edge is not tried again until a collapse changes something around it (the
outcome would be the same). Tetrahedral specks are set aside for good. The output
topology is checked; a mesh with more defects than the input is never
returned (the input is, with a warning).

Meshes of :data:`~mcube.stages.decimate_split.MIN_FACES` faces and more are
decimated in two slabs at once, with the same sweeps in step, then the band
along their seam (:mod:`mcube.stages.decimate_split`): on the smoothed
pancreas bone (848 k faces, 2 cores) 0.79 -> 0.62 s at 50 % and 1.27 ->
0.82 s at 90 %, the same maximum deviation and the mean within 1 % of the
serial run's. Smaller meshes take the serial kernel alone.

``max_error_mm`` bounds the decimation where it matters, not globally: no
collapse may raise its quadric error (the sum of squared distances to the
input planes it stands for) above ``(QUADRIC_SLACK * max_error_mm)^2``, so
the sweeps stop at features and run on over flat and gently curved surface;
then every face is measured both ways (exact distances on dense samples,
:class:`mcube.mesh.bounds.FaceErrors`) and the collapses around the faces
still over the bound are undone in place (:func:`_within_bound`), until
none is. Measured on the smoothed pancreas bone at 0.2 mm (asked 80 %):
bisecting one global face count reached 9.6 % in 80 s; this reaches 59 % in
6 s (slack 1.5: 53 %, 3: 53 % with far more undone, 5: 14 %).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..model import Mesh

from . import decimate_split
from .collapse import _Defects, _defects, _Run, _run, plane_quadrics

log = logging.getLogger("mcube")

#: Largest reduction tried when only ``max_error_mm`` is given.
MAX_AUTO_REDUCTION = 0.99
#: With ``max_error_mm``, no collapse's quadric error above ``(QUADRIC_SLACK * max_error_mm)^2`` (module docs).
QUADRIC_SLACK = 2.0


@dataclass
class DecimationResult:
    """What :func:`decimate` did.

    Attributes
    ----------
    mesh : Mesh
        The decimated mesh (closed and manifold whenever the input was).
    faces_in, faces_out, target_faces : int
    reduction : float
        Achieved fraction of faces removed, ``1 - faces_out / faces_in``.
    max_error_mm : float or None
        Two-sided distance between input and output measured on dense
        samples, when ``max_error_mm`` was asked for.
    rounds : int
        Threshold sweeps run.
    skipped_collapses : int
        Collapse attempts that fast-simplification's own tests allow and the
        safety tests (link condition, border rules, turn, frozen)
        refused; an edge refused in several sweeps counts each time.
    warnings : list of str
        One-line, user-facing notes (target not reached, input not manifold).
    vertex_map : ndarray of int64
        For each input vertex, the output vertex it was merged into; -1 for
        input vertices no face uses.
    """

    mesh: Mesh
    faces_in: int
    faces_out: int
    target_faces: int
    reduction: float
    max_error_mm: float | None = None
    rounds: int = 0
    skipped_collapses: int = 0
    warnings: list[str] = field(default_factory=list)
    vertex_map: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def as_dict(self) -> dict:
        """Report-ready summary (no mesh)."""
        return {
            "faces_in": self.faces_in,
            "faces_out": self.faces_out,
            "target_faces": self.target_faces,
            "reduction": round(self.reduction, 6),
            "max_error_mm": None if self.max_error_mm is None else round(self.max_error_mm, 6),
            "rounds": self.rounds,
            "skipped_collapses": self.skipped_collapses,
            "warnings": list(self.warnings),
        }


# ----------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------


def decimate(
    mesh: Mesh,
    *,
    reduction: float = 0.0,
    target_faces: int | None = None,
    max_error_mm: float | None = None,
    aggressiveness: float = 7.0,
    frozen: np.ndarray | None = None,
    quadrics: np.ndarray | None = None,
    verify: bool = True,
) -> DecimationResult:
    """Quadric edge-collapse decimation that keeps a closed mesh closed and manifold.

    Parameters
    ----------
    mesh : Mesh
    reduction : float, default 0.0
        Fraction of faces to remove, in ``[0, 1)`` (VTK's TargetReduction:
        0.9 leaves 10 % of the faces).
    target_faces : int, optional
        Number of faces to reduce to; takes precedence over ``reduction``.
    max_error_mm : float, optional
        Keep the two-sided distance between input and output within this
        (exact distances at samples no farther apart than about one input
        edge; see the module docs): collapses stop at features and are undone
        where the measured surface would still exceed it. Alone, reduces as far
        as this allows (up to 99 %); with a face target, stops at whichever
        comes first.
    aggressiveness : float, default 7.0
        fast-simplification's ``agg``: lower is slower and more careful.
    frozen : array of bool, optional
        One flag per input vertex: flagged vertices neither move nor merge,
        so faces whose three corners are all frozen come out unchanged.
    quadrics : ndarray (N, 10), optional
        Per-vertex error quadrics to start from instead of the input's own
        planes, from :func:`cluster_quadrics`: decimating an already
        decimated mesh further then still measures against the original
        surface (fresh quadrics forget it and shave off thin protrusions).
    verify : bool, default True
        Count the output's edge defects and return the input instead if it
        has more than the input had (never seen: every collapse is checked).
        ``False`` is for callers that check the result anyway, like
        :func:`mcube.stages.guard.smooth_and_decimate`, whose print-readiness
        check would find such a mesh and replace it (0.05 s on 424 k faces).

    Returns
    -------
    DecimationResult
        ``.mesh`` (label, name, colour and space carried over), the achieved
        reduction, warnings and ``.vertex_map``. The mesh is never torn: when
        the input is closed and manifold, so is the output; otherwise no
        defect count (open, non-manifold or misoriented edges, non-manifold
        vertices) grows.

    Raises
    ------
    UsageError
        Reduction outside ``[0, 1)``, non-positive ``target_faces`` or
        ``max_error_mm``, a ``frozen`` mask of the wrong length.
    """
    if not (0.0 <= float(reduction) < 1.0) or not math.isfinite(float(reduction)):
        raise UsageError(f"--decimate must be in [0, 1) (fraction of faces removed), got {reduction}")
    if target_faces is not None and int(target_faces) < 4:
        raise UsageError(f"--target-faces must be at least 4, got {target_faces}")
    if max_error_mm is not None and not (float(max_error_mm) > 0 and math.isfinite(float(max_error_mm))):
        raise UsageError(f"--max-error must be a positive distance in mm, got {max_error_mm}")
    if frozen is not None:
        frozen = np.asarray(frozen, dtype=bool).ravel()
        if frozen.shape[0] != mesh.n_vertices:
            raise UsageError(f"frozen mask has {frozen.shape[0]} entries for {mesh.n_vertices} vertices")

    n_in = mesh.n_faces
    if target_faces is not None:
        target = min(int(target_faces), n_in)
    elif reduction > 0:
        target = int(round((1.0 - float(reduction)) * n_in))
    elif max_error_mm is not None:
        target = int(round((1.0 - MAX_AUTO_REDUCTION) * n_in))
    else:
        target = n_in
    target = max(target, 4)
    warnings: list[str] = []
    center = mesh.vertices.mean(axis=0) if mesh.n_vertices else np.zeros(3)

    def result(V, F, vmap, sweeps=0, skipped=0, err=None, run=None):
        V = V + center
        if run is not None:
            # vertices that absorbed nothing have not moved: bit for bit
            V[run.single] = mesh.vertices[kept[run.oid[run.single]]]
        out = mesh.copy_with(vertices=V, faces=F, normals=_normals_like(mesh, V, F))
        red = 1.0 - F.shape[0] / n_in if n_in else 0.0
        return DecimationResult(out, n_in, int(F.shape[0]), int(target), red, err, sweeps, skipped, warnings, vmap)

    if n_in == 0 or target >= n_in:
        return result(mesh.vertices - center, mesh.faces, np.arange(mesh.n_vertices, dtype=np.int64))

    # Centred coordinates: patient-space meshes sit hundreds of mm from the
    # origin, and the quadrics' d^2 terms would eat the digits otherwise.
    V0 = np.ascontiguousarray(mesh.vertices - center, dtype=np.float64)
    F0 = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    V0, F0, kept = _compact(V0, F0)  # unused vertices would only cost time
    n0 = V0.shape[0]
    locked = np.zeros(n0, dtype=bool) if frozen is None else np.ascontiguousarray(frozen[kept])

    def vertex_map(run):
        vm = np.full(mesh.n_vertices, -1, dtype=np.int64)
        vm[kept] = run.rep
        return vm

    err = None
    Q0 = None
    if quadrics is not None:
        quadrics = np.asarray(quadrics, dtype=np.float64)
        if quadrics.shape != (mesh.n_vertices, 10):
            raise UsageError(f"quadrics must have shape ({mesh.n_vertices}, 10), got {quadrics.shape}")
        Q0 = np.ascontiguousarray(quadrics[kept])
    split = decimate_split
    # With a bound, no collapse may put its vertex farther than the bound from
    # the input planes it stands for (its quadric error); what the planes do
    # not see (a vertex sliding along a plane past the surface's edge) is
    # measured and undone afterwards.
    cap2 = 0.0 if max_error_mm is None else (QUADRIC_SLACK * float(max_error_mm)) ** 2
    if F0.shape[0] >= split.MIN_FACES and split.REGIONS > 1:
        run = split.split_run(V0, F0, locked, target, float(aggressiveness), Q0, _run, _defects, cap2)
    else:
        run = _run(V0, F0, locked, target, float(aggressiveness), Q0, max_err2=cap2)
    if max_error_mm is not None:
        # Output samples about one input edge apart (a voxel or so): as dense
        # as the input surface itself.
        spacing = float(np.median(np.linalg.norm(V0[F0[:, 1]] - V0[F0[:, 0]], axis=1)))
        run, err, undone = _within_bound(V0, F0, run, float(max_error_mm), spacing)
        if run is None:
            warnings.insert(0, f"decimation could not stay within {max_error_mm:g} mm; the mesh was left undecimated")
            run, err = _Run.identity(V0, F0, _defects(F0, n0)), 0.0
        elif undone:
            warnings.insert(0, f"decimation reached {1 - run.F.shape[0] / n_in:.1%} reduction: it was undone around "
                               f"{undone} input vertices to stay within {max_error_mm:g} mm of its input")
    d_in = run.defects_in  # (its non-manifold vertices are not counted: see below)
    if d_in.boundary or d_in.nonmanifold_edges or d_in.misoriented:
        warnings.insert(0, f"decimation input is not closed, manifold and oriented ({d_in.boundary} open, "
                           f"{d_in.nonmanifold_edges} non-manifold, {d_in.misoriented} misoriented edges); "
                           "those edges are kept as they are")
    d_out = _defects(run.F, run.V.shape[0]) if run.sweeps and verify else _Defects(0, 0, 0, 0)
    torn = d_out != _Defects(0, 0, 0, 0) and not d_out.not_worse_than(_defects(F0, n0))
    if torn:
        # Never expected (every collapse is checked), never returned either.
        log.debug("decimation result failed its topology check: %s", d_out)
        run = _Run.identity(V0, F0, d_in)
    V, F = run.V, run.F
    if F.shape[0] > target * 1.01 + 2 and (max_error_mm is None or torn):
        reached = 1.0 - F.shape[0] / n_in
        asked = 1.0 - target / n_in
        msg = f"decimation stopped at {reached:.1%} reduction (asked {asked:.1%}) to keep the surface closed and manifold"
        # A closed component cannot go below a tetrahedron without vanishing.
        if F.shape[0]:
            from ..mesh.topology import face_components

            _, lab = face_components(F, V.shape[0])
            n_tet = int(np.count_nonzero(np.bincount(lab) == 4))
            if n_tet:
                msg += f"; {n_tet} specks are down to 4 faces (remove them with --min-volume)"
        warnings.append(msg)
    for w in warnings:  # the caller reports them (an attempt the guard discards must not)
        log.debug("decimation: %s", w)
    return result(V, F, vertex_map(run), run.sweeps, run.skipped, err, run)


def cluster_quadrics(source: Mesh, vertex_map: np.ndarray, mesh: Mesh) -> np.ndarray:
    """The plane quadrics of ``source`` summed per vertex of ``mesh`` (for :func:`decimate`'s ``quadrics``).

    ``vertex_map``: source vertex -> ``mesh`` vertex (``DecimationResult.vertex_map``,
    or a composition of them); every source face adds its unit plane to its
    three corners' images, with the collapse kernel's own plane and in its
    order (so with the identity map these are its quadrics, bit for bit).
    Expressed about ``mesh.vertices.mean(axis=0)``, the frame :func:`decimate` works in.
    """
    center = mesh.vertices.mean(axis=0) if mesh.n_vertices else np.zeros(3)
    V = np.ascontiguousarray(source.vertices - center, dtype=np.float64)
    F = np.ascontiguousarray(source.faces, dtype=np.int64)
    vm = np.ascontiguousarray(vertex_map, dtype=np.int64)
    return plane_quadrics(V, F, vm, mesh.n_vertices)


#: Rounds of local undoing in :func:`_within_bound` before the input is kept as it is.
MAX_BOUND_ROUNDS = 12


def _within_bound(V0, F0, run: _Run, max_error: float, spacing: float):
    """Undo ``run``'s collapses wherever its surface is more than ``max_error`` from the input.

    Measures every face both ways (:class:`~mcube.mesh.bounds.FaceErrors`:
    exact distances on dense samples), puts the
    input surface back around the faces over the bound (and one ring of
    input faces around them: :func:`mcube.stages.splice.splice`), measures
    only the faces that changed, and repeats until nothing is over. The rest
    of the surface keeps its decimation, so one thin feature no longer holds
    the whole mesh back (a bisection on one global face count reached 9.6 %
    on the pancreas bone at 0.2 mm, this 70 %+).

    Returns ``(run, error, vertices put back)``, or ``(None, None, 0)`` when
    the rounds run out.
    """
    from ..mesh.bounds import FaceErrors
    from ..mesh.topology import any_corner, grow
    from .splice import splice

    n0 = V0.shape[0]
    fe = FaceErrors(V0, F0, spacing)
    source = Mesh(V0, F0)
    err_a, err_b = fe.errors(run.V, run.F, np.ones(F0.shape[0], bool), np.ones(run.F.shape[0], bool))
    undone = np.zeros(n0, dtype=bool)
    for _ in range(MAX_BOUND_ROUNDS):
        over_a, over_b = err_a > max_error, err_b > max_error
        if not (over_a.any() or over_b.any()):
            worst = max(float(err_a.max(initial=0.0)), float(err_b.max(initial=0.0)))
            return run, worst, int(undone.sum())
        region = np.zeros(n0, dtype=bool)
        region[F0[over_a].ravel()] = True
        bad_b = np.zeros(run.V.shape[0], dtype=bool)
        bad_b[run.F[over_b].ravel()] = True
        region |= (run.rep >= 0) & bad_b[np.maximum(run.rep, 0)]
        region = grow(region, F0, 1)
        sp = splice(source, Mesh(run.V, run.F), run.rep, region)
        undone |= sp.split
        old = sp.old_vertex
        keep = old >= 0
        oid = np.where(keep, run.oid[np.maximum(old, 0)], -1)
        oid[~keep] = np.flatnonzero(sp.split)
        single = np.where(keep, run.single[np.maximum(old, 0)], True)
        run = _Run(sp.mesh.vertices, sp.mesh.faces, oid, single, sp.vertex_map, run.defects_in, run.sweeps,
                   run.skipped)
        # what changed: the new faces, and the input faces mapped onto their vertices
        touched = np.zeros(run.V.shape[0], dtype=bool)
        touched[run.F[sp.changed].ravel()] = True
        a_mask = any_corner((run.rep >= 0) & touched[np.maximum(run.rep, 0)], F0)
        new_a, new_b = fe.errors(run.V, run.F, a_mask, sp.changed)
        err_b_next = np.zeros(run.F.shape[0])
        kept = sp.kept_faces >= 0
        err_b_next[sp.kept_faces[kept]] = err_b[kept]
        err_b = np.where(sp.changed, new_b, err_b_next)
        err_a = np.where(a_mask, new_a, err_a)
    return None, None, 0


def _compact(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop unused vertices; also returns the kept vertices' input ids."""
    used = np.zeros(V.shape[0], dtype=bool)
    used[F.ravel()] = True
    if used.all():
        return V, F, np.arange(V.shape[0])
    remap = np.cumsum(used) - 1
    return V[used], remap[F], np.flatnonzero(used)


def _normals_like(mesh: Mesh, V: np.ndarray, F: np.ndarray):
    """Recompute per-vertex normals only when the input carried them."""
    if mesh.normals is None:
        return None
    from ..mesh.normals import vertex_normals

    return vertex_normals(V, F)
