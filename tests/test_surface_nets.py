"""Multi-label surface nets: every label closed, manifold and print-ready on its own,
shared boundaries exact, volumes kept, in every local configuration."""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcube.mesh.check import check_mesh
from mcube.mesh.measure import signed_volume, surface_area
from mcube.model import Volume
from mcube.native import set_threads
from mcube.stages.surface_nets import label_surfaces

from phantoms import centered_affine, rotation

REPO = Path(__file__).resolve().parents[1]
TS = REPO.parent / "shared" / "data" / "totalsegmentator"


def _problems(s, *, full: bool = True) -> dict:
    """label -> problems (and duplicate vertex positions) of every label's mesh."""
    out = {}
    for v in s.labels:
        r = s.check(int(v), full=full)
        probs = list(r.problems) + ([f"{r.welded_vertices} coincident vertices"] if r.welded_vertices else [])
        if probs:
            out[int(v)] = probs
    return out


def _configurations(n_labels: int, surround: int = 0, *, block: int = 4) -> np.ndarray:
    """Every 2x2x2 labelling with labels 0..n-1 (shifted by one when the
    surrounding label is 1), each in its own block of a large volume,
    separated by two voxels of the surrounding label."""
    cfgs = np.array(list(itertools.product(range(n_labels), repeat=8)), np.uint8) + (1 if surround else 0)
    n = len(cfgs)
    side = int(np.ceil(n ** (1 / 3)))
    lab = np.full((side * block,) * 3, surround, np.uint8)
    i = np.arange(n)
    a, b, c = i // (side * side), (i // side) % side, i % side
    for o in range(8):
        lab[a * block + 1 + (o & 1), b * block + 1 + ((o >> 1) & 1), c * block + 1 + ((o >> 2) & 1)] = cfgs[:, o]
    return lab


# ---------------------------------------------------------------------------
# Topology: every local configuration
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("raw", [True, False], ids=["raw", "smoothed"])
@pytest.mark.parametrize("n_labels,surround", [(2, 0), (3, 0), (3, 1)])
def test_every_2x2x2_configuration(n_labels, surround, raw):
    """All 2x2x2 arrangements of up to three labels (with background around, or
    inside a third label): each label's mesh closed, manifold, consistently
    outward, free of degenerate and crossing faces, no two vertices at one
    position (a reader that merges coincident vertices sees the same mesh)."""
    s = label_surfaces(Volume(_configurations(n_labels, surround), np.eye(4), kind="labels"), raw=raw)
    assert _problems(s) == {}
    assert s.stats["fat_cells"] > 0 and s.stats["split_cells"] > 0
    for v in s.labels:
        assert s.mesh(int(v)).n_faces > 0


@pytest.mark.slow
@pytest.mark.parametrize("raw", [True, False], ids=["raw", "smoothed"])
def test_every_2x2x2_configuration_of_four_labels(raw):
    s = label_surfaces(Volume(_configurations(4), np.eye(4), kind="labels"), raw=raw)
    assert _problems(s) == {}


def test_raw_volume_is_the_voxel_volume():
    """The unsmoothed surface encloses each label's voxels (copies and fat cells
    move it by a few thousandths of a voxel each)."""
    lab = _configurations(3)
    s = label_surfaces(Volume(lab, np.eye(4), kind="labels"), raw=True)
    vol = s.volumes_mm3()
    assert np.allclose(vol, s.voxel_counts, rtol=0.02)
    boxes = np.zeros((12, 12, 12), np.uint8)
    boxes[2:6, 2:9, 3:7] = 1
    boxes[6:9, 2:9, 3:7] = 2
    s = label_surfaces(Volume(boxes, np.eye(4), kind="labels"), raw=True)
    assert np.allclose(s.volumes_mm3(), [4 * 7 * 4, 3 * 7 * 4], rtol=1e-12)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), blobby=st.booleans(), k=st.integers(2, 5),
       big_ids=st.booleans(), fortran=st.booleans(), mirrored=st.booleans())
def test_random_label_maps(seed, blobby, k, big_ids, fortran, mirrored):
    """Salt-and-pepper and blobby maps of 2-5 labels, raw and smoothed."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    shape = tuple(int(x) for x in rng.integers(3, 10, 3))
    if blobby:
        f = ndimage.gaussian_filter(rng.random(shape), 1.0)
        lab = np.digitize(f, np.quantile(f, np.linspace(0, 1, k + 1)[1:-1])).astype(np.uint8)
    else:
        lab = rng.integers(0, k, shape).astype(np.uint8)
    if big_ids:
        lab = np.where(lab > 0, 2000 + 7 * lab.astype(np.uint16), 0).astype(np.uint16)
    if fortran:
        lab = np.asfortranarray(lab)
    A = np.eye(4)
    A[:3, :3] = np.diag(rng.uniform(0.5, 2.0, 3))
    if mirrored:
        A[:3, :3] = A[:3, :3][:, [1, 0, 2]]
    for raw in (True, False):
        s = label_surfaces(Volume(lab, A, kind="labels"), raw=raw)
        assert _problems(s) == {}, (raw, seed)
        assert np.all(s.volumes_mm3() > 0)


# ---------------------------------------------------------------------------
# Shared boundaries, winding, geometry
# ---------------------------------------------------------------------------

def _triangle_keys(mesh, faces_mask):
    """Oriented triangles as tuples of rounded vertex positions, rotated to start at the smallest."""
    keys = set()
    for f in mesh.faces[faces_mask]:
        pts = [tuple(np.round(mesh.vertices[i], 9)) for i in f]
        k = min(range(3), key=lambda i: pts[i])
        keys.add(tuple(pts[k:] + pts[:k]))
    return keys


def _reversed(keys):
    out = set()
    for a, b, c in keys:
        r = [a, c, b]
        k = min(range(3), key=lambda i: r[i])
        out.add(tuple(r[k:] + r[:k]))
    return out


@pytest.mark.parametrize("raw", [True, False], ids=["raw", "smoothed"])
def test_shared_boundary_is_exact(raw):
    """A's triangles facing B are exactly B's triangles facing A, reversed: same
    vertices, no gap, no overlap."""
    lab = np.zeros((24, 24, 24), np.uint8)
    g = np.indices(lab.shape) - 11.5
    rad = np.sqrt((g ** 2).sum(0))
    lab[rad < 10] = 1
    lab[(rad < 10) & (g[0] > 1.3)] = 2  # touching hemispheres, the cut oblique to the grid
    lab[rad < 4] = 3  # nested inside both
    s = label_surfaces(Volume(lab, centered_affine(lab.shape, (0.9, 1.1, 1.3), (5, -3, 40), rotation(10, 20, 30)),
                              kind="labels"), raw=raw)
    assert _problems(s) == {}
    for a, b in ((1, 2), (1, 3), (2, 3)):
        ma, mb = s.mesh(a), s.mesh(b)
        ka = _triangle_keys(ma, s.face_labels(a) == b)
        kb = _triangle_keys(mb, s.face_labels(b) == a)
        assert ka and ka == _reversed(kb)


@pytest.mark.parametrize("mirror", [False, True])
def test_oblique_and_mirrored_affines_keep_outward_winding(mirror):
    lab = np.zeros((20, 18, 16), np.int16)
    lab[3:12, 3:12, 3:12] = 5
    lab[12:17, 3:12, 3:12] = -3  # negative ids are labels too
    A = centered_affine(lab.shape, (0.7, 1.2, 2.0), (-40, 12, 300), rotation(33, -12, 71))
    if mirror:
        A[:, 0] *= -1
    assert (np.linalg.det(A[:3, :3]) < 0) == mirror
    for raw in (True, False):
        s = label_surfaces(Volume(lab, A, kind="labels"), raw=raw)
        assert list(s.labels) == [-3, 5]
        vol = s.volumes_mm3()
        assert np.all(vol > 0)
        vox = s.voxel_counts * abs(np.linalg.det(A[:3, :3]))
        assert np.allclose(vol, vox, rtol=1e-12 if raw else 1.5e-2)
        assert _problems(s) == {}


def test_vertices_are_in_world_coordinates():
    lab = np.zeros((10, 10, 10), np.uint8)
    lab[4:6, 4:6, 4:6] = 1
    A = centered_affine(lab.shape, (0.5, 0.75, 2.0), (100, -50, 20), rotation(0, 0, 90))
    s = label_surfaces(Volume(lab, A, kind="labels"), raw=True)
    m = s.mesh(1)
    ijk = (m.vertices - A[:3, 3]) @ np.linalg.inv(A[:3, :3]).T
    assert np.allclose(ijk.min(axis=0), 3.5) and np.allclose(ijk.max(axis=0), 5.5)


# ---------------------------------------------------------------------------
# Volumes: analytic phantoms
# ---------------------------------------------------------------------------

def _phantoms():
    """(name, label map, affine, {label: analytic volume mm3 or None})."""
    out = []
    n = 64
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    sp = (0.8, 0.8, 1.6)
    A = np.diag(list(sp) + [1.0])
    xyz = g * np.asarray(sp)[:, None, None, None]
    rr = np.sqrt((xyz ** 2).sum(0))
    nested = np.zeros((n, n, n), np.uint16)
    for lbl, rad in ((2001, 24.0), (2002, 15.0), (2003, 7.0)):
        nested[rr < rad] = lbl
    vol = {2001: 4 / 3 * math.pi * (24 ** 3 - 15 ** 3), 2002: 4 / 3 * math.pi * (15 ** 3 - 7 ** 3),
           2003: 4 / 3 * math.pi * 7 ** 3}
    out.append(("nested spheres, anisotropic", nested, A, vol))

    boxes = np.zeros((40, 30, 30), np.uint8)
    boxes[5:20, 5:25, 5:25] = 1
    boxes[20:35, 5:25, 5:25] = 2  # sharing a face
    boxes[10:30, 10:20, 25:27] = 3  # a two-voxel plate on top of both
    out.append(("touching boxes and a plate", boxes, np.eye(4), {1: 6000.0, 2: 6000.0, 3: 400.0}))

    plate = np.zeros((50, 50, 7), np.uint8)
    plate[5:45, 5:45, 3] = 1  # one voxel thin
    plate[5:45, 5:45, 2] = 2
    plate[5:45, 5:45, 4] = 3
    out.append(("thin plates", plate, np.diag([1.0, 1.0, 0.5, 1.0]), {1: 800.0, 2: 800.0, 3: 800.0}))

    diag = np.zeros((40, 40, 40), np.uint8)
    diag[5:20, 5:20, 5:20] = 1
    diag[20:35, 20:35, 20:35] = 1  # the same label touching itself at a corner
    diag[20:35, 5:20, 5:20] = 2
    diag[5:20, 20:35, 5:20] = 3  # touching 1 and 2 along edges
    out.append(("diagonally touching cubes", diag, np.eye(4), {1: 6750.0, 2: 3375.0, 3: 3375.0}))

    rng = np.random.default_rng(3)
    many = np.zeros((60, 60, 60), np.uint16)
    for k in range(1, 60):
        c = rng.integers(4, 56, 3)
        rad = rng.uniform(1.0, 3.5)
        gg = np.indices((9, 9, 9)) - 4
        ball = np.sqrt((gg ** 2).sum(0)) < rad
        sl = tuple(slice(ci - 4, ci + 5) for ci in c)
        many[sl][ball] = k
    many[40:60, 40:60, 40:60][many[40:60, 40:60, 40:60] == 0] = 100  # a big one around some small ones
    out.append(("many small labels", many, np.diag([1.2, 1.2, 1.2, 1.0]), {}))

    lam = np.zeros((48, 48, 48), np.uint8)
    gg = np.indices(lam.shape) - 23.5
    rrr = np.sqrt((gg ** 2).sum(0))
    lam[rrr < 20] = 1
    lam[(rrr < 20) & ((gg[0] + gg[1]) % 5 == 0)] = 2  # thin diagonal sheets inside 1
    A = centered_affine(lam.shape, (1.0, 1.0, 1.0), (0, 0, 0), rotation(25, 35, 45))
    out.append(("oblique, thin diagonal sheets", lam, A, {}))
    return out


@pytest.mark.parametrize("case", _phantoms(), ids=lambda c: c[0])
def test_phantom_volumes(case):
    name, lab, A, analytic = case
    raw = label_surfaces(Volume(lab, A, kind="labels"), raw=True)
    s = label_surfaces(Volume(lab, A, kind="labels"))
    voxel = s.voxel_counts * s.voxel_size_mm3
    assert np.array_equal(s.voxel_counts, [np.count_nonzero(lab == v) for v in s.labels])
    # (split and fat cells move the unsmoothed surface by a few thousandths of a
    # voxel each; a one-voxel sheet stepping diagonally is made of them)
    assert np.allclose(raw.volumes_mm3(), voxel, rtol=0.02), name
    big = s.voxel_counts >= 1000
    err = s.volumes_mm3() / voxel - 1
    assert np.all(np.abs(err[big]) <= 0.015), (name, dict(zip(s.labels[big], err[big])))
    for v, ref in analytic.items():
        k = s.index(v)
        tol = 0.015 if s.voxel_counts[k] >= 1000 else 0.05
        assert abs(voxel[k] / ref - 1) < tol or abs(s.volumes_mm3()[k] / ref - 1) < tol, (name, v)
    assert _problems(s) == {} and _problems(raw) == {}


def test_smoothing_removes_the_terraces():
    """Surface area of a voxelised sphere: the raw cuberille +50 %, smoothed a few percent."""
    n, rad = 40, 15.0
    g = np.indices((n, n, n)) - (n - 1) / 2 + 0.3
    lab = (np.sqrt((g ** 2).sum(0)) < rad).astype(np.uint8)
    ref = 4 * math.pi * rad ** 2
    raw = label_surfaces(Volume(lab, np.eye(4), kind="labels"), raw=True).mesh(1)
    sm = label_surfaces(Volume(lab, np.eye(4), kind="labels")).mesh(1)
    assert surface_area(raw.vertices, raw.faces) / ref > 1.4
    assert surface_area(sm.vertices, sm.faces) / ref < 1.04
    assert abs(signed_volume(sm.vertices, sm.faces) / lab.sum() - 1) < 5e-3


# ---------------------------------------------------------------------------
# Inputs, selection, determinism
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", ["uint8", "int8", "uint16", "int16", "int32", "uint32", "int64", "float32", "bool"])
def test_dtypes_and_counts(dtype):
    rng = np.random.default_rng(1)
    base = rng.integers(0, 4, (9, 8, 7))
    if dtype == "bool":
        lab = base > 1
        expect = {1: int((base > 1).sum())}
    else:
        ids = {"uint8": [0, 3, 250, 7], "int8": [0, -5, 100, 7], "uint16": [0, 2001, 2035, 1002],
               "int16": [0, -300, 2000, 5], "int32": [0, 2001, 70000, -9], "uint32": [0, 4000000000, 2, 9],
               "int64": [0, 2 ** 40, -2 ** 40, 3], "float32": [0, 2.0, 17.0, 1000.0]}[dtype]
        lab = np.asarray(ids, dtype=dtype)[base]
        expect = {int(ids[i]): int((base == i).sum()) for i in (1, 2, 3)}
    s = label_surfaces(Volume(lab, np.eye(4), kind="labels"), raw=True)
    assert dict(zip(s.labels.tolist(), s.voxel_counts.tolist())) == dict(sorted(expect.items()))
    assert _problems(s) == {}


def test_selection_counts_other_labels_as_background():
    lab = np.zeros((16, 16, 16), np.uint8)
    lab[2:8, 2:14, 2:14] = 1
    lab[8:14, 2:14, 2:14] = 2
    only1 = label_surfaces(Volume(lab, np.eye(4), kind="labels"), labels=[1, 9], raw=True)
    both = label_surfaces(Volume(lab, np.eye(4), kind="labels"), raw=True)
    assert list(only1.labels) == [1] and list(both.labels) == [1, 2]
    m1, mb = only1.mesh(1), both.mesh(1)
    assert m1.n_faces == mb.n_faces
    assert np.all(only1.face_labels(1) == 0) and set(both.face_labels(1)) == {0, 2}
    with pytest.raises(KeyError):
        only1.mesh(2)


def test_empty_map_and_single_voxel():
    empty = label_surfaces(Volume(np.zeros((4, 4, 4), np.uint8), np.eye(4), kind="labels"))
    assert len(empty.labels) == 0 and len(empty.triangles) == 0
    one = np.zeros((1, 1, 1), np.uint8)
    one[0, 0, 0] = 4
    s = label_surfaces(Volume(one, np.eye(4), kind="labels"))
    m = s.mesh(4)
    assert m.n_faces == 12 and _problems(s) == {}


def test_same_result_on_any_number_of_threads_and_memory_order():
    rng = np.random.default_rng(5)
    from scipy import ndimage

    f = ndimage.gaussian_filter(rng.random((40, 36, 30)), 1.5)
    lab = np.digitize(f, np.quantile(f, [0.3, 0.5, 0.7, 0.85])).astype(np.uint8)
    outs = []
    try:
        for n in (1, 2, 3):
            set_threads(n)
            outs.append(label_surfaces(Volume(lab, np.eye(4), kind="labels")))
        fortran = label_surfaces(Volume(np.asfortranarray(lab), np.eye(4), kind="labels"))
    finally:
        set_threads(None)
    for o in outs[1:]:
        assert np.array_equal(o.triangles, outs[0].triangles)
        assert np.array_equal(o.vertices, outs[0].vertices)
    # Fortran order: read in another axis order, the same surfaces up to the
    # order of floating-point sums and of ties (which diagonal, which copy first)
    assert np.allclose(fortran.volumes_mm3(), outs[0].volumes_mm3(), rtol=1e-3)
    assert _problems(fortran) == {}
    for v in outs[0].labels:
        assert abs(outs[0].mesh(int(v)).n_faces / fortran.mesh(int(v)).n_faces - 1) < 0.01


# ---------------------------------------------------------------------------
# --raw: the checks it needs
# ---------------------------------------------------------------------------

def test_raw_surfaces_need_only_the_local_crossing_test():
    """An unsmoothed surface's check skips the BVH self-intersection test (its
    quads lie in voxel faces) and tests only the triangles on split and fat
    cells; it reports what the full check reports."""
    lab = _configurations(3)
    s = label_surfaces(Volume(lab, np.eye(4), kind="labels"), raw=True)
    assert s.raw and s.local_crossings() == 0
    for v in s.labels:
        cheap, full = s.check(int(v)), s.check(int(v), full=True)
        assert cheap.print_ready and full.print_ready
        assert cheap.self_intersections == full.self_intersections == 0


def test_raw_marching_cubes_does_not_self_intersect():
    """Every 2x2x2 sign pattern (random crossing positions) and random fields:
    mcube's raw marching cubes never self-intersects. (``--raw`` on a scan
    still runs the full test: the argument holds for exact crossing
    positions, and the written float32 coordinates move a crossing that a
    tie-shifted level put within 1e-7 voxel of a corner.)"""
    from mcube.stages.extract import extract_surface

    rng = np.random.default_rng(0)
    for m in range(1, 255):
        v = np.full((4, 4, 4), -1.0)
        for o in range(8):
            v[1 + (o & 1), 1 + ((o >> 1) & 1), 1 + ((o >> 2) & 1)] = rng.uniform(0.05, 1) * (1 if m >> o & 1 else -1)
        mesh = extract_surface(Volume(v, np.eye(4)), 0.0)
        res = check_mesh(mesh)
        assert res.self_intersections == 0 and res.print_ready
    for _ in range(30):
        v = rng.normal(size=tuple(rng.integers(3, 9, 3)))
        mesh = extract_surface(Volume(v, np.eye(4)), 0.0)
        assert check_mesh(mesh).self_intersections == 0


# ---------------------------------------------------------------------------
# Real data
# ---------------------------------------------------------------------------

@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.parametrize("name", ["example_seg", "example_seg_fast", "example_seg_dicom", "example_seg_mr"])
def test_totalsegmentator_examples(name):
    """Every structure print-ready; every one of at least 1,000 voxels within
    1.5 % of its voxel volume; voxel volumes equal TotalSegmentator's own."""
    from mcube.io.load import load_volume

    path = TS / f"{name}.nii.gz"
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    vol = load_volume(path)
    s = label_surfaces(Volume(vol.data, vol.affine, kind="labels"))
    assert _problems(s) == {}
    voxel = s.voxel_counts * s.voxel_size_mm3
    err = s.volumes_mm3() / voxel - 1
    big = s.voxel_counts >= 1000
    assert big.sum() >= 10
    assert np.all(np.abs(err[big]) <= 0.015), dict(zip(s.labels[big], err[big]))
    stats = TS / "example_seg_fast" / "statistics.json"
    if name == "example_seg_fast" and stats.exists():
        pub = json.loads(stats.read_text())
        by_volume = sorted(round(v["volume"], 3) for v in pub.values() if v["volume"] > 0)
        assert sorted(np.round(voxel, 3).tolist()) == by_volume


def test_portable_smoothing_pass_matches_the_vector_one(tmp_path):
    """Compilers without GCC vector types (MSVC) build the scalar form of
    sn_smooth_pass: built here from the same source, it gives the installed
    kernel's result bit for bit (same IEEE operations, lane by lane), on
    stencils of every width, the wide fallback and every box flag."""
    import ctypes
    import shutil
    import subprocess

    from mcube.stages import surface_nets as sn

    # the source of the checkout under test (an installed mcube has no .c files)
    src = Path(__file__).resolve().parents[1] / "src" / "mcube" / "native" / "surface_nets.c"
    cc = shutil.which("cc") or shutil.which("gcc")
    if not src.exists() or cc is None:
        pytest.skip("needs the C source and a C compiler")
    lib = tmp_path / "scalar.so"
    subprocess.run([cc, "-O2", "-std=c99", "-ffp-contract=off", "-fno-math-errno", "-shared", "-fPIC",
                    "-DMCUBE_SCALAR_SMOOTH", f"-I{src.parent}", str(src), "-o", str(lib), "-lm"], check=True)
    scalar = ctypes.CDLL(str(lib)).sn_smooth_pass
    scalar.restype = None
    scalar.argtypes = sn._smooth_pass.argtypes

    rng = np.random.default_rng(5)
    nv, width = 5000, sn._STENCIL_WIDTH
    vcell = rng.integers(0, 40, (nv, 3)).astype(np.int32)
    x = np.zeros((nv, 4), np.float32)
    x[:, :3] = vcell + rng.uniform(0.1, 0.9, (nv, 3))
    count = rng.integers(0, 9, nv).astype(np.uint8)  # 7 and 8: wider than the packed stencil
    start = np.concatenate([[0], np.cumsum(np.maximum(count, 1))]).astype(np.int64)
    nb = rng.integers(0, nv, int(start[-1])).astype(np.int32)
    pack = np.repeat(np.arange(nv, dtype=np.int32), width).reshape(nv, width)
    for v in np.flatnonzero(count <= width):
        pack[v, :count[v]] = nb[start[v]:start[v] + count[v]]
    vflag = rng.integers(0, 8, nv).astype(np.uint8)
    outs = []
    for fn in (sn._smooth_pass, scalar):
        y = np.full_like(x, np.nan)
        fn(x, y, np.ascontiguousarray(pack.ravel()), start, count, nb, vcell, vflag, 0.63, 0.5, 0, nv)
        outs.append(y[:, :3])
    assert np.array_equal(outs[0], outs[1])
    assert np.all(np.isfinite(outs[0])) and not np.array_equal(outs[0], x[:, :3])


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_one_interface_stencil_shortcut_finds_the_general_neighbours(seed, monkeypatch):
    """sn_stencil's shortcut for vertices on one interface (the next corner of
    each quad round the fan) gives the same neighbours, and the same
    junction flags, as its general search, on random multi-label maps with
    self-touching labels, junctions and fat cells."""
    from mcube.stages import surface_nets as sn

    calls = []
    kernel = sn._stencil
    monkeypatch.setattr(sn, "_stencil", lambda *a: (calls.append(a), kernel(*a))[1])
    rng = np.random.default_rng(seed)
    lab = rng.integers(0, 4, (14, 15, 16)).astype(np.uint8)
    lab[3:11, 3:11, 3:12] = np.where(rng.random((8, 8, 9)) < 0.7, 5, lab[3:11, 3:11, 3:12])
    label_surfaces(Volume(lab, np.diag([0.8, 0.9, 1.3, 1.0]), kind="labels"))
    quad, qlab, start, inc = calls[0][:4]
    nvs, width = len(start) - 1, sn._STENCIL_WIDTH
    out = {}
    for general in (0, 1):
        count = np.empty(nvs, np.uint8)
        pack = np.empty(width * nvs, np.int32)
        nb = np.empty(len(inc), np.int32)
        flag = (calls[0][-1] & 3).astype(np.uint8)
        kernel(quad, qlab, start, inc, 0, nvs, general, count, pack, nb, flag)
        sets = [sorted(pack[width * v:width * v + c]) if c <= width else sorted(nb[start[v]:start[v] + c])
                for v, c in enumerate(count.tolist())]
        out[general] = (count, flag, sets)
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
    assert out[0][2] == out[1][2]
    one = (out[0][1] & 4) == 0  # on one interface: where the shortcut applies
    assert 0.25 * nvs < np.count_nonzero(one) < nvs


def test_guard_puts_back_sheets_that_smoothing_made_cross(monkeypatch):
    """Banded noise (five labels, thin and pinched layers; of 40 seeds, this
    one's smoothing makes sheets cross, 14 face pairs by the exact check):
    the guard puts back enough of the extracted surface that every label's
    full check is clean again."""
    from scipy import ndimage

    from mcube.stages import surface_nets as sn

    rng = np.random.default_rng(24)
    f = ndimage.gaussian_filter(rng.standard_normal((36, 36, 36)), 1.2)
    lab = np.digitize(f, np.quantile(f, [0.3, 0.45, 0.55, 0.7])).astype(np.uint8)
    vol = Volume(lab, np.diag([1.0, 1.0, 1.0, 1.0]), kind="labels")
    s = label_surfaces(vol)
    assert s.stats["guard_vertices"] > 0
    assert all(s.check(int(v), full=True).print_ready for v in s.labels)
    monkeypatch.setattr(sn, "guard", lambda V, *a: (V, 0, 0))
    unguarded = label_surfaces(vol)
    assert sum(unguarded.check(int(v), full=True).self_intersections for v in unguarded.labels) > 0
