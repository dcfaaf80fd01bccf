"""The kernel warm-up: a tiny solid that walks the check's and deviation's code paths."""
from __future__ import annotations

import pytest

from mcube import warmup
from mcube.check import check_mesh


def test_tiny_solid_takes_the_cavity_path():
    """Two shells, the inner one inward-facing: the check's cavity test (and its BVH) runs."""
    solid = warmup.tiny_solid()
    chk = check_mesh(solid, locate=True)
    assert chk.print_ready, chk.problems
    assert chk.shells == 2 and chk.cavities == 1 and chk.inverted_shells == 0
    # outer octahedron (r = 2) minus inner (r = 1): (4/3) (2^3 - 1^3)
    assert chk.volume_mm3 == pytest.approx(4.0 / 3.0 * 7.0, rel=1e-12)


def test_warm_up_runs_in_the_background_and_never_raises(monkeypatch):
    warmup.start(deviation=True).result(timeout=600)
    assert {"mesh", "deviation"} <= warmup._LOADED
    assert warmup.start(deviation=True).done()  # once per process

    calls = []

    def broken(*a, **kw):
        calls.append(1)
        raise RuntimeError("boom")

    import mcube.check as check

    monkeypatch.setattr(check, "check_mesh", broken)
    monkeypatch.setattr(warmup, "_LOADED", set())
    assert warmup.start(deviation=False).result(timeout=60) is None  # logged, not raised
    assert calls and not warmup._LOADED
