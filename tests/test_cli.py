"""The command line end to end: sample data, report keys, exit codes, atomic outputs."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from mcube_env import MCUBE_PATH

import phantoms as P

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"


def run(*args, cwd=None, timeout=300):
    """Run `python -m mcube ARGS` in a subprocess (the real entry point, exit codes included)."""
    env = dict(os.environ)
    src = MCUBE_PATH
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "mcube", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


REPORT_KEYS = {"volume_mm3", "volume_ml", "surface_area_mm2", "voxel_volume_mm3", "faces", "vertices",
               "components", "watertight", "manifold", "bbox_mm", "space", "iso", "stages"}


def test_readme_run_command_on_sample_data(tmp_path):
    res = run("extract", SAMPLE / "ct_phantom.nii.gz", "--iso", "300", "-o", str(tmp_path) + "/")
    assert res.returncode == 0, res.stderr
    stl = tmp_path / "ct_phantom.stl"
    rep = json.loads((tmp_path / "ct_phantom.json").read_text())
    assert stl.stat().st_size == 84 + 50 * rep["faces"]
    assert REPORT_KEYS <= rep.keys()
    assert rep["watertight"] and rep["manifold"] and rep["print_ready"], rep["problems"]
    assert rep["space"] == "LPS" and rep["iso"] == 300
    assert [s["name"] for s in rep["stages"]][:1] == ["extract"]
    names = [s["name"] for s in rep["stages"]]
    assert "smooth" in names and "decimate" in names  # on by default
    # Smoothing and decimation keep the volume within 1 % of plain marching cubes.
    assert rep["volume_mm3"] == pytest.approx(rep["raw_volume_mm3"], rel=0.01)
    # The phantom's bone: column cortex+marrow, two rib arcs, left marker; all in the body.
    lo, hi = np.array(rep["bbox_mm"])
    assert np.all(lo > [-48, -40, -60]) and np.all(hi < [48, 40, 60])
    assert "mL" in res.stdout


def test_left_marker_stays_left(tmp_path):
    """The sample phantom's only bone sphere at patient left (+x LPS) must be at +x in the STL."""
    res = run("extract", SAMPLE / "ct_phantom.nii.gz", "--iso", "950", "--raw", "-o", tmp_path / "m.stl")
    assert res.returncode == 0, res.stderr
    rep = json.loads((tmp_path / "m.json").read_text())
    lo, hi = np.array(rep["bbox_mm"])
    # Only the 1000 HU marker exceeds 950 HU: centred at (30, -12, 0) LPS, radius 5.
    assert np.allclose((lo + hi) / 2, [30, -12, 0], atol=1.0)
    assert np.allclose(hi - lo, 10, atol=2.5)


@pytest.mark.slow
def test_ras_output_negates_x_and_y(tmp_path):
    a = run("extract", SAMPLE / "mask_ellipsoid.nii.gz", "--preset", "mask", "--raw", "-o", tmp_path / "a.stl")
    b = run("extract", SAMPLE / "mask_ellipsoid.nii.gz", "--preset", "mask", "--raw", "--space", "ras",
            "-o", tmp_path / "b.stl")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    ra, rb = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    assert rb["space"] == "RAS"
    la, ha = np.array(ra["bbox_mm"])
    lb, hb = np.array(rb["bbox_mm"])
    assert np.allclose(lb[:2], -ha[:2]) and np.allclose(hb[:2], -la[:2]) and np.allclose(lb[2], la[2])
    assert (tmp_path / "b.stl").read_bytes()[:80].find(b"SPACE=RAS") >= 0


def test_mask_preset_volume_against_analytic(tmp_path):
    res = run("extract", SAMPLE / "mask_ellipsoid.nii.gz", "--preset", "mask", "-o", tmp_path / "e.stl", "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    analytic = 4 / 3 * math.pi * 20 * 14 * 10
    assert rep["voxel_volume_mm3"] == pytest.approx(analytic, rel=0.02)
    assert rep["volume_mm3"] == pytest.approx(rep["voxel_volume_mm3"], rel=0.02)
    assert rep["watertight"] and rep["manifold"]


def test_missing_input_exit_code_and_one_line(tmp_path):
    res = run("extract", tmp_path / "nope.nii.gz", "--iso", "300", "-o", tmp_path / "x.stl")
    assert res.returncode == 3
    assert res.stderr.strip().count("\n") == 0 and "does not exist" in res.stderr
    assert "Traceback" not in res.stderr
    assert not list(tmp_path.iterdir())


def test_iso_outside_range(tmp_path):
    res = run("extract", SAMPLE / "ct_phantom.nii.gz", "--iso", "5000", "-o", tmp_path / "x.stl")
    assert res.returncode == 6 and "no surface at iso 5000" in res.stderr and "values span -" in res.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_existing_output_refused_without_overwrite(tmp_path):
    out = tmp_path / "x.stl"
    out.write_bytes(b"keep me")
    res = run("extract", SAMPLE / "mask_ellipsoid.nii.gz", "--preset", "mask", "-o", out)
    assert res.returncode == 7 and "--overwrite" in res.stderr
    assert out.read_bytes() == b"keep me"
    res = run("extract", SAMPLE / "mask_ellipsoid.nii.gz", "--preset", "mask", "-o", out, "--overwrite")
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 84


def test_intensity_without_iso_is_a_usage_error(tmp_path):
    res = run("extract", SAMPLE / "ct_phantom.nii.gz", "-o", tmp_path / "x.stl")
    assert res.returncode == 2 and "--iso" in res.stderr


@pytest.mark.parametrize("args", [("extract", "x.nii", "--bogus"), ("--versio",), ("extract",),
                                  ("extract", "x.nii", "--iso", "abc")])
def test_command_line_mistakes_are_usage_errors(args):
    """Unknown options, missing arguments and bad values: exit 2 and one line, ``mcube: error: ...``,
    pointing at the command's --help (issue #18.7; Typer 0.2x raises its own copy of click's
    exceptions: they once came out as exit 70)."""
    res = run(*args)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("mcube: error: ") and res.stderr.count("\n") == 1, res.stderr
    assert "--help`" in res.stderr and "Traceback" not in res.stderr and "internal error" not in res.stderr


def test_version():
    from mcube import __version__

    res = run("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"mcube {__version__}"


def test_debug_shows_traceback(tmp_path):
    res = run("--debug", "extract", tmp_path / "nope.nii", "--iso", "1", "-o", tmp_path / "x.stl")
    assert res.returncode != 0 and "Traceback" in res.stderr


def test_presets_and_help_and_python_m():
    res = run("presets")
    assert res.returncode == 0
    for name in ("bone", "skin", "soft_tissue", "mask", "sdf", "print"):
        assert name in res.stdout
    assert run("--help").returncode == 0


def test_info_lists_geometry():
    res = run("info", SAMPLE / "ct_phantom.nii.gz", "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["shape"] == [96, 80, 48] and d["spacing_mm"] == [1.0, 1.0, 2.5]
    assert d["value_range"][0] == -1000


def test_sdf_from_npy(tmp_path):
    shape = (44, 44, 32)
    a = P.make_affine((1.0, 1.0, 1.5), origin=(-20.0, -20.0, -20.0))
    sdf = P.sphere_sdf(P.world_grid(shape, a), (0.0, 0.0, 2.0), 16.0).astype(np.float32)
    np.save(tmp_path / "sdf.npy", sdf)
    res = run("extract", tmp_path / "sdf.npy", "--spacing", "1,1,1.5", "--origin", "-20,-20,-20", "--preset", "sdf",
              "--raw", "-o", tmp_path / "s.ply", "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["volume_mm3"] == pytest.approx(4 / 3 * math.pi * 16**3, rel=0.005)
    lo, hi = np.array(rep["bbox_mm"])
    assert np.allclose((lo + hi) / 2, [0, 0, 2], atol=0.2)


def test_extract_of_a_plain_ct_series_imports_neither_pydicom_nor_scipy_linalg(tmp_path):
    """The lean paths stay lean: an uncompressed CT series is read without
    pydicom (0.12 s to import; mcube.io.dicom_header reads the common layout)
    and nothing on the default path needs scipy.linalg (0.2 s); a regression
    in either shows up here, not as a slower benchmark nobody reruns."""
    import dicom_factory as fac

    data = np.zeros((24, 24, 12), np.int16)
    data[6:18, 6:18, 3:9] = 1500  # stored values; rescale -1024 puts them at 476 HU
    fac.write_series(tmp_path / "ct", data, np.diag([0.8, 0.8, 2.0, 1.0]))
    code = (
        "import sys\n"
        "from mcube.job import run_extract\n"
        "from mcube.options import ExtractOptions\n"
        f"rep = run_extract({str(tmp_path / 'ct')!r}, {str(tmp_path / 'out')!r} + '/', ExtractOptions(iso=300))\n"
        "assert rep['print_ready'] and rep['faces'] > 0, rep\n"
        "print(sorted(m for m in ('pydicom', 'scipy.linalg') if m in sys.modules))\n"
    )
    env = dict(os.environ, PYTHONPATH=MCUBE_PATH + os.pathsep + str(REPO / "tests"))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.slow
def test_entry_point_ends_like_a_normal_exit(tmp_path):
    """The console entry point exits through SystemExit and the interpreter's
    own shutdown: another thread's work is finished and atexit handlers run,
    idle thread pools (mcube's and a library's) do not keep the process
    alive, and the exit code is the command's."""
    code = (
        "import atexit, sys, threading, time\n"
        f"marks = {str(tmp_path / 'marks')!r}\n"
        "atexit.register(lambda: open(marks + '.atexit', 'w').write('ran'))\n"
        "def late():\n"
        "    time.sleep(0.5)\n"
        "    open(marks + '.thread', 'w').write('done')\n"
        "threading.Thread(target=late).start()\n"
        "from concurrent.futures import ThreadPoolExecutor\n"
        "idle = ThreadPoolExecutor(max_workers=1)\n"  # a library's pool, never shut down: must not hang the exit
        "idle.submit(lambda: None).result()\n"
        f"sys.argv = ['mcube', '-q', 'extract', {str(SAMPLE / 'ct_phantom.nii.gz')!r}, '--iso', '300',\n"
        f"            '-o', {str(tmp_path / 'out')!r} + '/']\n"
        "from mcube.cli import main\n"
        "main()\n"
        "print('not reached')\n"
    )
    env = dict(os.environ, PYTHONPATH=MCUBE_PATH)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "not reached" not in res.stdout
    assert (tmp_path / "marks.atexit").read_text() == "ran"
    assert (tmp_path / "marks.thread").read_text() == "done"
    rep = json.loads((tmp_path / "out" / "ct_phantom.json").read_text())
    assert rep["print_ready"] and rep["max_deviation_mm"] > 0
    # a failing command keeps its exit code through the same path
    bad = run("extract", tmp_path / "absent.nii.gz", "--iso", "300", "-o", str(tmp_path) + "/")
    assert bad.returncode == 3 and bad.stderr.count("\n") == 1
