"""Wavefront OBJ writer and reader.

Written: a ``# mcube SPACE=LPS`` comment, then per body an ``o NAME`` line,
its ``v`` lines, ``vn`` lines when it has normals (faces then reference them
as ``f a//a b//b c//c``) and its ``f`` lines with global 1-based indices.
Coordinates use ``%.9g`` - more digits than float32 holds, so a float32
round trip is exact. OBJ has no standard per-object colour without a
material library, so colours are not written (use 3MF, PLY or GLB for them).

The reader returns one Mesh per ``o`` object (a single Mesh when there is
one), each with only the vertices it references; ``g`` groups are kept
within their object. Polygons are fan-triangulated, negative (relative)
indices are resolved, texture coordinates are ignored.

Why not a library (``benchmarks/bench_formats.py``, 848 k faces in 8 named
bodies with normals, CPU seconds, median of 5 interleaved rounds, CPU-ratio
range over four runs): writing, mcube 1.13 s, +77 MB; trimesh 5
``export_obj`` 4.95 s, +472 MB (4.3x; 4.2-4.8x), fixed decimals, so at
``digits=9`` coordinates under 1/64 mm are no longer float32-exact (27 on
this mesh), 9 % larger; meshio 6.6 s (5.9x), one body. Reading: mcube
2.52 s; trimesh with ``split_objects=True`` (one mesh per body) 2.89 s
(1.17x; 1.17-1.23x) but not the same meshes: it makes a vertex per distinct
(position, normal) pair, so a closed flat-shaded OBJ (``f 1//1 3//1 2//1``
...) comes back open - 12 vertices for a tetrahedron, where this reader
gives 4 and ``mcube check`` a closed shell - and its objects are not in file
order; meshio 5.0 s (2.0x).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFormatError
from ..model import Mesh
from .atomic import atomic_open
from .mesh_write import clean_name, format_rows, unit_normals


def write_obj(meshes: Sequence[Mesh], path, *, space: str = "LPS") -> None:
    """Write bodies (already in ``space``) to one OBJ, one ``o`` group each."""
    with atomic_open(path, "w") as fh:
        fh.write(f"# mcube SPACE={space}\n# units: millimetre\n")
        offset = 1
        for i, m in enumerate(meshes):
            if len(meshes) > 1 or m.name:
                fallback = f"label_{m.label}" if m.label is not None else f"body_{i + 1}"
                fh.write(f"o {clean_name(m.name, fallback)}\n")
            for block in format_rows("v %.9g %.9g %.9g\n", m.vertices):
                fh.write(block)
            faces = m.faces + offset
            if m.normals is not None:
                for block in format_rows("vn %.7g %.7g %.7g\n", unit_normals(m.normals)):
                    fh.write(block)
                for block in format_rows("f %d//%d %d//%d %d//%d\n", np.repeat(faces, 2, axis=1)):
                    fh.write(block)
            else:
                for block in format_rows("f %d %d %d\n", faces):
                    fh.write(block)
            offset += m.n_vertices


def _index(token: str, n: int, name: str) -> int:
    i = int(token)
    if i < 0:
        i = n + i
    else:
        i -= 1
    if not 0 <= i < n:
        raise InputFormatError(f"{name}: OBJ face index {token} outside the {n} vertices defined so far")
    return i


def _floats(rows, name) -> np.ndarray:
    try:
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise InputFormatError(f"{name}: corrupt OBJ (a coordinate is not a number)") from None


def _parse_numbers(text: str, dtype, expected: int) -> np.ndarray | None:
    """Whitespace-separated numbers by one C-level parse; None unless exactly ``expected``."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # fromstring stops early on bad text
        arr = np.fromstring(text, dtype=dtype, sep=" ") if text.strip() else np.zeros(0, dtype)
    return arr if arr.size == expected else None


def _read_fast(text: str, name: str, space: str) -> list[Mesh] | None:
    """Reader for the common layout (``v x y z``, triangles ``f a b c`` or ``f a//n ...``).

    Lines are sorted by their first token with list comprehensions and the
    numbers parsed in one ``np.fromstring`` per kind - about 5x faster than
    the line-by-line parser. Returns None for anything else (polygons,
    negative indices, texture indices), which the general parser handles.
    """
    lines = text.split("\n")
    v_lines = [ln[2:] for ln in lines if ln.startswith("v ")]
    vn_lines = [ln[3:] for ln in lines if ln.startswith("vn ")]
    f_at = [i for i, ln in enumerate(lines) if ln.startswith("f ")]
    if len(v_lines) + len(vn_lines) + len(f_at) == 0 or any(ln.startswith(("f\t", "v\t")) for ln in lines):
        return None
    verts = _parse_numbers(" ".join(v_lines), np.float64, 3 * len(v_lines))
    if verts is None:  # extra per-vertex values (colours) or bad numbers
        return None
    normals = None
    if vn_lines:
        normals = _parse_numbers(" ".join(vn_lines), np.float64, 3 * len(vn_lines))
        if normals is None:
            return None
        normals = normals.reshape(-1, 3)
    face_text = " ".join(lines[i][2:] for i in f_at)
    with_normals = "//" in face_text
    if with_normals:
        face_text = face_text.replace("//", " ")
    if "/" in face_text or "-" in face_text:
        return None
    per_face = 6 if with_normals else 3
    ids = _parse_numbers(face_text, np.int64, per_face * len(f_at))
    if ids is None:
        return None
    ids = ids.reshape(len(f_at), per_face) - 1
    faces = ids[:, 0::2] if with_normals else ids
    nidx = ids[:, 1::2] if with_normals else None
    verts = verts.reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise InputFormatError(f"{name}: OBJ face index outside the {len(verts)} vertices")
    if nidx is not None and (normals is None or nidx.max() >= len(normals)):
        raise InputFormatError(f"{name}: OBJ normal index outside the defined normals")
    o_at = [i for i, ln in enumerate(lines) if ln.startswith("o ") or ln.rstrip() == "o"]
    names = [None] + [lines[i][1:].strip() or None for i in o_at]
    group = np.searchsorted(np.asarray(o_at, dtype=np.int64), np.asarray(f_at, dtype=np.int64))
    meshes = []
    for g in np.unique(group):
        sel = group == g
        meshes.append(_compact(verts, normals, faces[sel], None if nidx is None else nidx[sel], names[g], space))
    return meshes


def _compact(all_v, all_n, faces, nidx, obj_name, space) -> Mesh:
    """A Mesh with only the vertices its faces use (OBJ indices are global)."""
    used, local = np.unique(faces, return_inverse=True)
    vn = None
    if all_n is not None and nidx is not None:
        # One normal per vertex only when every use of a vertex names the same normal.
        per_vertex = np.full(len(used), -1, dtype=np.int64)
        per_vertex[local.reshape(-1)] = nidx.reshape(-1)
        if np.array_equal(per_vertex[local.reshape(-1)], nidx.reshape(-1)):
            vn = all_n[per_vertex]
    return Mesh(vertices=all_v[used], faces=local.reshape(-1, 3), normals=vn, name=obj_name, space=space)


def read_obj(path) -> Mesh | list[Mesh]:
    """Read an OBJ into one Mesh per ``o`` object."""
    path = Path(path)
    name = path.name
    text = path.read_text(encoding="utf-8", errors="replace").replace("\r\n", "\n")
    space = "LPS"
    m = re.search(r"^#.*SPACE=(LPS|RAS)", text[:4096], flags=re.IGNORECASE | re.MULTILINE)
    if m:
        space = m.group(1).upper()
    meshes = _read_fast(text, name, space)
    if meshes is None:
        meshes = _read_general(text, name, space)
    if not meshes:
        raise InputFormatError(f"{name}: OBJ without faces")
    return meshes[0] if len(meshes) == 1 else meshes


def _read_general(text: str, name: str, space: str) -> list[Mesh]:
    """Line-by-line reader: polygons, negative indices, any face syntax."""
    verts: list[list[str]] = []
    normals: list[list[str]] = []
    objects: list[dict] = [{"name": None, "faces": [], "nfaces": []}]
    for line in text.splitlines():
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        if key == "v":
            if len(tok) < 4:
                raise InputFormatError(f"{name}: corrupt OBJ vertex line {line[:60]!r}")
            verts.append(tok[1:4])
        elif key == "vn":
            normals.append(tok[1:4])
        elif key == "f":
            ids = [t.split("/") for t in tok[1:]]
            if len(ids) < 3:
                raise InputFormatError(f"{name}: OBJ face with fewer than 3 vertices")
            v = [_index(p[0], len(verts), name) for p in ids]
            nv = [_index(p[2], len(normals), name) if len(p) > 2 and p[2] else -1 for p in ids]
            for j in range(1, len(v) - 1):
                objects[-1]["faces"].append((v[0], v[j], v[j + 1]))
                objects[-1]["nfaces"].append((nv[0], nv[j], nv[j + 1]))
        elif key == "o":
            if objects[-1]["faces"] or objects[-1]["name"] is not None:
                objects.append({"name": None, "faces": [], "nfaces": []})
            objects[-1]["name"] = line.strip()[1:].strip() or None
    all_v = _floats(verts, name)
    all_n = _floats(normals, name) if normals else None
    meshes = []
    for obj in objects:
        if not obj["faces"]:
            continue
        nfaces = np.array(obj["nfaces"], dtype=np.int64)
        nidx = nfaces if np.all(nfaces >= 0) else None
        meshes.append(_compact(all_v, all_n, np.array(obj["faces"], dtype=np.int64), nidx, obj["name"], space))
    return meshes
