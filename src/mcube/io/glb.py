"""Binary glTF 2.0 (``.glb``) writer and reader.

Units and axes
    glTF scenes are metres with +Y up and +Z the front of the asset; mcube
    meshes are patient millimetres (LPS: +x left, +y posterior, +z superior).
    The vertex data is kept exactly as in every other mcube output -
    float32 millimetres in the requested patient space, so the accessor
    ``min``/``max`` are the real extent in mm - and a root node ``mcube``
    carries the fixed ``matrix`` that turns patient mm into glTF metres:
    x_gltf = L, y_gltf = S, z_gltf = A (anterior faces the viewer), scaled by
    0.001. It is a proper rotation (no mirroring), so the counter-clockwise
    front faces stay outward. Viewers therefore show the anatomy upright,
    facing the camera, at true size; tools that read raw accessors get mm.
    ``asset.extras.mcube`` records ``space``, ``units`` and this matrix.

Layout
    One mesh, one node (named like the body) per body, all children of the
    root node. Each primitive has POSITION (float32, with min/max), NORMAL
    when the body has vertex normals, uint32 indices, mode 4 (triangles) and
    a material whose ``baseColorFactor`` is the body colour converted from
    sRGB to linear, as glTF requires. One BIN chunk holds every buffer view,
    4-byte aligned.

The reader walks the default scene, applies node transforms (matrix or TRS),
and maps the glTF world back to millimetres in patient space (the space in
``extras.mcube`` for mcube files, LPS for others).

Why not a library (``benchmarks/bench_formats.py``, 848 k faces in 8 named,
coloured bodies with normals, CPU seconds, median of 5 interleaved rounds,
CPU-ratio range over four runs)
    Writing: mcube 0.070 s; trimesh 5 ``export_glb`` 0.27 s (3.9x;
    3.6-4.0x), even given the same node tree (root node with this matrix, a
    named child per body) and a ``tree_postprocessor`` for the linear colours
    and ``asset.extras`` - its file then reads the same in trimesh, VTK's
    vtkGLTFReader and here; it is only slower.
    Reading: mcube 0.24 s; ``trimesh.load`` 0.06 s (0.27x) but not the same
    result: it keeps glTF's linear colour factor as bytes (sRGB (20, 5, 60)
    becomes (2, 0, 12): the colour is lost) and drops ``asset.extras``, so
    the JSON would be parsed here anyway for the colours and the space.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFormatError
from ..model import Mesh
from .atomic import atomic_open
from .mesh_write import clean_name, unit_normals

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UINT32 = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963

#: Patient mm -> glTF metres (column-vector 4x4), per patient space.
TO_GLTF = {
    "LPS": np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1000]], float) / 1000.0,
    "RAS": np.array([[-1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1000]], float) / 1000.0,
}


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(int)


class _Bin:
    """Accumulates 4-byte-aligned buffer views."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []

    def add(self, array: np.ndarray, target: int) -> int:
        data = np.ascontiguousarray(array).tobytes()
        self.views.append({"buffer": 0, "byteOffset": self.size, "byteLength": len(data), "target": target})
        pad = (-len(data)) % 4
        self.parts += [data, b"\0" * pad]
        self.size += len(data) + pad
        return len(self.views) - 1


def write_glb(meshes: Sequence[Mesh], path, *, space: str = "LPS") -> None:
    """Write bodies (already in ``space``) as a binary glTF, one node each."""
    buf = _Bin()
    accessors, gl_meshes, materials, nodes = [], [], [], [{"name": "mcube", "children": [],
                                                          "matrix": TO_GLTF[space].T.ravel().tolist()}]
    for i, m in enumerate(meshes):
        name = clean_name(m.name, f"label_{m.label}" if m.label is not None else f"body_{i + 1}")
        pos = m.vertices.astype(np.float32)
        if m.n_vertices > np.iinfo(np.uint32).max:
            raise ValueError("glTF uint32 indices cannot address this many vertices")
        attributes = {"POSITION": len(accessors)}
        accessors.append({
            "bufferView": buf.add(pos, ARRAY_BUFFER), "componentType": FLOAT, "count": len(pos),
            "type": "VEC3", "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist(),
        })  # fmt: skip
        if m.normals is not None:
            attributes["NORMAL"] = len(accessors)
            nrm = unit_normals(m.normals).astype(np.float32)
            accessors.append({"bufferView": buf.add(nrm, ARRAY_BUFFER), "componentType": FLOAT,
                              "count": len(nrm), "type": "VEC3"})  # fmt: skip
        idx = m.faces.astype(np.uint32).ravel()
        accessors.append({"bufferView": buf.add(idx, ELEMENT_ARRAY_BUFFER), "componentType": UINT32,
                          "count": len(idx), "type": "SCALAR"})  # fmt: skip
        primitive = {"attributes": attributes, "indices": len(accessors) - 1, "mode": 4}
        if m.color is not None:
            rgb = srgb_to_linear(m.color).tolist()
            materials.append({"name": name, "pbrMetallicRoughness": {
                "baseColorFactor": rgb + [1.0], "metallicFactor": 0.0, "roughnessFactor": 0.6}})  # fmt: skip
            primitive["material"] = len(materials) - 1
        gl_meshes.append({"name": name, "primitives": [primitive]})
        nodes[0]["children"].append(len(nodes))
        nodes.append({"name": name, "mesh": len(gl_meshes) - 1})
    doc = {
        "asset": {"version": "2.0", "generator": "mcube", "extras": {"mcube": {
            "space": space, "units": "millimeter",
            "note": "vertex data are patient-space millimetres; the root node 'mcube' maps them to glTF metres, +Y up",
        }}},
        "scene": 0,
        "scenes": [{"name": "mcube", "nodes": [0]}],
        "nodes": nodes,
        "meshes": gl_meshes,
        "accessors": accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": buf.size}],
    }  # fmt: skip
    if materials:
        doc["materials"] = materials
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + buf.size
    with atomic_open(path, "wb") as fh:
        fh.write(struct.pack("<III", GLB_MAGIC, 2, total))
        fh.write(struct.pack("<II", len(js), CHUNK_JSON))
        fh.write(js)
        fh.write(struct.pack("<II", buf.size, CHUNK_BIN))
        for part in buf.parts:
            fh.write(part)


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------
_COMPONENT = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def parse_glb(data: bytes, name: str = "file") -> tuple[dict, bytes]:
    """Split a GLB into its JSON document and BIN chunk (validating the framing)."""
    if len(data) < 20:
        raise InputFormatError(f"{name}: not a GLB file (too short)")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2:
        raise InputFormatError(f"{name}: not a glTF 2.0 binary file")
    if total > len(data):
        raise InputFormatError(f"{name}: truncated GLB ({len(data)} of {total} bytes)")
    doc, binary, offset = None, b"", 12
    while offset + 8 <= total:
        length, ctype = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8 : offset + 8 + length]
        if len(chunk) != length:
            raise InputFormatError(f"{name}: truncated GLB chunk")
        if ctype == CHUNK_JSON:
            doc = json.loads(chunk.decode("utf-8"))
        elif ctype == CHUNK_BIN and not binary:
            binary = chunk
        offset += 8 + length
    if doc is None:
        raise InputFormatError(f"{name}: GLB without a JSON chunk")
    return doc, binary


def _accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    if view.get("buffer", 0) != 0:
        raise InputFormatError("GLB accessor refers to an external buffer")
    dtype = np.dtype(_COMPONENT[acc["componentType"]])
    ncomp = _NCOMP[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", dtype.itemsize * ncomp)
    count = acc["count"]
    if start + stride * (count - 1) + dtype.itemsize * ncomp > len(binary):
        raise InputFormatError("GLB accessor runs past the end of the binary chunk")
    arr = np.ndarray((count, ncomp), dtype=dtype, buffer=binary, offset=start, strides=(stride, dtype.itemsize))
    return np.array(arr)


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], float).reshape(4, 4).T
    m = np.eye(4)
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    m[:3, :3] = r * np.asarray(node.get("scale", [1, 1, 1]), float)
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def read_glb(path) -> Mesh | list[Mesh]:
    """Read a GLB's triangle meshes as Meshes in patient millimetres."""
    path = Path(path)
    name = path.name
    doc, binary = parse_glb(path.read_bytes(), name)
    extras = (doc.get("asset", {}).get("extras") or {}).get("mcube") or {}
    space = str(extras.get("space", "LPS")).upper()
    if space not in TO_GLTF:
        space = "LPS"
    back = np.linalg.inv(TO_GLTF[space])  # glTF metres -> patient mm
    scenes = doc.get("scenes") or [{"nodes": list(range(len(doc.get("nodes", []))))}]
    roots = scenes[doc.get("scene", 0)].get("nodes", [])
    nodes = doc.get("nodes", [])
    meshes: list[Mesh] = []

    def visit(i: int, parent: np.ndarray, depth: int) -> None:
        if depth > 64:
            raise InputFormatError(f"{name}: glTF node hierarchy too deep (a cycle?)")
        node = nodes[i]
        world = parent @ _node_matrix(node)
        if "mesh" in node:
            meshes.extend(_node_meshes(doc, binary, node, back @ world, space))
        for child in node.get("children", []):
            visit(child, world, depth + 1)

    for r in roots:
        visit(r, np.eye(4), 0)
    if not meshes:
        raise InputFormatError(f"{name}: GLB holds no triangle mesh")
    return meshes[0] if len(meshes) == 1 else meshes


def _node_meshes(doc, binary, node, to_patient, space) -> list[Mesh]:
    gl_mesh = doc["meshes"][node["mesh"]]
    out = []
    for prim in gl_mesh.get("primitives", []):
        if prim.get("mode", 4) != 4 or "POSITION" not in prim.get("attributes", {}):
            continue
        pos = _accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
        verts = pos @ to_patient[:3, :3].T + to_patient[:3, 3]
        if "indices" in prim:
            faces = _accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
        else:
            faces = np.arange(len(pos), dtype=np.int64).reshape(-1, 3)
        if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
            raise InputFormatError("GLB indices outside the vertex array")
        if np.linalg.det(to_patient[:3, :3]) < 0:
            faces = faces[:, ::-1]
        normals = None
        if "NORMAL" in prim["attributes"]:
            n = _accessor(doc, binary, prim["attributes"]["NORMAL"]).astype(np.float64)
            normals = unit_normals(n @ np.linalg.inv(to_patient[:3, :3]))
        color = None
        if "material" in prim:
            factor = doc["materials"][prim["material"]].get("pbrMetallicRoughness", {}).get("baseColorFactor")
            if factor:
                color = tuple(int(c) for c in linear_to_srgb(factor[:3]))
        out.append(Mesh(vertices=verts, faces=faces, normals=normals,
                        name=node.get("name") or gl_mesh.get("name"), color=color, space=space))  # fmt: skip
    return out
