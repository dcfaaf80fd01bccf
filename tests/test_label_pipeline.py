"""Label maps through the whole command: surface nets by default, shared
boundaries kept in the written files, per-label volumes in the report."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from mcube_env import MCUBE_PATH

import phantoms as P

REPO = Path(__file__).resolve().parents[1]


def run(*args, timeout=300):
    env = dict(os.environ)
    env["PYTHONPATH"] = MCUBE_PATH + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "mcube", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout)


def ras_affine(lps: np.ndarray) -> np.ndarray:
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps


@pytest.fixture(scope="module")
def label_map(tmp_path_factory):
    """Two boxes sharing a 16 x 16 mm face, a ball inside one, a plate across
    both; anisotropic, oblique voxels. Returns (path, labels, lps affine)."""
    lab = np.zeros((44, 30, 24), np.uint8)
    lab[4:22, 4:24, 4:16] = 1
    lab[22:40, 4:24, 4:16] = 2
    g = np.indices(lab.shape) - np.array([13, 14, 10])[:, None, None, None]
    lab[(g ** 2).sum(0) <= 16] = 3  # a ball inside box 1
    lab[10:34, 8:20, 16:18] = 4  # a plate on top of both boxes
    A = P.centered_affine(lab.shape, (0.8, 0.9, 1.6), (30.0, -20.0, 100.0), P.rotation(10, 20, 30))
    path = tmp_path_factory.mktemp("labels") / "boxes.nii.gz"
    nib.save(nib.Nifti1Image(lab, ras_affine(A)), path)
    return path, lab, A


def _report(folder: Path, stem: str) -> dict:
    return {s["label"]: s for s in json.loads((folder / f"{stem}.json").read_text())["labels"]}


def test_label_maps_default_to_surface_nets_undecimated(label_map, tmp_path):
    path, lab, A = label_map
    res = run("extract", path, "--labels", "all", "-o", str(tmp_path) + "/")
    assert res.returncode == 0, res.stderr
    rep = _report(tmp_path, "boxes")
    voxel_mm3 = abs(np.linalg.det(A[:3, :3]))
    assert sorted(rep) == [1, 2, 3, 4]
    for lbl, s in rep.items():
        names = [st["name"] for st in s["stages"]]
        assert names[0] == "extract" and s["stages"][0]["engine"] == "surfacenets"
        assert "decimate" not in names and "smooth" not in names, names
        assert s["print_ready"], (lbl, s["problems"])
        assert s["voxel_volume_mm3"] == pytest.approx(np.count_nonzero(lab == lbl) * voxel_mm3, rel=1e-6)  # (NIfTI stores the affine in float32)
        assert s["volume_mm3"] == pytest.approx(s["voxel_volume_mm3"], rel=0.015), lbl
        assert not s["warnings"]


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Each triangle as a key independent of its first corner and of vertex numbering, with its area."""
    out = {}
    p = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    for tri, a in zip(p, area):
        corners = [tuple(c) for c in tri]
        k = min(range(3), key=lambda i: corners[i])
        out[tuple(corners[k:] + corners[:k])] = a
    return out


def _reversed(key: tuple) -> tuple:
    a, b, c = key
    corners = [a, c, b]
    k = min(range(3), key=lambda i: corners[i])
    return tuple(corners[k:] + corners[:k])


def _bodies(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """The bodies of a multi-body file as stored (millimetres), read without mcube:
    GLB with trimesh (the geometry, not the scene's metre/Y-up view), 3MF's XML
    and OBJ's ``o`` blocks here (trimesh's 3MF reader needs lxml; its OBJ
    reader merges objects that share a material)."""
    if path.suffix == ".3mf":
        import zipfile
        import xml.etree.ElementTree as ET

        ns = {"m": "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"}
        with zipfile.ZipFile(path) as z:
            root = ET.fromstring(z.read("3D/3dmodel.model"))
        out = []
        for mesh in root.iterfind(".//m:object/m:mesh", ns):
            v = np.array([[float(x.get(a)) for a in "xyz"] for x in mesh.iterfind("m:vertices/m:vertex", ns)],
                         np.float32)
            f = np.array([[int(t.get(a)) for a in ("v1", "v2", "v3")] for t in mesh.iterfind("m:triangles/m:triangle", ns)])
            out.append((v, f))
        return out
    if path.suffix == ".obj":
        verts, bodies = [], []
        for line in path.read_text().splitlines():
            if line.startswith("o "):
                bodies.append([])
            elif line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                bodies[-1].append([int(c.split("/")[0]) - 1 for c in line.split()[1:4]])
        v = np.asarray(verts, np.float32)
        return [(v, np.asarray(f)) for f in bodies]
    trimesh = pytest.importorskip("trimesh")
    scene = trimesh.load(path, process=False, force="scene")
    return [(np.asarray(g.vertices, np.float32), np.asarray(g.faces)) for g in scene.geometry.values()]


@pytest.mark.parametrize("fmt", ["3mf", "glb", "obj"])
def test_multi_body_files_keep_the_shared_boundary(label_map, tmp_path, fmt):
    """Box 1 and box 2 share a face: in the written file the two bodies have
    the same triangles there (reversed), covering their contact face;
    together with the rest they close up: no gap, no overlap."""
    path, lab, A = label_map
    out = tmp_path / f"boxes.{fmt}"
    res = run("extract", path, "--labels", "1,2", "-o", out)
    assert res.returncode == 0, res.stderr
    bodies = _bodies(out)
    assert len(bodies) == 2
    t1, t2 = (_triangles(v.astype(np.float64), f) for v, f in bodies)
    shared = [k for k in t1 if _reversed(k) in t2]
    contact = 20 * 12 * abs(np.linalg.det(A[:3, :3])) / np.linalg.norm(A[:3, 0])  # voxel faces between i=21, 22
    shared_area = sum(t1[k] for k in shared)
    # the shared sheet is smoothed, but flat: its area is the contact face's,
    # less the rim that bends away where it meets the background
    assert 0.85 * contact < shared_area < 1.02 * contact, (shared_area, contact)
    # the union's surface: every other triangle, closed and manifold
    from mcube.mesh.check import check_mesh
    from mcube.model import Mesh

    rest = [k for k in t1 if _reversed(k) not in t2] + [k for k in t2 if _reversed(k) not in t1]
    pts = np.array([c for k in rest for c in k], np.float64)
    uniq, idx = np.unique(pts, axis=0, return_inverse=True)
    union = check_mesh(Mesh(uniq, idx.reshape(-1, 3)))
    assert union.boundary_edges == 0 and union.nonmanifold_edges == 0 and union.print_ready, union.problems


def test_decimating_a_label_map_says_what_it_costs(label_map, tmp_path):
    path, _, _ = label_map
    res = run("extract", path, "--labels", "all", "--decimate", "0.5", "-o", str(tmp_path) + "/")
    assert res.returncode == 0, res.stderr
    rep = _report(tmp_path, "boxes")
    for s in rep.values():
        assert s["print_ready"], s["problems"]
        assert any("no longer shares its boundary" in w for w in s["warnings"])
        assert "decimate" in [st["name"] for st in s["stages"]]


def test_raw_label_surfaces_enclose_the_voxel_volume(label_map, tmp_path):
    path, _, _ = label_map
    res = run("extract", path, "--labels", "all", "--raw", "-o", str(tmp_path) + "/")
    assert res.returncode == 0, res.stderr
    for lbl, s in _report(tmp_path, "boxes").items():
        assert s["print_ready"], s["problems"]
        # (the ball's split cells move the raw surface by thousandths of a voxel)
        assert s["volume_mm3"] == pytest.approx(s["voxel_volume_mm3"], rel=2e-3), lbl
        assert s["self_intersections"] == 0


def test_marching_cubes_on_request(label_map, tmp_path):
    path, _, _ = label_map
    res = run("extract", path, "--labels", "all", "--engine", "fast", "-o", str(tmp_path) + "/")
    assert res.returncode == 0, res.stderr
    for s in _report(tmp_path, "boxes").values():
        assert "mask_sigma_mm" in s["stages"][0] and "engine" not in s["stages"][0]
        assert "decimate" in [st["name"] for st in s["stages"]]
        assert s["print_ready"], s["problems"]


def test_surface_nets_refuses_what_it_cannot_mesh(label_map, tmp_path):
    path, _, _ = label_map
    img = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(np.random.default_rng(0).normal(size=(10, 10, 10)).astype(np.float32), np.eye(4)), img)
    res = run("extract", img, "--iso", "0.5", "--engine", "surfacenets", "-o", str(tmp_path) + "/")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "label maps" in res.stderr
    res = run("extract", path, "--labels", "1", "--hollow", "2", "--engine", "surfacenets", "-o", str(tmp_path) + "/")
    assert res.returncode == 2 and "marching cubes" in res.stderr, res.stderr
    res = run("extract", path, "--labels", "1", "--hollow", "4", "-o", str(tmp_path / "h") + "/")
    assert res.returncode == 0, res.stderr  # hollowing a label: marching cubes on its mask
