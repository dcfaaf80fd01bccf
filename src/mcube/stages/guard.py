"""Smoothing and decimation that never hand on a broken surface.

Taubin smoothing and quadric decimation are fast and almost always harmless,
but on thin structures they can make faces degenerate, make two sheets cross,
or turn a speck inside out. Measured on the shared pancreas CT at iso 300
(848 k faces, 1302 shells): 15 Taubin iterations made 96 degenerate faces and
36 crossing face pairs; a 50 % decimation of the smoothed surface another 10
crossings. A mesh that claims to be print-ready must have none.

Checking after every stage costs a full self-intersection test each time, so
:func:`smooth_and_decimate` checks once, at the end, and repairs locally:

1. smooth; shells whose volume collapsed (specks of a voxel or two, where the
   96 degenerate faces were) go back as extracted - same connectivity, so one
   signed volume per shell finds them - and stay out of the decimation;
2. decimate, and run the print-readiness check on the result;
3. if it found defects, map the defective output faces back to the input
   vertices merged into them (``DecimationResult.vertex_map``) and
   :func:`splice` the input surface back in around them: those collapses are
   undone in place, with no second decimation, and the next check searches
   only the new faces for intersections (``check_mesh(changed=...)``). A
   vertex comes back first at its smoothed position (most crossings are the
   decimation's), and if the damage persists, where the input had it; the
   region grows each round. Crossings that the smoothed surface already has
   around the defects (a self-intersection test of those few faces) go
   straight back to the input: no undone collapse can remove them.

Measured on the pancreas bone at 50 %: 22 crossing pairs after decimation,
17 of them the smoothing's; one round, 10 451 of 424 k vertices put back
(the specks, mostly), 424 012 faces for a target of 423 871. Recognising
the smoothing's crossings saved the second round (0.2 s); splicing costs
0.04 s where re-decimating with the region frozen cost 1.8 s.

When splicing misses the face target by more than 1 %, the sound spliced
mesh is decimated further (:func:`_top_up`: at most halving its faces each
time, with the first decimation's quadrics, repaired the same way against
it) while that gains. Reductions deeper than 85 % (:data:`CASCADE_FROM`)
start with a first pass to 15 % of the faces and go on that way. Pancreas
bone (iso 300), guard alone: 90 % -> 89.4 % print-ready in 4.4 s, 95 % ->
90.7 % in 4.0 s, where re-decimating everything with the repaired region
frozen failed its check and left 85.7 % (4.8 s) and 13.9 % (9.4 s: one pass
to 94 % had made collapse clusters so big that the first round put back
275 k of 424 k vertices); at iso 150, 95 % now gives 94.0 % where the guard
used to give up and keep the undecimated surface. When
the defects cannot be localised (they were in the input) or do not go away
in :data:`MAX_ROUNDS` rounds, the result is the input surface with a warning -
never a worse mesh than the one given.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..model import Mesh
from ..mesh.topology import any_corner, grow
from .splice import Splice, splice

log = logging.getLogger("mcube")

#: Repair rounds before giving up (each a splice and an incremental check, ~0.1 s on 424 k faces).
MAX_ROUNDS = 8
#: Further decimations of the repaired patches when the result misses its face target (see :func:`_top_up`).
MAX_TOP_UPS = 6
#: Deeper reductions start with a first pass to this fraction of the faces and go on by top-ups.
CASCADE_FROM = 0.15


@dataclass
class Guarded:
    """What :func:`smooth_and_decimate` produced."""

    mesh: Mesh
    check: object  # mcube.mesh.check.CheckResult of ``mesh``
    stages: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    restored_vertices: int = 0
    rounds: int = 0
    check_seconds: float = 0.0


class _Shells:
    """The input's face components and their volumes, computed once per guard run."""

    def __init__(self, source: Mesh):
        from ..mesh.topology import face_components
        from .clean import component_volumes

        self.n, self.face_label = face_components(source.faces, source.n_vertices)
        self.vertex_label = np.full(source.n_vertices, -1, dtype=np.int64)
        self.vertex_label[source.faces] = self.face_label[:, None]
        self.volume = component_volumes(source.vertices, source.faces, self.face_label, self.n)

    def collapsed(self, volume: np.ndarray) -> np.ndarray:
        """Shells whose volume changed sign or shrank below a quarter (a speck about to invert)."""
        return (np.sign(volume) != np.sign(self.volume)) | (np.abs(volume) < 0.25 * np.abs(self.volume))


def bad_faces(mesh: Mesh, chk, source: Mesh, vertex_map: np.ndarray | None, shells: _Shells | None = None
              ) -> np.ndarray:
    """Faces of ``mesh`` behind a failed check: degenerate, crossing, or in a flipped shell.

    A shell is flipped when its signed volume changed sign against the shell
    of ``source`` it came from (``vertex_map``: source vertex -> mesh vertex),
    or shrank below a quarter of it (a speck about to turn inside out).
    """
    from .clean import component_volumes

    f = mesh.faces
    located = getattr(chk, "bad_faces", None)  # degenerate and crossing faces (check_mesh(locate=True))
    bad = np.zeros(len(f), dtype=bool) if located is None else located.copy()
    if chk.inverted_shells:
        shells = shells or _Shells(source)
        n = shells.n
        # the source shell of each output face, through any source vertex merged into its first vertex
        rep = np.full(mesh.n_vertices, -1, dtype=np.int64)
        if vertex_map is None:
            rep = np.arange(mesh.n_vertices)
        else:
            ok = vertex_map >= 0
            rep[vertex_map[ok]] = np.nonzero(ok)[0]
        first = rep[f[:, 0]]
        shell = np.where(first >= 0, shells.vertex_label[np.maximum(first, 0)], n)  # n: not attributable
        va = component_volumes(mesh.vertices, f, shell, n + 1)
        flipped = np.append(shells.collapsed(va[:n]), False)
        bad |= flipped[shell]
    return bad


def _face_goal(decimation: dict | None, n_faces: int) -> int | None:
    """The face count a valid face-target request asks for (None otherwise: decimate validates)."""
    if not decimation or decimation.get("max_error_mm"):
        return None
    faces, reduction = decimation.get("target_faces"), decimation.get("reduction")
    if faces is not None:
        return min(int(faces), n_faces) if int(faces) >= 4 else None
    if reduction is not None and 0.0 < float(reduction) < 1.0:
        return max(int(round((1.0 - float(reduction)) * n_faces)), 4)
    return None


def _smoothing_crossings(smoothed: Mesh, region: np.ndarray) -> np.ndarray:
    """Vertices of ``smoothed`` faces near ``region`` that already cross each other (bool per vertex).

    Many crossings after decimation are the smoothing's (thin bone, two
    sheets pulled through each other) that decimation only moved: undoing
    collapses cannot remove them. Only the faces around the defects are
    tested, so this costs milliseconds.
    """
    from ..mesh.selfintersect import self_intersections

    near = grow(region, smoothed.faces, 1)
    sub = smoothed.faces[any_corner(near, smoothed.faces)]
    found = np.zeros(smoothed.n_vertices, dtype=bool)
    if len(sub) < 2:
        return found
    ids, local = np.unique(sub, return_inverse=True)
    pairs = self_intersections(smoothed.vertices[ids], local.reshape(-1, 3))
    found[ids[local.reshape(-1, 3)[pairs.ravel()].ravel()]] = True
    return found


def _moved(smoothed: Mesh, out: Mesh, region: np.ndarray) -> Splice:
    """No decimation: the same mesh with ``region`` at its ``smoothed`` (put-back) positions."""
    mesh = out.copy_with(vertices=smoothed.vertices)
    changed = any_corner(region, out.faces)
    kept = np.where(changed, -1, np.arange(out.n_faces))
    return Splice(mesh, np.arange(out.n_vertices), changed, kept, region.copy())


def _known_pairs(chk, kept_faces: np.ndarray) -> np.ndarray:
    """The earlier check's intersecting pairs between two faces that were kept, renumbered."""
    pairs = getattr(chk, "intersecting_pairs", np.zeros((0, 2), dtype=np.int64))
    p = kept_faces[pairs]
    return np.sort(p[(p >= 0).all(axis=1)], axis=1)


def _misses(n_faces: int, goal: int) -> bool:
    """More than 1 % (and two faces) above the face goal."""
    return n_faces > 1.01 * goal + 2


def _tree_order(chk, sp: "Splice"):
    """The earlier check's search-tree order carried through a splice: kept faces where they were, new ones last.

    Spares the incremental check the kd-ordering of the whole mesh (0.09 s
    on the pancreas bone); the new faces are a few local patches, so the
    tree stays tight.
    """
    old = getattr(chk, "tree_order", None)
    if old is None:
        return None
    pos = sp.kept_faces[old]
    return np.concatenate([pos[pos >= 0], np.flatnonzero(sp.changed)])


def _edge_defects(chk) -> tuple:
    return (chk.boundary_edges, chk.nonmanifold_edges, chk.nonmanifold_vertices, chk.misoriented_edges,
            chk.duplicate_faces)


def _no_worse_edges(new, old) -> bool:
    """No edge-level defect count of check ``new`` exceeds ``old``'s (a splice may only fix)."""
    return all(a <= b for a, b in zip(_edge_defects(new), _edge_defects(old)))


def _defect_region(out: Mesh, chk, source: Mesh, vertex_map: np.ndarray | None, shells, rings: int):
    """Source vertices behind ``out``'s defective faces, grown by ``rings``; None when no face is to blame."""
    bad = bad_faces(out, chk, source, vertex_map, shells)
    if not bad.any():
        return None
    hit = np.zeros(out.n_vertices, dtype=bool)
    hit[out.faces[bad].ravel()] = True
    region = hit[vertex_map] & (vertex_map >= 0) if vertex_map is not None else hit
    return grow(region, source.faces, rings)


def _stage(name: str, seconds: float, mesh: Mesh, **extra) -> dict:
    from ..mesh.measure import signed_volume

    rec = {"name": name, "seconds": round(seconds, 4), "faces": mesh.n_faces,
           "volume_mm3": signed_volume(mesh.vertices, mesh.faces)}
    rec.update(extra)
    return rec


def smooth_and_decimate(mesh: Mesh, *, smooth_iterations: int = 0, pass_band: float = 0.1,
                        decimation: dict | None = None, max_rounds: int = MAX_ROUNDS) -> Guarded:
    """Taubin-smooth and decimate ``mesh``, then verify and repair locally.

    Parameters
    ----------
    mesh : Mesh
        The extracted (and cleaned) surface; its own defects are left as they are.
    smooth_iterations : int
        Taubin lambda|mu iterations (0: no smoothing).
    pass_band : float
        Taubin pass-band frequency.
    decimation : dict, optional
        Keyword arguments for :func:`mcube.stages.decimate.decimate`
        (``reduction``, ``target_faces``, ``max_error_mm``); ``None``: no decimation.
    max_rounds : int
        Repair rounds before falling back to the input surface.

    Returns
    -------
    Guarded
        The final mesh with its check result (the caller's validation), stage
        records (smooth, decimate, validate), warnings and how many input
        vertices were put back.
    """
    from ..mesh.check import check_mesh

    stages: list[dict] = []
    warnings: list[str] = []
    timer = {"smooth": 0.0, "decimate": 0.0, "check": 0.0}
    t = time.perf_counter()
    smoothed = mesh
    # Per input vertex: 0 decimated as usual, 1 kept out of the decimation
    # (at its smoothed position), 2 put back where the input had it.
    level = np.zeros(mesh.n_vertices, dtype=np.int8)
    shells = None
    if smooth_iterations > 0:
        from .clean import component_volumes
        from .smooth import taubin

        smoothed = taubin(mesh, smooth_iterations, pass_band=pass_band)
        # Specks (a voxel or two) shrink or turn inside out under smoothing:
        # same connectivity, so one volume per shell finds them. They go back
        # as extracted and stay out of the decimation.
        shells = _Shells(mesh)
        lost = shells.collapsed(component_volumes(smoothed.vertices, mesh.faces, shells.face_label, shells.n))
        if lost.any():
            level[lost[np.maximum(shells.vertex_label, 0)] & (shells.vertex_label >= 0)] = 2
            smoothed = _put_back(smoothed, mesh, level)
    specks = level == 2
    timer["smooth"] += time.perf_counter() - t

    dec_warnings: list[str] = []
    target = None
    first_pass, goal = decimation, _face_goal(decimation, mesh.n_faces)
    if goal is not None and goal < CASCADE_FROM * mesh.n_faces:
        # A deep reduction in one pass makes collapse clusters of ~20 input
        # vertices, and undoing one around a crossing puts back a whole patch
        # (pancreas at 95 %: 275 k of 424 k vertices in one round). So the
        # first pass stops at CASCADE_FROM of the faces and top-ups go on.
        first_pass = {"target_faces": int(math.ceil(CASCADE_FROM * mesh.n_faces))}

    def timed(key, fn, *a, **kw):
        t0 = time.perf_counter()
        r = fn(*a, **kw)
        timer[key] += time.perf_counter() - t0
        return r

    dec_error = None

    def run(frozen):
        """Decimate the (partly restored) smoothed surface from scratch and check it in full."""
        nonlocal dec_warnings, target, dec_error
        if decimation is None:
            out, vmap = smoothed, None
        else:
            from .decimate import decimate

            # verify=False: the check below finds any defect the decimator's own test would
            res = timed("decimate", decimate, smoothed, frozen=frozen if frozen.any() else None, verify=False,
                        **first_pass)
            out, vmap, dec_warnings, target = res.mesh, res.vertex_map, list(res.warnings), res.target_faces
            dec_error = res.max_error_mm
        return out, vmap, timed("check", check_mesh, out, locate=True)

    out, vmap, chk = run(level > 0)
    rounds = 0
    spliced = False
    while not chk.print_ready and rounds < max_rounds:
        region = _defect_region(out, chk, mesh, vmap, shells, 1 + rounds // 2)
        if region is None:
            break  # open or non-manifold edges: not something a vertex can undo
        if not (region & (level < 2)).any():
            break  # the defects sit on input vertices already put back: the input's own
        rounds += 1
        # Escalate around the damage: a decimated vertex first comes back
        # undecimated but smoothed (most crossings are the decimation's, and
        # such a patch fits its smoothed neighbours), one that already was
        # goes back to the input. Without decimation there is only the input.
        # A crossing already in the smoothed surface is the smoothing's:
        # undoing collapses cannot help there, so it goes to the input now.
        t0 = time.perf_counter()
        escalate = (level >= 1) | (decimation is None)
        if vmap is not None and chk.self_intersections:
            escalate |= grow(_smoothing_crossings(smoothed, region), mesh.faces, 1 + (rounds - 1) // 2)
        level[region & escalate] = 2
        smoothed = _put_back(smoothed, mesh, level)
        # Undo the collapses there in place: no second decimation, and the
        # check only searches the new faces for intersections.
        sp = splice(smoothed, out, vmap, region) if vmap is not None else _moved(smoothed, out, region)
        level[sp.split & (level == 0)] = 1
        timer["decimate" if decimation is not None else "smooth"] += time.perf_counter() - t0
        new_chk = timed("check", check_mesh, sp.mesh, locate=True, changed=sp.changed,
                        known_pairs=_known_pairs(chk, sp.kept_faces), tree_order=_tree_order(chk, sp))
        log.debug("guard round %d: %s around %d vertices -> %d vertices out of the decimation, %d put back -> %s",
                  rounds, "; ".join(chk.problems), int(region.sum()), int(np.count_nonzero(level == 1)),
                  int(np.count_nonzero(level == 2)), "; ".join(new_chk.problems) or "print-ready")
        if _no_worse_edges(new_chk, chk):
            out, vmap, chk, spliced = sp.mesh, (sp.vertex_map if vmap is not None else None), new_chk, True
        else:  # the undone collapses do not fit their neighbours' (rare): decimate again around them
            out, vmap, chk = run(level > 0)
            spliced = False

    bounded = decimation is not None and decimation.get("max_error_mm") is not None
    # (an error bound decides how far decimation may go: no top-up past it)
    goal = goal if goal is not None or bounded else target
    if (spliced or first_pass is not decimation) and chk.print_ready and goal is not None \
            and _misses(out.n_faces, goal):
        # The repaired patches are undecimated (or the first pass stopped
        # early on purpose); while the target is missed by more than 1 %,
        # decimate this sound mesh further and repair that the same way,
        # against it.
        for _ in range(MAX_TOP_UPS):
            t0, checking = time.perf_counter(), timer["check"]
            up = _top_up(out, vmap, level, specks, smoothed, goal, max_rounds,
                         lambda m, **kw: timed("check", check_mesh, m, **kw))
            timer["decimate"] += time.perf_counter() - t0 - (timer["check"] - checking)
            if up.mesh is None:
                break
            out, vmap, chk = up.mesh, up.vertex_map, up.check
            level[up.merged] = 0  # decimated after all
            dec_warnings = []  # the first decimation's figures no longer describe the result
            if not _misses(out.n_faces, goal):
                break
        if _misses(out.n_faces, goal):
            n_in = mesh.n_faces
            dec_warnings = dec_warnings + [
                f"decimation reached {1 - out.n_faces / n_in:.1%} reduction (asked {1 - goal / n_in:.1%}): "
                f"{int(np.count_nonzero(level > 0))} vertices around crossings and collapsing specks were "
                "left undecimated"]

    if not chk.print_ready and (smooth_iterations > 0 or decimation is not None):
        before = timed("check", check_mesh, mesh)
        if len(before.problems) < len(chk.problems) or before.print_ready:
            warnings.append("smoothing and decimation could not keep the surface whole here; "
                            "the unsmoothed, undecimated surface was kept")
            out, chk = mesh, before
            level[:] = 2
            dec_warnings = []
    warnings += dec_warnings

    restored = int(np.count_nonzero(level == 2))
    if smooth_iterations > 0:
        stages.append(_stage("smooth", timer["smooth"], smoothed, vertices_restored=restored))
    if decimation is not None:
        extra = {} if dec_error is None else {"max_error_mm": round(float(dec_error), 6)}
        stages.append(_stage("decimate", timer["decimate"], out, repair_rounds=rounds, **extra))
    return Guarded(mesh=out, check=chk, stages=stages, warnings=warnings,
                   restored_vertices=restored, rounds=rounds, check_seconds=timer["check"])


@dataclass
class _TopUp:
    """A sound, smaller mesh from :func:`_top_up`, or ``mesh=None``."""

    mesh: Mesh | None  # None: no sound, smaller mesh was found
    vertex_map: np.ndarray | None = None  # guard input vertex -> vertex of ``mesh``
    check: object = None
    merged: np.ndarray | None = None  # guard input vertices merged by this decimation


def _top_up(sound: Mesh, vmap: np.ndarray, level: np.ndarray, specks: np.ndarray, source: Mesh, target: int,
            max_rounds: int, check) -> _TopUp:
    """Decimate ``sound`` (print-ready, its repaired patches undecimated) further towards ``target``.

    The error quadrics are ``source``'s planes summed per vertex of ``sound``
    (:func:`~mcube.stages.decimate.cluster_quadrics`), so the decimation goes
    on measuring against the surface it started from; with fresh quadrics a
    second pass takes its own output for the truth and shaves thin parts off
    (pancreas at 90 %: 14 mm maximum deviation instead of 3.8 mm). Defects
    are repaired by :func:`splice` against ``sound`` itself, so the worst
    outcome is ``sound`` again (returned as ``mesh=None``).
    """
    from .decimate import cluster_quadrics, decimate

    # Only the specks stay frozen, as in the first decimation. The
    # undecimated patches have the cheapest edges, so they go first. At most
    # halving per top-up: a collapse cluster then holds about two vertices of
    # ``sound``, so a repair puts back little.
    frozen = np.zeros(sound.n_vertices, dtype=bool)
    on = specks & (vmap >= 0)
    frozen[vmap[on]] = True
    # The quadrics of the surface that was decimated (``source``), summed
    # per cluster: the top-up measures against it, not against ``sound``.
    res = decimate(sound, target_faces=max(target, sound.n_faces // 2), frozen=frozen if frozen.any() else None,
                   quadrics=cluster_quadrics(source, vmap, sound), verify=False)
    cand, cmap = res.mesh, res.vertex_map
    if cand.n_faces >= sound.n_faces:
        return _TopUp(None)
    chk = check(cand, locate=True)
    for rounds in range(max_rounds):
        if chk.print_ready:
            break
        region = _defect_region(cand, chk, sound, cmap, None, 1 + rounds // 2)
        if region is None:
            break
        sp = splice(sound, cand, cmap, region)
        new = check(sp.mesh, locate=True, changed=sp.changed, known_pairs=_known_pairs(chk, sp.kept_faces),
                    tree_order=_tree_order(chk, sp))
        if not _no_worse_edges(new, chk):
            break
        cand, cmap, chk = sp.mesh, sp.vertex_map, new
    if not chk.print_ready or cand.n_faces >= 0.99 * sound.n_faces:
        return _TopUp(None)
    total = np.where(vmap >= 0, cmap[np.maximum(vmap, 0)], -1)
    ok = total >= 0
    size = np.bincount(total[ok], minlength=cand.n_vertices)
    merged = np.zeros(level.shape[0], dtype=bool)
    merged[ok] = size[total[ok]] > 1
    return _TopUp(cand, total, chk, merged)


def _put_back(smoothed: Mesh, source: Mesh, level: np.ndarray) -> Mesh:
    """``smoothed`` with the level-2 vertices back at their ``source`` positions."""
    back = level == 2
    v = smoothed.vertices.copy()
    v[back] = source.vertices[back]
    return smoothed.copy_with(vertices=v)
