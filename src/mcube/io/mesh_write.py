"""Write meshes: one entry point dispatching on the file extension.

========  ==============================================================
``.stl``  binary STL, bodies merged into one file (:mod:`mcube.io.stl`)
``.ply``  binary little-endian PLY, bodies merged (:mod:`mcube.io.ply`)
``.obj``  Wavefront OBJ, one ``o`` group per body (:mod:`mcube.io.obj`)
``.3mf``  3MF, one object per body with name and colour (:mod:`mcube.io.threemf`)
``.glb``  binary glTF 2.0, one named node per body (:mod:`mcube.io.glb`)
========  ==============================================================

The writers (and the readers of :mod:`mcube.io.mesh_read`) are mcube's
own. trimesh, meshio and lib3mf were measured against them on the 848 k-face
pancreas surface (``benchmarks/bench_formats.py``): trimesh's writers take
1.7-4.8x the CPU time (configured, its STL/PLY/OBJ/GLB files read the same;
its 3MF has no colours), lib3mf's 3MF is not float32-exact, meshio's STL and
PLY are as fast but cannot record the space (and meshio is no dependency).
Each format module's docstring has the numbers. Judged by CPU time: on the
shared 2-core machines wall-time ratios moved by up to 2x between runs (PLY:
trimesh 1.1-2.0x wall, 1.86-2.5x CPU); ranges are over four runs, three on
848 k faces and one on 1.1 M (iso 200), all with the same verdicts.

Every file goes through :mod:`mcube.io.atomic`: readers never see half a
mesh. Coordinates are millimetres in the space asked for (``LPS`` by
default; ``RAS`` negates x and y, a rotation, so the winding and outward
normals are kept) and every format records that space in its header.
Empty bodies are skipped (several formats cannot hold an empty object); if
nothing is left, :class:`~mcube.errors.EmptyResultError` is raised.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import EmptyResultError, UsageError
from ..model import Mesh

WRITERS = {
    ".stl": ("stl", "write_stl"),
    ".ply": ("ply", "write_ply"),
    ".obj": ("obj", "write_obj"),
    ".3mf": ("threemf", "write_3mf"),
    ".glb": ("glb", "write_glb"),
}

#: Colour given to uncoloured bodies when a format needs one per vertex.
DEFAULT_COLOR = (200, 200, 200)


def write_mesh(mesh_or_list: Mesh | Sequence[Mesh], path: str | os.PathLike, *, space: str = "LPS") -> Path:
    """Write one mesh or several bodies to ``path``, format from the extension.

    Parameters
    ----------
    mesh_or_list : Mesh or sequence of Mesh
        The bodies. STL and PLY merge them into one file; OBJ keeps one ``o``
        group each; 3MF and GLB keep separate named, coloured objects.
    path : path-like
        Output file: ``.stl``, ``.ply``, ``.obj``, ``.3mf`` or ``.glb``.
    space : {"LPS", "RAS"}
        Patient coordinate convention of the written vertices.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    UsageError
        Unknown extension or space.
    EmptyResultError
        No body has any triangle.
    OutputError
        The file cannot be written (from :mod:`mcube.io.atomic`).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in WRITERS:
        raise UsageError(f"unsupported mesh format {ext or '(no extension)'!r} for {path.name}; use {', '.join(WRITERS)}")
    space = str(space).upper()
    if space not in ("LPS", "RAS"):
        raise UsageError(f"--space must be LPS or RAS, got {space!r}")
    meshes = [mesh_or_list] if isinstance(mesh_or_list, Mesh) else list(mesh_or_list)
    for m in meshes:
        if not isinstance(m, Mesh):
            raise TypeError(f"write_mesh expects Mesh objects, got {type(m).__name__}")
        _check_mesh(m)
    meshes = [m.to_space(space) for m in meshes if not m.is_empty]
    if not meshes:
        raise EmptyResultError(f"nothing to write to {path.name}: the mesh has no triangles")
    module_name, func_name = WRITERS[ext]
    import importlib

    module = importlib.import_module(f"{__package__}.{module_name}")
    getattr(module, func_name)(meshes, path, space=space)
    return path


def _check_mesh(mesh: Mesh) -> None:
    """Programming errors upstream must not turn into corrupt files."""
    if mesh.n_faces and (mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices):
        raise ValueError(f"mesh {mesh.name or ''} has face indices outside its {mesh.n_vertices} vertices")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"mesh {mesh.name or ''} has non-finite vertex coordinates")
    if mesh.normals is not None and np.shape(mesh.normals) != mesh.vertices.shape:
        raise ValueError("mesh normals must have the same shape as its vertices")


# --------------------------------------------------------------------------
# helpers shared by the format modules
# --------------------------------------------------------------------------
def merge(meshes: Sequence[Mesh], *, colors: bool = False):
    """Concatenate bodies into one vertex/face array.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (M, 3) int64
    normals : (N, 3) float64 or None
        Only when every body has normals.
    vertex_colors : (N, 3) uint8 or None
        With ``colors=True`` and at least one coloured body; uncoloured
        bodies get :data:`DEFAULT_COLOR`.
    """
    if len(meshes) == 1:
        m = meshes[0]
        vc = None
        if colors and m.color is not None:
            vc = np.broadcast_to(np.asarray(m.color, np.uint8), (m.n_vertices, 3))
        return m.vertices, m.faces, m.normals, vc
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes])
    vertices = np.concatenate([m.vertices for m in meshes])
    faces = np.concatenate([m.faces + off for m, off in zip(meshes, offsets[:-1])])
    normals = None
    if all(m.normals is not None for m in meshes):
        normals = np.concatenate([m.normals for m in meshes])
    vc = None
    if colors and any(m.color is not None for m in meshes):
        vc = np.concatenate(
            [np.broadcast_to(np.asarray(m.color or DEFAULT_COLOR, np.uint8), (m.n_vertices, 3)) for m in meshes]
        )
    return vertices, faces, normals, vc


def facet_normals(tri: np.ndarray) -> np.ndarray:
    """Unit normals ``(B - A) x (C - A)`` of (M, 3, 3) triangles; 0 for degenerate ones.

    Computed in the dtype of ``tri`` (float32 for STL: the normal of the
    triangle as stored, at half the memory traffic). The corners are first
    laid out coordinate by coordinate so that every operation runs over
    contiguous (M,) arrays - 1.5-2x faster than strided (M, 3) columns or
    ``np.cross``.
    """
    tri = np.asarray(tri)
    if tri.dtype not in (np.float32, np.float64):
        tri = tri.astype(np.float64)
    x, y, z = np.ascontiguousarray(tri.transpose(2, 1, 0))  # each (3 corners, M)
    e1x, e1y, e1z = x[1] - x[0], y[1] - y[0], z[1] - z[0]
    e2x, e2y, e2z = x[2] - x[0], y[2] - y[0], z[2] - z[0]
    n = np.empty((tri.shape[0], 3), dtype=tri.dtype)
    n[:, 0] = nx = e1y * e2z - e1z * e2y
    n[:, 1] = ny = e1z * e2x - e1x * e2z
    n[:, 2] = nz = e1x * e2y - e1y * e2x
    length = np.sqrt(nx * nx + ny * ny + nz * nz)[:, None]
    np.divide(n, length, out=n, where=length > 0)  # degenerate: the cross product is already 0
    return n


def unit_normals(normals: np.ndarray) -> np.ndarray:
    """Normalise vertex normals (zero vectors stay zero)."""
    normals = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def format_rows(template: str, rows: np.ndarray, chunk: int = 65536) -> Iterable[str]:
    """Yield ``template % row`` for every row, in large blocks.

    One ``%`` over a repeated template per block is several times faster than
    ``np.savetxt`` (which formats row by row) and keeps memory bounded.
    """
    rows = np.asarray(rows)
    for start in range(0, len(rows), chunk):
        block = rows[start : start + chunk]
        yield (template * len(block)) % tuple(block.ravel().tolist())


def clean_name(name: str | None, fallback: str) -> str:
    """A one-line, printable body name for file formats with text headers."""
    text = " ".join(str(name).split()) if name else ""
    return text or fallback
