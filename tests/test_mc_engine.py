"""The fast marching-cubes engine: manifoldness, orientation, agreement with scikit-image."""
from __future__ import annotations

import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from mcube_env import MCUBE_PATH
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import phantoms as ph
from mcube.errors import InputFormatError, UsageError
from mcube.stages import mc_tables
from mcube.stages.mc_engine import marching_cubes_fast

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
HEADSQ = SHARED_DATA / "headsq" / "headsq_quarter_64x64x93.nrrd"
PANCREAS = SHARED_DATA / "ct-pancreas" / "series"


# --------------------------------------------------------------------------
# Mesh measurements (independent of the engine)
# --------------------------------------------------------------------------


def signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def tri_areas(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def n_components(v, f):
    n = len(v)
    g = coo_matrix((np.ones(2 * len(f)), (np.r_[f[:, 0], f[:, 1]], np.r_[f[:, 1], f[:, 2]])), shape=(n, n))
    used = np.unique(f)
    labels = connected_components(g, directed=False)[1]
    return len(np.unique(labels[used]))


def _edge_keys(f, directed):
    d = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).astype(np.int64)
    if not directed:
        d = np.sort(d, axis=1)
    return d[:, 0] * (int(f.max()) + 1) + d[:, 1]


def euler(f):
    return len(np.unique(f)) - len(np.unique(_edge_keys(f, False))) + len(f)


def edge_valence(f):
    """Counter {faces per undirected edge: number of edges}, and duplicated directed edges."""
    _, c = np.unique(_edge_keys(f, False), return_counts=True)
    keys = _edge_keys(f, True)
    dup_directed = len(keys) - len(np.unique(keys))
    return Counter(c.tolist()), dup_directed


def assert_closed_manifold(v, f):
    """Closed, edge- and vertex-manifold, consistently oriented, no degenerate or unused parts."""
    assert v.dtype == np.float64 and f.dtype == np.int64 and v.shape[1] == 3 and f.shape[1] == 3
    assert len(f) > 0
    valence, dup = edge_valence(f)
    assert set(valence) == {2}, f"edges by face count: {dict(valence)}"
    assert dup == 0, "two faces traverse an edge the same way (inconsistent orientation)"
    assert (f[:, 0] != f[:, 1]).all() and (f[:, 1] != f[:, 2]).all() and (f[:, 0] != f[:, 2]).all()
    assert tri_areas(v, f).min() > 0.0
    # Every vertex used, and no two vertices at the same place (one per cut edge).
    assert len(np.unique(f)) == len(v)
    sv = v[np.lexsort(v.T)]
    assert (np.diff(sv, axis=0) != 0).any(axis=1).all(), "two vertices at the same place"
    # Vertex manifold: the corners around each vertex form one fan. Corner
    # (face, vertex v) is joined to the corner of the face across its edge
    # (v, next): that face holds the directed edge (next, v).
    nv = len(v)
    fv = f.ravel()
    nxt = np.roll(f, -1, axis=1).ravel()
    key = fv * nv + nxt
    order = np.argsort(key)
    partner = order[np.searchsorted(key[order], nxt * nv + fv)]
    # The corner of v in the partner face: partner face index + position of v.
    pf = partner // 3
    pos = (partner % 3 + 1) % 3  # the partner's directed edge is (nxt, v): v is its second vertex
    other = pf * 3 + pos
    assert (f.ravel()[other] == fv).all()
    g = coo_matrix((np.ones(len(fv)), (np.arange(len(fv)), other)), shape=(len(fv), len(fv)))
    n_fans = connected_components(g, directed=False)[0]
    assert n_fans == nv, f"{n_fans - nv} vertices have more than one fan"


# --------------------------------------------------------------------------
# The tables, exhaustively
# --------------------------------------------------------------------------


def _face_edges(face):
    fc = mc_tables.FACE_CORNERS[face]
    out = []
    for k in range(4):
        a, b = fc[k], fc[(k + 1) % 4]
        out.append(next(e for e, (x, y) in enumerate(mc_tables.EDGE_CORNERS) if {x, y} == {a, b}))
    return out


def _expected_contour(c, face, saddle_above):
    """Unordered contour segments of cube index c on a face (an independent derivation)."""
    state = [c >> int(x) & 1 for x in mc_tables.FACE_CORNERS[face]]
    edges = _face_edges(face)
    cut = [k for k in range(4) if state[k] != state[(k + 1) % 4]]
    if len(cut) == 2:
        return {frozenset((edges[cut[0]], edges[cut[1]]))}
    if len(cut) == 4:
        # Corner k sits between face edges k-1 and k; the corners not joined
        # across the saddle are cut off.
        lonely = 0 if saddle_above else 1
        return {frozenset((edges[(k - 1) % 4], edges[k])) for k in range(4) if state[k] == lonely}
    return set()


def test_tables_tile_every_outcome_consistently():
    """For all 256 cubes and every face/interior test outcome, the tiling's boundary
    is exactly the face contours, wound consistently, and each tile is a manifold
    with no inner edge lying in a face (which the neighbour cube could share)."""
    t = mc_tables.resolved_tables()
    corners = mc_tables.CORNER_OFFSETS.astype(float)
    mid = corners[mc_tables.EDGE_CORNERS].mean(axis=1)
    normals = [2 * (corners[fc].mean(axis=0) - 0.5) for fc in mc_tables.FACE_CORNERS]
    face_edges = [set(_face_edges(fi)) for fi in range(6)]
    checked = 0
    for c in range(1, 255):
        codes = [int(x) for x in t.faces[c, : t.n_faces[c]]]
        ambiguous = []
        for fi in range(6):
            s0, s1, s2, s3 = (c >> int(x) & 1 for x in mc_tables.FACE_CORNERS[fi])
            if s0 == s2 and s1 == s3 and s0 != s1:
                ambiguous.append(fi)
        assert sorted(abs(x) - 1 for x in codes) == ambiguous, c
        for key in range(1 << len(codes)):
            e = t.entry_base[c] + key
            # Lewiner's face test is True when face * saddle >= 0.
            saddle = {abs(code) - 1: (key >> i & 1 == 1) == (code > 0) for i, code in enumerate(codes)}
            tiles = [t.tile_a[e]] + ([t.tile_b[e]] if t.kind[e] != mc_tables.NO_TEST else [])
            for tile in tiles:
                tris = t.tris[t.tile_off[tile] : t.tile_off[tile] + t.tile_n[tile]].astype(int)
                assert bool(t.tile_center[tile]) == (12 in tris)
                assert tris.max() < 13 + t.tile_n_split[tile]
                directed = Counter((int(a), int(b)) for tri in tris for a, b in zip(tri, np.roll(tri, -1)))
                assert max(directed.values()) == 1
                got = {fi: set() for fi in range(6)}
                for a, b in directed:
                    if (b, a) in directed:
                        # An inner edge: never both ends on one face.
                        assert not any(a in fe and b in fe for fe in face_edges), (c, key, a, b)
                        continue
                    assert a < 12 and b < 12
                    (fi,) = [fi for fi in range(6) if a in face_edges[fi] and b in face_edges[fi]]
                    got[fi].add(frozenset((a, b)))
                    # Outward winding: face normal x (b - a) points into the below-iso side.
                    shared = set(mc_tables.EDGE_CORNERS[a]) & set(mc_tables.EDGE_CORNERS[b])
                    x = shared.pop() if shared else int(mc_tables.FACE_CORNERS[fi][0])
                    side = np.dot(np.cross(normals[fi], mid[b] - mid[a]), corners[x] - (mid[a] + mid[b]) / 2)
                    assert (side > 0) == ((c >> x & 1) == 0), (c, key, a, b)
                for fi in range(6):
                    assert got[fi] == _expected_contour(c, fi, saddle.get(fi, True)), (c, key, fi)
                # Each vertex's triangles form one fan (a disk).
                for vert in set(tris.ravel()):
                    link = {int(t_[(list(t_).index(vert) + 1) % 3]): int(t_[(list(t_).index(vert) + 2) % 3])
                            for t_ in tris if vert in t_}  # fmt: skip
                    start = next((a for a in link if a not in link.values()), next(iter(link)))
                    walk, cur = 0, start
                    while cur in link and walk <= len(link):
                        cur = link[cur]
                        walk += 1
                        if cur == start:
                            break
                    assert walk == len(link), (c, key, vert)
                checked += 1
    assert checked > 600


def test_single_cubes_match_skimage_cube_for_cube():
    """Random lone cubes of the ambiguous MC33 cases (3, 4, 6, 7, 10, 12, 13):
    same pieces and same Euler characteristic as scikit-image, in C and
    Fortran order (the Lewiner frame follows the data axes, not memory)."""
    from skimage.measure import marching_cubes

    cases = mc_tables._decode(mc_tables.CASES)[:, 0]
    rng = np.random.default_rng(11)
    seen = Counter()
    for _ in range(6000):
        c = rng.standard_normal((2, 2, 2)).astype(np.float32)
        corner = [c[0, 0, 0], c[0, 0, 1], c[0, 1, 1], c[0, 1, 0], c[1, 0, 0], c[1, 0, 1], c[1, 1, 1], c[1, 1, 0]]
        case = int(cases[sum(1 << n for n, x in enumerate(corner) if x > 0)])
        if case not in (3, 4, 6, 7, 10, 12, 13) or seen[case] >= 40:
            continue
        seen[case] += 1
        vs, fs, _, _ = marching_cubes(c, 0.0, method="lewiner")
        for arr in (c, np.asfortranarray(c)):
            v, f = marching_cubes_fast(arr, 0.0)
            assert euler(f) == euler(fs), (case, c.tolist())
            assert n_components(v, f) == n_components(vs, fs), (case, c.tolist())
    assert min(seen.values()) >= 10 and len(seen) == 7


def test_float32_threshold_compares_like_float64():
    from mcube.stages.mc_engine import _native_threshold

    x = np.random.default_rng(1).standard_normal(100_000).astype(np.float32)
    for iso in (0.1, -1.2345678901, float(np.float32(0.7)), 1e-45, 0.0):
        near = np.float32(iso)
        x[:3] = [np.nextafter(near, np.float32(-1)), near, np.nextafter(near, np.float32(1))]
        for below in (False, True):
            t = np.float32(_native_threshold(np.dtype(np.float32), iso, below))
            got = (x < t) if below else (x > t)
            want = (x.astype(np.float64) < iso) if below else (x.astype(np.float64) > iso)
            np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------
# Manifold output on hard fields
# --------------------------------------------------------------------------


def _pad(a, value):
    return np.pad(a, 1, constant_values=value)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_is_closed_manifold_and_matches_skimage_topology(seed):
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(seed)
    a = rng.standard_normal((24, 25, 26)).astype(np.float32)
    if seed == 2:
        a = ndi.gaussian_filter(a, 0.8).astype(np.float32)
    a = _pad(a, -10)
    v, f = marching_cubes_fast(a, 0.1)
    assert_closed_manifold(v, f)
    vs, fs, _, _ = marching_cubes(a, 0.1, method="lewiner")
    valence, _ = edge_valence(fs)
    if set(valence) == {2}:
        assert euler(f) == euler(fs)
    assert n_components(v, f) == n_components(vs, fs)
    vol, vol_sk = signed_volume(v, f), -signed_volume(vs, fs)
    assert vol > 0
    assert vol == pytest.approx(vol_sk, rel=2e-4)


@pytest.mark.parametrize("seed", [3, 4])
def test_random_mask_is_manifold_where_skimage_is_not(seed):
    """0/1 noise at 0.5: every face saddle is tied and scikit-image puts four
    triangles on some edges; each such edge costs exactly one in the Euler
    characteristic once its two sheets are split apart."""
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(seed)
    m = _pad((rng.random((20, 21, 22)) > 0.5).astype(np.uint8), 0)
    v, f = marching_cubes_fast(m, 0.5)
    assert_closed_manifold(v, f)
    vs, fs, _, _ = marching_cubes(m.astype(np.float32), 0.5, method="lewiner")
    valence, _ = edge_valence(fs)
    assert valence[4] > 0 and set(valence) <= {2, 4}
    assert euler(f) == euler(fs) - valence[4]
    assert n_components(v, f) == n_components(vs, fs)
    assert signed_volume(v, f) == pytest.approx(-signed_volume(vs, fs), rel=5e-3)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.int8, st.tuples(*[st.integers(2, 7)] * 3), elements=st.integers(-2, 2)), st.sampled_from([0.0, 0.5]))
def test_fuzz_small_fields_incl_ties(a, iso):
    """Small integer fields, with values equal to iso (counted as outside) at iso 0."""
    a = _pad(a, -3)
    v, f = marching_cubes_fast(a, iso)
    if not (a > iso).any():
        assert v.shape == (0, 3) and f.shape == (0, 3)
        return
    assert_closed_manifold(v, f)
    assert signed_volume(v, f) > 0


def test_thin_plates_and_lines():
    a = np.zeros((12, 12, 12), np.float32)
    a[5, 2:10, 2:10] = 1.0  # one-voxel plate
    a[2:10, 8, 8] = 1.0  # one-voxel line touching it
    a[1, 1, 1] = 1.0  # single voxel
    v, f = marching_cubes_fast(a, 0.5)
    assert_closed_manifold(v, f)
    assert n_components(v, f) == 2


# --------------------------------------------------------------------------
# Agreement with scikit-image on analytic phantoms and a CT-like volume
# --------------------------------------------------------------------------


def _phantom(name, shape=(56, 50, 44)):
    aff = ph.centered_affine(shape, (1.0, 1.0, 1.0), (0.3, -0.2, 0.1))
    xyz = ph.world_grid(shape, aff)
    if name == "sphere":
        return ph.sphere_sdf(xyz, (0, 0, 0), 17.5)
    if name == "ellipsoid":
        return ph.ellipsoid_field(xyz, (0, 0, 0), (22.0, 15.0, 11.0))
    return ph.torus_sdf(xyz, (0, 0, 0), 14.0, 5.5)


def ct_like(shape=(96, 80, 40), seed=0):
    """A CT-like int16 slice stack data[i, j, k] (Fortran order, as stacked slices).

    Air at -1000, a noisy soft-tissue ellipse at ~40 HU, a spine whose
    radius changes along k and 8 ribs at >= 300 HU, int16 noise.
    """
    ni, nj, nk = shape
    rng = np.random.default_rng(seed)
    i = (np.arange(ni) - ni / 2)[None, :] * (512 / ni)
    j = (np.arange(nj) - nj / 2)[:, None] * (512 / nj)
    out = np.empty((nk, nj, ni), np.int16)
    for k in range(nk):
        sl = np.where((i / 230) ** 2 + (j / 170) ** 2 < 1, 40.0, -1000.0)
        sl[i**2 + (j - 100) ** 2 < (28 + 6 * np.sin(2 * np.pi * k / 12)) ** 2] = 700
        for n in range(8):
            ang = 2 * np.pi * n / 8 + 0.4 * k / nk
            sl[(i - 200 * np.cos(ang)) ** 2 + (j - 140 * np.sin(ang)) ** 2 < 14**2] = 500
        sl += rng.normal(0, 25, sl.shape)
        out[k] = np.clip(sl, -1024, 3071).astype(np.int16)
    return out.transpose(2, 1, 0)


def _compare_to_skimage(a, level, vol_rtol=1e-3):
    from skimage.measure import marching_cubes

    v, f = marching_cubes_fast(a, level)
    assert_closed_manifold(v, f)
    arr = a if a.dtype in (np.float32, np.float64) else a.astype(np.float32)
    vs, fs, _, _ = marching_cubes(arr, level, method="lewiner")
    assert set(edge_valence(fs)[0]) == {2}
    vol, vol_sk = signed_volume(v, f), -signed_volume(vs, fs)
    assert vol > 0
    assert abs(vol / vol_sk - 1) < vol_rtol
    assert euler(f) == euler(fs)
    assert n_components(v, f) == n_components(vs, fs)
    return v, f, vol, vol_sk


@pytest.mark.parametrize("name", ["sphere", "ellipsoid", "torus"])
def test_sdf_phantoms_match_skimage(name):
    d = _phantom(name).astype(np.float32)
    # Inside the SDF is negative: extract -d above 0.
    v, f, vol, vol_sk = _compare_to_skimage(-d, 0.0, vol_rtol=1e-5)
    assert euler(f) == (0 if name == "torus" else 2)


@pytest.mark.parametrize("name", ["sphere", "torus"])
def test_mask_phantoms_match_skimage(name):
    m = (_phantom(name) < 0).astype(np.uint8)
    _compare_to_skimage(np.pad(m, 1), 0.5, vol_rtol=1e-5)


def test_ct_like_matches_skimage():
    ct = np.pad(ct_like(), 1, constant_values=-1024)
    v, f, vol, vol_sk = _compare_to_skimage(ct, 299.5, vol_rtol=1e-4)
    assert n_components(v, f) >= 9  # spine + 8 ribs, plus noise specks


@pytest.mark.shared
@pytest.mark.skipif(not HEADSQ.exists(), reason="shared data not available")
@pytest.mark.parametrize("level", [499.5, 1149.5])
def test_real_head_ct_matches_skimage(level):
    import nrrd

    data, _ = nrrd.read(str(HEADSQ))
    data = np.pad(np.asarray(data), 1, constant_values=0)
    _compare_to_skimage(data, level, vol_rtol=1e-4)


@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.skipif(not PANCREAS.is_dir(), reason="shared data not available")
def test_real_abdominal_ct_bone_matches_skimage():
    """Bone (299.5 HU) in 60 slices of the abdominal CT (the whole 512x512x134
    series: same topology, volume 4e-5 off skimage; cropped for test time)."""
    import pydicom

    slices = []
    for path in PANCREAS.glob("*.dcm"):
        ds = pydicom.dcmread(path)
        hu = ds.pixel_array.astype(np.int32) * int(getattr(ds, "RescaleSlope", 1)) + int(ds.RescaleIntercept)
        slices.append((float(ds.ImagePositionPatient[2]), hu.astype(np.int16)))
    slices.sort(key=lambda s: s[0])
    ct = np.stack([s[1] for s in slices]).transpose(2, 1, 0)  # data[i, j, k], Fortran order
    ct = np.asfortranarray(np.pad(ct[64:448, 64:448, 40:100], 1, constant_values=-1024))
    _compare_to_skimage(ct, 299.5, vol_rtol=2e-4)


# --------------------------------------------------------------------------
# Conventions: orientation, dtypes, layouts, edge cases
# --------------------------------------------------------------------------


def test_orientation_and_inside_below():
    d = _phantom("sphere", (40, 40, 40)).astype(np.float32)
    v, f = marching_cubes_fast(-d, 0.0)
    vb, fb = marching_cubes_fast(d, 0.0, inside="below")
    # "below" is exactly "above" on the negated data.
    np.testing.assert_array_equal(v, vb)
    np.testing.assert_array_equal(f, fb)
    r = 17.5
    assert signed_volume(v, f) == pytest.approx(4 / 3 * np.pi * r**3, rel=0.01)
    # Normals point away from the centre (outward).
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    centre = (np.array(d.shape) - 1) / 2 - np.array([0.3, -0.2, 0.1])
    assert (np.einsum("ij,ij->i", n, (a + b + c) / 3 - centre) > 0).all()


def test_int16_and_float32_give_identical_meshes():
    ct = ct_like((48, 40, 20), seed=3)
    v16, f16 = marching_cubes_fast(ct, 299.5)
    v32, f32 = marching_cubes_fast(ct.astype(np.float32), 299.5)
    assert len(f16) > 1000
    np.testing.assert_array_equal(v16, v32)
    np.testing.assert_array_equal(f16, f32)


def _canonical(v, f):
    """Triangles as sorted coordinate triples, rotation-invariant but winding-aware."""
    out = []
    for t in np.round(v[f], 9):
        rows = [tuple(x) for x in t]
        m = rows.index(min(rows))
        out.append(tuple(rows[m:] + rows[:m]))
    return sorted(out)


def test_memory_order_and_strides_do_not_change_the_surface():
    rng = np.random.default_rng(7)
    a = ndi.gaussian_filter(rng.standard_normal((14, 11, 9)), 1.0).astype(np.float32)
    a = _pad(a, -1)
    ref = _canonical(*marching_cubes_fast(np.ascontiguousarray(a), 0.05))
    assert ref
    assert _canonical(*marching_cubes_fast(np.asfortranarray(a), 0.05)) == ref
    # A transposed view (odd permutation) and a strided copy path.
    t = np.ascontiguousarray(a.transpose(1, 0, 2)).transpose(1, 0, 2)
    assert _canonical(*marching_cubes_fast(t, 0.05)) == ref
    big = np.zeros((a.shape[0], a.shape[1] * 2, a.shape[2]), np.float32)
    big[:, ::2] = a
    assert _canonical(*marching_cubes_fast(big[:, ::2], 0.05)) == ref
    # Big-endian input is read correctly.
    assert _canonical(*marching_cubes_fast(a.astype(">f4"), 0.05)) == ref


def test_dtypes_agree():
    m = (_phantom("sphere", (24, 24, 24)) < 0).astype(np.uint8)
    m = np.pad(m, 1)
    ref_v, ref_f = marching_cubes_fast(m, 0.5)
    for dt in (bool, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.uint64, np.int64, np.float16, np.float64):
        v, f = marching_cubes_fast(m.astype(dt), 0.5)
        np.testing.assert_array_equal(v, ref_v, err_msg=str(dt))
        np.testing.assert_array_equal(f, ref_f, err_msg=str(dt))


def test_empty_and_degenerate_inputs():
    z = np.zeros((5, 6, 7), np.int16)
    for arr, iso in [(z, 0.5), (z, -0.5), (z + 3, 1.0), (z, 40000.0), (z, -40000.0), (np.zeros((1, 5, 5)), 0.5)]:
        v, f = marching_cubes_fast(arr, iso)
        assert v.shape == (0, 3) and v.dtype == np.float64
        assert f.shape == (0, 3) and f.dtype == np.int64
    with pytest.raises(UsageError):
        marching_cubes_fast(z, 0.5, inside="inside")
    with pytest.raises(UsageError):
        marching_cubes_fast(z, float("nan"))
    with pytest.raises(InputFormatError):
        marching_cubes_fast(np.zeros((4, 4)), 0.5)
    with pytest.raises(InputFormatError):
        marching_cubes_fast(np.zeros((3, 3, 3), complex), 0.5)


def test_open_at_the_border_when_not_padded():
    a = np.zeros((6, 6, 6), np.float32)
    a[:3] = 1.0  # half space touching three borders
    v, f = marching_cubes_fast(a, 0.5)
    assert len(f) == 2 * 5 * 5
    assert np.allclose(v[:, 0], 2.5)


def test_nan_next_to_the_surface_is_an_error_far_from_it_is_not():
    d = -_phantom("sphere", (40, 40, 40)).astype(np.float32)
    far = d.copy()
    far[0, 0, 0] = np.nan
    v, f = marching_cubes_fast(far, 0.0)
    assert_closed_manifold(v, f)
    near = d.copy()
    near[19, 20, 36] = np.nan  # an inside voxel next to the surface
    with pytest.raises(InputFormatError, match="NaN"):
        marching_cubes_fast(near, 0.0)


def test_concurrent_calls_from_threads():
    ct = ct_like((40, 36, 16), seed=5)
    ref_v, ref_f = marching_cubes_fast(ct, 299.5)
    results = [None] * 4

    def work(i):
        results[i] = marching_cubes_fast(ct, 299.5)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for v, f in results:
        np.testing.assert_array_equal(v, ref_v)
        np.testing.assert_array_equal(f, ref_f)


def test_mesh_does_not_depend_on_the_thread_count():
    """Slabs are dealt round-robin to the threads; every count gives the very same mesh."""
    from mcube import native

    ct = ct_like((120, 100, 100), seed=2)  # above the single-thread threshold
    ref = None
    try:
        for n in (1, 2, 3, 7):
            native.set_threads(n)
            v, f = marching_cubes_fast(ct, 299.5, pad=-1024)
            if ref is None:
                ref = (v, f)
                assert len(f) > 10_000
                continue
            np.testing.assert_array_equal(v, ref[0])
            np.testing.assert_array_equal(f, ref[1])
    finally:
        native.set_threads(None)


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.float32, np.float64])
@pytest.mark.parametrize("below", [False, True])
def test_scan_kernel_matches_numpy(dtype, below):
    """Pass 1 (bit-packed inside states and crossings per row) against a NumPy reference,
    with rows of 1, 63, 64, 65 and 130 points, windows and the virtual pad (inside and outside)."""
    from mcube.stages import mc_engine as E

    rng = np.random.default_rng(3)
    for n2 in (1, 63, 64, 65, 130):
        a = rng.integers(0, 200, (5, 4, n2)).astype(dtype)
        for window, pad in [((slice(None),) * 3, None), ((slice(1, 4), slice(0, 3), slice(0, n2)), 7),
                            ((slice(0, 5), slice(1, 4), slice(0, n2)), 190)]:  # fmt: skip
            thr = E._native_threshold(a.dtype, 99.5, below)
            starts, sizes = E._window(window, a.shape)
            geo, padv = E._geometry(a, starts, sizes, pad)
            b = int(geo[6])
            inside = (a[window] < thr) if below else (a[window] > thr)
            pad_inside = pad is not None and ((pad < 99.5) if below else (pad > 99.5))
            if b:
                inside = np.pad(inside, 1, constant_values=pad_inside)
            n0, n1, m = inside.shape
            words = (m + 63) // 64
            bits = np.empty((n0, n1, words), np.uint64)
            n_r = np.empty((n0, n1), np.int32)
            E._scan(a, E._DTYPE_CODES[a.dtype], geo, padv, thr, below, pad_inside, 0, 1, bits, n_r)
            packed = np.packbits(inside, axis=2, bitorder="little")
            want = np.zeros((n0, n1, words * 8), np.uint8)
            want[..., : packed.shape[2]] = packed
            np.testing.assert_array_equal(bits, want.view("<u8").astype(np.uint64), err_msg=f"{n2} {window} {pad}")
            np.testing.assert_array_equal(n_r, np.count_nonzero(np.diff(inside, axis=2), axis=2))


# --------------------------------------------------------------------------
# Lean extraction: windows, virtual padding, in-kernel mapping, dtypes
# --------------------------------------------------------------------------
def _field(order="C", dtype=np.float32, seed=11, shape=(19, 23, 70)):
    rng = np.random.default_rng(seed)
    a = ndi.gaussian_filter(rng.standard_normal(shape), 1.5) * 1000
    return np.array(a.astype(dtype), order=order)


@pytest.mark.parametrize("order", ["C", "F"])
@pytest.mark.parametrize("dtype", [np.float32, np.int16, np.uint8])
@pytest.mark.parametrize("inside", ["above", "below"])
def test_window_and_virtual_pad_equal_an_explicit_padded_copy(order, dtype, inside):
    a = _field(order, np.float32)
    a = (a > 30).astype(dtype, order=order) if dtype == np.uint8 else a.astype(dtype, order=order)
    iso = 0.5 if dtype == np.uint8 else 30.5
    window = (slice(2, 17), slice(3, None), slice(1, 68))
    pad = a.min() if inside == "above" else a.max()
    copy = np.pad(a[window], 1, constant_values=pad)
    copy = np.asfortranarray(copy) if order == "F" else copy  # same memory order: same numbering
    ref_v, ref_f = marching_cubes_fast(copy, iso, inside=inside)
    v, f = marching_cubes_fast(a, iso, inside=inside, window=window, pad=pad)
    assert len(ref_f) > 1000
    np.testing.assert_array_equal(v, ref_v)
    np.testing.assert_array_equal(f, ref_f)
    # Without a pad, a window is the same as the sliced array (open at the border).
    v, f = marching_cubes_fast(a, iso, inside=inside, window=window)
    rv, rf = marching_cubes_fast(np.array(a[window], order=order), iso, inside=inside)
    np.testing.assert_array_equal(v, rv)
    np.testing.assert_array_equal(f, rf)


def test_virtual_pad_closes_a_surface_at_the_array_border():
    a = np.zeros((12, 10, 9), np.int16)
    a[:6, 3:8, :] = 500  # touches three faces of the array
    v, f = marching_cubes_fast(a, 250, pad=0)
    assert_closed_manifold(v, f)
    # Iso halfway: the 6x5x9 voxel box with its 12 edges chamfered (1/8 voxel
    # per unit length lost) and 8 corner cuts (1/12 each given back).
    assert signed_volume(v, f) == pytest.approx(6 * 5 * 9 - (6 + 5 + 9) / 2 + 8 / 12, abs=1e-9)
    rv, rf = marching_cubes_fast(np.pad(a, 1), 250)
    np.testing.assert_array_equal(v, rv)
    np.testing.assert_array_equal(f, rf)
    with pytest.raises(UsageError, match="pad value"):
        marching_cubes_fast(a, 250, pad=40000)  # not an int16
    with pytest.raises(UsageError, match="step 1"):
        marching_cubes_fast(a, 250, window=(slice(None, None, 2), slice(None), slice(None)))


def test_affine_offset_and_flip_are_applied_in_the_kernel():
    a = _field("F", np.int16)
    A = np.array([[0.0, -0.8, 0.1, 5.0], [0.9, 0.0, 0.0, -3.0], [0.0, 0.05, -2.5, 7.0], [0, 0, 0, 1.0]])
    off = np.array([-1.0, 2.5, 10.0])
    v, f = marching_cubes_fast(a, 30.5)
    w, g = marching_cubes_fast(a, 30.5, affine=A, offset=off, flip=True)
    np.testing.assert_allclose(w, (v + off) @ A[:3, :3].T + A[:3, 3], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(g, f[:, ::-1])  # every triangle reversed, nothing else
    # The determinant is negative: flipped triangles are outward in world space.
    assert np.linalg.det(A[:3, :3]) < 0 and signed_volume(w, g) > 0
    with pytest.raises(UsageError, match="4x4"):
        marching_cubes_fast(a, 30.5, affine=np.eye(3))


def test_kernel_dtype_is_exact_and_narrow():
    from mcube.stages.mc_engine import kernel_dtype

    assert kernel_dtype(np.int32, -1024, 3071) == np.int16
    assert kernel_dtype(np.uint16, 0, 32767) == np.int16
    assert kernel_dtype(np.uint16, 0, 40000) == np.float32
    assert kernel_dtype(np.int32, -5, 1 << 24) == np.float32
    assert kernel_dtype(np.int64, 0, (1 << 24) + 1) == np.float64
    assert kernel_dtype(np.int8) == np.int16 and kernel_dtype(bool) == np.uint8
    assert kernel_dtype(">i2") == np.int16 and kernel_dtype(np.float16) == np.float32
    # Values beyond int16 and float32's integers still give the exact surface.
    base = (_field("C", np.float32) > 30).astype(np.int64)
    for scale, offset in [(70_000, 0), (3, (1 << 40))]:
        big = base * scale + offset
        level = offset + scale / 2
        ref = marching_cubes_fast(big.astype(np.float64), level)
        got = marching_cubes_fast(big, level)
        np.testing.assert_array_equal(got[1], ref[1])
        np.testing.assert_allclose(got[0], ref[0], rtol=0, atol=1e-9)


def test_first_call_compiles_nothing_and_logs_nothing():
    """The kernels are prebuilt C: a fresh process extracts at once and says nothing about compiling."""
    import subprocess
    import sys
    import time

    code = (
        "import time, numpy as np; t = time.perf_counter()\n"
        "from mcube.stages.mc_engine import marching_cubes_fast\n"
        "a = np.zeros((3, 3, 3), np.uint8); a[1, 1, 1] = 1\n"
        "v, f = marching_cubes_fast(a, 0.5)\n"
        "print(len(f), time.perf_counter() - t)\n"
    )
    src = MCUBE_PATH
    env = {**__import__("os").environ, "PYTHONPATH": src}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    n_faces, seconds = out.stdout.split()
    assert int(n_faces) == 8 and float(seconds) < 5.0, out.stdout
    assert "compil" not in out.stderr.lower()
    assert time.perf_counter() - t0 < 30.0


def test_committed_tables_match_a_fresh_build():
    """mc_resolved.py (generated by ``python -m mcube.stages.mc_tables``) holds exactly
    what build_tables() makes, and loading them writes nothing next to the package."""
    fresh = mc_tables.build_tables()
    pkg = Path(mc_tables.__file__).parent
    before = {p: p.stat().st_mtime_ns for p in pkg.rglob("*") if p.suffix != ".pyc"}
    mc_tables.resolved_tables.cache_clear()
    try:
        got = mc_tables.resolved_tables()
    finally:
        mc_tables.resolved_tables.cache_clear()
    for name, x, y in zip(fresh._fields, got, fresh):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    # The generator's text decodes to the same arrays (a rewritten file would be equivalent).
    ns: dict = {}
    exec(mc_tables.resolved_source(fresh), ns)  # noqa: S102 - our own generated source
    for name in fresh._fields:
        assert np.array_equal(mc_tables._unpack(*ns["TABLES"][name]), getattr(fresh, name)), name
    after = {p: p.stat().st_mtime_ns for p in pkg.rglob("*") if p.suffix != ".pyc"}
    assert after == before


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_works_in_a_forked_child_after_use_in_the_parent():
    """The passes run in a thread pool; a forked child must not wait on the parent's threads."""
    import multiprocessing as mp

    a = _field("C", np.float32, shape=(110, 100, 100))  # big enough for two threads
    ref = marching_cubes_fast(a, 30.5)
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        n_faces = pool.apply_async(_faces_in_child, (a,)).get(timeout=60)
    assert n_faces == len(ref[1]) > 1000


def _faces_in_child(a):
    return len(marching_cubes_fast(a, 30.5)[1])
