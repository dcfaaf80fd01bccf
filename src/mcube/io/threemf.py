"""3MF (3D Manufacturing Format, core spec 1.x) writer and reader.

Package layout written (the minimum a consumer such as PrusaSlicer needs):

* ``[Content_Types].xml`` - ``rels`` and ``model`` content types;
* ``_rels/.rels`` - the StartPart relationship to ``/3D/3dmodel.model``;
* ``3D/3dmodel.model`` - ``<model unit="millimeter">`` with metadata
  (Application, Description carrying ``SPACE=LPS``), one ``<basematerials>``
  group holding the body colours as sRGB ``displaycolor``, one
  ``<object type="model">`` per body with its ``name`` (and ``pid``/``pindex``
  when coloured), and one build ``<item>`` per object, without transforms.

Coordinates are the patient-space millimetres themselves (z = superior, so a
body stands upright on the build plate); slicers move objects onto the bed.
Triangles are counter-clockwise seen from outside, as the spec requires.
The spec also requires the three vertex indices of a triangle to be
distinct, so triangles that repeat a vertex (zero area) are left out.

The reader follows the StartPart relationship, scales the model ``unit`` to
millimetres, resolves components and applies component and build-item
transforms (3MF's row-vector ``m00 ... m32`` convention).

Why not a library (``benchmarks/bench_formats.py``, 848 k faces in 8 named,
coloured bodies, CPU seconds, median of 5 interleaved rounds, CPU-ratio
range over four runs)
    Writing: mcube 2.05 s. lib3mf 2.5 1.08 s (0.54x; 0.54-0.60x), but its
    number formatting is not float32 round-trip exact: 657,179 coordinates
    (8.6 %) come back one float32 step or more off (up to 3e-5 mm), at every
    ``SetDecimalPrecision`` tried (6, 7, 9, 12) - after mcube has checked
    its final float32 positions for coincident vertices and degenerate
    faces. trimesh 5 3.6 s (1.8x; 1.7-1.8x), needs lxml, writes no colours.
    Reading: mcube 1.60 s, +515 MB. lib3mf 1.00 s, +73 MB (0.64x;
    0.51-0.64x, through its C entry points and numpy buffers; about 1.15x
    through the binding's Python lists), exact, names and colours; but it
    refuses packages without ``[Content_Types].xml`` or ``_rels/.rels``,
    which this reader reads ("The call parameter to the function was
    invalid"), and leaves units, components and transforms to the caller.
    trimesh 3.3 s, +1.3 GB (1.9x), no colours.
"""
from __future__ import annotations

import io
import itertools
import re
import zipfile
from pathlib import Path
from typing import Sequence
from xml.etree import ElementTree as ET
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from ..errors import InputFormatError
from ..model import Mesh
from .atomic import atomic_open
from .mesh_write import clean_name, format_rows

CORE_NS = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
MODEL_PATH = "3D/3dmodel.model"
REL_TYPE_MODEL = "http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"

CONTENT_TYPES = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Types xmlns="http://schemas.openxmlformats.org/package/2006/content-types">'
    '<Default Extension="rels" ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
    '<Default Extension="model" ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
    "</Types>\n"
)
RELS = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
    f'<Relationship Target="/{MODEL_PATH}" Id="rel0" Type="{REL_TYPE_MODEL}"/>'
    "</Relationships>\n"
)
UNIT_TO_MM = {"micron": 0.001, "millimeter": 1.0, "centimeter": 10.0, "inch": 25.4, "foot": 304.8, "meter": 1000.0}


def _hex(color) -> str:
    r, g, b = (int(c) for c in color)
    return f"#{r:02X}{g:02X}{b:02X}FF"


def write_3mf(meshes: Sequence[Mesh], path, *, space: str = "LPS") -> None:
    """Write bodies (already in ``space``) as separate 3MF objects."""
    colored = [i for i, m in enumerate(meshes) if m.color is not None]
    names = [clean_name(m.name, f"label_{m.label}" if m.label is not None else f"body_{i + 1}") for i, m in enumerate(meshes)]
    est_bytes = sum(60 * m.n_vertices + 55 * m.n_faces for m in meshes)
    with atomic_open(path, "wb") as fh, zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        zf.writestr("[Content_Types].xml", CONTENT_TYPES)
        zf.writestr("_rels/.rels", RELS)
        with zf.open(MODEL_PATH, "w", force_zip64=est_bytes > 2**31 - 2**26) as part:

            def put(text: str) -> None:
                part.write(text.encode("utf-8"))

            put('<?xml version="1.0" encoding="UTF-8"?>\n')
            put(f'<model unit="millimeter" xml:lang="en-US" xmlns="{CORE_NS}">\n')
            put('<metadata name="Application">mcube</metadata>\n')
            put(f'<metadata name="Description">{escape(f"mcube SPACE={space}; units millimetre")}</metadata>\n')
            put("<resources>\n")
            material_id, first_object = 1, 2
            if colored:
                put(f'<basematerials id="{material_id}">\n')
                for i in colored:
                    put(f"<base name={quoteattr(names[i])} displaycolor={quoteattr(_hex(meshes[i].color))}/>\n")
                put("</basematerials>\n")
            for i, m in enumerate(meshes):
                attrs = f'id="{first_object + i}" type="model" name={quoteattr(names[i])}'
                if i in colored:
                    attrs += f' pid="{material_id}" pindex="{colored.index(i)}"'
                put(f"<object {attrs}>\n<mesh>\n<vertices>\n")
                for block in format_rows('<vertex x="%.9g" y="%.9g" z="%.9g"/>\n', m.vertices):
                    put(block)
                put("</vertices>\n<triangles>\n")
                f = m.faces
                keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
                for block in format_rows('<triangle v1="%d" v2="%d" v3="%d"/>\n', f[keep]):
                    put(block)
                put("</triangles>\n</mesh>\n</object>\n")
            put("</resources>\n<build>\n")
            for i in range(len(meshes)):
                put(f'<item objectid="{first_object + i}"/>\n')
            put("</build>\n</model>\n")


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------
def _model_part(zf: zipfile.ZipFile) -> str:
    try:
        rels = ET.fromstring(zf.read("_rels/.rels"))
        for rel in rels:
            if rel.get("Type", "").endswith("/3dmodel") and rel.get("Target"):
                return rel.get("Target").lstrip("/")
    except KeyError:
        pass
    return MODEL_PATH


def _matrix(text: str | None) -> np.ndarray:
    """3MF ``m00 m01 m02 m10 ... m32`` as a 4x4 matrix acting on column vectors."""
    m = np.eye(4)
    if text:
        vals = [float(v) for v in text.split()]
        if len(vals) != 12:
            raise InputFormatError(f"3MF transform needs 12 numbers, got {len(vals)}")
        rows = np.array(vals).reshape(4, 3)  # row-vector convention: p' = [p 1] @ rows
        m[:3, :3] = rows[:3].T
        m[:3, 3] = rows[3]
    return m


def read_3mf(path) -> Mesh | list[Mesh]:
    """Read the build items of a 3MF as Meshes (mm, transforms applied)."""
    path = Path(path)
    name = path.name
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise InputFormatError(f"{name}: not a 3MF file (not a valid zip archive)") from None
    with zf:
        part = _model_part(zf)
        try:
            fh = zf.open(part)
        except KeyError:
            raise InputFormatError(f"{name}: 3MF without its model part {part}") from None
        with fh:
            raw = fh.read()
    skeleton, payloads = _split_mesh_payloads(raw, name)
    objects, build, unit, space, colors = _parse_model(io.BytesIO(skeleton), name, payloads)
    scale = UNIT_TO_MM.get(unit)
    if scale is None:
        raise InputFormatError(f"{name}: unknown 3MF unit {unit!r}")
    meshes = []
    for oid, transform in build:
        parts = _flatten(objects, oid, transform, name, depth=0)
        if not parts:
            continue
        verts = np.concatenate([p[0] for p in parts]) * scale
        offsets = np.cumsum([0] + [len(p[0]) for p in parts])
        faces = np.concatenate([p[1] + off for p, off in zip(parts, offsets[:-1])])
        obj = objects[oid]
        meshes.append(Mesh(vertices=verts, faces=faces, name=obj["name"], color=colors.get(oid), space=space))
    if not meshes:
        raise InputFormatError(f"{name}: 3MF build holds no mesh")
    return meshes[0] if len(meshes) == 1 else meshes


def _flatten(objects, oid, transform, name, depth):
    if depth > 32:
        raise InputFormatError(f"{name}: 3MF components nest too deeply (a cycle?)")
    if oid not in objects:
        raise InputFormatError(f"{name}: 3MF references undefined object {oid}")
    obj = objects[oid]
    out = []
    if obj["vertices"] is not None and len(obj["faces"]):
        v = obj["vertices"] @ transform[:3, :3].T + transform[:3, 3]
        f = obj["faces"]
        if np.linalg.det(transform[:3, :3]) < 0:
            f = f[:, ::-1]  # the spec: a mirroring transform must not flip the volume's sign
        out.append((v, f))
    for cid, ctrans in obj["components"]:
        out += _flatten(objects, cid, transform @ ctrans, name, depth + 1)
    return out


_VERTEX = re.compile(rb'<vertex\s+x="([^"]*)"\s+y="([^"]*)"\s+z="([^"]*)"\s*/>')
_TRIANGLE = re.compile(rb'<triangle\s+v1="(\d+)"\s+v2="(\d+)"\s+v3="(\d+)"[^>]*/>')


class _NotCanonical(Exception):
    pass


def _numbers(matches, dtype, name) -> np.ndarray:
    """(n, 3) array from regex groups, via one C-level text parse."""
    import warnings

    text = b" ".join(itertools.chain.from_iterable(matches))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # fromstring stops early on bad text: checked below
        arr = np.fromstring(text, dtype=dtype, sep=" ") if text else np.zeros(0, dtype)
    if arr.size != 3 * len(matches):
        raise InputFormatError(f"{name}: corrupt 3MF (a vertex or triangle attribute is not a number)")
    return arr.reshape(-1, 3)


def _split_mesh_payloads(raw: bytes, name: str):
    """Pull vertex/triangle arrays out of the XML with regular expressions.

    Parsing a million ``<vertex>`` elements one by one costs ~10 s in
    ElementTree; when every element is in the usual attribute order (x y z,
    v1 v2 v3 - as mcube, lib3mf and the slicers write) the numbers are taken
    with one regex pass per mesh and parsed by NumPy (~4x faster), and the
    remaining small XML skeleton is parsed normally. Anything unusual (other
    attribute order, namespace prefixes) falls back to the element parser.
    """
    payloads, pieces, pos = [], [], 0
    try:
        while True:
            start = raw.find(b"<mesh>", pos)
            if start < 0:
                break
            end = raw.find(b"</mesh>", start)
            if end < 0:
                raise _NotCanonical
            body = raw[start + 6 : end]
            verts, tris = _VERTEX.findall(body), _TRIANGLE.findall(body)
            n_vertex = body.count(b"<vertex")  # "<vertices" does not contain "<vertex"
            n_triangle = body.count(b"<triangle") - body.count(b"<triangles")
            if len(verts) != n_vertex or len(tris) != n_triangle:
                raise _NotCanonical
            payloads.append((_numbers(verts, np.float64, name), _numbers(tris, np.int64, name)))
            pieces += [raw[pos:start], b"<mesh/>"]
            pos = end + 7
    except _NotCanonical:
        return raw, None
    pieces.append(raw[pos:])
    return b"".join(pieces), payloads


def _parse_model(fh, name, payloads=None):
    ns = "{" + CORE_NS + "}"
    objects: dict[str, dict] = {}
    materials: dict[str, list] = {}
    colors: dict[str, tuple[int, int, int]] = {}
    build: list[tuple[str, np.ndarray]] = []
    unit, space = "millimeter", "LPS"
    verts: list = []
    tris: list = []
    current = None
    mesh_count = 0
    try:
        for event, el in ET.iterparse(fh, events=("start", "end")):
            tag = el.tag.replace(ns, "")
            if event == "start":
                if tag == "model":
                    unit = el.get("unit", "millimeter")
                elif tag == "object":
                    current = {"name": el.get("name"), "vertices": None, "faces": np.zeros((0, 3), np.int64), "components": []}
                    objects[el.get("id")] = current
                    pid, pindex = el.get("pid"), el.get("pindex")
                    if pid in materials and pindex is not None and int(pindex) < len(materials[pid]):
                        colors[el.get("id")] = materials[pid][int(pindex)]
                continue
            if tag == "vertex":
                verts.append((el.get("x"), el.get("y"), el.get("z")))
            elif tag == "triangle":
                tris.append((el.get("v1"), el.get("v2"), el.get("v3")))
            elif tag == "base":
                materials.setdefault("_pending", []).append(_parse_color(el.get("displaycolor")))
            elif tag == "basematerials":
                materials[el.get("id")] = materials.pop("_pending", [])
            elif tag == "mesh" and current is not None:
                if payloads is not None:
                    current["vertices"], current["faces"] = payloads[mesh_count]
                else:
                    current["vertices"] = np.array(verts, dtype=np.float64).reshape(-1, 3)
                    current["faces"] = np.array(tris, dtype=np.int64).reshape(-1, 3)
                mesh_count += 1
                if current["faces"].size and (
                    current["faces"].min() < 0 or current["faces"].max() >= len(current["vertices"])
                ):
                    raise InputFormatError(f"{name}: 3MF triangle indices outside the object's vertices")
                verts, tris = [], []
            elif tag == "component" and current is not None:
                current["components"].append((el.get("objectid"), _matrix(el.get("transform"))))
            elif tag == "item":
                build.append((el.get("objectid"), _matrix(el.get("transform"))))
            elif tag == "metadata" and el.get("name") == "Description" and el.text:
                m = re.search(r"SPACE=(LPS|RAS)", el.text, flags=re.IGNORECASE)
                if m:
                    space = m.group(1).upper()
            if tag in ("vertices", "triangles", "mesh", "base", "item", "component"):
                el.clear()  # bounded memory: drop the parsed subtree
    except ET.ParseError as exc:
        raise InputFormatError(f"{name}: corrupt 3MF model XML ({exc})") from None
    except (TypeError, ValueError, IndexError):
        raise InputFormatError(f"{name}: corrupt 3MF (a vertex or triangle attribute is missing or not a number)") from None
    return objects, build, unit, space, colors


def _parse_color(text: str | None):
    if text and re.fullmatch(r"#[0-9A-Fa-f]{6}([0-9A-Fa-f]{2})?", text):
        return tuple(int(text[i : i + 2], 16) for i in (1, 3, 5))
    return None
