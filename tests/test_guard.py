"""The guarded smoothing + decimation: one check at the end, local repair when it fails."""
from __future__ import annotations

import numpy as np
import pytest

from mcube.mesh.check import check_mesh
from mcube.model import Mesh, Volume
from mcube.stages import guard
from mcube.stages.extract import extract_surface
from phantoms import centered_affine, sphere_sdf, world_grid


def _ball() -> tuple[np.ndarray, np.ndarray]:
    """Signed distance to a 15 mm sphere on a 40^3 1 mm grid, and its affine."""
    shape = (40, 40, 40)
    aff = centered_affine(shape, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    return sphere_sdf(world_grid(shape, aff), (0.0, 0.0, 0.0), 15.0).astype(np.float32), aff


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    sdf, aff = _ball()
    return extract_surface(Volume(sdf, aff, kind="distance"), 0.0, inside="below")


def _push_through_after_decimating(monkeypatch) -> list:
    """Make every decimation push its top vertex through the far wall; returns the list of
    the frozen counts each such call was given."""
    import mcube.stages.decimate as dec

    real = dec.decimate
    seen = []

    def flaky(mesh, frozen=None, **kw):
        res = real(mesh, frozen=frozen, **kw)
        seen.append(None if frozen is None else int(frozen.sum()))
        v = res.mesh.vertices.copy()
        v[int(np.argmax(v[:, 2]))] = (0.0, 0.0, -25.0)
        res.mesh = res.mesh.copy_with(vertices=v)
        return res

    monkeypatch.setattr(dec, "decimate", flaky)
    return seen


def _pushed_through(mesh: Mesh, scale: float = 1.001):
    """A fake smoothing: everything scaled a little, one vertex pushed through the far wall."""
    v = mesh.vertices * scale
    top = int(np.argmax(v[:, 2]))
    v[top] = (0.0, 0.0, -25.0)  # from the north pole to beyond the south pole: its fan crosses the wall
    return mesh.copy_with(vertices=v), top


def test_damage_from_smoothing_is_repaired_locally(sphere, monkeypatch):
    bad, top = _pushed_through(sphere)
    assert not check_mesh(bad).print_ready  # the fake stage really breaks the surface
    import mcube.stages.smooth as smooth

    monkeypatch.setattr(smooth, "taubin", lambda mesh, n, pass_band=0.1: _pushed_through(mesh)[0])
    g = guard.smooth_and_decimate(sphere, smooth_iterations=5, decimation=None)
    assert g.check.print_ready and check_mesh(g.mesh).print_ready
    assert g.mesh.vertices[top] == pytest.approx(sphere.vertices[top])  # put back
    # Only the neighbourhood of the damage was restored; the rest keeps the stage's output.
    assert 1 <= g.restored_vertices < 0.02 * sphere.n_vertices
    kept = ~np.isclose(g.mesh.vertices, sphere.vertices).all(axis=1)
    assert kept.sum() == sphere.n_vertices - g.restored_vertices
    assert g.stages[0]["name"] == "smooth" and g.stages[0]["vertices_restored"] == g.restored_vertices


def test_undamaged_result_is_checked_once(sphere, monkeypatch):
    calls = []
    import mcube.mesh.check as check

    real = check.check_mesh
    monkeypatch.setattr(check, "check_mesh", lambda m, **kw: calls.append(m.n_faces) or real(m, **kw))
    g = guard.smooth_and_decimate(sphere, smooth_iterations=10, decimation={"reduction": 0.5})
    assert g.check.print_ready and g.rounds == 0 and calls == [g.mesh.n_faces]
    assert g.mesh.n_faces == pytest.approx(0.5 * sphere.n_faces, rel=0.02)
    rec = {s["name"]: s for s in g.stages}
    assert rec["smooth"]["vertices_restored"] == 0 and rec["decimate"]["faces"] == g.mesh.n_faces


def test_decimation_damage_is_undone_in_place(sphere, monkeypatch):
    """A decimator that pushes one output vertex through the far wall: the
    collapses around it are undone without a second decimation."""
    seen = _push_through_after_decimating(monkeypatch)
    g = guard.smooth_and_decimate(sphere, smooth_iterations=0, decimation={"reduction": 0.5})
    assert g.check.print_ready and check_mesh(g.mesh).print_ready and g.rounds >= 1
    assert seen == [None]  # one decimation, repaired by splicing
    # only a patch came back undecimated: the reduction stays within 1 % of the target
    assert g.mesh.n_faces <= 0.5 * sphere.n_faces * 1.01 + 2
    assert g.mesh.vertices[:, 2].min() > -16.0  # nothing left beyond the south pole


def test_smoothing_damage_under_decimation_goes_back_in_one_round(sphere, monkeypatch):
    """A crossing the smoothing made survives decimation: undoing collapses
    (vertices back at their smoothed positions) cannot remove it, so the
    guard recognises it in the smoothed surface and puts the input back at once."""
    import mcube.stages.smooth as smooth

    top = _pushed_through(sphere)[1]
    monkeypatch.setattr(smooth, "taubin", lambda mesh, n, pass_band=0.1: _pushed_through(mesh)[0])
    # around both sides of the damage (the guard's region holds both faces of a crossing pair)
    region = sphere.vertices[:, 2] < -14.0
    region[top] = True
    found = guard._smoothing_crossings(_pushed_through(sphere)[0], region)
    assert found[top] and found.sum() < 0.02 * sphere.n_vertices
    g = guard.smooth_and_decimate(sphere, smooth_iterations=5, decimation={"reduction": 0.5})
    assert g.check.print_ready and check_mesh(g.mesh).print_ready
    assert g.rounds == 1
    assert g.mesh.vertices[:, 2].min() > -16.0  # nothing left beyond the south pole
    assert g.mesh.n_faces <= 0.5 * sphere.n_faces * 1.01 + 2


def test_splice_undoes_collapses_exactly():
    """Splicing every vertex back gives the input; splicing none gives the output."""
    shape = (24, 24, 24)
    aff = centered_affine(shape, (1.0, 1.2, 0.9), (0.0, 0.0, 0.0))
    sdf = sphere_sdf(world_grid(shape, aff), (0.0, 0.0, 0.0), 8.0).astype(np.float32)
    src = extract_surface(Volume(sdf, aff, kind="distance"), 0.0, inside="below")
    from mcube.stages.decimate import decimate

    res = decimate(src, reduction=0.6)
    out, vmap = res.mesh, res.vertex_map
    none = guard.splice(src, out, vmap, np.zeros(src.n_vertices, bool))
    assert np.array_equal(none.mesh.faces, out.faces) and not none.changed.any()
    every = guard.splice(src, out, vmap, np.ones(src.n_vertices, bool))
    assert every.mesh.n_faces == src.n_faces and every.split.all()
    # the same faces as the input, up to the vertex numbering
    assert np.array_equal(np.sort(every.mesh.vertices[every.mesh.faces].reshape(-1, 9), axis=0),
                          np.sort(src.vertices[src.faces].reshape(-1, 9), axis=0))
    # a patch: the rest of the output is untouched, the result is closed and manifold
    region = np.zeros(src.n_vertices, bool)
    region[np.argsort(src.vertices[:, 0])[:40]] = True
    part = guard.splice(src, out, vmap, region)
    chk = check_mesh(part.mesh)
    assert chk.print_ready, chk.problems
    kept = part.kept_faces >= 0
    assert np.array_equal(part.mesh.vertices[part.mesh.faces[part.kept_faces[kept]]],
                          out.vertices[out.faces[kept]])
    assert out.n_faces < part.mesh.n_faces < src.n_faces
    # the vertex map still sends every input vertex to the output vertex that holds it
    assert np.allclose(part.mesh.vertices[part.vertex_map[part.split]], src.vertices[part.split])


def test_incremental_check_matches_full(sphere):
    """The check after a splice (only new faces searched) equals a full check."""
    from mcube.stages.decimate import decimate

    res = decimate(sphere, reduction=0.5)
    v = res.mesh.vertices.copy()
    v[int(np.argmax(v[:, 2]))] = (0.0, 0.0, -25.0)
    broken = res.mesh.copy_with(vertices=v)
    first = check_mesh(broken, locate=True)
    assert first.self_intersections > 0
    region = np.zeros(sphere.n_vertices, bool)
    region[np.argsort(sphere.vertices[:, 0])[:30]] = True  # far from the damage: it must stay found
    sp = guard.splice(sphere, broken, res.vertex_map, region)
    inc = check_mesh(sp.mesh, locate=True, changed=sp.changed, known_pairs=guard._known_pairs(first, sp.kept_faces))
    full = check_mesh(sp.mesh, locate=True)
    assert inc.self_intersections == full.self_intersections == first.self_intersections
    assert np.array_equal(inc.intersecting_pairs, full.intersecting_pairs)
    assert inc.problems == full.problems
    # The guard's way: the first check's tree order carried through the splice (no kd-ordering).
    order = guard._tree_order(first, sp)
    assert np.array_equal(np.sort(order), np.arange(sp.mesh.n_faces))
    hinted = check_mesh(sp.mesh, locate=True, changed=sp.changed,
                        known_pairs=guard._known_pairs(first, sp.kept_faces), tree_order=order)
    assert np.array_equal(hinted.tree_order, order)
    assert np.array_equal(hinted.intersecting_pairs, full.intersecting_pairs) and hinted.problems == full.problems


def test_input_defects_are_not_chased(sphere):
    """An open input stays open: the guard neither loops nor claims a repair."""
    keep = np.ones(sphere.n_faces, bool)
    keep[:3] = False
    holed = sphere.copy_with(faces=sphere.faces[keep])
    g = guard.smooth_and_decimate(holed, smooth_iterations=3, decimation=None)
    assert not g.check.print_ready and g.rounds == 0
    assert any("open edge" in p for p in g.check.problems)



def _cap_through_once(monkeypatch):
    """A decimator whose first result has a cap pushed through the far wall (a big patch to splice)."""
    import mcube.stages.decimate as dec

    real = dec.decimate
    calls = []

    def flaky(mesh, frozen=None, **kw):
        res = real(mesh, frozen=frozen, **kw)
        calls.append(kw)
        if len(calls) == 1:
            v = res.mesh.vertices.copy()
            top = np.argsort(v[:, 2])[-12:]
            v[top, 2] -= 40.0
            res.mesh = res.mesh.copy_with(vertices=v)
        return res

    monkeypatch.setattr(dec, "decimate", flaky)
    return calls


def test_spliced_patches_are_decimated_further(sphere, monkeypatch):
    """Splicing back a big patch misses the face target; the guard then decimates
    the sound spliced mesh further (halving at most each time) and repairs that
    against it, until the target is met: print-ready, no reduction warning."""
    calls = _cap_through_once(monkeypatch)
    g = guard.smooth_and_decimate(sphere, smooth_iterations=0, decimation={"reduction": 0.5})
    assert len(calls) >= 2 and "reduction" not in calls[1] and calls[1]["target_faces"]  # then topped up
    assert g.check.print_ready and check_mesh(g.mesh).print_ready
    assert g.mesh.n_faces <= 0.5 * sphere.n_faces * 1.01 + 2
    assert g.mesh.vertices[:, 2].min() > -16.0
    assert not any("reduction" in w for w in g.warnings)


def test_top_up_that_cannot_improve_keeps_the_spliced_mesh(sphere, monkeypatch):
    """A top-up that ends no smaller (here: its decimation collapses nothing)
    leaves the spliced mesh, with a warning giving the reduction reached."""
    calls = _cap_through_once(monkeypatch)
    import mcube.stages.decimate as dec

    flaky = dec.decimate

    def stuck(mesh, frozen=None, **kw):
        if calls and "reduction" not in kw:  # the top-up (a face target only)
            calls.append(kw)
            return flaky(mesh, frozen=frozen, reduction=0.0)
        return flaky(mesh, frozen=frozen, **kw)

    monkeypatch.setattr(dec, "decimate", stuck)
    g = guard.smooth_and_decimate(sphere, smooth_iterations=0, decimation={"reduction": 0.5})
    assert g.check.print_ready and check_mesh(g.mesh).print_ready
    assert 0.5 * sphere.n_faces * 1.01 + 2 < g.mesh.n_faces < sphere.n_faces
    assert any("decimation reached" in w for w in g.warnings)


def test_deep_reductions_go_in_steps(sphere, monkeypatch):
    """A 95 % request: the first pass stops at CASCADE_FROM of the faces, top-ups
    (each at most halving, with the first pass's quadrics) reach the target."""
    import mcube.stages.decimate as dec

    real = dec.decimate
    calls = []

    def recording(mesh, **kw):
        calls.append((mesh.n_faces, kw.get("target_faces"), kw.get("quadrics") is not None))
        return real(mesh, **kw)

    monkeypatch.setattr(dec, "decimate", recording)
    g = guard.smooth_and_decimate(sphere, smooth_iterations=5, decimation={"reduction": 0.95})
    n = sphere.n_faces
    assert calls[0] == (n, int(np.ceil(guard.CASCADE_FROM * n)), False)
    assert all(t >= faces // 2 and q for faces, t, q in calls[1:])  # halving at most, quadrics carried
    assert g.check.print_ready and check_mesh(g.mesh).print_ready
    assert g.mesh.n_faces <= 0.05 * n * 1.01 + 2 and not g.warnings
    assert guard._face_goal({"reduction": 0.95}, n) == round(0.05 * n)
    assert guard._face_goal({"reduction": 1.5}, n) is None  # left to decimate's validation
    assert guard._face_goal({"reduction": 0.9, "max_error_mm": 0.5}, n) is None


def test_a_repaired_mesh_reports_its_own_deviation(tmp_path, monkeypatch):
    """After a repair round, the report's deviation is that of the final mesh against the cleaned
    marching-cubes surface, and the report on disk says the same."""
    import json

    import nibabel as nib

    from mcube.job import run_extract
    from mcube.mesh.deviation import surface_deviation
    from mcube.options import ExtractOptions

    sdf, aff = _ball()
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff
    nib.save(nib.Nifti1Image(-sdf, ras), tmp_path / "ball.nii.gz")
    _push_through_after_decimating(monkeypatch)  # a repair round in every run
    opts = ExtractOptions(iso=0.0, kind="intensity", smooth=0)
    rep = run_extract(tmp_path / "ball.nii.gz", tmp_path / "a.stl", opts)
    assert rep["stages"][-1]["name"] == "deviation" and rep["print_ready"]
    raw = extract_surface(Volume(-sdf, aff, kind="intensity"), 0.0)
    from mcube.io.mesh_read import read_mesh

    dmax, dmean = surface_deviation(read_mesh(tmp_path / "a.stl"), raw)
    on_disk = json.loads((tmp_path / "a.json").read_text())
    for key, value in (("max_deviation_mm", dmax), ("mean_deviation_mm", dmean)):
        assert rep[key] == on_disk[key] and 0 < rep[key] < 1.5
        assert rep[key] == pytest.approx(value, rel=0.05, abs=1e-3)


def test_an_error_bound_is_not_topped_up_past(sphere):
    """With max_error_mm the bound decides how far decimation goes: the guard's top-ups (which decimate a
    spliced mesh further toward the face target) must not run past it (they did: the print preset's
    0.2 mm came out as a plain 80 % reduction)."""
    from mcube.mesh.deviation import deviation_details

    g = guard.smooth_and_decimate(sphere, smooth_iterations=0, decimation={"reduction": 0.95, "max_error_mm": 0.05})
    assert g.check.print_ready
    dec = next(s for s in g.stages if s["name"] == "decimate")
    assert dec["max_error_mm"] <= 0.05
    d = deviation_details(g.mesh, sphere)
    assert d.max_mm <= 0.05 * 1.05  # an independent, denser measurement agrees
    assert g.mesh.n_faces > 0.05 * sphere.n_faces * 1.5  # stopped by the bound, not the face target
