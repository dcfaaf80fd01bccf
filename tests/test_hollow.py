"""Mask-level stages: hollowing for resin printing and cavity filling.

Measured against analytic shells (volume of 4/3 pi (R^3 - r^3)), on isotropic,
oblique-anisotropic and mirrored grids, from binary masks and from smooth
fields; the extracted shells must pass the print-readiness check.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

import phantoms as P
from mcube.mesh.check import check_mesh
from mcube.errors import EmptyResultError, UsageError
from mcube.model import Volume
from mcube.stages.extract import extract_surface
from mcube.stages.fill import fill_cavities, fill_holes
from mcube.stages.hollow import bounded_depth, hollow
from mcube.mesh.measure import signed_volume

CENTER = np.array([12.3, -31.7, 104.2])
GRIDS = {
    "iso": (None, (1.0, 1.0, 1.0), False),
    "oblique": (P.rotation(20, -35, 50), (0.7, 0.9, 1.2), False),
    "mirrored": (P.rotation(-15, 25, 110), (0.8, 1.0, 0.9), True),
}
SHELL = 4 / 3 * math.pi * (20.0**3 - 18.0**3)


def sphere_volume(grid, radius=20.0, kind="mask", extent=50.0, center=CENTER):
    rot, sp, mirror = grid
    r = np.eye(3) if rot is None else rot
    if mirror:
        r = r @ np.diag([1.0, -1.0, 1.0])
    shape = tuple(int(extent / s) for s in sp)
    a = P.centered_affine(shape, sp, center + 0.37, r)
    sdf = P.sphere_sdf(P.world_grid(shape, a), center, radius)
    if kind == "mask":
        return Volume((sdf < 0).astype(np.uint8), a, kind="mask")
    return Volume(sdf.astype(np.float32), a, kind="distance")


def shells(mesh):
    """Signed volume and mean distance from CENTER of each connected shell."""
    from mcube.mesh.topology import face_components

    n, lab = face_components(mesh.faces, mesh.n_vertices)
    out = []
    for s in range(n):
        f = mesh.faces[lab == s]
        vid = np.unique(f)
        out.append((signed_volume(mesh.vertices, f), np.linalg.norm(mesh.vertices[vid] - CENTER, axis=1)))
    return sorted(out, key=lambda t: -t[0])


@pytest.mark.parametrize("grid", list(GRIDS.values()), ids=list(GRIDS))
@pytest.mark.parametrize("kind", ["mask", "distance"])
def test_hollow_sphere_wall_2mm(grid, kind):
    vol = sphere_volume(grid, kind=kind)
    shell_vol = hollow(vol, 2.0)
    assert shell_vol.kind == "probability" and shell_vol.data.dtype == np.float32
    assert shell_vol.meta["cavities"] == 1 and shell_vol.meta["hollow_wall_mm"] == 2.0
    mesh = extract_surface(shell_vol, 0.5, inside="above")
    material = signed_volume(mesh.vertices, mesh.faces)
    # Measured 0.06-0.3 % (masks) and 0.14-0.16 % (distance fields); 2 % asked.
    assert material == pytest.approx(SHELL, rel=0.01)
    (v_out, r_out), (v_in, r_in) = shells(mesh)
    assert v_out > 0 > v_in  # the cavity wall faces into the cavity
    assert v_out == pytest.approx(4 / 3 * math.pi * 20.0**3, rel=0.01)
    assert v_in == pytest.approx(-4 / 3 * math.pi * 18.0**3, rel=0.015)
    # The inner face sits at 18 mm: exactly for a smooth field, on average for a mask.
    assert r_in.mean() == pytest.approx(18.0, abs=0.05 if kind == "distance" else 0.12)
    res = check_mesh(mesh)
    assert res.shells == 2 and res.cavities == 1 and res.inverted_shells == 0
    assert res.boundary_edges == res.nonmanifold_edges == res.nonmanifold_vertices == 0
    assert res.self_intersections == 0 and res.misoriented_edges == 0
    if kind == "mask":
        assert res.print_ready, res.problems  # float fields may add raw-MC slivers (clean stage's job)


def test_hollow_keeps_the_outer_surface():
    # The outer face is the original surface: same volume as extracting without hollowing.
    vol = sphere_volume(GRIDS["oblique"], kind="distance")
    plain = signed_volume(*(lambda m: (m.vertices, m.faces))(extract_surface(vol)))
    mesh = extract_surface(hollow(vol, 3.0), 0.5, inside="above")
    (v_out, r_out), _ = shells(mesh)
    assert v_out == pytest.approx(plain, rel=2e-3)
    assert np.abs(r_out - 20.0).max() < 0.05


def test_hollow_intensity_and_label_inputs():
    vol = sphere_volume(GRIDS["iso"], kind="distance")
    ct = vol.with_data((1000 - 50 * vol.data).clip(-1000, 3000).astype(np.int16), kind="intensity")
    m1 = extract_surface(hollow(ct, 2.0, level=1000, inside="above"), 0.5, inside="above")
    assert signed_volume(m1.vertices, m1.faces) == pytest.approx(SHELL, rel=0.01)
    labels = np.zeros(vol.shape, np.uint8)
    labels[vol.data < 0] = 3
    labels[:, :, :5] = 1  # another structure elsewhere
    lv = vol.with_data(labels, kind="labels")
    m2 = extract_surface(hollow(lv, 2.0, label=3), 0.5, inside="above")
    assert signed_volume(m2.vertices, m2.faces) == pytest.approx(SHELL, rel=0.01)


def test_thin_object_stays_solid_and_small_cavities_fill():
    # A 3 mm thick slab can't hold a 2 mm wall on each side: no cavity.
    shape = (40, 40, 30)
    a = P.make_affine((1.0, 1.0, 1.0))
    slab = np.zeros(shape, np.uint8)
    slab[5:35, 5:35, 10:13] = 1
    vol = Volume(slab, a, kind="mask")
    v = hollow(vol, 2.0)
    assert v.meta["cavities"] == 0
    mesh = extract_surface(v, 0.5, inside="above")
    assert check_mesh(mesh).shells == 1
    # Same solid as without hollowing, up to the rounding of the slab's sharp
    # edges by the distance field (measured -1.1 %: 2639 vs 2669 mm^3).
    raw = extract_surface(vol)
    assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(signed_volume(raw.vertices, raw.faces), rel=0.02)
    # A sphere of r = 4.5 mm with a 2 mm wall leaves a cavity of ~r 2.5 mm (65 mm^3):
    # kept by default, filled when asked for cavities >= 100 mm^3.
    small = sphere_volume(GRIDS["iso"], radius=4.5, extent=16.0)
    assert hollow(small, 2.0).meta["cavities"] == 1
    assert hollow(small, 2.0, min_cavity_mm3=100.0).meta["cavities"] == 0


def test_hollow_rejects_bad_walls_and_empty_input():
    vol = sphere_volume(GRIDS["oblique"])
    with pytest.raises(UsageError, match="positive"):
        hollow(vol, 0.0)
    with pytest.raises(UsageError, match="thinner than the voxel spacing"):
        hollow(vol, 1.0)  # spacing up to 1.2 mm
    with pytest.raises(EmptyResultError):
        hollow(vol.with_data(np.zeros(vol.shape, np.uint8)), 2.0)


def test_bounded_depth_matches_one_global_transform():
    rng = np.random.default_rng(4)
    mask = ndimage.binary_opening(rng.random((30, 26, 150)) > 0.25, iterations=2)
    mask[:, :, 60:80] = True  # a solid block deeper than the clip
    mask[0] = False
    sp = (0.8, 1.1, 0.6)
    got = bounded_depth(mask, sp, 5.0, slab=16)
    want = np.minimum(ndimage.distance_transform_edt(mask, sampling=sp), 5.0)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------
# Cavity filling
# ----------------------------------------------------------------------------


def _ball_with_cavity(shape=(40, 40, 40), r_out=15, r_in=6):
    i, j, k = np.indices(shape)
    d = np.sqrt((i - 20) ** 2 + (j - 20) ** 2 + (k - 20) ** 2)
    return (d <= r_out) & (d > r_in), d <= r_out


def test_fill_holes_mask_and_array():
    shell, solid = _ball_with_cavity()
    np.testing.assert_array_equal(fill_holes(shell), solid)
    # A cavity open to the outside through a tunnel is not a hole.
    tunnel = shell.copy()
    tunnel[20, 20, :20] = False
    assert fill_holes(tunnel).sum() == tunnel.sum()
    vol = Volume(shell.astype(np.uint8), np.eye(4), kind="mask")
    out = fill_holes(vol)
    assert out.data.dtype == np.uint8 and out.data.sum() == solid.sum()


def test_fill_holes_label_map_keeps_nested_labels():
    shell, solid = _ball_with_cavity()
    lab = np.zeros(shell.shape, np.uint8)
    lab[shell] = 2
    lab[18:22, 18:22, 18:22] = 5  # a structure inside the cavity
    out = fill_holes(Volume(lab, np.eye(4), kind="labels")).data
    assert np.all(out[18:22, 18:22, 18:22] == 5)
    assert np.count_nonzero(out == 2) == solid.sum() - 64
    with pytest.raises(UsageError, match="fill_cavities"):
        fill_holes(Volume(lab.astype(np.float32), np.eye(4), kind="intensity"))


def test_fill_cavities_intensity_keeps_the_outer_surface_exactly():
    # A hollow ball in CT-like integers: the fill must remove the inner shell and
    # leave the outer surface where extraction at the iso puts it.
    grid = GRIDS["oblique"]
    outer = sphere_volume(grid, radius=15.0, kind="distance")
    inner = sphere_volume(grid, radius=7.0, kind="distance")
    hu = np.where(inner.data < 0, 40, np.where(outer.data < 0, 700, -900)).astype(np.int16)
    hu = (hu + (np.clip(-outer.data, -1, 1) * 150)).astype(np.int16)  # soft edges
    ct = outer.with_data(hu, kind="intensity")
    before = extract_surface(ct, 300)
    filled = fill_cavities(ct, 300)
    assert filled.kind == "probability" and filled.data.dtype == np.float32
    after = extract_surface(filled, 0.5, inside="above")
    assert check_mesh(before).shells == 2 and check_mesh(after).shells == 1
    (v_out, r_out), _ = shells(before)
    ((v_after, r_after),) = shells(after)
    assert v_after == pytest.approx(v_out, rel=1e-5)
    np.testing.assert_allclose(np.sort(r_after), np.sort(r_out), atol=1e-4)
    # Same voxels inside as extraction's own rule (value >= 300), plus the cavity.
    assert np.count_nonzero(filled.data > 0.5) == np.count_nonzero(ndimage.binary_fill_holes(hu >= 300))
    m = fill_cavities(ct, 300, as_mask=True)
    assert m.kind == "mask" and m.data.dtype == np.uint8 and m.meta["filled_cavity_voxels"] > 0
    # The crop keeps world geometry: same bounding box in mm.
    lo_a, hi_a = after.vertices.min(0), after.vertices.max(0)
    lo_b, hi_b = before.vertices.min(0), before.vertices.max(0)
    assert np.allclose(lo_a, lo_b, atol=1e-4) and np.allclose(hi_a, hi_b, atol=1e-4)


def test_fill_cavities_mask_and_label():
    shell, solid = _ball_with_cavity()
    a = P.make_affine((0.8, 0.8, 1.5), origin=(10, -20, 30))
    vol = Volume(shell.astype(np.uint8), a, kind="mask")
    out = fill_cavities(vol)
    assert out.kind == "mask" and out.data.sum() == solid.sum()
    mesh = extract_surface(out)
    assert check_mesh(mesh).shells == 1
    lab = Volume(np.where(shell, 4, 0).astype(np.uint8), a, kind="labels")
    assert fill_cavities(lab, label=4).data.sum() == solid.sum()
    with pytest.raises(EmptyResultError):
        fill_cavities(lab, label=9)


# --------------------------------------------------------------------- topology of a hollow
def test_a_wall_that_would_break_through_is_refused_with_a_wall_that_works():
    """A 12 mm ball in 3 mm voxels: a 3 mm wall tunnels through (outside and cavity meet within a
    grid cell); the refusal says where and names a wall that works, and that wall gives one cavity."""
    from mcube.mesh.shells import shells

    n, h = 14, 3.0
    d = np.sqrt(((np.indices((n, n, n)) - 6.8) ** 2).sum(0)) * h
    vol = Volume((d < 12.0).astype(np.uint8), np.diag([h, h, h, 1.0]), kind="mask")
    with pytest.raises(UsageError, match=r"break through .* mm LPS.*--hollow \d+(\.5)? keeps the wall closed") as exc:
        hollow(vol, 3.0)
    assert "\n" not in str(exc.value)
    import re

    works = float(re.search(r"--hollow (\S+) keeps the wall closed", str(exc.value)).group(1))
    ok = hollow(vol, works)  # the wall the message names does work
    got = shells(extract_surface(ok, 0.5))
    assert [s.inward for s in got] == [False, True] and [s.euler for s in got] == [2, 2]


@pytest.mark.shared
@pytest.mark.slow
def test_liver_hollow_keeps_its_topology_or_is_refused(tmp_path, shared):
    """issue #18.1: at 4 mm the liver's wall tunnelled through 65 times; now it is refused, and 6 mm is
    the liver's own surface (its mask's marching-cubes surface has Euler -6: vessels pass through it)
    and one cavity with no more handles (-2: the wall around the two thinnest tunnels stays solid)."""
    import json

    from mcube.cli import main

    liver = shared("totalsegmentator", "example_seg_fast", "liver.nii.gz")
    with pytest.raises(SystemExit) as exc:
        main(["extract", str(liver), "--preset", "mask", "--hollow", "4", "-o", str(tmp_path / "h4.stl")])
    assert exc.value.code == 2 and not (tmp_path / "h4.stl").exists()
    with pytest.raises(SystemExit) as exc:
        main(["extract", str(liver), "--preset", "mask", "--hollow", "6", "-o", str(tmp_path / "h6.stl")])
    assert exc.value.code == 0
    rep = json.loads((tmp_path / "h6.json").read_text())
    solid = json.loads(json.dumps(rep))  # (for the message below)
    assert rep["print_ready"], solid["problems"]
    outer = [s for s in rep["shells"] if not s["inward"]]
    inner = [s for s in rep["shells"] if s["inward"]]
    assert len(outer) == 1 and len(inner) == 1 and rep["cavities"] == 1
    assert outer[0]["euler"] == -6 and inner[0]["euler"] == -2
    assert 0.3 < rep["material_volume_mm3"] / outer[0]["volume_mm3"] < 0.6
