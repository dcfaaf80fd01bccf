"""Messy real input through the real CLI (issue 7).

Every case runs ``python -m mcube ...`` in a subprocess and checks what a
user sees: the documented exit code (README "Errors and exit codes"), one
stderr line ``mcube: error: ...`` naming the problem and what to do, no
traceback, and nothing (not even a ``.mcube-tmp-*`` file) in the output
folder. Cases the loaders handle with a warning check the warning and the
measured result instead, against the intact input run in-process.

Inputs are small synthetic files built per case (tests/dicom_factory.py for
DICOM), so nothing here needs ../shared/data.

Speed: each CLI start costs 0.5-2 s of imports, so the cases are declared up
front (``@case``) and the ``ran`` fixture builds and runs those the selected
tests need concurrently, one subprocess per core; the tests then only check
the results.
"""
from __future__ import annotations

import gzip
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import nibabel as nib
import numpy as np
import pydicom
import pytest

from mcube_env import MCUBE_PATH

import dicom_factory as fac
from phantoms import make_affine, rotation

REPO = Path(__file__).resolve().parents[1]
TMP_PREFIX = ".mcube-tmp-"


# ---------------------------------------------------------------------------
# running the CLI
# ---------------------------------------------------------------------------
def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = MCUBE_PATH + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run(*args, timeout=300):
    """`python -m mcube ARGS` in a subprocess: the real entry point and exit codes."""
    return subprocess.run([sys.executable, "-m", "mcube", *map(str, args)], capture_output=True, text=True,
                          env=_env(), timeout=timeout)


#: name -> builder(in_dir, out_dir) returning (CLI args, context for the test)
CASES: dict[str, Callable[[Path, Path], tuple[list, dict]]] = {}


def case(name: str):
    """Register a CLI case: ``builder(src, out) -> (args, ctx)`` writes its inputs under ``src``."""
    def register(builder):
        assert name not in CASES, name
        CASES[name] = builder
        return builder
    return register


def uses(*names: str):
    """Mark a test as needing these cases (so the fixture runs only what is selected)."""
    def mark(fn):
        fn.cli_cases = names
        return fn
    return mark


class Ran:
    """One finished case: its result, folders and builder context."""

    def __init__(self, res, src: Path, out: Path, ctx: dict):
        self.res, self.src, self.out, self.ctx = res, src, out, ctx


@pytest.fixture(scope="module")
def ran(request, tmp_path_factory) -> dict[str, Ran]:
    wanted = set()
    for item in request.session.items:
        if getattr(item, "module", None) is request.module:
            wanted.update(getattr(item.function, "cli_cases", ()))
    jobs = {}
    root = tmp_path_factory.mktemp("cases")
    for name in sorted(wanted):
        src, out = root / name / "in", root / name / "out"
        src.mkdir(parents=True)
        args, ctx = CASES[name](src, out)
        jobs[name] = (args, src, out, ctx)
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        futures = {name: pool.submit(run, *args) for name, (args, *_rest) in jobs.items()}
        return {name: Ran(futures[name].result(), src, out, ctx) for name, (_, src, out, ctx) in jobs.items()}


def files_in(folder: Path) -> list[Path]:
    """Every file under ``folder`` (hidden temporaries included); [] if it does not exist."""
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


def assert_one_line_error(r: Ran, code: int, *needles: str, check_out: bool = True) -> str:
    """Exit ``code``, exactly one ``mcube: error:`` line holding ``needles``, no traceback, no output."""
    res = r.res
    assert res.returncode == code, f"exit {res.returncode} (want {code}); stderr:\n{res.stderr}"
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, f"want one stderr line, got:\n{res.stderr}"
    line = lines[0]
    assert line.startswith("mcube: error: "), line
    for needle in needles:
        assert needle in line, f"{needle!r} not in {line!r}"
    if check_out:
        assert files_in(r.out) == [], f"left in the output folder: {files_in(r.out)}"
    return line


def report_of(r: Ran) -> dict:
    """The report of a successful ``--json`` run (stdout), checked against the file written."""
    res = r.res
    assert res.returncode == 0, f"exit {res.returncode}; stderr:\n{res.stderr}"
    assert "Traceback" not in res.stderr
    rep = json.loads(res.stdout)
    assert json.loads(Path(rep["report_path"]).read_text())["volume_mm3"] == rep["volume_mm3"]
    assert not [p for p in files_in(r.out) if p.name.startswith(TMP_PREFIX)]
    return rep


def extract_raw(path, out: Path, *extra, iso="300", name="m.stl") -> list:
    """CLI args of a plain-marching-cubes extract with the report on stdout."""
    return ["extract", path, "--iso", iso, "--raw", "-o", out / name, "--json", *extra]


def reference_report(path, out: Path, iso=300.0) -> dict:
    """The same plain-marching-cubes job in-process: a reference without CLI start-up cost."""
    from mcube.job import run_extract
    from mcube.options import ExtractOptions

    return run_extract(path, out / "ref.stl", ExtractOptions(iso=iso, raw=True))


# ---------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------
def ball_hu(shape=(24, 20, 16), center=(11.5, 9.5, 7.5), radius=6.0, inside=1000.0, outside=-1000.0):
    """Integer HU: ``inside`` within ``radius`` voxels of ``center`` (index space), else ``outside``."""
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    r = np.sqrt((i - center[0]) ** 2 + (j - center[1]) ** 2 + (k - center[2]) ** 2)
    return np.where(r < radius, inside, outside)


AXIAL = make_affine((1.0, 1.0, 2.0), (-10.0, -20.0, 30.0))


def write_nifti(path: Path, data: np.ndarray, affine=None, *, intent: str | None = None) -> Path:
    img = nib.Nifti1Image(data, np.eye(4) if affine is None else affine)
    if intent:
        img.header.set_intent(intent)
    img.to_filename(str(path))
    return path


def good_nii(src: Path) -> Path:
    return write_nifti(src / "good.nii", ball_hu((12, 12, 12), (5.5, 5.5, 5.5), 4.0).astype(np.int16))


def patch_bytes(src: Path, dst: Path, offset: int, fmt: str, *values) -> Path:
    """Copy ``src`` to ``dst`` with ``struct.pack(fmt, *values)`` written at ``offset``."""
    raw = bytearray(src.read_bytes())
    struct.pack_into(fmt, raw, offset, *values)
    dst.write_bytes(bytes(raw))
    return dst


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> dict:
    """The regular series every irregular case is compared with (its report at iso 300)."""
    folder = tmp_path_factory.mktemp("intact")
    fac.write_series(folder / "ct", ball_hu(), AXIAL)
    rep = reference_report(folder / "ct", folder / "out")
    rep["folder"] = folder / "ct"
    return rep


# ---------------------------------------------------------------------------
# nothing to read
# ---------------------------------------------------------------------------
@case("missing")
def _(src, out):
    return ["extract", src / "no_such_scan", "--iso", "300", "-o", out / "x.stl"], {}


@case("empty_folder")
def _(src, out):
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {}


@case("text_only")
def _(src, out):
    (src / "notes.txt").write_text("scan notes\n")
    (src / "table.csv").write_text("a,b\n1,2\n")
    (src / "README").write_bytes(b"\x00\x01binary junk" * 20)
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {}


@pytest.mark.slow
@uses("missing", "empty_folder", "text_only")
def test_nothing_to_read(ran):
    assert_one_line_error(ran["missing"], 3, "no_such_scan does not exist")
    assert_one_line_error(ran["empty_folder"], 3, f"no DICOM image files found in {ran['empty_folder'].src}")
    assert_one_line_error(ran["text_only"], 3, "no DICOM image files found", "(3 non-DICOM file(s) skipped)")


# ---------------------------------------------------------------------------
# DICOM that is not one image volume
# ---------------------------------------------------------------------------
@case("all_truncated")
def _(src, out):
    for f in fac.write_series(src, ball_hu(), AXIAL):
        fac.truncate_file(f, 0.6)  # header intact, pixel data cut
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {}


NON_IMAGE = [("RTPLAN", "an RT plan", False), ("RTPLAN", "an RT plan", True),
             ("SR", "a structured report", False), ("SR", "a structured report", True)]
for _modality, _what, _folder in NON_IMAGE:
    @case(f"non_image_{_modality}_{'folder' if _folder else 'file'}")
    def _(src, out, modality=_modality, folder=_folder):
        obj = fac.write_non_image(src / f"{modality.lower()}.dcm", modality)
        return ["extract", src if folder else obj, "--iso", "300", "-o", out / "x.stl"], {}


@uses("all_truncated")
def test_every_dicom_file_truncated(ran):
    assert_one_line_error(ran["all_truncated"], 4, "corrupt or truncated")


@uses(*[f"non_image_{m}_{'folder' if f else 'file'}" for m, _, f in NON_IMAGE])
@pytest.mark.parametrize("modality, what, folder", NON_IMAGE)
def test_non_image_dicom_as_volume(ran, modality, what, folder):
    assert_one_line_error(ran[f"non_image_{modality}_{'folder' if folder else 'file'}"], 4, what,
                          f"({modality}), not an image series", "point mcube at the image series folder")


@case("unknown_series")
def _(src, out):
    fac.write_series(src, ball_hu(), AXIAL, name_fmt="A{:03d}", series_uid="1.2.826.0.1.3680043.10.1")
    fac.write_series(src, ball_hu((24, 20, 9)), AXIAL, name_fmt="B{:03d}", series_uid="1.2.826.0.1.3680043.10.2")
    return ["extract", src, "--iso", "300", "--series", "1.2.3.999", "-o", out / "x.stl"], {}


@uses("unknown_series")
def test_unknown_series_uid_lists_the_available_ones(ran):
    assert_one_line_error(ran["unknown_series"], 2, "series 1.2.3.999 is not in",
                          "1.2.826.0.1.3680043.10.1 (16 slices, CT)", "1.2.826.0.1.3680043.10.2 (9 slices, CT)")


@case("gap_too_wide")
def _(src, out):
    fac.write_series(src, ball_hu(), AXIAL, omit=range(4, 11))  # 16 mm hole in a 2 mm series
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {}


@uses("gap_too_wide")
def test_gap_too_wide_to_interpolate_is_refused(ran):
    assert_one_line_error(ran["gap_too_wide"], 5, "gap of 16 mm (8 slice spacings) is too wide to interpolate",
                          "the folder may hold separate stacks")


@case("dup_conflict")
def _(src, out):
    files = fac.write_series(src, ball_hu(), AXIAL)
    ds = pydicom.dcmread(files[5])
    pixels = ds.pixel_array.copy()
    pixels[0, 0] += 7  # same position, different content: a second echo/phase
    ds.PixelData = pixels.tobytes()
    ds.SOPInstanceUID = pydicom.uid.generate_uid()
    ds.save_as(src / "echo2")
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {"z": AXIAL[2, 3] + 5 * AXIAL[2, 2]}


@uses("dup_conflict")
def test_two_different_images_at_one_position_refused(ran):
    r = ran["dup_conflict"]
    assert_one_line_error(r, 5, f"two different images at the same position (-10.00, -20.00, {r.ctx['z']:.2f}) mm",
                          "split it or pick one series")


@case("mixed_sizes")
def _(src, out):
    uid = "1.2.826.0.1.3680043.10.5"
    fac.write_series(src, ball_hu(), AXIAL, series_uid=uid, name_fmt="A{:03d}")
    fac.write_series(src, ball_hu((20, 20, 3)), make_affine((1.0, 1.0, 2.0), (-10.0, -20.0, 70.0)),
                     series_uid=uid, name_fmt="B{:03d}")
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {}


@case("mixed_orientations")
def _(src, out):
    uid = "1.2.826.0.1.3680043.10.6"
    fac.write_series(src, ball_hu(), AXIAL, series_uid=uid, name_fmt="A{:03d}")
    tilted = make_affine((1.0, 1.0, 2.0), (-10.0, -20.0, 70.0), rotation(0, 0, 30))
    fac.write_series(src, ball_hu((24, 20, 4)), tilted, series_uid=uid, name_fmt="B{:03d}")
    return ["extract", src, "--iso", "300", "-o", out / "x.stl"], {}


@uses("mixed_sizes", "mixed_orientations")
def test_slices_with_different_sizes_or_orientations_refused(ran):
    assert_one_line_error(ran["mixed_sizes"], 5, "series mixes image sizes 24x20 (16 slices) and 20x20 (3 slices)",
                          "split the folder so each series is one stack")
    assert_one_line_error(ran["mixed_orientations"], 5, "series mixes orientations", "(16 slices) and",
                          "(4 slices)", "split the folder so each series is one stack")


# ---------------------------------------------------------------------------
# NIfTI that cannot be read
# ---------------------------------------------------------------------------
BROKEN_NIFTI = [("garbage", "not a readable NIfTI file"), ("magic", "not a readable NIfTI file"),
                ("datatype", "data code 1234 not recognized"), ("truncated", "cannot read the voxel data")]
for _breakage, _ in BROKEN_NIFTI:
    @case(f"nifti_{_breakage}")
    def _(src, out, breakage=_breakage):
        good = good_nii(src)
        bad = src / f"{breakage}.nii"
        if breakage == "garbage":
            bad.write_bytes(np.random.default_rng(7).integers(0, 256, 600, dtype=np.uint8).tobytes())
        elif breakage == "magic":
            patch_bytes(good, bad, 344, "4s", b"xyz\x00")
        elif breakage == "datatype":
            patch_bytes(good, bad, 70, "<h", 1234)
        else:
            bad.write_bytes(good.read_bytes()[: 352 + 100])
        return ["extract", bad, "--iso", "0", "-o", out / "x.stl"], {}


@uses(*[f"nifti_{b}" for b, _ in BROKEN_NIFTI])
@pytest.mark.parametrize("breakage, needle", BROKEN_NIFTI)
def test_nifti_with_a_broken_header(ran, breakage, needle):
    line = assert_one_line_error(ran[f"nifti_{breakage}"], 4, f"{breakage}.nii: ", needle)
    if breakage == "truncated":
        assert "the file may be truncated" in line


@case("all_nan")
def _(src, out):
    nii = write_nifti(src / "nan.nii", np.full((8, 8, 8), np.nan, np.float32))
    return ["extract", nii, "--iso", "0.5", "-o", out / "x.stl"], {}


for _value in (0.0, -2.0):
    @case(f"pixdim_{_value:g}")
    def _(src, out, value=_value):
        # pixdim[2] is at byte 76 + 4*2. nibabel would silently "fix" it (1, or abs).
        bad = patch_bytes(good_nii(src), src / "pixdim.nii", 76 + 8, "<f", value)
        return ["extract", bad, "--iso", "0", "-o", out / "x.stl"], {}


@case("nifti_2d")
def _(src, out):
    nii = write_nifti(src / "slice.nii", np.zeros((16, 12), np.int16))
    return ["extract", nii, "--iso", "0", "-o", out / "x.stl"], {}


@uses("all_nan", "pixdim_0", "pixdim_-2", "nifti_2d")
def test_nifti_nan_pixdim_and_2d_refused(ran):
    assert_one_line_error(ran["all_nan"], 4, "every voxel is NaN or infinite")
    for value in (0.0, -2.0):
        assert_one_line_error(ran[f"pixdim_{value:g}"], 4,
                              f"invalid voxel size pixdim[1:4] = (1.0, {value}, 1.0) (must be positive)",
                              "the header is broken")
    assert_one_line_error(ran["nifti_2d"], 4, "slice.nii: 2-D image (16, 12); mcube needs a 3-D volume")


def _mha(src: Path, edit: tuple[bytes, bytes]) -> Path:
    import SimpleITK as sitk

    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((7, 8, 9), np.int16)), str(src / "ok.mha"))
    raw = (src / "ok.mha").read_bytes()
    assert raw.count(edit[0]) == 1
    (src / "bad.mha").write_bytes(raw.replace(*edit))
    return src / "bad.mha"


BROKEN_ITK = {
    # MetaIO prints its reason to C++ stderr and raises a generic error: both must become one line.
    "mha_no_type": ((b"ElementType = MET_SHORT\n", b""), "bad.mha: cannot read the image (ElementType required"),
    # This one crashed the whole process (segfault in MetaIO) before mcube checked NDims itself.
    "mha_ndims": ((b"NDims = 3", b"NDims = 4294967296"), "bad.mha: corrupt MetaImage header (NDims = '4294967296')"),
    "mha_empty": ((b"DimSize = 9 8 7", b"DimSize = 9 0 7"), "bad.mha: empty image (size 9x0x7)"),
    "nrrd_sizes": (None, "bad.nrrd: cannot read the image (_nrrdReadNrrdParse_sizes: parsed 2 values, "
                         "but dimension is 3)"),
}
for _name, (_edit, _) in BROKEN_ITK.items():
    @case(_name)
    def _(src, out, edit=_edit):
        if edit is None:
            (src / "bad.nrrd").write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 9 8\nencoding: raw\n\n" + bytes(144))
            bad = src / "bad.nrrd"
        else:
            bad = _mha(src, edit)
        return ["extract", bad, "--iso", "0", "-o", out / "x.stl"], {}


@uses(*BROKEN_ITK)
@pytest.mark.parametrize("name", list(BROKEN_ITK))
def test_broken_nrrd_and_metaimage(ran, name):
    assert_one_line_error(ran[name], 4, BROKEN_ITK[name][1])


# ---------------------------------------------------------------------------
# nothing to extract
# ---------------------------------------------------------------------------
@case("iso_out_of_range")
def _(src, out):
    data = ball_hu((16, 16, 12), (7.5, 7.5, 5.5), 4.0, inside=250, outside=-1024).astype(np.int16)
    return ["extract", write_nifti(src / "ct.nii.gz", data), "--iso", "300", "-o", out / "x.stl"], {}


@case("label_absent")
def _(src, out):
    lab = np.zeros((16, 16, 12), np.uint8)
    lab[2:7, 2:7, 2:6] = 1
    lab[9:14, 9:14, 6:10] = 3
    return ["extract", write_nifti(src / "seg.nii.gz", lab, intent="label"), "--label", "7", "-o", out / "x.stl"], {}


@case("empty_mask")
def _(src, out):
    return ["extract", write_nifti(src / "mask.nii.gz", np.zeros((16, 16, 12), np.uint8)), "-o", out / "x.stl"], {}


@uses("iso_out_of_range", "label_absent", "empty_mask")
def test_nothing_to_extract(ran):
    assert_one_line_error(ran["iso_out_of_range"], 6, "no surface at iso 300", "values span -1024…250",
                          "pick an --iso inside that range")
    assert_one_line_error(ran["label_absent"], 6, "label 7 ", "not present; labels found: 1, 3", "pick one of those")
    assert_one_line_error(ran["empty_mask"], 6, "no surface at iso 0.5", "every voxel is 0 (an empty mask)")


# ---------------------------------------------------------------------------
# not enough memory: refused from the header, before anything is allocated
# ---------------------------------------------------------------------------
for _suffix in (".nii", ".nii.gz"):
    @case(f"huge{_suffix}")
    def _(src, out, suffix=_suffix):
        # A header claiming 4000^3 int16 voxels (119 GiB) before 3 KB of data: reading
        # it would fail (or swap); the memory check must fire first.
        good = good_nii(src)
        with open(good, "rb") as fh:
            hdr = nib.Nifti1Header.from_fileobj(fh)
        hdr.set_data_shape((4000, 4000, 4000))
        raw = hdr.binaryblock + b"\x00" * 4 + good.read_bytes()[352:]
        huge = src / f"huge{suffix}"
        huge.write_bytes(raw if suffix == ".nii" else gzip.compress(raw))
        return ["extract", huge, "--iso", "0", "-o", out / "x.stl"], {}


@uses("huge.nii", "huge.nii.gz")
@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_volume_larger_than_memory_refused_from_the_header(ran, suffix):
    line = assert_one_line_error(ran[f"huge{suffix}"], 8, f"huge{suffix} (4000x4000x4000 voxels) needs ~",
                                 "GiB available", "crop or downsample it, or use a machine with more memory")
    need = float(line.split("needs ~")[1].split(" GiB")[0])
    assert need >= 4000**3 * 2 / 2**30  # at least the voxels themselves (119.2 GiB)


def test_memory_check_on_dicom_and_nrrd_in_process(tmp_path, monkeypatch):
    """The same check in the DICOM and ITK readers, with psutil's answer replaced."""
    import SimpleITK as sitk

    import mcube.io.common as common
    import mcube.io.load as load
    from mcube.errors import ResourceError

    fac.write_series(tmp_path / "ct", ball_hu(), AXIAL)
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((16, 20, 24), np.int16)), str(tmp_path / "v.nrrd"))
    assert load.load_volume(tmp_path / "ct").shape == (24, 20, 16)  # fits as it is
    monkeypatch.setattr(common, "available_memory", lambda: 2**20)  # 1 MiB left
    for path in (tmp_path / "ct", tmp_path / "v.nrrd"):
        with pytest.raises(ResourceError, match=r"\(24x20x16 voxels\) needs ~0\.3 GiB of memory, 0\.0 GiB available"):
            load.load_volume(path)


# ---------------------------------------------------------------------------
# outputs that must not or cannot be written
# ---------------------------------------------------------------------------
@case("exists")
def _(src, out):
    out.mkdir()
    (out / "keep.stl").write_bytes(b"the user's mesh")
    return ["extract", good_nii(src), "--iso", "0", "-o", out / "keep.stl"], {}


@uses("exists")
def test_output_file_exists_without_overwrite(ran):
    r = ran["exists"]
    assert_one_line_error(r, 7, f"{r.out / 'keep.stl'} already exists", "pass --overwrite to replace it",
                          check_out=False)
    assert [p.name for p in r.out.iterdir()] == ["keep.stl"]
    assert (r.out / "keep.stl").read_bytes() == b"the user's mesh"


def _unwritable(out: Path) -> tuple[Path, str]:
    """chmod 0o500 blocks writes only for non-root users; as root (CI) a "folder" that is
    a regular file is the unwritable target, which stops root too."""
    out.mkdir()
    locked = out / "locked"
    if os.geteuid() != 0:
        locked.mkdir()
        locked.chmod(0o500)
        return locked, f"folder {locked} is not writable"
    locked.write_text("a file, not a folder")
    return locked, f"{locked} is not a folder"


for _form in ("file", "folder"):
    @case(f"unwritable_{_form}")
    def _(src, out, form=_form):
        locked, needle = _unwritable(out)
        target = locked / "x.stl" if form == "file" else str(locked) + "/"
        return ["extract", good_nii(src), "--iso", "0", "-o", target], {"locked": locked, "needle": needle}


@uses("unwritable_file", "unwritable_folder")
def test_output_folder_cannot_be_written(ran):
    for form in ("file", "folder"):
        r = ran[f"unwritable_{form}"]
        locked = r.ctx["locked"]
        try:
            assert_one_line_error(r, 7, "cannot write", r.ctx["needle"], check_out=False)
        finally:
            if locked.is_dir():
                locked.chmod(0o700)
        if locked.is_dir():
            assert files_in(locked) == []
        else:
            assert locked.read_text() == "a file, not a folder"
            assert [p.name for p in r.out.iterdir()] == ["locked"]


@case("write_time")
def _(src, out):
    (out / "rep.json").mkdir(parents=True)  # the report path is a folder: fails when written, after the mesh
    return ["extract", good_nii(src), "--iso", "0", "--raw", "-o", out / "x.stl", "--report", out / "rep.json",
            "--overwrite"], {}


@uses("write_time")
def test_output_fails_at_write_time_and_the_mesh_is_taken_back(ran):
    r = ran["write_time"]
    assert_one_line_error(r, 7, f"cannot write {r.out / 'rep.json'}", check_out=False)
    assert sorted(p.name for p in r.out.iterdir()) == ["rep.json"] and not any((r.out / "rep.json").iterdir())


# ---------------------------------------------------------------------------
# irregular DICOM that is handled (with a warning) - measured against the intact series
# ---------------------------------------------------------------------------
@case("truncated_slice")
def _(src, out):
    files = fac.write_series(src, ball_hu(), AXIAL, shuffle_names=False)
    fac.truncate_file(files[10], 0.7)
    return extract_raw(src, out), {}


@uses("truncated_slice")
def test_truncated_slice_among_good_ones_is_skipped(ran, intact):
    """Documented policy (io/dicom.py): a file cut mid-pixel-data is skipped with a
    warning; in the middle of the stack it leaves a gap, which is interpolated."""
    rep = report_of(ran["truncated_slice"])
    assert any("skipped 1 truncated or corrupt DICOM file(s)" in w for w in rep["warnings"]), rep["warnings"]
    assert any("resampled linearly to 16 slices at 2 mm (1 interpolated)" in w for w in rep["warnings"])
    assert rep["shape"] == [24, 20, 16] and rep["spacing_mm"] == [1.0, 1.0, 2.0]
    # Slice 10 is replaced by the mean of slices 9 and 11: the surface moves there,
    # the volume changes a little (measured: -0.02 %).
    assert rep["volume_mm3"] == pytest.approx(intact["volume_mm3"], rel=0.01)
    assert rep["volume_mm3"] != intact["volume_mm3"]


BIG, SMALL = "1.2.826.0.1.3680043.10.11", "1.2.826.0.1.3680043.10.12"


def _two_series(src: Path) -> None:
    fac.write_series(src, ball_hu(), AXIAL, name_fmt="A{:03d}", series_uid=BIG)
    small_ball = ball_hu((24, 20, 9), center=(11.5, 9.5, 4.0), radius=4.0)
    fac.write_series(src, small_ball, AXIAL, name_fmt="B{:03d}", series_uid=SMALL)


@case("two_series")
def _(src, out):
    _two_series(src)
    return extract_raw(src, out), {}


@case("two_series_pick")
def _(src, out):
    _two_series(src)
    return extract_raw(src, out, "--series", SMALL), {}


@uses("two_series", "two_series_pick")
def test_two_series_largest_taken_with_warning_and_series_picks(ran):
    rep = report_of(ran["two_series"])
    warning = next(w for w in rep["warnings"] if "image series found" in w)
    assert f"using the largest (16 slices, CT, {BIG}); others: {SMALL} (9 slices, CT);" in warning
    assert warning.endswith("pick another with --series UID")
    assert rep["shape"] == [24, 20, 16]
    picked = report_of(ran["two_series_pick"])
    assert picked["shape"] == [24, 20, 9]
    assert not any("image series found" in w for w in picked["warnings"])
    # Radius 4 vs 6 voxels: the volumes tell the two series apart.
    assert picked["volume_mm3"] == pytest.approx(rep["volume_mm3"] * (4 / 6) ** 3, rel=0.15)


@case("missing_slice")
def _(src, out):
    fac.write_series(src, ball_hu(), AXIAL, omit=[6])
    return extract_raw(src, out), {}


@uses("missing_slice")
def test_missing_slice_is_interpolated_with_a_warning(ran, intact):
    rep = report_of(ran["missing_slice"])
    z5, z7 = AXIAL[2, 3] + 5 * 2.0, AXIAL[2, 3] + 7 * 2.0
    assert any(f"gap of 4 mm between slices at (-10.00, -20.00, {z5:.2f}) mm and (-10.00, -20.00, {z7:.2f}) mm"
               in w and "(1 interpolated)" in w for w in rep["warnings"]), rep["warnings"]
    assert rep["shape"] == [24, 20, 16]
    assert rep["volume_mm3"] == pytest.approx(intact["volume_mm3"], rel=0.02)


@case("uneven")
def _(src, out):
    # 2 mm steps with a pair of 2.5 mm steps in the middle; a ball of radius 9 mm sampled at 1 mm in-plane.
    z = np.array([0, 2, 4, 6, 8, 10, 12, 14, 16.5, 19, 21, 23, 25, 27, 29, 31.0])
    positions = [AXIAL[:3, 3] + [0, 0, zz] for zz in z]
    i, j = np.meshgrid(np.arange(24), np.arange(20), indexing="ij")
    data = np.stack([np.where((i - 11.5) ** 2 + (j - 9.5) ** 2 + (zz - 15.5) ** 2 < 81, 1000.0, -1000.0)
                     for zz in z], axis=2)
    fac.write_series(src, data, AXIAL, positions=positions)
    return extract_raw(src, out), {}


@uses("uneven")
def test_uneven_spacing_is_resampled_at_the_median(ran):
    rep = report_of(ran["uneven"])
    assert any("uneven slice spacing (median 2 mm)" in w and "resampled linearly to 17 slices at 1.938 mm" in w
               for w in rep["warnings"]), rep["warnings"]
    assert rep["shape"] == [24, 20, 17] and rep["spacing_mm"][2] == pytest.approx(31 / 16)
    # Marching cubes of a ball of radius 9 mm on this grid: within 6 % of the analytic volume.
    assert rep["volume_mm3"] == pytest.approx(4 / 3 * math.pi * 9**3, rel=0.06)


@case("duplicate")
def _(src, out):
    files = fac.write_series(src, ball_hu(), AXIAL)
    ds = pydicom.dcmread(files[5])
    ds.SOPInstanceUID = pydicom.uid.generate_uid()  # a re-sent copy: same position, same pixels
    ds.save_as(src / "resent")
    return extract_raw(src, out), {}


@uses("duplicate")
def test_duplicate_slice_is_kept_once(ran, intact):
    rep = report_of(ran["duplicate"])
    assert any("ignored 1 duplicate slice(s) with identical pixels" in w for w in rep["warnings"]), rep["warnings"]
    assert rep["shape"] == [24, 20, 16]
    assert rep["volume_mm3"] == pytest.approx(intact["volume_mm3"], rel=1e-9)


TILT_DEG = 15.0


@case("tilt")
def _(src, out):
    tilted = AXIAL.copy()
    tilted[:3, 2] = [0.0, 2.0 * math.tan(math.radians(TILT_DEG)), 2.0]  # still 2 mm apart along z
    fac.write_series(src, ball_hu(), tilted)
    return extract_raw(src, out), {}


@uses("tilt")
def test_gantry_tilt_kept_exactly_with_a_sheared_affine(ran, intact):
    rep = report_of(ran["tilt"])
    assert any("gantry tilt of 15 degrees: kept exactly with a sheared affine" in w for w in rep["warnings"])
    # A shear keeps volumes: the same voxels give the same volume, each slice displaced along y.
    assert rep["volume_mm3"] == pytest.approx(intact["volume_mm3"], rel=1e-6)
    lo, hi = np.array(rep["bbox_mm"])
    lo0, hi0 = np.array(intact["bbox_mm"])
    shift = (lo + hi) / 2 - (lo0 + hi0) / 2
    assert shift[0] == pytest.approx(0, abs=1e-6) and shift[2] == pytest.approx(0, abs=1e-6)
    assert shift[1] == pytest.approx(7.5 * 2.0 * math.tan(math.radians(TILT_DEG)), abs=0.05)


@case("slope")
def _(src, out):
    slopes, intercepts = [1.0] * 16, [-1024.0] * 16
    slopes[7], intercepts[7] = 2.0, -2048.0  # slice 7 stores (HU + 2048) / 2
    files = fac.write_series(src, ball_hu(), AXIAL, slopes=slopes, intercepts=intercepts, shuffle_names=False)
    return extract_raw(src, out, iso="700"), {"slice7": files[7]}


@uses("slope")
def test_slice_with_a_different_rescale_slope_gives_correct_hu(ran, intact, tmp_path):
    r = ran["slope"]
    assert pydicom.dcmread(r.ctx["slice7"]).pixel_array.max() == (1000 + 2048) / 2  # stored differently...
    # ...but read as the same HU: at iso 700, a slope ignored (524 HU) would lose slice 7.
    rep = report_of(r)
    ref = reference_report(intact["folder"], tmp_path, iso=700)
    assert rep["volume_mm3"] == pytest.approx(ref["volume_mm3"], rel=1e-9)
    assert rep["volume_mm3"] > 1000  # a 6-voxel ball (1.8 mL nominal)


@case("nan_inf")
def _(src, out):
    clean = ball_hu((20, 20, 16), (9.5, 9.5, 7.5), 6.0, 1.0, 0.0).astype(np.float32)
    dirty = clean.copy()
    dirty[0, 0, :4] = np.nan
    dirty[19, 19, 0] = np.inf
    dirty[19, 0, 15] = -np.inf
    write_nifti(src / "clean.nii.gz", clean)
    return extract_raw(write_nifti(src / "dirty.nii.gz", dirty), out, iso="0.5"), {"clean": src / "clean.nii.gz"}


@uses("nan_inf")
def test_nifti_nan_and_inf_voxels_replaced_with_a_warning(ran, tmp_path):
    r = ran["nan_inf"]
    rep = report_of(r)
    assert any("6 NaN/infinite voxel(s) replaced by the finite minimum 0" in w for w in rep["warnings"])
    assert rep["volume_mm3"] == pytest.approx(reference_report(r.ctx["clean"], tmp_path, iso=0.5)["volume_mm3"],
                                              rel=1e-12)
    assert rep["watertight"] and rep["manifold"]


# ---------------------------------------------------------------------------
# Ctrl-C / SIGTERM while the mesh is being written
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def big_sphere(tmp_path_factory) -> Path:
    """A float SDF whose raw surface has ~94k faces: its OBJ takes ~0.3 s to write."""
    d = tmp_path_factory.mktemp("big")
    n = 110
    g = np.arange(n, dtype=np.float32) - (n - 1) / 2
    sdf = np.sqrt(g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2) - 50.0
    return write_nifti(d / "sdf.nii", sdf.astype(np.float32))


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_while_writing_leaves_nothing(big_sphere, tmp_path, sig):
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "mcube", "extract", str(big_sphere), "--iso", "0", "--inside",
                             "below", "--raw", "-o", str(out / "sphere.obj")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    seen = None
    deadline = time.monotonic() + 240
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            tmp = [p for p in os.listdir(out) if p.startswith(TMP_PREFIX)]
            if tmp:  # the writer has its temporary file open: interrupt it now
                seen = tmp[0]
                proc.send_signal(sig)
                break
            time.sleep(0.001)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert seen is not None, f"the run ended (exit {proc.returncode}) before its temporary file was seen"
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1] == "mcube: interrupted; partial outputs removed"
    assert os.listdir(out) == [], os.listdir(out)  # neither the partial mesh nor its temporary
