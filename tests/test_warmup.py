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


_LOAD_PROBE = """
import json, sys
import numba.core.base as base
refreshes = []
_orig = base.BaseContext.refresh
def _counted(self):
    refreshes.append(1)
    return _orig(self)
base.BaseContext.refresh = _counted
import numpy as np
from mcube.model import Volume
from mcube.stages.extract import extract_surface
from mcube.stages import mc_engine
from llvmlite.binding import ffi
a = np.zeros((9, 8, 7), dtype=np.int16)
a[2:7, 2:6, 2:5] = 1000
mesh = extract_surface(Volume(a, np.diag([0.5, 0.7, 2.0, 1.0]), kind="intensity"), 300.0, inside="above")
hits = sum(sum(d.stats.cache_hits.values()) for d in (mc_engine._scan, mc_engine._fill))
misses = sum(sum(d.stats.cache_misses.values()) for d in (mc_engine._scan, mc_engine._fill))
numba_events = [a for a, r in getattr(ffi.lib._lock, "_cblist", ()) if a.__module__ == "numba.core.base"]
print(json.dumps({"refreshes": len(refreshes), "hits": hits, "misses": misses, "faces": int(mesh.n_faces),
                  "volume": float(abs(np.einsum("ij,ij->i", mesh.vertices[mesh.faces[:, 0]],
                                                np.cross(mesh.vertices[mesh.faces[:, 1]],
                                                         mesh.vertices[mesh.faces[:, 2]])).sum() / 6)),
                  "numba_lock_events": len(numba_events)}))
"""


def test_cached_kernels_load_without_the_registry_refresh():
    """mcube._numba: a kernel read from numba's cache skips the typing/lowering registry
    refresh (0.11 s of every command) and gives the same surface as when it was compiled;
    numba's per-LLVM-call lock events are off."""
    import json
    import subprocess
    import sys

    runs = [json.loads(subprocess.run([sys.executable, "-c", _LOAD_PROBE], capture_output=True, text=True,
                                      check=True).stdout) for _ in range(2)]
    loaded = runs[-1]
    if loaded["misses"]:  # the cache folder is not writable here: nothing was loaded
        pytest.skip("numba could not cache the kernels in this environment")
    assert loaded["hits"] >= 2 and loaded["refreshes"] == 0
    assert loaded["faces"] == runs[0]["faces"] > 0
    assert loaded["volume"] == runs[0]["volume"]
    # a 5 x 4 x 3 voxel box of 0.7 mm^3 voxels at iso 300 of 1000: the surface lies 0.7 voxel
    # beyond the outer voxel centres, corners cut: between the centres' box and (n + 0.4) per axis
    assert 4 * 3 * 2 * 0.7 < loaded["volume"] < 5.4 * 4.4 * 3.4 * 0.7
    assert loaded["numba_lock_events"] == 0


def test_early_loads_decimation_first_then_warms_when_the_layer_allows(monkeypatch):
    """load_early: the decimation's kernels are flagged as soon as they are in; the
    check's and deviation's follow in the same thread only where two threads may
    launch parallel kernels at once (omp, tbb), else the guard warms them later."""
    from mcube._numba import numba

    monkeypatch.setattr(warmup, "_LOADED", set())
    early = warmup.load_early(deviation=True)
    assert early.decimation.wait(timeout=600)
    early.done.result(timeout=600)
    assert "decimation" in warmup._LOADED
    assert early.warms == ({"mesh", "deviation"} <= warmup._LOADED)
    try:
        layer = numba.threading_layer()
    except ValueError:
        layer = None
    if layer is not None:
        assert early.warms == (layer in ("omp", "tbb"))
    # a layer that does not allow it: no warm-up in the early thread
    monkeypatch.setattr(warmup, "parallel_launches_are_threadsafe", lambda: False)
    monkeypatch.setattr(warmup, "_LOADED", {"decimation"})
    late = warmup.load_early(deviation=True)
    late.done.result(timeout=60)
    assert not late.warms and warmup._LOADED == {"decimation"}


def test_threading_layer_rule(monkeypatch):
    from mcube._numba import numba

    monkeypatch.setattr(numba, "threading_layer", lambda: (_ for _ in ()).throw(ValueError("not chosen")))
    monkeypatch.setattr(numba.config, "THREADING_LAYER", "workqueue")
    assert not warmup.parallel_launches_are_threadsafe()
    monkeypatch.setattr(numba.config, "THREADING_LAYER", "omp")
    assert warmup.parallel_launches_are_threadsafe()
    monkeypatch.setattr(numba, "threading_layer", lambda: "workqueue")
    assert not warmup.parallel_launches_are_threadsafe()
