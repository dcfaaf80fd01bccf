"""No patient identifier in anything mcube writes or prints (issue 7).

The inputs are DICOM files (a CT series, a DICOM SEG made from it, an
RTSTRUCT drawn on it) whose identifying attributes carry unique marker
strings. Every command is run through the real CLI - ``extract`` to every
mesh format, ``--labels``, ``info`` (text and JSON), ``check``, ``batch``
(meshes, reports, manifests, its log on stderr) and error paths - and every
byte it produced is scanned: each file written (zip members and gzip
streams decompressed), its name, stdout and stderr. The scan looks for the
marker prefix in any letter case (every marker value, and every caret-split
part of every person name, contains it) and for the birth date in the usual
spellings.

Positive controls: the markers are really in the input files (raw bytes and
pydicom), and ``mcube info --show-phi`` prints every one of them - so a scan
that finds nothing means nothing leaked, not that the markers were missing.
"""
from __future__ import annotations

import gzip
import io
import json
import os
import re
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pydicom
import pytest

from mcube_env import MCUBE_PATH

import dicom_factory as fac
from phantoms import make_affine, rotation

REPO = Path(__file__).resolve().parents[1]

#: Prefix of every marker: 5 letters, so a chance match in binary mesh data
#: (32 case variants x 2**-40 per position) is ~1e-7 for a megabyte.
M = "ZQXJV"
BIRTH_DATE = "19230417"
#: Identifying attributes and their marker values. Person names have three
#: marked components, so a caret-split part ("GIVEN" alone) is caught too.
IDENTIFIERS = {
    "PatientName": f"{M}FAMILY^{M}GIVEN^{M}MIDDLE",
    "PatientID": f"{M}PID4711",
    "PatientBirthDate": BIRTH_DATE,
    "AccessionNumber": f"{M}ACC0815",
    "InstitutionName": f"{M} General Hospital",
    "InstitutionAddress": f"1 {M} Street, Springfield",
    "InstitutionalDepartmentName": f"{M} Radiology",
    "StationName": f"{M}CT01",
    "ReferringPhysicianName": f"{M}REFFAM^{M}REFGIV",
    "PerformingPhysicianName": f"{M}PERFAM^{M}PERGIV",
    "OperatorsName": f"{M}OPFAM^{M}OPGIV",
    "OtherPatientIDs": f"{M}OTHER1",
    "StudyID": f"{M}ST42",
    "PatientAddress": f"7 {M} Road",
}
#: The birth date as the usual formatters write it.
DATE_SPELLINGS = [BIRTH_DATE, "1923-04-17", "17.04.1923", "04/17/1923", "17/04/1923", "1923/04/17"]
PERSON_NAMES = ("PatientName", "ReferringPhysicianName", "PerformingPhysicianName", "OperatorsName")  # VR PN
NAME_PARTS = sorted({part for k in PERSON_NAMES for part in IDENTIFIERS[k].split("^")})


def run(*args, cwd=None, timeout=300):
    env = dict(os.environ)
    env["PYTHONPATH"] = MCUBE_PATH + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "mcube", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout)


def run_all(commands: dict[str, list]) -> dict:
    """Run independent CLI commands concurrently (one per core): CLI start-up dominates."""
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        futures = {k: pool.submit(run, *args) for k, args in commands.items()}
        return {k: f.result() for k, f in futures.items()}


# ---------------------------------------------------------------------------
# scanning
# ---------------------------------------------------------------------------
_NEEDLES = [re.compile(re.escape(M).encode(), re.IGNORECASE)] + [
    re.compile(re.escape(d).encode()) for d in DATE_SPELLINGS]


def _expand(name: str, data: bytes, depth: int = 0):
    """``data`` plus what compressed containers inside it hold (3MF zips, gzip)."""
    yield name, data
    if depth > 2:
        return
    if data[:4] == b"PK\x03\x04":
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            for member in zf.namelist():
                yield from _expand(f"{name}!{member}", zf.read(member), depth + 1)
    elif data[:2] == b"\x1f\x8b":
        yield from _expand(f"{name}!gunzip", gzip.decompress(data), depth + 1)


def leaks_in(name: str, data: bytes) -> list[str]:
    """Every marker hit in ``data`` as "where: matched text"."""
    found = []
    for where, blob in _expand(name, data):
        for rx in _NEEDLES:
            for m in rx.finditer(blob):
                context = blob[max(0, m.start() - 20): m.end() + 20]
                found.append(f"{where}: {context!r}")
    return found


def scan_run(res, *folders: Path) -> list[str]:
    """Leaks in a finished run: stdout, stderr, and every file (and file name) under ``folders``."""
    found = leaks_in("stdout", res.stdout.encode()) + leaks_in("stderr", res.stderr.encode())
    for folder in folders:
        for p in sorted(folder.rglob("*")):
            found += leaks_in(f"name of {p}", str(p.relative_to(folder)).encode())
            if p.is_file():
                found += leaks_in(str(p.relative_to(folder)), p.read_bytes())
    return found


def test_scanner_finds_every_spelling():
    """The scan itself: case variants, caret parts, JSON, zipped and gzipped text."""
    for text in [IDENTIFIERS["PatientID"], IDENTIFIERS["PatientID"].lower(), f"x{M.title()}y", "ZQXJVGIVEN",
                 "born 1923-04-17", json.dumps({"p": IDENTIFIERS["PatientName"]})]:
        assert leaks_in("t", text.encode()), text
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("3D/3dmodel.model", f'<object name="{M}FAMILY"/>')
    assert leaks_in("t.3mf", buf.getvalue())
    assert leaks_in("t.gz", gzip.compress(b"zqxjvpid4711"))
    assert not leaks_in("t", b"ZQXJ V ZQX 1923 0417 19230418")
    assert all(M in p for p in NAME_PARTS) and len(NAME_PARTS) == 9


# ---------------------------------------------------------------------------
# inputs carrying the markers
# ---------------------------------------------------------------------------
def _mark(path: Path) -> None:
    ds = pydicom.dcmread(path)
    for key, value in IDENTIFIERS.items():
        setattr(ds, key, value)
    ds.save_as(path)


def _bone_ct(shape=(28, 24, 14)):
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    r = np.sqrt((i - 13.5) ** 2 + (j - 11.5) ** 2 + ((k - 6.5) * 1.6) ** 2)
    return np.where(r < 7.0, 700.0, -50.0)


def _write_seg(path: Path, ct_files: list[Path], shape) -> Path:
    """A BINARY SEG with two disjoint segments; highdicom copies the patient module from the CT."""
    import warnings

    import highdicom as hd
    from pydicom.uid import generate_uid

    sources = [pydicom.dcmread(f) for f in ct_files]
    for ds in sources:
        for key in ("PatientSex", "StudyTime"):
            if key not in ds:
                setattr(ds, key, "")
    n_cols, n_rows, n_slices = shape
    mask = np.zeros((n_slices, n_rows, n_cols), np.uint8)
    mask[3:9, 5:12, 4:12] = 1
    mask[5:11, 13:20, 15:24] = 2
    desc = [hd.seg.SegmentDescription(
        segment_number=n, segment_label=name,
        segmented_property_category=hd.sr.CodedConcept("85756007", "SCT", "Tissue"),
        segmented_property_type=hd.sr.CodedConcept("10200004", "SCT", "Liver"), algorithm_type="MANUAL")
        for n, name in ((1, "liver"), (2, "spleen"))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seg = hd.seg.Segmentation(
            source_images=sources, pixel_array=mask, segmentation_type=hd.seg.SegmentationTypeValues.BINARY,
            segment_descriptions=desc, series_instance_uid=generate_uid(), series_number=9,
            sop_instance_uid=generate_uid(), instance_number=1, manufacturer="mcube-test",
            manufacturer_model_name="t", software_versions="1", device_serial_number="1",
            content_creator_name=f"{M}CREATOR^{M}CRGIV")
    seg.save_as(path)
    return path


def _write_rtstruct(path: Path, ct_files: list[Path], affine: np.ndarray) -> Path:
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence as Seq
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    heads = [pydicom.dcmread(f, stop_before_pixels=True) for f in ct_files]
    ds = Dataset()
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.481.3"
    ds.SOPInstanceUID = generate_uid()
    ds.Modality = "RTSTRUCT"
    ds.StudyInstanceUID = heads[0].StudyInstanceUID
    ds.SeriesInstanceUID = generate_uid()
    ds.StructureSetLabel = "plan"
    for key, value in IDENTIFIERS.items():
        setattr(ds, key, value)
    fr = Dataset()
    fr.FrameOfReferenceUID = heads[0].FrameOfReferenceUID
    ds.ReferencedFrameOfReferenceSequence = Seq([fr])
    ssroi, roic = [], []
    for number, name, center in ((1, "gtv", (9.0, 8.0)), (2, "ptv", (19.0, 16.0))):
        s = Dataset()
        s.ROINumber, s.ROIName, s.ReferencedFrameOfReferenceUID = number, name, fr.FrameOfReferenceUID
        ssroi.append(s)
        c = Dataset()
        c.ReferencedROINumber = number
        c.ROIDisplayColor = [200, 30 * number, 10]
        items = []
        for k in range(3, 10):
            a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            ijk = np.column_stack([center[0] + 4.2 * np.cos(a), center[1] + 4.2 * np.sin(a), np.full(16, k)])
            xyz = ijk @ affine[:3, :3].T + affine[:3, 3]
            it = Dataset()
            it.ContourGeometricType = "CLOSED_PLANAR"
            it.NumberOfContourPoints = 16
            it.ContourData = [f"{v:.4f}" for v in xyz.ravel()]
            ref = Dataset()
            ref.ReferencedSOPClassUID = heads[k].SOPClassUID
            ref.ReferencedSOPInstanceUID = heads[k].SOPInstanceUID
            it.ContourImageSequence = Seq([ref])
            items.append(it)
        c.ContourSequence = Seq(items)
        roic.append(c)
    ds.StructureSetROISequence = Seq(ssroi)
    ds.ROIContourSequence = Seq(roic)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta = meta
    ds.save_as(path, enforce_file_format=True)
    return path


@pytest.fixture(scope="module")
def phi(tmp_path_factory) -> dict:
    """A marked CT series (in a batch-style tree), a SEG and an RTSTRUCT made on it."""
    root = tmp_path_factory.mktemp("phi")
    affine = make_affine((0.9, 0.8, 1.5), (-12.0, 30.0, -40.0), rotation(4, -3, 8))
    data = _bone_ct()
    ct = root / "cases" / "case01" / "ct"
    files = fac.write_series(ct, data, affine, shuffle_names=False)
    for f in files:
        _mark(f)
    objects = root / "objects"
    objects.mkdir()
    seg = _write_seg(objects / "seg.dcm", files, data.shape)
    rt = _write_rtstruct(objects / "rt.dcm", files, affine)
    return {"root": root, "ct": ct, "files": files, "seg": seg, "rt": rt, "cases": root / "cases"}


def test_markers_are_really_in_the_inputs(phi):
    for path in [phi["files"][0], phi["rt"]]:
        assert leaks_in(path.name, path.read_bytes())
        ds = pydicom.dcmread(path, stop_before_pixels=True)
        for key, value in IDENTIFIERS.items():
            assert str(ds.get(key)) == value, key
    seg = pydicom.dcmread(phi["seg"], stop_before_pixels=True)
    assert str(seg.PatientName) == IDENTIFIERS["PatientName"] and str(seg.PatientID) == IDENTIFIERS["PatientID"]


@pytest.fixture(scope="module")
def infos(phi) -> dict:
    """`mcube info` on each marked input: with --show-phi (JSON; text for the series) and without."""
    targets = {"ct": phi["ct"], "file": phi["files"][3], "seg": phi["seg"], "rt": phi["rt"]}
    commands = {}
    for name, path in targets.items():
        commands[f"{name} json"] = ["info", path, "--json"]
        if name != "seg":  # highdicom copies only the patient/study modules into a SEG
            commands[f"{name} phi-json"] = ["info", path, "--show-phi", "--json"]
    commands["ct text"] = ["info", phi["ct"]]  # the text form prints the same dict
    commands["rt text"] = ["info", phi["rt"]]
    commands["ct phi-text"] = ["info", phi["ct"], "--show-phi"]
    return run_all(commands)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["ct", "file", "rt"])
def test_info_show_phi_prints_every_marker(infos, which):
    """Positive control: the identifiers are there and mcube can show them when asked."""
    res = infos[f"{which} phi-json"]
    assert res.returncode == 0, res.stderr
    patient = json.loads(res.stdout)["patient"]
    for key, value in IDENTIFIERS.items():
        assert patient.get(key) == value, (key, patient.get(key))
    if which == "ct":
        text = infos["ct phi-text"]
        assert text.returncode == 0, text.stderr
        for value in IDENTIFIERS.values():
            assert value in text.stdout


# ---------------------------------------------------------------------------
# nothing leaks
# ---------------------------------------------------------------------------
def _assert_clean(res, *folders):
    leaks = scan_run(res, *folders)
    assert not leaks, "patient identifiers leaked:\n" + "\n".join(leaks[:20])


@pytest.mark.parametrize("which", ["ct json", "file json", "seg json", "rt json", "ct text", "rt text"])
def test_info_without_show_phi(infos, which):
    res = infos[which]
    form = which.split()[1]
    assert res.returncode == 0, res.stderr
    if form == "json":
        d = json.loads(res.stdout)
        assert "patient" not in d
        assert d.get("shape") or d.get("non_image_objects") or d.get("rois"), d  # it did describe the input
    _assert_clean(res)


@pytest.fixture(scope="module")
def extracted(phi, tmp_path_factory) -> dict:
    """One extract run per mesh format (+ report), plus --labels runs on the SEG and RTSTRUCT."""
    out = tmp_path_factory.mktemp("extract")
    commands = {}
    for ext in (".stl", ".obj", ".3mf", ".glb"):
        commands[ext] = ["extract", phi["ct"], "--iso", "300", "-o", out / ext[1:] / f"bone{ext}", "--json"]
    # PLY from one file of the series (the series is found from it), with gradient normals.
    commands[".ply"] = ["extract", phi["files"][4], "--iso", "300", "--normals", "gradient",
                        "-o", out / "ply" / "bone.ply", "--json"]
    commands["seg-labels"] = ["extract", phi["seg"], "--labels", "all", "-o", str(out / "seg") + "/"]
    commands["seg-3mf"] = ["extract", phi["seg"], "--labels", "all", "-o", out / "seg3mf" / "organs.3mf"]
    commands["rt-labels"] = ["extract", phi["rt"], "--reference", phi["ct"], "--labels", "all",
                             "-o", str(out / "rt") + "/"]
    return {"out": out, "runs": run_all(commands)}


@pytest.mark.slow
def test_extract_outputs_and_output_streams(extracted):
    out = extracted["out"]
    for name, res in extracted["runs"].items():
        assert res.returncode == 0, f"{name}: {res.stderr}"
    written = {p.suffix for p in out.rglob("*") if p.is_file()}
    assert {".stl", ".ply", ".obj", ".3mf", ".glb", ".json"} <= written
    # The reports measured what was asked: the bone ellipsoid (semi-axes 7, 7, 4.375 voxels of
    # 0.9 x 0.8 x 1.5 mm: 970 mm3), two SEG segments, two ROIs.
    rep = json.loads((out / "stl" / "bone.json").read_text())
    assert rep["volume_mm3"] == pytest.approx(4 / 3 * np.pi * 7 * 7 * 4.375 * 0.9 * 0.8 * 1.5, rel=0.05)
    assert len(list((out / "seg").glob("*.stl"))) == 2 and len(list((out / "rt").glob("*.stl"))) == 2
    for name, res in extracted["runs"].items():
        leaks = scan_run(res)
        assert not leaks, f"{name}: " + "\n".join(leaks[:10])
    leaks = scan_run(extracted["runs"][".stl"], out)
    assert not leaks, "patient identifiers in written files:\n" + "\n".join(leaks[:20])


def test_check_on_the_written_meshes(extracted):
    meshes = sorted(p for p in extracted["out"].rglob("*") if p.suffix in (".stl", ".ply", ".obj", ".3mf", ".glb"))
    assert len(meshes) >= 9
    res = run("check", *meshes, "--json")  # the text table prints the same names and numbers
    assert res.returncode in (0, 9), res.stderr
    results = json.loads(res.stdout)
    assert len(results) >= len(meshes)
    _assert_clean(res)


@pytest.mark.slow
def test_batch_outputs_manifest_and_log(phi, tmp_path):
    out, dry = tmp_path / "batch", tmp_path / "dry"
    runs = run_all({"batch": ["batch", phi["cases"], "-o", out, "--iso", "300", "--workers", "1"],
                    "dry": ["batch", phi["cases"], "-o", dry, "--iso", "300", "--dry-run"]})
    res = runs["batch"]
    assert res.returncode == 0, res.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert "ok" in json.dumps(manifest) and (out / "manifest.csv").is_file(), manifest
    assert [p for p in out.rglob("*.stl")], "the batch wrote no mesh"
    _assert_clean(res, out)
    assert runs["dry"].returncode == 0, runs["dry"].stderr
    _assert_clean(runs["dry"], *([dry] if dry.exists() else []))


@pytest.mark.slow
def test_error_paths(phi, tmp_path):
    """Errors name files, positions and UIDs - never who the scan belongs to."""
    out = tmp_path / "out"
    (out / "exists").mkdir(parents=True)
    (out / "exists" / "x.stl").write_bytes(b"keep")
    # A second, different image at a slice position of the marked series.
    folder = tmp_path / "ct"
    folder.mkdir()
    for f in phi["files"]:
        (folder / f.name).write_bytes(f.read_bytes())
    ds = pydicom.dcmread(phi["files"][5])
    px = ds.pixel_array.copy()
    px[0, 0] += 3
    ds.PixelData = px.tobytes()
    ds.SOPInstanceUID = pydicom.uid.generate_uid()
    ds.save_as(folder / "echo2")
    cases = {
        "iso-out-of-range": (6, ["extract", phi["ct"], "--iso", "3000", "-o", out / "a" / "x.stl"]),
        "unknown-series": (2, ["extract", phi["ct"], "--iso", "300", "--series", "1.2.3", "-o", out / "b" / "x.stl"]),
        "absent-label": (6, ["extract", phi["seg"], "--label", "9", "-o", out / "c" / "x.stl"]),
        "rt-without-reference": (2, ["extract", phi["rt"], "-o", out / "d" / "x.stl"]),
        "exists": (7, ["extract", phi["ct"], "--iso", "300", "-o", out / "exists" / "x.stl"]),
        "duplicate-conflict": (5, ["extract", folder, "--iso", "300", "-o", out / "e" / "x.stl"]),
        # --debug re-raises: Python prints the traceback and exits 1; it must be clean too.
        "debug-traceback": (1, ["--debug", "extract", phi["ct"], "--iso", "3000", "-o", out / "f" / "x.stl"]),
    }
    runs = run_all({k: args for k, (_, args) in cases.items()})
    for name, (code, _) in cases.items():
        res = runs[name]
        assert res.returncode == code, f"{name}: exit {res.returncode}: {res.stderr}"
        if name == "debug-traceback":
            assert "Traceback" in res.stderr and "EmptyResultError" in res.stderr, res.stderr
        else:
            assert res.stderr.startswith("mcube: error: ") and "Traceback" not in res.stderr, (name, res.stderr)
        leaks = scan_run(res)
        assert not leaks, f"{name}: " + "\n".join(leaks[:10])
    leaks = scan_run(runs["iso-out-of-range"], out)
    assert not leaks, "\n".join(leaks[:10])
    assert (out / "exists" / "x.stl").read_bytes() == b"keep"


# ---------------------------------------------------------------------------
# mcube view (issue 19): the page, its API answers, its logs, its exports
# ---------------------------------------------------------------------------
def _view_session(args: list, export_dir: Path, calls: list[tuple[str, str, bytes | None]]) -> tuple[list, str, str]:
    """Start `mcube --debug view ARGS`, make ``calls`` (method, path, body), stop it with SIGINT.

    Returns ([(path, status, headers + body bytes)], stdout, stderr). --debug:
    the most the server ever logs.
    """
    import http.client
    import signal

    env = dict(os.environ)
    env["PYTHONPATH"] = MCUBE_PATH + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.Popen([sys.executable, "-m", "mcube", "--debug", "view", *map(str, args), "--no-browser",
                          "--export-dir", str(export_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env)
    answers = []
    try:
        url = p.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), p.stderr.read()
        port, token = int(url.split(":")[2].split("/")[0]), url.split("token=")[1]
        for method, path, body in [("GET", f"/?token={token}", None), ("GET", "/", None)] + calls:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=300)
            headers = {"X-Mcube-Token": token, "Origin": f"http://127.0.0.1:{port}"}
            if body is not None:
                headers["Content-Type"] = "application/json"
            conn.request(method, path, body=body, headers=headers)
            r = conn.getresponse()
            data = r.read()
            answers.append((path, r.status, str(r.getheaders()).encode() + b"\n" + data))
            conn.close()
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    return answers, url + "\n" + out, err


@pytest.mark.slow
def test_view_page_api_logs_and_exports(phi, tmp_path):
    """Every byte `mcube view` serves, prints or writes, for the marked CT, SEG and RTSTRUCT."""
    ct_calls = [("GET", p, None) for p in (
        "/static/view.js", "/static/view.css", "/api/info", "/api/surface?iso=300&detail=full",
        "/api/surface?iso=300&detail=coarse", "/api/figures?iso=300&detail=full", "/api/slice?plane=axial",
        "/api/slice?plane=coronal&position=0.3", "/api/surface?iso=9000", "/api/labels")]
    ct_calls.append(("POST", "/api/export", json.dumps({"iso": 300, "preset": "bone", "format": "3mf"}).encode()))
    label_calls = [("GET", p, None) for p in ("/api/info", "/api/labels", "/api/label-figures")]
    label_calls.append(("POST", "/api/export", json.dumps({"labels": [1, 2], "format": "glb"}).encode()))
    sessions = {"ct": ([phi["ct"]], ct_calls), "seg": ([phi["seg"]], label_calls),
                "rt": ([phi["rt"], "--reference", phi["ct"]], label_calls)}
    for name, (args, calls) in sessions.items():
        out = tmp_path / name
        out.mkdir()
        answers, stdout, stderr = _view_session(args, out, calls)
        statuses = {path: status for path, status, _ in answers}
        assert statuses["/api/info"] == 200 and statuses["/api/export"] == 200, (name, statuses, stderr)
        assert statuses.get("/api/labels", 200) == (400 if name == "ct" else 200) and statuses["/"] == 200
        found = leaks_in("stdout", stdout.encode()) + leaks_in("stderr", stderr.encode())
        for path, _, data in answers:
            found += leaks_in(f"{name} {path}", data)
        for f in sorted(out.rglob("*")):
            found += leaks_in(f"name of {f}", str(f.relative_to(out)).encode())
            if f.is_file():
                found += leaks_in(str(f), f.read_bytes())
        assert [f for f in out.rglob("*") if f.is_file()], f"{name}: the export wrote nothing"
        assert not found, f"{name}: patient identifiers leaked:\n" + "\n".join(found[:20])
