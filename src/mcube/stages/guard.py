"""Smoothing and decimation that never hand on a broken surface.

Taubin smoothing and quadric decimation are fast and almost always harmless,
but on thin structures they can make faces degenerate, make two sheets cross,
or turn a speck inside out. Measured on the shared pancreas CT at iso 300
(848 k faces, 1302 shells): 15 Taubin iterations made 96 degenerate faces and
36 crossing face pairs; a 50 % decimation of the smoothed surface another 10
crossings. A mesh that claims to be print-ready must have none.

Checking after every stage costs a full self-intersection test each time, so
:func:`smooth_and_decimate` checks once, at the end, and repairs locally:

1. smooth, decimate, and run the print-readiness check on the result;
2. if it found defects, map the defective output faces back to the input
   vertices they were merged from (``DecimationResult.vertex_map``), put those
   vertices (grown by a ring or two) back where the unsmoothed surface had
   them, *freeze* them so decimation leaves them alone, and redo the
   decimation; check again, growing the region each round.

The repaired region is tiny (specks, trabeculae) and the rest of the surface
keeps its smoothing and decimation. When the defects cannot be localised
(they were in the input) or do not go away in a few rounds, the result is the
input surface with a warning - never a worse mesh than the one given.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..model import Mesh

#: Repair rounds before giving up (each grows the repaired region by a ring).
MAX_ROUNDS = 4


@dataclass
class Guarded:
    """What :func:`smooth_and_decimate` produced."""

    mesh: Mesh
    check: object  # mcube.check.CheckResult of ``mesh``
    stages: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    restored_vertices: int = 0
    rounds: int = 0
    check_seconds: float = 0.0


def bad_faces(mesh: Mesh, chk, source: Mesh, vertex_map: np.ndarray | None) -> np.ndarray:
    """Faces of ``mesh`` behind a failed check: degenerate, crossing, or in a flipped shell.

    A shell is flipped when its signed volume changed sign against the shell
    of ``source`` it came from (``vertex_map``: source vertex -> mesh vertex),
    or shrank below a quarter of it (a speck about to turn inside out).
    """
    from ..topology import face_components
    from .clean import component_volumes

    f = mesh.faces
    located = getattr(chk, "bad_faces", None)  # degenerate and crossing faces (check_mesh(locate=True))
    bad = np.zeros(len(f), dtype=bool) if located is None else located.copy()
    if chk.inverted_shells:
        n, flab = face_components(source.faces, source.n_vertices)
        vlab = np.full(source.n_vertices, -1, dtype=np.int64)
        vlab[source.faces] = flab[:, None]
        # the source shell of each output face, through any source vertex merged into its first vertex
        rep = np.full(mesh.n_vertices, -1, dtype=np.int64)
        if vertex_map is None:
            rep = np.arange(mesh.n_vertices)
        else:
            ok = vertex_map >= 0
            rep[vertex_map[ok]] = np.nonzero(ok)[0]
        first = rep[f[:, 0]]
        shell = np.where(first >= 0, vlab[first], n)  # n: no input vertex maps here (not attributable)
        vb = component_volumes(source.vertices, source.faces, flab, n + 1)
        va = component_volumes(mesh.vertices, f, shell, n + 1)
        flipped = (np.sign(va) != np.sign(vb)) | (np.abs(va) < 0.25 * np.abs(vb))
        flipped[n] = False
        bad |= flipped[shell]
    return bad


def _grow(region: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """Add ``rings`` rings of neighbouring vertices (through shared faces)."""
    region = region.copy()
    for _ in range(rings):
        touching = region[faces].any(axis=1)
        region[faces[touching].ravel()] = True
    return region


def _stage(name: str, seconds: float, mesh: Mesh, **extra) -> dict:
    from .measure import signed_volume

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
    from ..check import check_mesh

    stages: list[dict] = []
    warnings: list[str] = []
    t = time.perf_counter()
    smoothed = mesh
    if smooth_iterations > 0:
        from .smooth import taubin

        smoothed = taubin(mesh, smooth_iterations, pass_band=pass_band)
    t_smooth = time.perf_counter() - t

    t_dec = t_check = 0.0
    restored = np.zeros(mesh.n_vertices, dtype=bool)
    dec_warnings: list[str] = []

    def run(frozen):
        nonlocal t_dec, t_check, dec_warnings
        t0 = time.perf_counter()
        if decimation is None:
            out, vmap = smoothed, None
        else:
            from .decimate import decimate

            res = decimate(smoothed, frozen=frozen, **decimation)
            out, vmap, dec_warnings = res.mesh, res.vertex_map, list(res.warnings)
        t1 = time.perf_counter()
        chk = check_mesh(out, locate=True)
        t_dec += t1 - t0
        t_check += time.perf_counter() - t1
        return out, vmap, chk

    out, vmap, chk = run(None)
    rounds = 0
    while not chk.print_ready and rounds < max_rounds:
        bad = bad_faces(out, chk, mesh, vmap)
        if not bad.any():
            break  # open or non-manifold edges: not something a vertex can undo
        hit = np.zeros(out.n_vertices, dtype=bool)
        hit[out.faces[bad].ravel()] = True
        region = hit[vmap] & (vmap >= 0) if vmap is not None else hit
        region = _grow(region, mesh.faces, rounds + 1)
        if not (region & ~restored).any():
            break  # the defects sit on input vertices already restored: the input's own
        restored |= region
        t0 = time.perf_counter()
        v = smoothed.vertices.copy()
        v[restored] = mesh.vertices[restored]
        smoothed = smoothed.copy_with(vertices=v)
        t_smooth += time.perf_counter() - t0
        out, vmap, chk = run(restored if decimation is not None else None)
        rounds += 1

    if not chk.print_ready and (smooth_iterations > 0 or decimation is not None):
        t0 = time.perf_counter()
        before = check_mesh(mesh)
        t_check += time.perf_counter() - t0
        if len(before.problems) < len(chk.problems) or before.print_ready:
            warnings.append("smoothing and decimation could not keep the surface whole here; "
                            "the unsmoothed, undecimated surface was kept")
            out, chk, restored[:] = mesh, before, True
            dec_warnings = []
    warnings += dec_warnings

    if smooth_iterations > 0:
        stages.append(_stage("smooth", t_smooth, smoothed, vertices_restored=int(restored.sum())))
    if decimation is not None:
        stages.append(_stage("decimate", t_dec, out, repair_rounds=rounds))
    return Guarded(mesh=out, check=chk, stages=stages, warnings=warnings,
                   restored_vertices=int(restored.sum()), rounds=rounds, check_seconds=t_check)
