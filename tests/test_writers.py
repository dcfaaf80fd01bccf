"""Mesh writers and readers: STL, PLY, OBJ, 3MF, GLB."""
from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
import time
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcube.errors import EmptyResultError, InputFormatError, InputNotFoundError, UsageError
from mcube.io.mesh_read import read_mesh
from mcube.io.mesh_write import write_mesh
from mcube.io.stl import STL_DTYPE, merge_float32_points, stl_header, stl_records
from mcube.model import Mesh

FORMATS = ["stl", "ply", "obj", "3mf", "glb"]
NS3MF = "{http://schemas.microsoft.com/3dmanufacturing/core/2015/02}"


def icosphere(radius=10.0, center=(0.0, 0.0, 0.0), subdivisions=2) -> Mesh:
    """A closed, outward-wound sphere built here (no library) by subdividing an icosahedron."""
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(subdivisions):
        cache, new_faces = {}, []

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new_faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = new_faces
    unit = np.array(verts)
    return Mesh(vertices=unit * radius + np.asarray(center), faces=np.array(f), normals=unit.copy())


def signed_volume(m: Mesh) -> float:
    a, b, c = (m.vertices[m.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def corners(m: Mesh) -> np.ndarray:
    """Per-face corner coordinates: independent of vertex numbering."""
    return m.vertices[m.faces]


@pytest.fixture
def liver():
    m = icosphere(30.0, center=(-120.5, 45.25, -310.0))
    return m.copy_with(name="liver", label=5, color=(221, 130, 101))


@pytest.fixture
def spleen():
    return icosphere(12.0, center=(60.0, 20.0, -300.0), subdivisions=1).copy_with(name="spleen", label=1)


# --------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_roundtrip_single_body(tmp_path, liver, fmt):
    path = write_mesh(liver, tmp_path / f"liver.{fmt}")
    back = read_mesh(path)
    assert isinstance(back, Mesh)
    assert back.n_faces == liver.n_faces
    assert back.n_vertices == liver.n_vertices  # STL: shared vertices merged back exactly
    # Same corners face by face, to float32 precision (|x| ~ 340 mm: ulp 3e-5 mm).
    np.testing.assert_allclose(corners(back), corners(liver), rtol=0, atol=1e-4)
    vol = signed_volume(liver)
    assert vol > 0 and signed_volume(back) == pytest.approx(vol, rel=1e-6)  # outward winding kept
    assert back.space == "LPS"
    if fmt in ("3mf", "glb"):
        assert back.name == "liver" and back.color == (221, 130, 101)
    if fmt == "ply":  # per-vertex colour, uniform for one body
        assert back.color == (221, 130, 101)
    if fmt == "obj":
        assert back.name == "liver"
    if fmt in ("ply", "obj", "glb"):
        np.testing.assert_allclose(back.normals, liver.normals, atol=1e-6)


@pytest.mark.parametrize("fmt", FORMATS)
def test_multibody(tmp_path, liver, spleen, fmt):
    back = read_mesh(write_mesh([liver, spleen], tmp_path / f"two.{fmt}"))
    if fmt in ("stl", "ply"):  # merged into one body
        assert isinstance(back, Mesh)
        assert back.n_faces == liver.n_faces + spleen.n_faces
        np.testing.assert_allclose(corners(back), np.concatenate([corners(liver), corners(spleen)]), atol=1e-4)
    else:  # OBJ groups, 3MF objects, GLB nodes stay separate and named
        assert [m.name for m in back] == ["liver", "spleen"]
        for got, want in zip(back, (liver, spleen)):
            np.testing.assert_allclose(corners(got), corners(want), atol=1e-4)
        if fmt in ("3mf", "glb"):
            assert [m.color for m in back] == [(221, 130, 101), None]


@pytest.mark.parametrize("fmt", FORMATS)
def test_ras_output_negates_x_and_y(tmp_path, liver, fmt):
    lps = read_mesh(write_mesh(liver, tmp_path / f"lps.{fmt}"))
    ras = read_mesh(write_mesh(liver, tmp_path / f"ras.{fmt}", space="RAS"))
    assert ras.space == "RAS"
    np.testing.assert_allclose(corners(ras), corners(lps) * [-1, -1, 1], atol=1e-4)
    assert signed_volume(ras) == pytest.approx(signed_volume(lps), rel=1e-6)  # a rotation: not mirrored


@pytest.mark.parametrize("fmt", FORMATS)
def test_header_records_space(tmp_path, liver, fmt):
    for space in ("LPS", "RAS"):
        data = write_mesh(liver, tmp_path / f"{space}.{fmt}", space=space).read_bytes()
        if fmt == "3mf":
            with zipfile.ZipFile(tmp_path / f"{space}.{fmt}") as zf:
                data = zf.read("3D/3dmodel.model")
        assert f"SPACE={space}".encode() in data[:4096] or f'"space":"{space}"'.encode() in data[:4096]


def test_no_temporary_files_left(tmp_path, liver):
    for fmt in FORMATS:
        write_mesh(liver, tmp_path / f"x.{fmt}")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"x.{f}" for f in FORMATS)


def test_write_errors(tmp_path, liver):
    with pytest.raises(UsageError, match="unsupported mesh format"):
        write_mesh(liver, tmp_path / "x.vtk")
    with pytest.raises(UsageError, match="LPS or RAS"):
        write_mesh(liver, tmp_path / "x.stl", space="RAI")
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    with pytest.raises(EmptyResultError):
        write_mesh([empty, empty], tmp_path / "x.stl")
    # Empty bodies among real ones are skipped.
    back = read_mesh(write_mesh([empty, liver], tmp_path / "y.3mf"))
    assert isinstance(back, Mesh) and back.name == "liver"


# --------------------------------------------------------------------------
# STL specifics
# --------------------------------------------------------------------------
def admesh_says_ascii(data: bytes) -> bool:
    """PrusaSlicer/admesh rule: ASCII when none of the 128 bytes after the header exceeds 127."""
    return not any(b > 127 for b in data[84 : 84 + 128])


# Three facets on round coordinates in the positive octant: every byte of
# the first 128 body bytes is <= 127 when written naively (normals from the
# winding, attribute 0). Found by a search over small grid triangles.
SMALL_TRIS = np.array(
    [
        [[9, 12, 12], [0, 12, 14], [2, 10, 14]],
        [[14, 13, 3], [8, 3, 11], [13, 0, 13]],
        [[0, 12, 8], [10, 2, 8], [11, 3, 0]],
        [[13, 0.5, 9], [11, 10, 3], [8, 15, 2]],  # admesh refuses binary files under 4 facets
    ],
    dtype=np.float64,
)


def naive_stl(vertices, faces) -> bytes:
    tri = vertices[faces].astype(np.float32)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rec = np.zeros(len(faces), STL_DTYPE)
    rec["normal"], rec["vertices"] = n, tri
    return stl_header("LPS") + struct.pack("<I", len(faces)) + rec.tobytes()


def test_stl_binary_detection_guard(tmp_path):
    mesh = Mesh(SMALL_TRIS.reshape(-1, 3), np.arange(12).reshape(4, 3))
    assert admesh_says_ascii(naive_stl(mesh.vertices, mesh.faces))  # the hazard is real
    data = write_mesh(mesh, tmp_path / "small.stl").read_bytes()
    assert not admesh_says_ascii(data)
    rec = np.frombuffer(data, STL_DTYPE, offset=84)
    np.testing.assert_array_equal(rec["vertices"], SMALL_TRIS.astype(np.float32))  # geometry untouched
    assert np.all(rec["attr"] == 0)
    exact = naive_stl(mesh.vertices, mesh.faces)
    exact_normals = np.frombuffer(exact, STL_DTYPE, offset=84)["normal"]
    np.testing.assert_allclose(rec["normal"], exact_normals, rtol=0, atol=2e-5)


@pytest.mark.skipif(shutil.which("admesh") is None, reason="admesh not installed")
def test_stl_guard_admesh_reads_binary(tmp_path):
    # The naive file sends admesh into its ASCII parser (it never returns on
    # this one), so only the guarded file is run through the real program.
    mesh = Mesh(SMALL_TRIS.reshape(-1, 3), np.arange(12).reshape(4, 3))
    path = write_mesh(mesh, tmp_path / "small.stl")
    out = subprocess.run(["admesh", str(path)], capture_output=True, timeout=30).stdout.decode("utf-8", "replace")
    assert re.search(r"File type\s*:\s*Binary STL file", out)
    assert re.search(r"Number of facets\s*:\s*4\b", out)


def test_stl_guard_on_degenerate_first_facet(tmp_path):
    # Zero-area first facets have normal (0, 0, 0): the guard writes -0.0.
    v = np.array([[2, 2, 2], [2, 2, 2], [3, 3, 3], [0.5, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5], [0, 1, 2]])
    naive = np.zeros(len(f), STL_DTYPE)
    naive["vertices"] = v[f]  # every normal is (0, 0, 0): the facets have no area
    assert admesh_says_ascii(stl_header("LPS") + struct.pack("<I", len(f)) + naive.tobytes())
    data = write_mesh(Mesh(v, f), tmp_path / "degenerate.stl").read_bytes()
    assert not admesh_says_ascii(data)
    np.testing.assert_array_equal(np.frombuffer(data, STL_DTYPE, offset=84)["vertices"], naive["vertices"])
    rec = np.frombuffer(data, STL_DTYPE, offset=84)
    assert rec["normal"][0, 0] == 0.0 and np.signbit(rec["normal"][0, 0])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(*[st.sampled_from([0.0, 0.5, 0.75, 2.0, 3.0, 8.0, 9.0, 12.0, 15.0])] * 9),
        min_size=1,
        max_size=4,
    )
)
def test_stl_guard_property(coords):
    tri = np.array(coords, float).reshape(-1, 3, 3)
    rec = stl_records(tri.reshape(-1, 3), np.arange(tri.shape[0] * 3).reshape(-1, 3))
    body = rec.view(np.uint8)
    assert body[:128].max() > 127
    np.testing.assert_array_equal(rec["vertices"], tri.astype(np.float32))


def test_stl_header_and_normals(tmp_path, liver):
    data = write_mesh(liver, tmp_path / "l.stl").read_bytes()
    assert data[:80].rstrip(b"\0") == b"mcube SPACE=LPS"
    assert struct.unpack_from("<I", data, 80)[0] == liver.n_faces
    assert len(data) == 84 + 50 * liver.n_faces
    rec = np.frombuffer(data, STL_DTYPE, offset=84)
    centroid = rec["vertices"].mean(axis=1) - np.array([-120.5, 45.25, -310.0], np.float32)
    radial = centroid / np.linalg.norm(centroid, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", rec["normal"], radial) > 0.98)  # outward, unit
    np.testing.assert_allclose(np.linalg.norm(rec["normal"], axis=1), 1.0, atol=1e-6)


def test_stl_readable_by_trimesh(tmp_path, liver):
    trimesh = pytest.importorskip("trimesh")
    tm = trimesh.load(write_mesh(liver, tmp_path / "l.stl"), process=False)
    np.testing.assert_allclose(tm.vertices.reshape(-1, 3, 3), corners(liver), atol=1e-4)


def test_stl_ascii_reader_merges_vertices(tmp_path):
    tet = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    lines = ["solid tet SPACE=RAS"]
    for f in faces:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {x:e} {y:e} {z:e}" for x, y, z in tet[f]]
        lines += ["    endloop", "  endfacet"]
    lines.append("endsolid tet")
    (tmp_path / "tet.stl").write_text("\n".join(lines) + "\n")
    m = read_mesh(tmp_path / "tet.stl")
    assert m.n_vertices == 4 and m.n_faces == 4 and m.space == "RAS"
    assert signed_volume(m) == pytest.approx(1000 / 6)


def test_merge_float32_points_matches_numpy_unique():
    rng = np.random.default_rng(3)
    pts = rng.integers(0, 5, (2000, 3)).astype(np.float32) * 0.5
    pts[::7, 0] = -0.0  # -0.0 must merge with +0.0
    uniq, inv = merge_float32_points(pts)
    ref = np.unique(pts, axis=0)
    assert len(uniq) == len(ref)
    np.testing.assert_array_equal(uniq[inv], pts + np.float32(0.0))
    first = [int(np.flatnonzero(inv == g)[0]) for g in range(len(uniq))]
    assert first == sorted(first)  # first-occurrence order


def test_stl_write_speed(tmp_path):
    rng = np.random.default_rng(0)
    n = 1_000_000
    faces = np.sort(rng.integers(0, n // 2, (n, 3)), axis=0)  # some locality, like a real mesh
    mesh = Mesh(rng.random((n // 2, 3)) * 200, faces)
    start = time.perf_counter()
    write_mesh(mesh, tmp_path / "big.stl")
    elapsed = time.perf_counter() - start
    assert (tmp_path / "big.stl").stat().st_size == 84 + 50 * n
    assert elapsed < 3.0, f"1 M-facet STL took {elapsed:.2f} s (~0.3 s expected on an idle machine)"


# --------------------------------------------------------------------------
# 3MF specifics
# --------------------------------------------------------------------------
def test_3mf_package_structure(tmp_path, liver, spleen):
    path = write_mesh([liver, spleen], tmp_path / "two.3mf")
    with zipfile.ZipFile(path) as zf:
        assert set(zf.namelist()) == {"[Content_Types].xml", "_rels/.rels", "3D/3dmodel.model"}
        types = ET.fromstring(zf.read("[Content_Types].xml"))
        content = {d.get("Extension"): d.get("ContentType") for d in types}
        assert content["model"] == "application/vnd.ms-package.3dmanufacturing-3dmodel+xml"
        rel = ET.fromstring(zf.read("_rels/.rels"))[0]
        assert rel.get("Target") == "/3D/3dmodel.model"
        assert rel.get("Type") == "http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"
        model = ET.fromstring(zf.read("3D/3dmodel.model"))
    assert model.tag == NS3MF + "model" and model.get("unit") == "millimeter"
    resources = model.find(NS3MF + "resources")
    bases = resources.find(NS3MF + "basematerials")
    assert [b.get("displaycolor") for b in bases] == ["#DD8265FF"]
    objects = resources.findall(NS3MF + "object")
    assert [o.get("name") for o in objects] == ["liver", "spleen"]
    assert all(o.get("type") == "model" for o in objects)
    assert objects[0].get("pid") == bases.get("id") and objects[0].get("pindex") == "0"
    assert objects[1].get("pid") is None
    tris = objects[0].find(NS3MF + "mesh").find(NS3MF + "triangles")
    idx = np.array([[int(t.get(k)) for k in ("v1", "v2", "v3")] for t in tris])
    assert len(idx) == liver.n_faces and np.all(idx[:, 0] != idx[:, 1]) and np.all(idx[:, 1] != idx[:, 2])
    items = model.find(NS3MF + "build").findall(NS3MF + "item")
    assert [i.get("objectid") for i in items] == [o.get("id") for o in objects]


def test_3mf_reader_applies_units_and_transforms(tmp_path):
    model = f"""<?xml version="1.0" encoding="UTF-8"?>
<model unit="centimeter" xmlns="{NS3MF[1:-1]}"><resources>
<object id="1" type="model"><mesh><vertices>
<vertex x="0" y="0" z="0"/><vertex x="1" y="0" z="0"/><vertex x="0" y="1" z="0"/><vertex x="0" y="0" z="1"/>
</vertices><triangles><triangle v1="0" v2="2" v3="1"/><triangle v1="0" v2="1" v3="3"/>
<triangle v1="0" v2="3" v3="2"/><triangle v1="1" v2="2" v3="3"/></triangles></mesh></object>
</resources><build><item objectid="1" transform="1 0 0 0 1 0 0 0 1 5 0 0"/></build></model>"""
    with zipfile.ZipFile(tmp_path / "cm.3mf", "w") as zf:
        zf.writestr("3D/3dmodel.model", model)
    m = read_mesh(tmp_path / "cm.3mf")
    np.testing.assert_allclose(m.vertices.min(axis=0), [50, 0, 0])  # 5 cm translation, in mm
    assert signed_volume(m) == pytest.approx(1000 / 6)


# --------------------------------------------------------------------------
# GLB specifics
# --------------------------------------------------------------------------
def _parse_glb(data: bytes):
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    doc = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and blen % 4 == 0
    binary = data[28 + jlen : 28 + jlen + blen]
    assert len(binary) == blen == doc["buffers"][0]["byteLength"]
    return doc, binary


def test_glb_structure(tmp_path, liver, spleen):
    doc, binary = _parse_glb(write_mesh([liver, spleen], tmp_path / "two.glb").read_bytes())
    assert doc["asset"]["version"] == "2.0"
    assert doc["asset"]["extras"]["mcube"]["units"] == "millimeter"
    root = doc["nodes"][doc["scenes"][doc["scene"]]["nodes"][0]]
    m = np.asarray(root["matrix"]).reshape(4, 4).T  # column-major
    np.testing.assert_allclose(m[:3, :3] @ [0, 0, 1000.0], [0, 1, 0])  # superior is glTF +Y, mm -> m
    np.testing.assert_allclose(m[:3, :3] @ [0, -1000.0, 0], [0, 0, 1])  # anterior faces +Z
    assert np.linalg.det(m[:3, :3]) > 0  # not mirrored
    children = [doc["nodes"][c] for c in root["children"]]
    assert [c["name"] for c in children] == ["liver", "spleen"]
    for node, body in zip(children, (liver, spleen)):
        prim = doc["meshes"][node["mesh"]]["primitives"][0]
        assert prim["mode"] == 4
        pos_acc = doc["accessors"][prim["attributes"]["POSITION"]]
        idx_acc = doc["accessors"][prim["indices"]]
        assert pos_acc["count"] == body.n_vertices and pos_acc["componentType"] == 5126
        assert idx_acc["count"] == 3 * body.n_faces and idx_acc["componentType"] == 5125
        view = doc["bufferViews"][pos_acc["bufferView"]]
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= len(binary)
        pos = np.frombuffer(binary, "<f4", 3 * pos_acc["count"], view["byteOffset"]).reshape(-1, 3)
        np.testing.assert_array_equal(pos_acc["min"], pos.min(axis=0))
        np.testing.assert_array_equal(pos_acc["max"], pos.max(axis=0))
        np.testing.assert_allclose(pos, body.vertices, atol=1e-4)  # millimetres, as written
        iv = doc["bufferViews"][idx_acc["bufferView"]]
        idx = np.frombuffer(binary, "<u4", idx_acc["count"], iv["byteOffset"])
        np.testing.assert_array_equal(idx.reshape(-1, 3), body.faces)
    lin = doc["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"]
    assert lin[0] == pytest.approx(((221 / 255 + 0.055) / 1.055) ** 2.4) and lin[3] == 1.0


def test_glb_true_size_in_trimesh(tmp_path, liver):
    trimesh = pytest.importorskip("trimesh")
    scene = trimesh.load(write_mesh(liver, tmp_path / "l.glb"))
    extent = scene.bounds[1] - scene.bounds[0]
    np.testing.assert_allclose(extent, [0.060, 0.060, 0.060], rtol=2e-3)  # 60 mm sphere = 0.06 m


# --------------------------------------------------------------------------
# readers on foreign and broken files
# --------------------------------------------------------------------------
def test_read_ascii_ply_with_quads(tmp_path):
    text = """ply
format ascii 1.0
comment SPACE=RAS
element vertex 8
property float x
property float y
property float z
element face 6
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
1 1 0
0 1 0
0 0 1
1 0 1
1 1 1
0 1 1
4 0 3 2 1
4 4 5 6 7
4 0 1 5 4
4 1 2 6 5
4 2 3 7 6
4 3 0 4 7
"""
    (tmp_path / "cube.ply").write_text(text)
    m = read_mesh(tmp_path / "cube.ply")
    assert m.n_faces == 12 and m.space == "RAS" and signed_volume(m) == pytest.approx(1.0)


def test_read_obj_negative_indices_and_polygons(tmp_path):
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\n")
    m = read_mesh(tmp_path / "q.obj")
    assert m.n_faces == 2 and m.n_vertices == 4
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("fmt", FORMATS)
def test_truncated_and_corrupt_files(tmp_path, liver, fmt):
    good = write_mesh(liver, tmp_path / f"good.{fmt}").read_bytes()
    cut = tmp_path / f"cut.{fmt}"
    cut.write_bytes(good[: len(good) // 2])
    junk = tmp_path / f"junk.{fmt}"
    junk.write_bytes(b"\x00\xff garbage " * 50)
    for path in (cut, junk):
        with pytest.raises(InputFormatError, match=path.name):
            read_mesh(path)


@pytest.mark.parametrize("with_normals", [True, False])
def test_obj_fast_and_general_readers_agree(tmp_path, liver, spleen, with_normals):
    from mcube.io import obj

    bodies = [liver, spleen.copy_with(normals=spleen.normals if with_normals else None)]
    if not with_normals:
        bodies[0] = liver.copy_with(normals=None)
    text = write_mesh(bodies, tmp_path / "b.obj").read_text()
    fast, general = obj._read_fast(text, "b", "LPS"), obj._read_general(text, "b", "LPS")
    assert fast is not None and len(fast) == len(general) == 2
    for a, b in zip(fast, general):
        assert a.name == b.name
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        assert (a.normals is None) == (b.normals is None) == (not with_normals)


def test_3mf_fallback_parser_agrees(tmp_path, liver):
    path = write_mesh(liver, tmp_path / "l.3mf")
    with zipfile.ZipFile(path) as zf:
        parts = {n: zf.read(n) for n in zf.namelist()}
    # Reordered attributes defeat the fast regex path: the element parser must take over.
    model = parts["3D/3dmodel.model"].decode()
    model = re.sub(r'<vertex x="([^"]*)" y="([^"]*)" z="([^"]*)"/>', r'<vertex z="\3" x="\1" y="\2"/>', model)
    parts["3D/3dmodel.model"] = model.encode()
    with zipfile.ZipFile(tmp_path / "r.3mf", "w") as zf:
        for n, data in parts.items():
            zf.writestr(n, data)
    from mcube.io import threemf

    assert threemf._split_mesh_payloads(parts["3D/3dmodel.model"], "r")[1] is None
    a, b = read_mesh(path), read_mesh(tmp_path / "r.3mf")
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.name == b.name and a.color == b.color


def test_read_errors(tmp_path):
    with pytest.raises(InputNotFoundError, match="does not exist"):
        read_mesh(tmp_path / "none.stl")
    (tmp_path / "m.vtk").write_text("x")
    with pytest.raises(InputFormatError, match="unknown mesh format"):
        read_mesh(tmp_path / "m.vtk")
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(InputFormatError, match="outside"):
        read_mesh(tmp_path / "bad.obj")
