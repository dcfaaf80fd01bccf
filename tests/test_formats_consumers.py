"""Every format mcube writes, read back by the programs people open it with (issue #16, item 5).

mcube's own reader is not a witness for its writers: here each file is read
by independent readers - trimesh (STL/PLY/OBJ/GLB), VTK's readers, the ones
3D Slicer uses (vtkSTLReader, vtkPLYReader, vtkOBJReader, and vtkGLTFReader),
lib3mf (the 3MF Consortium's reference library), admesh (STL) and
PrusaSlicer's console (STL/OBJ/3MF) - and compared with the bodies written:
the same faces, the same vertex positions at float32, outward winding
(positive volume), names and colours where the format carries them, the
patient space where the format records it, and for GLB metres with +Y up.
Each reader skips when it is not installed.
"""
from __future__ import annotations

import numpy as np
import pytest

from admesh import admesh_report, needs_admesh
from mcube.io.glb import TO_GLTF, srgb_to_linear
from mcube.io.mesh_write import write_mesh
from prusaslicer import needs_prusaslicer, prusa_info, prusa_loaded_objects
from test_writers import icosphere, signed_volume


def _f32(m):
    """Vertices rounded to float32, as mcube's pipeline leaves them (every format stores float32)."""
    return m.copy_with(vertices=m.vertices.astype(np.float32).astype(np.float64))


@pytest.fixture
def bodies():
    liver = icosphere(30.0, center=(-120.5, 45.25, -310.0)).copy_with(name="liver", label=5, color=(221, 130, 101))
    spleen = _f32(icosphere(12.0, center=(60.0, 20.0, -300.0), subdivisions=1).copy_with(name="spleen", label=1))
    # Near the origin (small coordinates: every digit counts) and dark (sRGB -> linear matters most).
    node = icosphere(5.0, center=(0.001, -0.003, 0.25), subdivisions=1).copy_with(name="lymph node", color=(20, 5, 60))
    return [_f32(liver), spleen, _f32(node)]


def corners32(m) -> np.ndarray:
    return np.asarray(m.vertices[m.faces], dtype=np.float32)


def all_corners(bodies) -> np.ndarray:
    return np.concatenate([corners32(m) for m in bodies])


def volume_of(corners) -> float:
    a, b, c = (np.asarray(corners[:, i], np.float64) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# --------------------------------------------------------------------------
# STL
# --------------------------------------------------------------------------
def test_stl_in_trimesh(tmp_path, bodies):
    trimesh = pytest.importorskip("trimesh")
    path = write_mesh(bodies, tmp_path / "b.stl")
    tm = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(tm.triangles, np.float32), all_corners(bodies))
    assert tm.metadata["header"].rstrip("\0") == "mcube SPACE=LPS"
    merged = trimesh.load(path)  # trimesh's default: shared vertices
    assert merged.is_watertight and merged.is_winding_consistent
    assert merged.volume == pytest.approx(sum(signed_volume(m) for m in bodies), rel=1e-6) and merged.volume > 0


@needs_admesh
def test_stl_in_admesh(tmp_path, bodies):
    path = write_mesh(bodies, tmp_path / "b.stl")
    rep = admesh_report(path)
    assert rep["facets"] == sum(m.n_faces for m in bodies) and rep["parts"] == 3
    assert rep["volume_mm3"] == pytest.approx(sum(signed_volume(m) for m in bodies), rel=1e-5)
    for key in ("disconnected_facets", "degenerate_facets", "edges_fixed", "facets_removed", "facets_added",
                "facets_reversed", "backwards_edges", "normals_fixed"):
        assert rep[key] == 0, key


def test_stl_in_vtk(tmp_path, bodies):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    path = write_mesh(bodies, tmp_path / "b.stl", space="RAS")
    reader = vtk.vtkSTLReader()
    reader.SetFileName(str(path))
    reader.Update()
    assert reader.GetHeader().rstrip("\0") == "mcube SPACE=RAS"  # how 3D Slicer tells LPS from RAS files
    pd = reader.GetOutput()
    pts = vtk_to_numpy(pd.GetPoints().GetData())
    tri = vtk_to_numpy(pd.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    ras = [m.to_space("RAS") for m in bodies]
    np.testing.assert_array_equal(pts[tri].astype(np.float32), all_corners(ras))
    assert pd.GetNumberOfPoints() == sum(m.n_vertices for m in bodies)  # vtkSTLReader merges them back exactly
    assert volume_of(pts[tri]) > 0


@needs_prusaslicer
def test_stl_in_prusaslicer(tmp_path, bodies):
    (obj,) = prusa_info(write_mesh(bodies, tmp_path / "b.stl"))
    assert obj["facets"] == sum(m.n_faces for m in bodies) and obj["parts"] == 3 and obj["manifold"]
    assert obj["volume_mm3"] == pytest.approx(sum(signed_volume(m) for m in bodies), rel=1e-5)
    c = all_corners(bodies).reshape(-1, 3)
    np.testing.assert_allclose(obj["min"], c.min(axis=0), atol=1e-5)
    np.testing.assert_allclose(obj["max"], c.max(axis=0), atol=1e-5)


# --------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------
def test_ply_in_trimesh(tmp_path, bodies):
    trimesh = pytest.importorskip("trimesh")
    liver = bodies[0]
    tm = trimesh.load(write_mesh(liver, tmp_path / "l.ply"), process=False)
    np.testing.assert_array_equal(np.asarray(tm.vertices, np.float32), liver.vertices.astype(np.float32))
    np.testing.assert_array_equal(tm.faces, liver.faces)
    np.testing.assert_allclose(tm.vertex_normals, liver.normals, atol=1e-6)
    assert np.all(tm.visual.vertex_colors[:, :3] == liver.color)
    assert tm.volume > 0


def test_ply_in_vtk(tmp_path, bodies):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkPLYReader()
    reader.SetFileName(str(write_mesh(bodies, tmp_path / "b.ply")))
    reader.Update()
    comments = reader.GetComments()
    assert "mcube SPACE=LPS" in [comments.GetValue(i) for i in range(comments.GetNumberOfValues())]
    pd = reader.GetOutput()
    pts = vtk_to_numpy(pd.GetPoints().GetData())
    tri = vtk_to_numpy(pd.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    np.testing.assert_array_equal(pts[tri], all_corners(bodies))
    np.testing.assert_allclose(vtk_to_numpy(pd.GetPointData().GetNormals()),
                               np.concatenate([m.normals for m in bodies]), atol=1e-6)
    rgb = vtk_to_numpy(pd.GetPointData().GetScalars())
    want = np.concatenate([np.broadcast_to(m.color or (200, 200, 200), (m.n_vertices, 3)) for m in bodies])
    np.testing.assert_array_equal(rgb, want)
    assert volume_of(pts[tri]) > 0


# --------------------------------------------------------------------------
# OBJ
# --------------------------------------------------------------------------
def test_obj_in_trimesh(tmp_path, bodies):
    trimesh = pytest.importorskip("trimesh")
    scene = trimesh.load(write_mesh(bodies, tmp_path / "b.obj"), process=False, split_objects=True,
                         group_material=False, force="scene")
    assert sorted(scene.geometry) == sorted(m.name for m in bodies)  # one object per body, by name
    for m in bodies:
        g = scene.geometry[m.name]
        np.testing.assert_array_equal(np.asarray(g.triangles, np.float32), corners32(m))
        np.testing.assert_allclose(g.vertex_normals[g.faces], m.normals[m.faces], atol=1e-6)
        assert g.volume > 0


def test_obj_in_vtk(tmp_path, bodies):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkOBJReader()
    reader.SetFileName(str(write_mesh(bodies, tmp_path / "b.obj")))
    reader.Update()
    assert reader.GetComment().startswith("mcube SPACE=LPS")
    pd = reader.GetOutput()
    pts = vtk_to_numpy(pd.GetPoints().GetData())
    tri = vtk_to_numpy(pd.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    np.testing.assert_array_equal(pts[tri].astype(np.float32), all_corners(bodies))
    normals = vtk_to_numpy(pd.GetPointData().GetNormals())
    np.testing.assert_allclose(normals[tri], np.concatenate([m.normals[m.faces] for m in bodies]), atol=1e-6)
    assert volume_of(pts[tri]) > 0  # (vtkOBJReader groups by "g", not "o": 3D Slicer sees one model)


@needs_prusaslicer
def test_obj_in_prusaslicer(tmp_path, bodies):
    (obj,) = prusa_info(write_mesh(bodies, tmp_path / "b.obj"))  # PrusaSlicer loads an OBJ as one object
    assert obj["facets"] == sum(m.n_faces for m in bodies) and obj["parts"] == 3 and obj["manifold"]
    assert obj["volume_mm3"] == pytest.approx(sum(signed_volume(m) for m in bodies), rel=1e-5)


# --------------------------------------------------------------------------
# 3MF
# --------------------------------------------------------------------------
def _lib3mf_objects(path):
    """(name, colour, vertices float32, faces) per build item, through lib3mf's public API."""
    lib3mf = pytest.importorskip("lib3mf")
    wrapper = lib3mf.get_wrapper()
    model = wrapper.CreateModel()
    model.QueryReader("3mf").ReadFromFile(str(path))
    assert model.GetUnit() == lib3mf.Lib3MF.ModelUnit.MilliMeter
    meta = model.GetMetaDataGroup()
    described = [meta.GetMetaData(i).GetValue() for i in range(meta.GetMetaDataCount())
                 if meta.GetMetaData(i).GetName() == "Description"]
    out, items = [], model.GetBuildItems()
    while items.MoveNext():
        item = items.GetCurrent()
        assert item.HasObjectTransform() is False or np.allclose(
            [list(r) for r in item.GetObjectTransform().Fields], np.eye(4)[:, :3].tolist())
        obj = model.GetMeshObjectByID(item.GetObjectResourceID())
        verts = np.array([p.Coordinates[:] for p in obj.GetVertices()], dtype=np.float32)
        faces = np.array([t.Indices[:] for t in obj.GetTriangleIndices()], dtype=np.int64)
        rid, pid, has = obj.GetObjectLevelProperty()
        color = None
        if has:
            color = tuple(wrapper.ColorToRGBA(model.GetBaseMaterialGroupByID(rid).GetDisplayColor(pid))[:3])
        out.append((obj.GetName(), color, verts, faces))
    return out, described


def test_3mf_in_lib3mf(tmp_path, bodies):
    objects, described = _lib3mf_objects(write_mesh(bodies, tmp_path / "b.3mf", space="RAS"))
    assert any("SPACE=RAS" in d for d in described)
    ras = [m.to_space("RAS") for m in bodies]
    assert [o[0] for o in objects] == [m.name for m in ras]
    assert [o[1] for o in objects] == [m.color for m in ras]
    for (_, _, verts, faces), m in zip(objects, ras):
        np.testing.assert_array_equal(verts[faces], corners32(m))
        assert volume_of(verts[faces]) > 0


@needs_prusaslicer
def test_3mf_in_prusaslicer(tmp_path, bodies):
    path = write_mesh(bodies, tmp_path / "b.3mf")
    info = prusa_info(path)
    assert [o["facets"] for o in info] == [m.n_faces for m in bodies]
    assert all(o["manifold"] and o["parts"] == 1 for o in info)
    for o, m in zip(info, bodies):
        assert o["volume_mm3"] == pytest.approx(signed_volume(m), rel=1e-5)
        np.testing.assert_allclose(o["min"], corners32(m).reshape(-1, 3).min(axis=0), atol=1e-5)
    loaded = prusa_loaded_objects(path, tmp_path)
    assert [o["name"] for o in loaded] == [m.name for m in bodies]
    assert all(set(o["repairs"].values()) == {0} for o in loaded)  # nothing fixed, reversed or removed


# --------------------------------------------------------------------------
# GLB: metres, +Y up (glTF's convention), through the root node's matrix
# --------------------------------------------------------------------------
def _gltf_corners(m) -> np.ndarray:
    """Where a glTF viewer must put the body: patient mm through the fixed mm -> m, Y-up matrix."""
    t = TO_GLTF[m.space]
    return corners32(m).astype(np.float64) @ t[:3, :3].T


def test_glb_in_trimesh(tmp_path, bodies):
    trimesh = pytest.importorskip("trimesh")
    scene = trimesh.load(write_mesh(bodies, tmp_path / "b.glb"), process=False)
    seen = {}
    for node in scene.graph.nodes_geometry:
        transform, geom = scene.graph[node]
        g = scene.geometry[geom]
        seen[node] = (trimesh.transformations.transform_points(g.vertices, transform)[g.faces], g)
    assert sorted(seen) == sorted(m.name for m in bodies)
    for m in bodies:
        world, g = seen[m.name]
        np.testing.assert_allclose(world, _gltf_corners(m), rtol=0, atol=1e-9)  # metres
        assert volume_of(world) > 0  # a rotation and a scale: outward winding kept
        if m.color is not None:  # trimesh keeps glTF's linear factor as bytes
            np.testing.assert_array_equal(g.visual.material.baseColorFactor[:3],
                                          np.round(srgb_to_linear(m.color) * 255).astype(np.uint8))
    up = np.array([0.0, 0.0, 1.0])  # superior in LPS
    assert np.allclose(TO_GLTF["LPS"][:3, :3] @ up, [0, 0.001, 0])  # ... is +Y in glTF, in metres


def test_glb_in_vtk(tmp_path, bodies):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkGLTFReader()
    reader.SetFileName(str(write_mesh(bodies, tmp_path / "b.glb")))
    reader.Update()
    blocks = []
    it = reader.GetOutput().NewIterator()
    it.InitTraversal()
    while not it.IsDoneWithTraversal():
        blocks.append(it.GetCurrentDataObject())
        it.GoToNextItem()
    assert len(blocks) == len(bodies)
    for pd, m in zip(blocks, bodies):  # vtkGLTFReader applies the node transforms
        pts = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64)
        tri = vtk_to_numpy(pd.GetPolys().GetConnectivityArray()).reshape(-1, 3)
        np.testing.assert_allclose(pts[tri], _gltf_corners(m), rtol=0, atol=1e-7)
        assert volume_of(pts[tri]) > 0
