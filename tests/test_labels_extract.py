"""Multi-label extraction: closed outward meshes per label, volume kept, neighbours apart."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mcube.errors import EmptyResultError, InputFormatError, UsageError
from mcube.model import Volume
from mcube.stages import labels_extract as le
from mcube.stages.extract import extract_surface
from mcube.stages.labels_extract import (
    LabelMesh,
    extract_labels,
    label_array,
    locate_labels,
    pair_overlap,
    touching_pairs,
    voxel_size_mm3,
)
from mcube.mesh.measure import centroid, measure, surface_area

from phantoms import centered_affine, rotation, sphere_sdf, world_grid

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
TS = SHARED / "totalsegmentator"
needs_ts = pytest.mark.skipif(not (TS / "example_seg_fast.nii.gz").exists(), reason="../shared/data absent")

NAMES = {1: "alpha", 2: "beta", 3: "gamma", 4: "dot", 5: "speck", 6: "edge"}
COLORS = {1: (200, 30, 30), 2: (30, 200, 30), 3: (30, 30, 200), 4: (9, 9, 9), 5: (1, 2, 3), 6: (250, 250, 0)}


def _multilabel(mirror: bool = False) -> Volume:
    """Six labels on an anisotropic, oblique (optionally mirrored) grid.

    1-3 are overlapping ellipsoids split by nearest centre (shared faces),
    4 is a single voxel, 5 three voxels in an L, 6 a slab cut by the array edge
    and touching label 1.
    """
    shape = (48, 40, 26)
    rot = rotation(25, -20, 35)
    if mirror:
        rot = rot @ np.diag([1.0, -1.0, 1.0])
    aff = centered_affine(shape, (0.9, 1.2, 2.1), (10.0, -30.0, 50.0), rot=rot)
    xyz = world_grid(shape, aff)
    c = np.array([10.0, -30.0, 50.0])
    blobs = [(c + [-3, -2, 0], (11.0, 9.0, 10.0)),
             (c + [11, 4, 0], (8.0, 8.0, 8.0)),
             (c + [-5, 10, 7], (6.0, 6.0, 6.0))]
    best = np.full(shape, 1.0)
    lab = np.zeros(shape, np.uint8)
    for v, (ctr, radii) in enumerate(blobs, start=1):
        rn = np.linalg.norm((xyz - ctr) / np.asarray(radii), axis=-1)
        win = rn < best
        best[win], lab[win] = rn[win], v
    assert not lab[:4].any() and not lab[40:44, 30:34, 20:22].any()
    lab[0:3, 12:28, 6:20] = 6
    arm = lab[3:12, 14:26, 10:16]  # reaches across to label 1 and stops at its face
    arm[arm == 0] = 6
    lab[42, 31, 21] = 4
    lab[40, 33, 20] = lab[41, 33, 20] = lab[41, 34, 20] = 5
    return Volume(lab, aff, kind="labels", label_names=dict(NAMES), label_colors=dict(COLORS))


@pytest.fixture(scope="module", params=[False, True], ids=["oblique", "oblique-mirrored"])
def multi(request):
    vol = _multilabel(mirror=request.param)
    return vol, extract_labels(vol)


def test_every_label_closed_manifold_outward(multi):
    vol, res = multi
    assert [r.label for r in res] == [1, 2, 3, 4, 5, 6]
    for r in res:
        m = measure(r.mesh)
        assert m["watertight"] and m["manifold"], (r.label, m)
        assert m["nonmanifold_vertices"] == 0 and m["volume_mm3"] > 0
        assert r.mesh.name == NAMES[r.label] and r.mesh.color == COLORS[r.label]
        assert r.mesh.space == "LPS"
    # The three blobs and the edge slab do touch (otherwise the overlap test below is empty).
    assert {(1, 2), (1, 3), (1, 6)} <= touching_pairs(vol.data)


def test_voxel_counts_exact_and_volumes_within_2_percent(multi):
    vol, res = multi
    vsize = 0.9 * 1.2 * 2.1
    assert voxel_size_mm3(vol.affine) == pytest.approx(vsize, rel=1e-12)
    for r in res:
        n = int(np.count_nonzero(vol.data == r.label))
        assert r.voxel_count == n
        assert r.voxel_volume_mm3 == pytest.approx(n * vsize, rel=1e-12)
        if n >= 50:  # the single voxel and the 3-voxel L are tested on their own
            assert measure(r.mesh)["volume_mm3"] == pytest.approx(r.voxel_volume_mm3, rel=0.02), r.label
            # The default blur was applied to the big ones (not silently dropped).
            assert r.sigma_mm == pytest.approx((0.9, 1.2, 2.1))


def test_world_position_matches_voxel_centroid(multi):
    vol, res = multi
    for r in res:
        idx = np.argwhere(vol.data == r.label).mean(axis=0)
        got = vol.world_to_index(centroid(r.mesh.vertices, r.mesh.faces)[None])[0]
        assert np.linalg.norm(got - idx) < 0.5, (r.label, got, idx)


def test_touching_labels_do_not_overlap(multi):
    vol, res = multi
    by = {r.label: r.mesh for r in res}
    for a, b in sorted(touching_pairs(vol.data)):
        o = pair_overlap(by[a], by[b])
        # Overlap below 0.1 % of the smaller structure and thinner than 1 % of a voxel.
        assert o["overlap_fraction"] < 1e-3 and o["overlap_thickness_mm"] < 0.01, (a, b, o)


def test_overlap_metric_catches_independent_extraction():
    """The same labels extracted one at a time (neighbours unknown) do overlap: the metric can fail."""
    vol = _multilabel()
    joint = {r.label: r.mesh for r in extract_labels(vol, [1, 2])}
    alone = {
        v: extract_labels(vol.with_data(np.where(vol.data == v, v, 0).astype(np.uint8)), [v])[0].mesh for v in (1, 2)
    }
    # Measured: 0.42 % of label 2's volume when each level is matched without the other label's field.
    assert pair_overlap(alone[1], alone[2])["overlap_fraction"] > 2e-3
    assert pair_overlap(joint[1], joint[2])["overlap_fraction"] < 1e-4


def test_few_voxel_labels_survive():
    vol = _multilabel()
    dot, speck = extract_labels(vol, [4, 5])
    for r, n in ((dot, 1), (speck, 3)):
        m = measure(r.mesh)
        assert r.voxel_count == n and m["watertight"] and m["manifold"] and m["components"] == 1
    # One voxel cannot be matched: smoothing is dropped and the level stops at the low end
    # of the range, where the surface is an octahedron of half-diagonals (1 - t) voxels.
    t = le.LEVEL_RANGE[0]
    assert dot.sigma_mm == (0.0, 0.0, 0.0) and dot.level == pytest.approx(t)
    assert measure(dot.mesh)["volume_mm3"] == pytest.approx(4 / 3 * (1 - t) ** 3 * dot.voxel_volume_mm3, rel=1e-6)
    # Three voxels in an L: the default blur is too wide, half of it matches the volume.
    assert max(speck.sigma_mm) < 2.1 and max(speck.sigma_mm) > 0
    assert measure(speck.mesh)["volume_mm3"] == pytest.approx(speck.voxel_volume_mm3, rel=0.02)


def test_smoothing_removes_terracing_and_keeps_volume():
    # A sphere of radius 8 voxels: the raw mask surface is ~8 % too large in area.
    shape = (26, 26, 26)
    aff = centered_affine(shape, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), rot=rotation(10, 20, 30))
    r = 8.0
    lab = (sphere_sdf(world_grid(shape, aff), (0.3, -0.2, 0.1), r) <= 0).astype(np.uint8)
    vol = Volume(lab, aff, kind="labels")
    raw = extract_labels(vol, smooth_mask_sigma_mm=0, preserve_volume=False)[0].mesh
    smooth = extract_labels(vol)[0]
    area = 4 * math.pi * r**2
    assert surface_area(raw.vertices, raw.faces) / area > 1.06
    assert surface_area(smooth.mesh.vertices, smooth.mesh.faces) / area == pytest.approx(1.0, abs=0.015)
    assert measure(smooth.mesh)["volume_mm3"] == pytest.approx(smooth.voxel_volume_mm3, rel=le.VOLUME_RTOL * 1.01)
    # At 0.5 without the level search the same blur shrinks the sphere by several percent.
    at_half = extract_labels(vol, preserve_volume=False)[0].mesh
    assert measure(at_half)["volume_mm3"] / smooth.voxel_volume_mm3 < 0.97


def test_unsmoothed_crop_equals_full_volume_extraction():
    vol = _multilabel(mirror=True)
    for r in extract_labels(vol, [2, 6], smooth_mask_sigma_mm=0, preserve_volume=False, engine="skimage"):
        full = extract_surface(vol, label=r.label, engine="skimage")
        np.testing.assert_allclose(r.mesh.vertices, full.vertices, atol=1e-9)
        np.testing.assert_array_equal(r.mesh.faces, full.faces)


def test_each_label_works_on_its_crop(monkeypatch):
    vol = _multilabel()
    seen = []
    real = le.extract_surface

    def spy(v, *a, **k):
        seen.append(v.shape)
        return real(v, *a, **k)

    monkeypatch.setattr(le, "extract_surface", spy)
    res = extract_labels(vol, [4, 5], workers=1)
    assert len(res) == 2 and seen
    # Margin: ceil(3 sigma) + 2 voxels per side with sigma = 1 voxel -> box + 10 at most.
    assert max(max(s) for s in seen) <= 3 + 10 < min(vol.shape)


def test_memory_stays_at_crop_size():
    """Small labels in a big map: no full-volume float (or int64) copy is ever made."""
    import tracemalloc

    lab = np.zeros((200, 200, 100), np.uint8)  # 4 MB; a float32 copy would be 16 MB
    lab[20:30, 20:30, 10:20] = 1
    lab[150:160, 100:112, 60:70] = 2
    lab[160:165, 100:112, 60:70] = 3
    vol = Volume(lab, np.diag([0.7, 0.7, 2.0, 1.0]), kind="labels")
    extract_labels(vol, workers=1)  # warm-up: imports and first-call caches
    tracemalloc.start()
    try:
        res = extract_labels(vol, workers=1)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert [r.voxel_count for r in res] == [1000, 1200, 600]
    # find_objects and the bounding boxes need no copy at all; the crops are ~30^3 voxels.
    assert peak < lab.nbytes / 4, peak  # measured 0.45 MB


@pytest.mark.parametrize("parallel", ["threads", "processes"])
def test_parallel_matches_serial_and_request_order(parallel):
    vol = _multilabel()
    a = extract_labels(vol, [6, 2, 5], workers=1)
    b = extract_labels(vol, [6, 2, 5], workers=2, parallel=parallel)
    assert [r.label for r in b] == [6, 2, 5]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
        np.testing.assert_array_equal(x.mesh.faces, y.mesh.faces)
        assert x.level == y.level and x.mesh.name == y.mesh.name


def test_float_labels_and_errors():
    vol = _multilabel()
    f = vol.with_data(vol.data.astype(np.float32))
    assert label_array(f.data).dtype == np.uint8
    assert extract_labels(f, [3])[0].voxel_count == extract_labels(vol, [3])[0].voxel_count
    with pytest.raises(InputFormatError):
        extract_labels(vol.with_data(vol.data.astype(np.float32) + 0.25))
    with pytest.raises(EmptyResultError, match="label 9 not present"):
        extract_labels(vol, [1, 9])
    with pytest.raises(UsageError):
        extract_labels(vol, [0])
    with pytest.raises(UsageError):
        extract_labels(vol, smooth_mask_sigma_mm=-1.0)
    with pytest.raises(EmptyResultError):
        extract_labels(vol.with_data(np.zeros_like(vol.data)))
    with pytest.raises(UsageError):
        extract_labels(vol, [4], workers=2, parallel="gpu")


def test_report_entry_and_locate():
    vol = _multilabel()
    boxes = locate_labels(vol.data)
    assert list(boxes) == [1, 2, 3, 4, 5, 6]
    assert boxes[4] == (slice(42, 43), slice(31, 32), slice(21, 22))
    e = extract_labels(vol, [4])[0].report_entry()
    assert e["label"] == 4 and e["name"] == "dot" and e["voxel_count"] == 1 and e["color"] == [9, 9, 9]
    assert e["voxel_volume_ml"] == pytest.approx(0.9 * 1.2 * 2.1 / 1000)
    assert isinstance(extract_labels(vol, [4])[0], LabelMesh)


# --- TotalSegmentator's published example ---------------------------------


def _ts_volume() -> Volume:
    import nibabel as nib

    img = nib.load(TS / "example_seg_fast.nii.gz")
    return Volume(np.asanyarray(img.dataobj), np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine, kind="labels")


def _ts_id(name: str) -> int:
    """Class id of a TotalSegmentator structure, from mcube's built-in v2 table."""
    from mcube.io.label_table import builtin_table

    i = builtin_table("totalsegmentator").id_for(name)
    assert i is not None, name
    return i


@pytest.fixture(scope="module")
def ts():
    vol = _ts_volume()
    return vol, extract_labels(vol)


@needs_ts
def test_totalsegmentator_voxel_volumes_equal_statistics(ts):
    _, res = ts
    stats = json.loads((TS / "example_seg_fast" / "statistics.json").read_text())
    got = {r.label: r.voxel_volume_mm3 for r in res}
    checked = 0
    for name, entry in stats.items():
        # Structures TotalSegmentator found nothing of are reported with volume 0.
        assert got.get(_ts_id(name), 0.0) == entry["volume"], name
        checked += entry["volume"] > 0
    assert checked == len(res) == 40


@needs_ts
def test_totalsegmentator_mesh_volumes_and_overlap(ts):
    vol, res = ts
    worst = max(abs(measure(r.mesh)["volume_mm3"] / r.voxel_volume_mm3 - 1) for r in res)
    assert worst < 0.02
    assert all(measure(r.mesh)["watertight"] for r in res)
    by = {r.label: r.mesh for r in res}
    pairs = sorted(touching_pairs(vol.data))
    assert len(pairs) > 50
    fr = [pair_overlap(by[a], by[b])["overlap_fraction"] for a, b in pairs]
    assert max(fr) < 1e-4
