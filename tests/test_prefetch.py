"""Reading the input in a forked process (mcube.io.prefetch): the same Volume, or a clean fallback."""
from __future__ import annotations

import os

import nibabel as nib
import numpy as np
import pytest

import dicom_factory as fac
from mcube.io import prefetch
from mcube.io.load import load_volume

pytestmark = pytest.mark.skipif(not prefetch.supported(), reason="needs fork, memfd_create and send_fds (Linux)")


@pytest.fixture(autouse=True)
def single_threaded(monkeypatch):
    """prefetch forks only a single-threaded process. Earlier tests leave idle pools behind
    (the extraction's, dask's offload thread), which a fork here does not disturb: they are
    stopped where possible and otherwise overlooked (the refusal itself is tested below)."""
    import sys

    engine = sys.modules.get("mcube.stages.mc_engine")
    if engine is not None:
        engine.stop_threads()
    monkeypatch.setattr(prefetch, "_threads_running", lambda: False)


def _same(a, b):
    assert type(a) is type(b)
    if isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
        return
    assert a.data.dtype == b.data.dtype and np.array_equal(a.data, b.data)
    assert np.array_equal(a.affine, b.affine) and a.kind == b.kind
    assert a.meta == b.meta and a.label_names == b.label_names


def _shmem_kb() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssShmem"):
            return int(line.split()[1])
    return 0


def test_dicom_series_comes_back_the_same(tmp_path):
    data = (np.arange(40 * 36 * 9, dtype=np.int32).reshape(40, 36, 9) % 3000).astype(np.int16)
    fac.write_series(tmp_path / "ct", data, np.diag([0.7, 0.8, 2.5, 1.0]))
    here = load_volume(tmp_path / "ct")
    pending = prefetch.start(tmp_path / "ct")
    there = pending.result()
    _same(there, here)
    there.data[0, 0, 0] += 1  # an ordinary writable array
    assert there.data.base is not None  # (backed by the child's memfd, not a copy)


def test_nifti_4d_frames_and_options_pass_through(tmp_path):
    a = np.random.default_rng(0).normal(size=(12, 10, 8, 3)).astype(np.float32)
    nib.save(nib.Nifti1Image(a, np.diag([-1.5, -1.5, 2.0, 1.0])), tmp_path / "four.nii.gz")
    for kw in ({"frame": "all"}, {"frame": 2, "kind": "distance"}):
        _same(prefetch.start(tmp_path / "four.nii.gz", **kw).result(), load_volume(tmp_path / "four.nii.gz", **kw))


def test_a_failing_load_is_left_to_the_caller(tmp_path):
    """The child's errors are not passed on: the caller loads itself and raises its own."""
    (tmp_path / "junk.nii.gz").write_bytes(b"not a nifti")
    for path in (tmp_path / "absent", tmp_path / "junk.nii.gz"):
        assert prefetch.start(path).result() is None


def test_the_mapping_goes_with_the_array(tmp_path):
    """Each big array has its own mapping (small ones travel in the pickle), so the
    voxels' memory is freed when the volume is dropped, even if its affine is kept."""
    a = np.zeros((160, 160, 80), dtype=np.int16)  # 4 MB
    a[40:120, 40:120, 20:60] = 500
    nib.save(nib.Nifti1Image(a, np.eye(4)), tmp_path / "block.nii.gz")
    before = _shmem_kb()
    vol = prefetch.start(tmp_path / "block.nii.gz").result()
    assert int(vol.data.sum()) == 500 * 80 * 80 * 40  # (reading maps the pages in)
    assert _shmem_kb() - before >= 3500
    affine = vol.affine
    del vol
    assert _shmem_kb() - before < 500
    assert affine.shape == (4, 4)


def test_unsupported_platform_or_other_threads_mean_no_prefetch(monkeypatch):
    import threading

    monkeypatch.setattr(prefetch, "supported", lambda: False)
    assert prefetch.start("anything") is None
    monkeypatch.undo()  # (the real supported() and _threads_running())
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert prefetch.start("anything") is None
    finally:
        stop.set()
        other.join()


def test_memory_mapped_inputs_are_not_worth_it():
    assert not prefetch.worth_it("a/scan.nii") and not prefetch.worth_it("x.NPY")
    assert prefetch.worth_it("scan.nii.gz") and prefetch.worth_it("dicom/folder") and prefetch.worth_it("a.nrrd")


def test_no_child_is_left_behind(tmp_path):
    data = np.zeros((8, 8, 4), dtype=np.int16)
    fac.write_series(tmp_path / "ct", data, np.eye(4))
    pending = prefetch.start(tmp_path / "ct")
    pid = pending._pid
    pending.result()
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


def test_then_runs_in_the_child_and_failures_there_are_nobodys(tmp_path):
    a = np.zeros((20, 20, 10), dtype=np.int16)
    a[5:15, 5:15, 3:7] = 800
    nib.save(nib.Nifti1Image(a, np.eye(4)), tmp_path / "b.nii.gz")
    pending = prefetch.start(tmp_path / "b.nii.gz", then=lambda v: (os.getpid(), int((v.data > 300).sum())))
    vol = pending.result()
    pid, count = pending.extra
    assert pid != os.getpid() and count == 10 * 10 * 4 and vol.data.shape == a.shape
    broken = prefetch.start(tmp_path / "b.nii.gz", then=lambda v: 1 / 0)
    assert broken.result() is not None and broken.extra is None


def test_job_with_prefetch_reports_what_the_plain_job_does(tmp_path, monkeypatch):
    """The whole extract job, its input read and its voxels counted in the child,
    gives the report of the in-process job (timings aside) on a DICOM series."""
    from mcube.job import run_extract
    from mcube.options import ExtractOptions

    z, y, x = np.mgrid[:12, :40, :44]
    data = np.where((x - 22) ** 2 / 14 ** 2 + (y - 20) ** 2 / 11 ** 2 + (z - 6) ** 2 / 4 ** 2 < 1, 1400, 0)
    fac.write_series(tmp_path / "ct", np.transpose(data, (2, 1, 0)).astype(np.int16), np.diag([0.7, 0.8, 2.5, 1.0]))
    forked = []
    real = prefetch.start
    monkeypatch.setattr(prefetch, "start", lambda *a, **k: forked.append(real(*a, **k)) or forked[-1])
    reps = [run_extract(tmp_path / "ct", tmp_path / f"{p}.stl", ExtractOptions(iso=300), prefetch=p)
            for p in (True, False)]
    assert len(forked) == 1 and forked[0] is not None and forked[0].extra[2] > 0  # (counted in the child)
    timing = {"seconds", "load_seconds", "stages", "outputs", "file", "report_path"}
    for k in set(reps[0]) - timing:
        assert reps[0][k] == reps[1][k], k
    assert reps[0]["voxel_volume_mm3"] > 0
    assert [s["volume_mm3"] for s in reps[0]["stages"]] == [s["volume_mm3"] for s in reps[1]["stages"]]
