"""PLY: binary little-endian writer, ASCII/binary reader.

Written layout: ``x y z`` float32, then ``nx ny nz`` float32 when every body
has vertex normals, then ``red green blue`` uchar when any body has a colour
(per-vertex, uncoloured bodies grey); faces as ``list uchar int``. A
``comment mcube SPACE=LPS`` line records the patient space. Bodies are
merged into one vertex/face list.

The reader handles the common subset: ASCII and binary (either byte order)
files whose ``vertex`` element has scalar properties and whose ``face``
element has one list property (``vertex_indices``/``vertex_index``);
polygons are fan-triangulated and other elements are skipped.

Why not a library (``benchmarks/bench_formats.py``, 848 k faces with
normals and colours, CPU seconds, median of 5 interleaved rounds, CPU-ratio
range over four runs): writing, mcube 0.058 s; trimesh 5 ``export_ply``
0.102 s (1.86x; 1.86-2.5x, wall 1.1-2.0x), RGBA colours and a fixed
``comment https://github.com/mikedh/trimesh`` line to replace for the space,
otherwise the same in VTK and trimesh; meshio 0.056 s (0.94x) with its own
fixed comment line (no space) and no dependency of mcube. Reading: mcube
0.024 s; trimesh 0.069 s (3.0x); meshio 0.34 s (15x).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFormatError
from ..model import Mesh
from .atomic import atomic_open
from .mesh_write import merge, unit_normals

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def write_ply(meshes: Sequence[Mesh], path, *, space: str = "LPS") -> None:
    """Write bodies (already in ``space``) merged into one binary PLY."""
    vertices, faces, normals, colors = merge(meshes, colors=True)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(vertices), dtype=np.dtype(fields))
    for axis, key in enumerate("xyz"):
        vert[key] = vertices[:, axis]
    if normals is not None:
        nrm = unit_normals(normals)
        for axis, key in enumerate(("nx", "ny", "nz")):
            vert[key] = nrm[:, axis]
    if colors is not None:
        for axis, key in enumerate(("red", "green", "blue")):
            vert[key] = colors[:, axis]
    if len(vertices) > np.iinfo(np.int32).max:
        raise ValueError("PLY int face indices cannot address more than 2^31 vertices")
    face = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    face["n"] = 3
    face["v"] = faces
    names = ", ".join(m.name for m in meshes if m.name)
    lines = ["ply", "format binary_little_endian 1.0", f"comment mcube SPACE={space}", "comment units millimetre"]
    if names:
        lines.append("comment bodies " + " ".join(names.split()))
    lines.append(f"element vertex {len(vert)}")
    lines += [f"property {_ply_type(dt)} {key}" for key, dt in fields]
    lines += [f"element face {len(face)}", "property list uchar int vertex_indices", "end_header"]
    with atomic_open(path, "wb") as fh:
        fh.write(("\n".join(lines) + "\n").encode("ascii", "replace"))
        fh.write(memoryview(vert.view(np.uint8)))
        fh.write(memoryview(face.view(np.uint8)))


def _ply_type(dt: str) -> str:
    return {"<f4": "float", "u1": "uchar"}[dt]


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------
def _parse_header(data: bytes, name: str):
    if not data.startswith(b"ply"):
        raise InputFormatError(f"{name}: not a PLY file (no 'ply' magic)")
    end = re.search(rb"end_header\r?\n", data[:65536])
    if end is None:
        raise InputFormatError(f"{name}: corrupt PLY (no end_header)")
    fmt, elements, comments = None, [], []
    for raw in data[: end.start()].decode("ascii", "replace").splitlines()[1:]:
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(raw)
        elif tok[0] == "element" and len(tok) == 3:
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property" and elements:
            if tok[1] == "list" and len(tok) == 5:
                elements[-1]["props"].append((tok[4], "list", _TYPES[tok[2]], _TYPES[tok[3]]))
            elif len(tok) == 3:
                elements[-1]["props"].append((tok[2], _TYPES[tok[1]]))
            else:
                raise InputFormatError(f"{name}: corrupt PLY header line {raw!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputFormatError(f"{name}: unsupported PLY format {fmt!r}")
    return fmt, elements, comments, end.end()


def _read_binary_element(data, offset, el, endian, name):
    """Returns (structured array or list-of-rows, new offset)."""
    props, count = el["props"], el["count"]
    if all(len(p) == 2 for p in props):
        dt = np.dtype([(p[0], endian + p[1]) for p in props])
        if offset + dt.itemsize * count > len(data):
            raise InputFormatError(f"{name}: truncated PLY ({el['name']} data ends early)")
        return np.frombuffer(data, dt, count, offset), offset + dt.itemsize * count
    if len(props) != 1:
        raise InputFormatError(f"{name}: unsupported PLY element {el['name']!r} (list with other properties)")
    _, _, ctype, itype = props[0]
    if count == 0:
        return np.zeros((0, 3), np.int64), offset
    # Fast path: every polygon has the same size as the first one.
    k = int(np.frombuffer(data, endian + ctype, 1, offset)[0])
    dt = np.dtype([("n", endian + ctype), ("v", endian + itype, (k,))])
    if k >= 3 and offset + dt.itemsize * count <= len(data):
        rec = np.frombuffer(data, dt, count, offset)
        if np.all(rec["n"] == k):
            return rec["v"].astype(np.int64), offset + dt.itemsize * count
    csize, isize = np.dtype(ctype).itemsize, np.dtype(itype).itemsize
    rows = []
    for _ in range(count):
        if offset + csize > len(data):
            raise InputFormatError(f"{name}: truncated PLY ({el['name']} data ends early)")
        n = int(np.frombuffer(data, endian + ctype, 1, offset)[0])
        offset += csize
        if offset + n * isize > len(data):
            raise InputFormatError(f"{name}: truncated PLY ({el['name']} data ends early)")
        rows.append(np.frombuffer(data, endian + itype, n, offset).astype(np.int64))
        offset += n * isize
    return rows, offset


def _read_ascii_elements(text_lines, elements, name):
    out, pos = {}, 0
    for el in elements:
        lines = text_lines[pos : pos + el["count"]]
        if len(lines) < el["count"]:
            raise InputFormatError(f"{name}: truncated PLY ({el['name']} has fewer lines than announced)")
        pos += el["count"]
        if el["name"] == "vertex":
            cols = [p[0] for p in el["props"]]
            if any(len(p) != 2 for p in el["props"]):
                raise InputFormatError(f"{name}: unsupported list property in PLY vertices")
            values = np.array(" ".join(lines).split(), dtype=np.float64)
            if values.size != len(cols) * el["count"]:
                raise InputFormatError(f"{name}: corrupt PLY vertex lines")
            values = values.reshape(el["count"], len(cols))
            out["vertex"] = {c: values[:, i] for i, c in enumerate(cols)}
        elif el["name"] == "face":
            rows = [np.array(line.split(), dtype=np.int64) for line in lines]
            for r in rows:
                if r.size == 0 or r[0] + 1 > r.size:
                    raise InputFormatError(f"{name}: corrupt PLY face line")
            out["face"] = [r[1 : 1 + r[0]] for r in rows]
    return out


def _triangulate(polys) -> np.ndarray:
    if isinstance(polys, np.ndarray):
        if polys.shape[1] == 3:
            return polys
        k = polys.shape[1]
        return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, k - 1)])
    tris = [p[[0, i, i + 1]] for p in polys for i in range(1, len(p) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def read_ply(path) -> Mesh:
    """Read an ASCII or binary PLY into a Mesh (normals and uniform colour kept)."""
    path = Path(path)
    name = path.name
    data = path.read_bytes()
    fmt, elements, comments, offset = _parse_header(data, name)
    if fmt == "ascii":
        lines = [ln for ln in data[offset:].decode("ascii", "replace").splitlines() if ln.strip()]
        parsed = _read_ascii_elements(lines, elements, name)
        vertex, polys = parsed.get("vertex"), parsed.get("face")
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        vertex = polys = None
        for el in elements:
            arr, offset = _read_binary_element(data, offset, el, endian, name)
            if el["name"] == "vertex":
                vertex = {key: arr[key] for key in arr.dtype.names}
            elif el["name"] == "face":
                polys = arr
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise InputFormatError(f"{name}: PLY without x/y/z vertex coordinates")
    if polys is None:
        raise InputFormatError(f"{name}: PLY without faces (a point cloud, not a mesh)")
    vertices = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], axis=1)
    faces = _triangulate(polys)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputFormatError(f"{name}: PLY face indices outside the {len(vertices)} vertices")
    normals = None
    if all(k in vertex for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vertex[k], np.float64) for k in ("nx", "ny", "nz")], axis=1)
    color = None
    if all(k in vertex for k in ("red", "green", "blue")) and len(vertices):
        rgb = np.stack([np.asarray(vertex[k]) for k in ("red", "green", "blue")], axis=1)
        if np.all(rgb == rgb[0]):
            color = tuple(int(c) for c in rgb[0])
    space = "LPS"
    for c in comments:
        m = re.search(r"SPACE=(LPS|RAS)", c, flags=re.IGNORECASE)
        if m:
            space = m.group(1).upper()
    return Mesh(vertices=vertices, faces=faces, normals=normals, color=color, space=space)
