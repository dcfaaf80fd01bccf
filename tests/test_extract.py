"""Extraction geometry: analytic shapes under anisotropic, oblique and mirrored grids."""
from __future__ import annotations

import math

import numpy as np
import pytest

import phantoms as P
from mcube.errors import EmptyResultError, UsageError
from mcube.model import Volume
from mcube.stages.extract import extract_surface, tie_free_level
from mcube.mesh.measure import centroid, measure, signed_volume
from mcube.mesh.topology import edge_stats, nonmanifold_vertices

# (rotation, spacing, mirror): axis-aligned isotropic, anisotropic oblique, mirrored oblique.
GRIDS = [
    (None, (1.0, 1.0, 1.0), False),
    (P.rotation(20, -35, 50), (0.7, 0.9, 1.6), False),
    (P.rotation(-15, 25, 110), (0.8, 1.1, 1.3), True),
]
CENTER = np.array([12.3, -31.7, 104.2])  # off-grid, patient-space-like position


def _volume(field_fn, shape, grid, kind="distance"):
    rot, sp, mirror = grid
    r = np.eye(3) if rot is None else rot
    if mirror:
        r = r @ np.diag([1.0, -1.0, 1.0])  # negative determinant: mirrored index order
    a = P.centered_affine(shape, sp, CENTER + 0.37, r)
    return Volume(field_fn(P.world_grid(shape, a)).astype(np.float32), a, kind=kind)


def _closed_manifold(mesh):
    es = edge_stats(mesh.faces, mesh.n_vertices)
    assert es.closed and es.edge_manifold and es.oriented, es
    assert nonmanifold_vertices(mesh.faces, mesh.n_vertices) == 0


@pytest.mark.parametrize("grid", GRIDS, ids=["iso", "oblique", "mirrored"])
def test_sphere_volume_area_centroid(grid):
    r = 16.0
    vol = _volume(lambda xyz: P.sphere_sdf(xyz, CENTER, r), (52, 46, 34), grid)
    mesh = extract_surface(vol)  # distance field: iso 0, inside below
    _closed_manifold(mesh)
    m = measure(mesh)
    assert m["volume_mm3"] == pytest.approx(4 / 3 * math.pi * r**3, rel=0.005)
    assert m["surface_area_mm2"] == pytest.approx(4 * math.pi * r**2, rel=0.015)
    assert np.linalg.norm(centroid(mesh.vertices, mesh.faces) - CENTER) < 0.5


@pytest.mark.parametrize("grid", GRIDS, ids=["iso", "oblique", "mirrored"])
def test_ellipsoid(grid):
    radii = (20.0, 13.0, 9.0)
    vol = _volume(lambda xyz: P.ellipsoid_field(xyz, CENTER, radii), (60, 50, 40), grid)
    mesh = extract_surface(vol)
    _closed_manifold(mesh)
    m = measure(mesh)
    assert m["volume_mm3"] == pytest.approx(P.ellipsoid_volume(radii), rel=0.005)
    assert m["surface_area_mm2"] == pytest.approx(P.ellipsoid_area_exact(radii, 600), rel=0.015)
    assert np.linalg.norm(centroid(mesh.vertices, mesh.faces) - CENTER) < 0.5


@pytest.mark.parametrize("grid", GRIDS, ids=["iso", "oblique", "mirrored"])
def test_torus_genus_one(grid):
    R, rr = 17.0, 8.0  # minor radius >= 5 voxels: chord error of MC below 0.5 %
    shape = tuple(int(56 / s) for s in grid[1])
    vol = _volume(lambda xyz: P.torus_sdf(xyz, CENTER, R, rr), shape, grid)
    mesh = extract_surface(vol)
    _closed_manifold(mesh)
    m = measure(mesh)
    assert m["volume_mm3"] == pytest.approx(P.torus_volume(R, rr), rel=0.005)
    assert m["surface_area_mm2"] == pytest.approx(P.torus_area(R, rr), rel=0.015)
    es = edge_stats(mesh.faces, mesh.n_vertices)
    euler = mesh.n_vertices - es.n_edges + mesh.n_faces
    assert euler == 0  # a torus


def test_inside_above_equals_inside_below_of_negated_field():
    grid = GRIDS[1]
    vol = _volume(lambda xyz: P.sphere_sdf(xyz, CENTER, 12.0), (40, 36, 28), grid)
    below = extract_surface(vol, 0.0, inside="below")
    above = extract_surface(vol.with_data(-vol.data, kind="intensity"), 0.0, inside="above")
    assert signed_volume(below.vertices, below.faces) > 0
    assert signed_volume(above.vertices, above.faces) == pytest.approx(
        signed_volume(below.vertices, below.faces), rel=1e-9)


def test_integer_ties_give_closed_manifold_mesh():
    """Integer HU exactly at an integer iso: no cracks, no degenerate faces."""
    rng = np.random.default_rng(1)
    data = rng.integers(295, 306, size=(24, 22, 20)).astype(np.int16)  # many voxels == 300
    data[:2] = -1000
    vol = Volume(data, P.make_affine((0.8, 0.8, 2.0)))
    assert tie_free_level(data, 300, "above") == 299.5
    mesh = extract_surface(vol, 300)
    _closed_manifold(mesh)
    from mcube.mesh.topology import degenerate_faces, duplicate_faces

    assert not degenerate_faces(mesh.vertices, mesh.faces).any()
    assert not duplicate_faces(mesh.faces).any()


def test_float_ties_are_moved_off_the_data():
    data = np.zeros((10, 10, 10), np.float32)
    data[3:7, 3:7, 3:7] = 1.0
    data[5, 5, 5] = 0.5
    lvl = tie_free_level(data, 0.5, "above")
    # a thousandth of the value step across the surface (here 0.5-1): crossings near the tie voxel
    # stay distinct at float32 precision, the surface moves by 1e-3 voxel at most
    assert np.float32(lvl) == lvl and not np.any(data == np.float32(lvl)) and 1e-5 < 0.5 - lvl <= 1.001e-3
    mesh = extract_surface(Volume(data, np.eye(4), kind="probability"))
    _closed_manifold(mesh)
    from mcube.mesh.topology import degenerate_faces

    assert not degenerate_faces(mesh.vertices, mesh.faces).any()


def test_object_touching_the_array_edge_is_closed():
    data = np.full((12, 12, 12), 1000, np.int16)
    data[:, :, 8:] = -1000
    mesh = extract_surface(Volume(data, P.make_affine((1.0, 1.5, 2.0))), 300)
    _closed_manifold(mesh)
    # The box spans index 0..7 in k plus interpolation; volume close to 12*12*8.5 voxels.
    m = measure(mesh)
    assert m["volume_mm3"] == pytest.approx(12 * 12 * 8 * 3.0, rel=0.12)


def test_mask_sphere_volume_close_to_analytic():
    """Binary mask at 0.5: the mesh follows the voxels (0.5 %), the voxels the sphere (1.5 %)."""
    shape = (48, 44, 40)
    a = P.centered_affine(shape, (1.0, 1.0, 1.0), CENTER)
    mask = (P.sphere_sdf(P.world_grid(shape, a), CENTER, 15.0) <= 0).astype(np.uint8)
    m = measure(extract_surface(Volume(mask, a, kind="mask")))
    assert m["volume_mm3"] == pytest.approx(float(mask.sum()), rel=0.005)
    assert m["volume_mm3"] == pytest.approx(4 / 3 * math.pi * 15**3, rel=0.015)
    # Terracing: unsmoothed area is 8-10 % too high (FIELD-NOTES); smoothing is the stages' job.
    assert 1.05 < m["surface_area_mm2"] / (4 * math.pi * 15**2) < 1.12


def test_label_selection_and_absent_label():
    data = np.zeros((20, 20, 20), np.uint8)
    data[2:8, 2:8, 2:8] = 3
    data[10:18, 10:18, 10:18] = 7
    vol = Volume(data, np.eye(4), kind="labels", label_names={7: "liver"})
    mesh = extract_surface(vol, label=7)
    assert mesh.label == 7 and mesh.name == "liver"
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    assert np.all(lo > 9) and np.all(hi < 18)
    with pytest.raises(EmptyResultError, match="label 5 is not present; labels found: 3, 7"):
        extract_surface(vol, label=5)


def test_iso_outside_range_message():
    data = np.linspace(-1024, 250, 1000).reshape(10, 10, 10).astype(np.int16)
    with pytest.raises(EmptyResultError, match=r"no surface at iso 300 .*values span -1024…250"):
        extract_surface(Volume(data, np.eye(4)), 300)


def test_iso_below_every_value_is_refused_like_one_above():
    """issue #18.3: an iso below the data is not the box of the whole scan."""
    data = np.linspace(-1024, 250, 1000).reshape(10, 10, 10).astype(np.int16)
    with pytest.raises(EmptyResultError, match=r"iso -3000 is below every value .*-1024…250.*box of the whole scan"):
        extract_surface(Volume(data, np.eye(4)), -3000)
    with pytest.raises(EmptyResultError, match=r"iso 500 is above every value"):
        extract_surface(Volume(data, np.eye(4)), 500, inside="below")


@pytest.mark.parametrize("fmt", [".stl", ".ply", ".obj", ".3mf", ".glb"])
def test_distance_field_with_exact_zeros_reads_back_as_reported(tmp_path, fmt):
    """issue #18.2: a sphere SDF with many exact zeros. The verdict in the report is the written file's as any
    reader sees it (coincident vertices merged): no two vertices at one position, no degenerate face."""
    import json

    from mcube.cli import main
    from mcube.io.mesh_read import read_mesh
    from mcube.mesh.check import check_mesh
    from mcube.mesh.topology import degenerate_faces

    i, j, k = np.indices((64, 64, 64))
    sdf = (np.sqrt((i - 32.0) ** 2 + (j - 32.0) ** 2 + (k - 32.0) ** 2) - 20).astype(np.float32)
    assert np.count_nonzero(sdf == 0) >= 30
    np.save(tmp_path / "sdf.npy", sdf)
    for extra in ([], ["--raw"]):
        out = tmp_path / f"s{len(extra)}{fmt}"
        with pytest.raises(SystemExit) as exc:
            main(["extract", str(tmp_path / "sdf.npy"), "--spacing", "1,1,1", "--preset", "sdf", "-o", str(out), *extra])
        assert exc.value.code == 0
        rep = json.loads(out.with_suffix(".json").read_text())
        back = read_mesh(out)
        back = back[0] if isinstance(back, list) else back
        v = back.vertices.astype(np.float32)  # what a float32 reader holds
        assert len(np.unique(v, axis=0)) == len(np.unique(back.faces))  # no two vertices at one position
        assert not degenerate_faces(v.astype(np.float64), back.faces).any()
        got = check_mesh(back)
        assert rep["print_ready"] and got.print_ready, (rep["problems"], got.problems)
        assert back.n_faces == rep["faces"]


def test_intensity_needs_iso():
    with pytest.raises(UsageError, match="--iso"):
        extract_surface(Volume(np.zeros((4, 4, 4), np.int16), np.eye(4)))


def test_l_shape_not_mirrored():
    """An L sampled on a mirrored oblique grid lands exactly where it is in LPS."""
    corner = np.array([-20.0, -12.0, -9.0])
    for rot, sp in [(np.eye(3), (1.0, 1.0, 1.0)), (P.rotation(0, 0, 90) @ np.diag([-1, 1, 1]), (0.5, 0.6, 0.7))]:
        shape = tuple(int(np.ceil(80 / s)) for s in sp)
        a = P.centered_affine(shape, sp, (0.0, 0.0, 0.0), rot)
        mask = P.l_shape_mask(P.world_grid(shape, a), corner)
        mesh = extract_surface(Volume(mask, a, kind="mask"))
        assert signed_volume(mesh.vertices, mesh.faces) > 0
        c = centroid(mesh.vertices, mesh.faces)
        # Analytic centroid of bar (40x10x10) + foot (10x25x10, overlapping 10x10x10) + knob (10x10x8).
        parts = [((20, 5, 5), 4000.0), ((5, 17.5, 5), 1500.0), ((35, 5, 14), 800.0)]
        expect = corner + sum(np.array(p) * w for p, w in parts) / sum(w for _, w in parts)
        assert np.linalg.norm(c - expect) < 0.6 * max(sp)


# --------------------------------------------------------------------------
# Fast and lean: default engine, memory order, dtypes, no volume copies
# --------------------------------------------------------------------------
def _ct_like(shape=(70, 64, 40), seed=3):
    """int16 'CT': noisy soft tissue, a bone block touching two faces of the array."""
    rng = np.random.default_rng(seed)
    data = rng.normal(40, 25, shape).astype(np.int16)
    data[10:50, 20:45, :] = 700  # bone through every slice: reaches the first and last
    data[:, :, :3] = -1000
    return data


def _triangles(mesh):
    """World triangles as a sorted set of rounded coordinate triples (order-free)."""
    t = np.round(mesh.vertices[mesh.faces], 8)
    out = []
    for tri in map(lambda x: [tuple(r) for r in x], t):
        m = tri.index(min(tri))
        out.append(tuple(tri[m:] + tri[:m]))
    return sorted(out)


def test_default_engine_is_fast_and_agrees_with_skimage():
    from mcube.options import ExtractOptions

    assert ExtractOptions().scalar_engine() == "fast" and ExtractOptions().label_engine() == "surfacenets"
    vol = _volume(lambda xyz: P.ellipsoid_field(xyz, CENTER, (20.0, 13.0, 9.0)), (60, 50, 40), GRIDS[2])
    fast, sk = extract_surface(vol), extract_surface(vol, engine="skimage")
    _closed_manifold(fast)
    assert measure(fast)["volume_mm3"] == pytest.approx(measure(sk)["volume_mm3"], rel=1e-3)


@pytest.mark.parametrize("mirror", [False, True])
def test_memory_order_and_integer_width_do_not_change_the_surface(mirror):
    data = _ct_like()
    a = P.make_affine((0.7, 0.8, 2.5), (5.0, -3.0, 60.0), P.rotation(10, -20, 30))
    if mirror:
        a[:3, 0] *= -1
    ref = extract_surface(Volume(data, a), 300)
    _closed_manifold(ref)
    assert signed_volume(ref.vertices, ref.faces) > 0
    tris = _triangles(ref)
    for variant in (np.asfortranarray(data), data.astype(np.int32), np.asfortranarray(data.astype(np.uint16) + 2000)):
        iso = 300 + (2000 if variant.dtype == np.uint16 else 0)
        mesh = extract_surface(Volume(variant, a), iso)
        assert mesh.n_faces == ref.n_faces and mesh.n_vertices == ref.n_vertices
        if variant.dtype == np.uint16:  # same cubes; values shifted, vertices identical
            np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(ref.vertices, axis=0), atol=1e-9)
        else:
            assert _triangles(mesh) == tris


def test_extraction_makes_no_copy_of_the_volume():
    """Peak traced memory: the mesh, the bit-packed states (1/16 of int16), no crop or mask."""
    import tracemalloc

    data = np.asfortranarray(_ct_like((160, 150, 120)))
    data[:4, :4, 4:8] = data[-4:, -4:, -4:] = 700  # bone in two far corners: the box is the volume
    vol = Volume(data, P.make_affine((0.7, 0.7, 1.5)))
    extract_surface(vol, 300)  # kernels loaded
    tracemalloc.start()
    try:
        mesh = extract_surface(vol, 300)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    mesh_bytes = mesh.vertices.nbytes + mesh.faces.nbytes
    # The previous version peaked at a padded int16 crop + a bool mask: 1.3x
    # the volume here. Now: the bits (1/16 of int16) and per-row counters
    # (0.27x on this small, short-rowed volume).
    assert peak - mesh_bytes < 0.4 * data.nbytes, (peak, mesh_bytes, data.nbytes)


def test_empty_result_messages_for_both_sides():
    data = np.linspace(-1024, 250, 1000).reshape(10, 10, 10).astype(np.int16)
    with pytest.raises(EmptyResultError, match=r"no surface at iso -2000 \(inside below\).*-1024…250"):
        extract_surface(Volume(data, np.eye(4)), -2000, inside="below")
    with pytest.raises(EmptyResultError, match=r"every voxel is 0 \(an empty mask\)"):
        extract_surface(Volume(np.zeros((6, 6, 6), np.uint8), np.eye(4), kind="mask"))
