"""`mcube batch`: discovery, parallel runs, failure isolation, manifests, resume, Dask, PHI.

One generated tree serves most tests: eight good cases of mixed kinds (DICOM
series with extension-less files, one split over two sub-folders and two
sharing a folder, NIfTI intensity, a NIfTI label map, MHA, NRRD, nested
folders) plus one truncated .nii.gz. Every object is an analytic sphere, so
the manifest's volumes are checked against 4/3 pi r^3.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from mcube_env import MCUBE_PATH

import dicom_factory as F
import phantoms as P
from mcube.batch import case as BC, local as BL, manifest as BM, run as B
from mcube.batch.discover import discover_cases, glob_regex, series_suffix
from mcube.options import ExtractOptions

REPO = Path(__file__).resolve().parents[1]
MARKER = "ZQXPHI"
PHI_STRINGS = [MARKER.encode(), F.PHI_BIRTH_DATE.encode()]
FAST = ["--smooth", "0", "--decimate", "0"]
# Spheres: case id -> radius (mm). Intensity fields are linear in the signed
# distance near the surface, so marching cubes at iso 0 is within ~1 %.
RADII = {"patient01/ct": 9.0, "patient02/ct": 12.0, "site2/p04/visit1/mr": 10.0, "site2/p05/t1": 11.0,
         "patient06/series": 7.0}
MIXED_RADII = (8.0, 10.0)  # the two series in patient03/mixed
LABEL_RADII = {1: 8.0, 2: 6.0}  # patient02/seg.nii.gz


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=MCUBE_PATH + os.pathsep + os.environ.get("PYTHONPATH", ""))


def run_cli(*args, timeout=240, **kw):
    return subprocess.run([sys.executable, "-m", "mcube", *map(str, args)], capture_output=True, text=True,
                          env=_env(), timeout=timeout, **kw)


def _field(shape, affine, center, radius, scale=100.0):
    xyz = P.world_grid(shape, affine)
    return np.clip(-P.sphere_sdf(xyz, center, radius) * scale, -1000, 1000)


def _dicom_sphere(folder, radius, center=(0.0, 0.0, 0.0), shape=(32, 32, 20), spacing=(0.9, 0.9, 1.5), **kw):
    aff = P.centered_affine(shape, spacing, center)
    hu = np.rint(_field(shape, aff, center, radius))
    return F.write_series(folder, hu, aff, phi_marker=MARKER, **kw)


def _nifti(path, data, affine_lps):
    # NIfTI stores RAS: flip the first two rows of the LPS affine.
    path.parent.mkdir(parents=True, exist_ok=True)
    nib.save(nib.Nifti1Image(data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine_lps), str(path))


def _itk(path, data_ijk, spacing, origin):
    import SimpleITK as sitk

    path.parent.mkdir(parents=True, exist_ok=True)
    img = sitk.GetImageFromArray(np.ascontiguousarray(data_ijk.transpose(2, 1, 0)))
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    sitk.WriteImage(img, str(path))


def make_tree(root: Path) -> dict:
    """Build the mixed case tree; returns the SeriesInstanceUIDs used."""
    uids = {"p01": "1.2.826.0.1.3680043.8.498.101", "a": "1.2.826.0.1.3680043.8.498.201",
            "b": "1.2.826.0.1.3680043.8.498.202", "p06": "1.2.826.0.1.3680043.8.498.601"}
    _dicom_sphere(root / "patient01" / "ct", RADII["patient01/ct"], series_uid=uids["p01"])
    F.write_non_image(root / "patient01" / "ct" / "RS0001", "RTSTRUCT", phi_marker=MARKER)
    # Two series in one folder, told apart only by their headers.
    _dicom_sphere(root / "patient03" / "mixed", MIXED_RADII[0], series_uid=uids["a"], name_fmt="X{:04d}", seed=1)
    _dicom_sphere(root / "patient03" / "mixed", MIXED_RADII[1], series_uid=uids["b"], name_fmt="Y{:04d}", seed=2)
    # One series whose files are split over two sub-folders.
    files = _dicom_sphere(root / "patient06" / "series" / "part1", RADII["patient06/series"], series_uid=uids["p06"])
    (root / "patient06" / "series" / "part2").mkdir()
    for f in files[::2]:
        f.rename(root / "patient06" / "series" / "part2" / f.name)

    n = 40
    aff = P.centered_affine((n, n, n), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    _nifti(root / "patient02" / "ct.nii.gz", np.rint(_field((n, n, n), aff, (0, 0, 0), RADII["patient02/ct"]))
           .astype(np.int16), aff)
    xyz = P.world_grid((n, n, n), aff)
    seg = np.zeros((n, n, n), np.uint8)
    seg[P.sphere_sdf(xyz, (-8, -8, -8), LABEL_RADII[1]) < 0] = 1
    seg[P.sphere_sdf(xyz, (9, 9, 9), LABEL_RADII[2]) < 0] = 2
    _nifti(root / "patient02" / "seg.nii.gz", seg, aff)

    sp = (1.2, 1.2, 1.2)
    aff = P.centered_affine((30, 30, 30), sp, (0, 0, 0))
    mr = (-P.sphere_sdf(P.world_grid((30, 30, 30), aff), (0, 0, 0), RADII["site2/p04/visit1/mr"])).astype(np.float32)
    _itk(root / "site2" / "p04" / "visit1" / "mr.mha", mr, sp, tuple(aff[:3, 3]))
    aff = P.centered_affine((36, 36, 36), (1.0, 1.0, 1.0), (0, 0, 0))
    t1 = np.rint(_field((36, 36, 36), aff, (0, 0, 0), RADII["site2/p05/t1"])).astype(np.int16)
    _itk(root / "site2" / "p05" / "t1.nrrd", t1, (1.0, 1.0, 1.0), tuple(aff[:3, 3]))

    raw = (root / "patient02" / "ct.nii.gz").read_bytes()
    (root / "bad").mkdir()
    (root / "bad" / "broken.nii.gz").write_bytes(raw[: len(raw) // 2])
    return uids


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("cases")
    uids = make_tree(root)
    return root, uids


@pytest.fixture(scope="module")
def batch_run(tree, tmp_path_factory):
    """The whole tree through the real CLI with two worker processes."""
    root, _ = tree
    out = tmp_path_factory.mktemp("out") / "batch"
    t0 = time.perf_counter()
    res = run_cli("batch", root, "-o", out, "--iso", "0", "--labels", "all", "--workers", "2", *FAST)
    return out, res, time.perf_counter() - t0


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _rows(out: Path) -> dict[str, dict]:
    return {r["case"]: r for r in _manifest(out)["cases"]}


def _sphere_ml(r: float) -> float:
    return 4.0 / 3.0 * math.pi * r**3 / 1000.0


# ---------------------------------------------------------------- discovery ---
def test_discovery_ids_from_paths_and_uid_hash_suffix(tree):
    root, uids = tree
    d = discover_cases(root)
    ids = [c.case_id for c in d.cases]
    mixed = sorted(f"patient03/mixed-{hashlib.sha256(uids[k].encode()).hexdigest()[:8]}" for k in ("a", "b"))
    assert ids == sorted(["bad/broken", "patient01/ct", "patient02/ct", "patient02/seg", *mixed,
                          "patient06/series", "site2/p04/visit1/mr", "site2/p05/t1"])
    by_id = {c.case_id: c for c in d.cases}
    # The split series is one case of all 20 files; the mixed folder needs --series, the others not.
    assert by_id["patient06/series"].n_files == 20 and by_id["patient06/series"].series_uid is None
    assert {by_id[m].series_uid for m in mixed} == {uids["a"], uids["b"]}
    assert by_id["patient01/ct"].n_files == 20 and by_id["patient01/ct"].series_uid is None
    assert d.n_non_image == 1  # the RTSTRUCT beside patient01's CT is not a case
    # Header-only sizes: 32*32*20 DICOM voxels, 40^3 NIfTI, 30^3 MHA (float32).
    assert by_id["patient01/ct"].voxels == 32 * 32 * 20
    assert by_id["patient02/seg"].voxels == 40**3 and by_id["patient02/seg"].bytes_per_voxel == 1
    assert by_id["site2/p04/visit1/mr"].voxels == 30**3 and by_id["site2/p04/visit1/mr"].bytes_per_voxel == 4
    assert by_id["site2/p05/t1"].voxels == 36**3 and by_id["site2/p05/t1"].bytes_per_voxel == 2
    # No id holds a UID, only its 8-hex-digit hash.
    assert not any(u in i for u in uids.values() for i in ids)
    assert series_suffix(uids["a"]) == hashlib.sha256(uids["a"].encode()).hexdigest()[:8]
    # An output folder inside ROOT is not searched.
    assert [c.case_id for c in discover_cases(root, exclude=[root / "site2"]).cases] == [
        i for i in ids if not i.startswith("site2/")]


def test_copies_of_one_series_are_separate_cases(tmp_path):
    # Same SeriesInstanceUID *and* SOPInstanceUIDs in two folders: two copies, two cases
    # (a split series, with distinct instances, is one case: see patient06 above).
    files = _dicom_sphere(tmp_path / "site1" / "ct", 8.0, shape=(16, 16, 6), series_uid="1.2.3.4")
    (tmp_path / "site2" / "ct").mkdir(parents=True)
    for f in files:
        (tmp_path / "site2" / "ct" / f.name).write_bytes(f.read_bytes())
    cases = discover_cases(tmp_path).cases
    assert [(c.case_id, c.n_files, c.series_uid) for c in cases] == [("site1/ct", 6, None), ("site2/ct", 6, None)]


@pytest.mark.parametrize("pattern, expected", [
    ("*/seg.nii.gz", ["patient02/seg"]),
    ("patient0[13]", ["patient01/ct", "patient03/mixed-*", "patient03/mixed-*"]),
    ("**/visit1/*", ["site2/p04/visit1/mr"]),
    ("site2", ["site2/p04/visit1/mr", "site2/p05/t1"]),
    ("patient06/series/part2/*", ["patient06/series"]),
])
def test_pattern_narrows_cases(tree, pattern, expected):
    root, _ = tree
    ids = [c.case_id for c in discover_cases(root, pattern).cases]
    assert [i if not i.startswith("patient03/mixed-") else "patient03/mixed-*" for i in ids] == expected


def test_glob_regex_semantics():
    assert glob_regex("*/seg.nii.gz").match("p2/seg.nii.gz")
    assert not glob_regex("*/seg.nii.gz").match("a/p2/seg.nii.gz")  # * stays in one folder
    assert glob_regex("**/ct").match("ct") and glob_regex("**/ct").match("a/b/ct")
    assert glob_regex("p[!1]").match("p2") and not glob_regex("p[!1]").match("p1")


def test_dry_run_lists_cases_and_writes_nothing(tree, tmp_path):
    root, _ = tree
    out = tmp_path / "never"
    res = run_cli("batch", root, "-o", out, "--iso", "0", "--dry-run")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 10  # 9 cases + summary
    assert any(line.startswith("patient01/ct ") and "patient01/ct/ct.stl" in line for line in lines)
    assert "9 case(s)" in lines[-1] and "1 non-image" in lines[-1]
    assert not out.exists()


# -------------------------------------------------------------- end to end ---
@pytest.mark.slow
def test_batch_meshes_every_good_case_and_isolates_the_corrupt_one(batch_run, tree):
    out, res, seconds = batch_run
    assert res.returncode == 10, res.stderr  # PartialFailure
    assert "1 of 9 case(s) failed" in res.stderr
    rows = _rows(out)
    assert len(rows) == 9
    bad = rows.pop("bad/broken")
    assert bad["status"] == "failed" and "truncated" in bad["error"] and not bad["outputs"]
    assert "\n" not in bad["error"] and str(tree[0]) not in bad["error"]  # one line, relative paths
    assert all(r["status"] == "ok" for r in rows.values()), {k: r["error"] for k, r in rows.items()}
    for case, r in rows.items():
        assert r["report"] and (out / r["report"]).is_file()
        for rel in r["outputs"]:
            stl = out / rel
            assert stl.parent == out / case  # OUTDIR/<case>/<stem>.stl
            n = int.from_bytes(stl.read_bytes()[80:84], "little")
            assert stl.stat().st_size == 84 + 50 * n and n > 100
        assert r["watertight"] is True
    for case, radius in RADII.items():
        assert rows[case]["volume_ml"] == pytest.approx(_sphere_ml(radius), rel=0.02), case
        assert rows[case]["outputs"] == [f"{case}/{Path(rows[case]['input']).name.split('.')[0]}.stl"]
    mixed = sorted(r["volume_ml"] for c, r in rows.items() if c.startswith("patient03/mixed-"))
    assert mixed == pytest.approx([_sphere_ml(r) for r in MIXED_RADII], rel=0.02)
    print(f"\nbatch of 9 cases, 2 workers: {seconds:.1f} s")


def test_label_map_rows(batch_run):
    out, _, _ = batch_run
    seg = _rows(out)["patient02/seg"]
    assert seg["n_labels"] == 2 and len(seg["outputs"]) == 2
    by_label = {e["label"]: e for e in seg["labels"]}
    for lab, radius in LABEL_RADII.items():
        # A binary sphere of radius 6-8 voxels: marching cubes within a few percent.
        assert by_label[lab]["volume_ml"] == pytest.approx(_sphere_ml(radius), rel=0.06)
        assert by_label[lab]["file"] in seg["outputs"]
    assert seg["volume_ml"] == pytest.approx(sum(e["volume_ml"] for e in seg["labels"]), rel=1e-6)
    import csv

    lab_rows = list(csv.DictReader((out / "manifest_labels.csv").open()))
    assert [(r["case"], r["label"]) for r in lab_rows] == [("patient02/seg", "1"), ("patient02/seg", "2")]
    assert float(lab_rows[0]["volume_ml"]) == pytest.approx(by_label[1]["volume_ml"])
    flat = {r["case"]: r for r in csv.DictReader((out / "manifest.csv").open())}
    assert flat["patient02/seg"]["outputs"] == ";".join(seg["outputs"])
    assert flat["bad/broken"]["status"] == "failed"
    # The intensity NIfTI in the same --labels run was meshed at --iso, as one surface.
    assert _rows(out)["patient02/ct"]["n_labels"] is None


def test_no_phi_anywhere(batch_run, tree):
    out, res, _ = batch_run
    # The markers really are in the inputs...
    raw = b"".join(p.read_bytes() for p in (tree[0] / "patient01" / "ct").iterdir())
    assert all(s in raw for s in PHI_STRINGS)
    # ...and nowhere in what the batch wrote or printed: paths, manifests, reports, meshes, logs.
    blobs = [res.stdout.encode(), res.stderr.encode()]
    for p in out.rglob("*"):
        blobs.append(str(p.relative_to(out)).encode())
        if p.is_file():
            blobs.append(p.read_bytes())
    for s in PHI_STRINGS:
        assert not any(s in b for b in blobs), s


# -------------------------------------------------------------------- dask ---
def _comparable_manifest(out: Path) -> dict:
    doc = _manifest(out)
    doc["summary"].pop("seconds")
    for r in doc["cases"]:
        r.pop("seconds")
    return doc


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_manifest(batch_run, tree, tmp_path):
    root, _ = tree
    out, _, _ = batch_run
    opts = ExtractOptions.merged({"iso": 0.0, "labels": "all", "smooth": 0, "decimate": 0.0})
    res = B.run_batch(root, tmp_path / "dask", opts, scheduler="local", workers=2, progress=False)
    assert res.count("ok") == 8 and res.count("failed") == 1
    assert _comparable_manifest(tmp_path / "dask") == _comparable_manifest(out)


@pytest.mark.slow
def test_dask_scheduler_address(tree, tmp_path):
    """`--scheduler tcp://...` from the CLI, against a cluster this test runs."""
    from distributed import LocalCluster

    root, _ = tree
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                      dashboard_address=None) as cluster:
        res = run_cli("batch", root, "-o", tmp_path / "o", "--iso", "0", "--labels", "all", "--pattern", "patient0[12]/*.nii.gz",
                      "--scheduler", cluster.scheduler_address, *FAST)
    assert res.returncode == 0, res.stderr
    rows = _rows(tmp_path / "o")
    assert sorted(rows) == ["patient02/ct", "patient02/seg"]
    assert rows["patient02/ct"]["volume_ml"] == pytest.approx(_sphere_ml(RADII["patient02/ct"]), rel=0.02)


# --------------------------------------------------- failure isolation units ---
def fake_case(task):
    """Stand-in for run_case in worker processes: 'crash' kills its worker outright."""
    if task["case"] == "crash":
        time.sleep(0.2)  # let the others be in flight
        os._exit(137)
    time.sleep(0.05)
    row = BC.empty_row(task["case"], task["rel_input"], "ok")
    row["seconds"] = 0.05
    row["faces"] = os.getpid()
    return row


@pytest.mark.slow
def test_dead_worker_is_one_failed_row_and_the_rest_complete(tmp_path):
    names = ["a", "b", "crash", "c", "d", "e", "f", "g", "h", "i"]
    tasks = [{"case": c, "rel_input": c, "case_dir": str(tmp_path / c)} for c in names]
    rows = []
    BL.run_local(tasks, 2, rows.append, fn=fake_case, cases_per_worker=3)
    by = {r["case"]: r for r in rows}
    assert sorted(by) == sorted(names) and len(rows) == len(names)
    assert by["crash"]["status"] == "failed" and by["crash"]["error"] == BC.WORKER_DIED
    assert all(by[c]["status"] == "ok" for c in names if c != "crash")
    # Worker processes are reused for at most cases_per_worker cases, then replaced.
    pids = [by[c]["faces"] for c in names if c != "crash"]
    assert max(pids.count(p) for p in pids) <= 3 and len(set(pids)) >= 3


def test_memory_guard_fails_cases_that_cannot_fit(tree, tmp_path):
    root, _ = tree
    d = discover_cases(root, "patient02/ct.nii.gz")
    need = d.cases[0].est_bytes
    # Fits alone but not beside a second worker: advice to use --workers 1.
    msg = B.memory_error(d.cases[0], need * 0.75, need * 1.5, 2)
    assert msg.startswith("needs ~") and msg.endswith("use --workers 1")
    assert "available" in B.memory_error(d.cases[0], need / 2, need / 2, 1)
    assert B.memory_error(d.cases[0], need * 1.01, need * 2, 2) is None
    res = B.run_batch(root, tmp_path / "o", ExtractOptions.merged({"iso": 0.0}), pattern="patient02/*",
                      workers=2, memory_available=need * 1.5, progress=False)
    assert [r["status"] for r in res.rows] == ["failed", "failed"]
    assert all("use --workers 1" in r["error"] for r in res.rows)
    assert _manifest(tmp_path / "o")["summary"]["failed"] == 2
    assert not list((tmp_path / "o").glob("patient02/*"))  # nothing was run


def test_mesh_file_ok_checks_stl_size_and_faces(tmp_path):
    p = tmp_path / "m.stl"
    p.write_bytes(b"\0" * 80 + (3).to_bytes(4, "little") + b"\0" * 150)
    assert BM.mesh_file_ok(p, 3) and BM.mesh_file_ok(p)
    assert not BM.mesh_file_ok(p, 4)
    p.write_bytes(p.read_bytes()[:-10])  # cut short
    assert not BM.mesh_file_ok(p, 3)
    p.write_bytes(b"")
    assert not BM.mesh_file_ok(p)


# ------------------------------------------------------ errors and exit codes ---
@pytest.mark.slow
def test_exit_codes_for_batches_that_cannot_run(tmp_path, batch_run, tree):
    (tmp_path / "empty").mkdir()
    res = run_cli("batch", tmp_path / "empty", "-o", tmp_path / "o")
    assert res.returncode == 3 and res.stderr.startswith("mcube: error: no cases") and "Traceback" not in res.stderr
    out, _, _ = batch_run
    res = run_cli("batch", tree[0], "-o", out, "--iso", "0")  # results there, no --resume/--overwrite
    assert res.returncode == 7 and "--resume" in res.stderr
    res = run_cli("batch", tree[0], "-o", tmp_path / "o", "--workers", "0")
    assert res.returncode == 2


# ----------------------------------------------------------------- resume ---
def _small_tree(root: Path, n: int = 6) -> None:
    aff = P.centered_affine((40, 40, 40), (1.0, 1.0, 1.0), (0, 0, 0))
    for i in range(n):
        data = np.rint(_field((40, 40, 40), aff, (0, 0, 0), 8.0 + i)).astype(np.int16)
        _nifti(root / f"p{i:02d}" / "ct.nii.gz", data, aff)


def _reports(out: Path) -> dict[str, int]:
    """Case id -> mtime of its report (case p03/ct reports to OUTDIR/p03/ct/ct.json)."""
    return {p.parent.relative_to(out).as_posix(): p.stat().st_mtime_ns for p in out.glob("*/ct/ct.json")}


@pytest.mark.slow
def test_resume_after_sigkill_redoes_only_what_is_missing(tmp_path):
    root, out = tmp_path / "cases", tmp_path / "out"
    _small_tree(root)
    proc = subprocess.Popen([sys.executable, "-m", "mcube", "batch", root, "-o", out, "--iso", "0", "--workers", "1", *FAST],
                            env=_env(), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while len(_reports(out)) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)  # the batch, its forkserver and the worker mid-case
    proc.wait()
    before = _reports(out)
    assert 2 <= len(before) < 6
    assert {r["status"] for r in _manifest(out)["cases"]} <= {"ok", "pending"}
    # What a worker killed while writing leaves behind, and a mesh cut short.
    (out / "p05" / "ct").mkdir(parents=True, exist_ok=True)
    (out / "p05" / "ct" / ".mcube-tmp-k1ll3d.stl").write_bytes(b"partial")
    first = sorted(before)[0]
    stl = out / first / "ct.stl"
    stl.write_bytes(stl.read_bytes()[:-50])

    res = run_cli("batch", root, "-o", out, "--iso", "0", "--workers", "2", "--resume", *FAST)
    assert res.returncode == 0, res.stderr
    after = _reports(out)
    assert len(after) == 6
    for rep, mtime in before.items():
        assert (after[rep] == mtime) == (rep != first), rep  # untouched, except the truncated one
    rows = _rows(out)
    # issue #18.8: what the earlier run finished is listed as ok, with its figures
    assert all(r["status"] == "ok" for r in rows.values())
    assert all(r["volume_ml"] == pytest.approx(_sphere_ml(8.0 + int(c[1:3])), rel=0.03) for c, r in rows.items())
    assert all(r["print_ready"] in (True, "True") for r in rows.values())
    kept = len(before) - 1
    assert f"6 ok ({kept} kept from the earlier run)" in res.stdout
    assert not list(out.rglob(".mcube-tmp-*"))


@pytest.mark.slow
def test_sigterm_stops_the_batch_marks_interrupted_and_cleans_up(tmp_path):
    root, out = tmp_path / "cases", tmp_path / "out"
    _small_tree(root, 8)
    proc = subprocess.Popen([sys.executable, "-m", "mcube", "batch", root, "-o", out, "--iso", "0", "--workers", "2", *FAST],
                            env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not _reports(out) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    rows = _rows(out)
    status = {c: r["status"] for c, r in rows.items()}
    assert set(status.values()) <= {"ok", "interrupted"} and "interrupted" in status.values()
    for c, s in status.items():
        assert (out / c / "ct.json").exists() == (s == "ok")
    assert not list(out.rglob(".mcube-tmp-*"))
