"""The shells of a mesh and their topology: Euler characteristic, genus, enclosed volume.

A shell is a connected component of faces (sharing vertices). For a closed,
orientable shell the Euler characteristic ``V - E + F`` is ``2 - 2g`` with
``g`` the number of handles (tunnels): a sphere-like organ has 2, a torus 0,
a hollowed wall with 65 tunnels through it -128. A shell with negative
signed volume faces inward: a cavity when it lies inside another shell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import Mesh
from .topology import face_components


@dataclass
class Shell:
    """One connected component of a mesh."""

    faces: int
    vertices: int
    edges: int
    euler: int
    volume_mm3: float

    @property
    def genus(self) -> float:
        """Handles of a closed orientable shell, ``(2 - euler) / 2``."""
        return (2 - self.euler) / 2

    @property
    def inward(self) -> bool:
        return self.volume_mm3 < 0

    def as_dict(self) -> dict:
        return {"faces": self.faces, "euler": self.euler, "volume_mm3": round(self.volume_mm3, 3),
                "inward": self.inward}


def shells(mesh: Mesh) -> list[Shell]:
    """The shells of ``mesh``, largest enclosed volume (in magnitude) first."""
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.size == 0:
        return []
    v = np.asarray(mesh.vertices, dtype=np.float64)
    n, label = face_components(f, mesh.n_vertices)
    # Unique undirected edges per shell: an edge belongs to the shell of its faces.
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    e_shell = np.tile(label, 3)
    key = (e[:, 0] * mesh.n_vertices + e[:, 1])
    _, first = np.unique(key, return_index=True)
    edges = np.bincount(e_shell[first], minlength=n)
    faces = np.bincount(label, minlength=n)
    vert_shell = np.full(mesh.n_vertices, -1, dtype=np.int64)
    vert_shell[f.ravel()] = np.repeat(label, 3)
    verts = np.bincount(vert_shell[vert_shell >= 0], minlength=n)
    o = v[np.unique(f)].mean(axis=0)
    a, b, c = v[f[:, 0]] - o, v[f[:, 1]] - o, v[f[:, 2]] - o
    six = np.einsum("ij,ij->i", a, np.cross(b, c))
    vol = np.bincount(label, weights=six, minlength=n) / 6.0
    out = [Shell(int(faces[i]), int(verts[i]), int(edges[i]), int(verts[i] - edges[i] + faces[i]), float(vol[i]))
           for i in range(n)]
    return sorted(out, key=lambda s: -abs(s.volume_mm3))
