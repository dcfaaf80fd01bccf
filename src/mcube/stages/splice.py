"""Undo an edge-collapse decimation locally: put the input surface back around some vertices.

Used by the guard (around crossings and degenerate faces the check found)
and by the error-bounded decimation (where a collapse moved the surface
farther than allowed): everything else keeps its decimation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mesh.topology import any_corner
from ..model import Mesh


@dataclass
class Splice:
    mesh: Mesh
    vertex_map: np.ndarray
    changed: np.ndarray  # bool per face of ``mesh``: new faces
    kept_faces: np.ndarray  # new index of each face of the old mesh, -1 if replaced
    split: np.ndarray  # bool per source vertex: now a vertex of its own, at its source position
    #: per vertex of ``mesh``: its index in the old mesh, or -1 for a vertex put back
    old_vertex: np.ndarray = None


def splice(source: Mesh, out: Mesh, vertex_map: np.ndarray, region: np.ndarray, max_passes: int = 8) -> Splice:
    """Put the input surface back around ``region``, undoing only the collapses there.

    An edge-collapse decimation maps every input vertex to the output vertex
    it was merged into (``vertex_map``), and every output face is the image of
    an input face. So the collapses of a few output vertices can be undone
    without decimating again: every input vertex merged into an output vertex
    that absorbed a ``region`` vertex becomes a vertex of its own again, at
    its ``source`` position, and the input faces around them come back. The
    rest of ``out`` (its vertices, faces and their order) is untouched, so a
    check only has to look at the new faces. With the identity map this
    simply puts ``region`` back at its ``source`` positions.

    Undoing some collapses but not their neighbours' can make two faces
    share an edge the same way round (the neighbours' collapses relied on
    the undone ones for their link condition). Such an edge's merged
    endpoints are taken apart too, until no directed edge of the patch
    repeats (a few passes at most).
    """
    nvo = out.n_vertices
    mapped = vertex_map >= 0
    target = np.where(mapped, vertex_map, 0)
    gone = np.zeros(nvo, dtype=bool)  # output vertices whose clusters are taken apart
    gone[vertex_map[region & mapped]] = True
    for _ in range(max_passes):
        split = mapped & gone[target]
        n_split = int(split.sum())
        vm = vertex_map.copy()
        vm[split] = nvo + np.arange(n_split)
        keep = ~any_corner(gone, out.faces)
        Fn = vm[source.faces[any_corner(split, source.faces)]]
        Fn = Fn[(Fn[:, 0] != Fn[:, 1]) & (Fn[:, 1] != Fn[:, 2]) & (Fn[:, 0] != Fn[:, 2])]
        # the patch's directed edges: its new faces and the kept faces around them
        near = np.zeros(nvo + n_split, dtype=bool)
        near[Fn.ravel()] = True
        ring = out.faces[keep & any_corner(near, out.faces)]
        P = np.concatenate([Fn, ring])
        e = np.stack([P.ravel(), np.roll(P, -1, axis=1).ravel()], axis=1)
        key = e[:, 0] * np.int64(nvo + n_split) + e[:, 1]
        uniq, count = np.unique(key, return_counts=True)
        rep = uniq[count > 1]
        if rep.size == 0:
            break
        ends = np.concatenate([rep // (nvo + n_split), rep % (nvo + n_split)])
        ends = ends[ends < nvo]
        if not (~gone[ends]).any():
            break  # nothing left to take apart here; the check will say what is wrong
        gone[ends] = True
    V = np.concatenate([out.vertices, source.vertices[split]])
    F = np.concatenate([out.faces[keep], Fn])
    used = np.ones(V.shape[0], dtype=bool)
    used[:nvo][gone] = False  # every face that used them was replaced
    remap = np.cumsum(used) - 1
    F = remap[F]
    vm = np.where(vm >= 0, remap[np.maximum(vm, 0)], -1)
    changed = np.zeros(len(F), dtype=bool)
    changed[int(keep.sum()):] = True
    kept_faces = np.full(out.n_faces, -1, dtype=np.int64)
    kept_faces[keep] = np.arange(int(keep.sum()))
    V = V[used]
    old_vertex = np.concatenate([np.arange(nvo), np.full(n_split, -1)])[used]
    normals = None
    if out.normals is not None:
        from ..mesh.normals import vertex_normals

        normals = vertex_normals(V, F)
    return Splice(out.copy_with(vertices=V, faces=F, normals=normals), vm, changed, kept_faces, split, old_vertex)
