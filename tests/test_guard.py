"""The guarded smoothing + decimation: one check at the end, local repair when it fails."""
from __future__ import annotations

import numpy as np
import pytest

from mcube.check import check_mesh
from mcube.model import Mesh, Volume
from mcube.stages import guard
from mcube.stages.extract import extract_surface
from phantoms import centered_affine, sphere_sdf, world_grid


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    shape = (40, 40, 40)
    aff = centered_affine(shape, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    sdf = sphere_sdf(world_grid(shape, aff), (0.0, 0.0, 0.0), 15.0).astype(np.float32)
    return extract_surface(Volume(sdf, aff, kind="distance"), 0.0, inside="below")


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
    import mcube.check as check

    real = check.check_mesh
    monkeypatch.setattr(check, "check_mesh", lambda m, **kw: calls.append(1) or real(m, **kw))
    g = guard.smooth_and_decimate(sphere, smooth_iterations=10, decimation={"reduction": 0.5})
    assert g.check.print_ready and g.rounds == 0 and len(calls) == 1
    assert g.mesh.n_faces == pytest.approx(0.5 * sphere.n_faces, rel=0.02)
    rec = {s["name"]: s for s in g.stages}
    assert rec["smooth"]["vertices_restored"] == 0 and rec["decimate"]["faces"] == g.mesh.n_faces


def test_decimation_damage_is_frozen_and_redone(sphere, monkeypatch):
    """A decimator that breaks the surface unless the damaged region is frozen."""
    import mcube.stages.decimate as dec

    real = dec.decimate
    seen = []

    def flaky(mesh, frozen=None, **kw):
        res = real(mesh, frozen=frozen, **kw)
        seen.append(None if frozen is None else int(frozen.sum()))
        if frozen is None:  # the first attempt pushes one output vertex through the wall
            v = res.mesh.vertices.copy()
            v[int(np.argmax(v[:, 2]))] = (0.0, 0.0, -25.0)
            res.mesh = res.mesh.copy_with(vertices=v)
        return res

    monkeypatch.setattr(dec, "decimate", flaky)
    g = guard.smooth_and_decimate(sphere, smooth_iterations=0, decimation={"reduction": 0.5})
    assert g.check.print_ready and g.rounds == 1
    assert seen[0] is None and 0 < seen[1] < 0.05 * sphere.n_vertices
    assert g.mesh.n_faces < 0.55 * sphere.n_faces


def test_input_defects_are_not_chased(sphere):
    """An open input stays open: the guard neither loops nor claims a repair."""
    keep = np.ones(sphere.n_faces, bool)
    keep[:3] = False
    holed = sphere.copy_with(faces=sphere.faces[keep])
    g = guard.smooth_and_decimate(holed, smooth_iterations=3, decimation=None)
    assert not g.check.print_ready and g.rounds == 0
    assert any("open edge" in p for p in g.check.problems)
