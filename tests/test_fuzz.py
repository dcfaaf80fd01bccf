"""Byte-level fuzzing of every reader (issue 7).

Seeds are small valid files - generated here (so the test runs without
../shared/data) plus a few real ones from ../shared/data when present: DICOM
slices (single- and multi-frame, among good companions), NIfTI (.nii and
.nii.gz), NRRD, MetaImage, DICOM SEG, RTSTRUCT, and STL/PLY/OBJ/3MF/GLB
meshes. Each is mutated (bit flips, "interesting" integers written into
header fields, chunks deleted/duplicated/inserted, truncation, number tokens
replaced in text formats) and fed to :func:`mcube.io.load.load_volume` or
:func:`mcube.io.mesh_read.read_mesh`.

The only outcomes allowed are a well-formed result (3-D volume with a finite,
invertible affine; mesh with finite vertices and in-range faces) or an
:class:`~mcube.errors.McubeError`. Any other exception, or a reader taking
longer than ``TIME_LIMIT_S``, is a bug. Mutations are drawn from
``random.Random(f"{seed}:{i}")``, so every failure report names an input that
can be rebuilt exactly (:func:`mutated`). ``benchmarks/fuzz_long.py`` runs the
same harness with a larger budget.
"""
from __future__ import annotations

import contextlib
import gzip
import random
import re
import shutil
import signal
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"

#: Examples per seed in the test (benchmarks/fuzz_long.py passes more).
EXAMPLES = 40
#: Wall-clock limit for one reader call; a mutated header must not make a reader hang.
TIME_LIMIT_S = 20.0
#: Fork per input of native-code readers (ITK) where possible, so a segfault is a reported
#: failure rather than the end of the test run (forking costs ~30 ms, 10x a read).
CAN_FORK = hasattr(__import__("os"), "fork")

INTERESTING = [0, 1, 2, 0x7F, 0x80, 0xFF, 0x100, 0x7FFF, 0x8000, 0xFFFF, 0x10000, 0x7FFFFFFF, 0x80000000,
               0xFFFFFFFF, 0xFFFFFFFE, 3, 4, 8, 16, 352, 1024, 65535 * 3]
WEIRD_NUMBERS = [b"nan", b"inf", b"-inf", b"1e309", b"-1", b"0", b"99999999999", b"1e-320", b"-0", b"abc", b"",
                 b"4294967296", b"3.5", b"1,2"]


# ---------------------------------------------------------------------------
# seeds
# ---------------------------------------------------------------------------
@dataclass
class Seed:
    """A valid input and how to feed a mutated copy of it to a reader.

    ``name`` is the file name the mutated bytes get (its extension picks the
    reader); ``companions`` are unchanged files written beside it (the other
    slices of a series); ``folder=True`` loads the folder rather than the
    file; ``kwargs`` go to the reader (e.g. an RTSTRUCT's reference).
    """

    label: str
    name: str
    data: bytes
    kind: str = "volume"  # "volume" | "mesh"
    companions: dict[str, bytes] = field(default_factory=dict)
    folder: bool = False
    kwargs: dict = field(default_factory=dict)
    text: bool = False  # also mutate number tokens
    native: bool = False  # read by native (C++) code that could crash: fuzz it in a forked child


def _ball(shape, radius, inside=1.0, outside=0.0):
    c = (np.asarray(shape) - 1) / 2
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    r = np.sqrt((i - c[0]) ** 2 + (j - c[1]) ** 2 + (k - c[2]) ** 2)
    return np.where(r < radius, inside, outside)


def _octahedron():
    from mcube.model import Mesh

    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float) * 7.5
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return Mesh(v + [3.25, -1.5, 40.0], f, name="octa", color=(200, 40, 10))


def generated_seeds(tmp: Path) -> list[Seed]:
    """Valid small files of every format, written by mcube's own writers or the factories."""
    import nibabel as nib
    import SimpleITK as sitk

    import dicom_factory as fac
    from mcube.io.mesh_write import write_mesh
    from phantoms import make_affine, rotation

    tmp.mkdir(parents=True, exist_ok=True)
    seeds: list[Seed] = []

    # DICOM: a 4-slice oblique series; the fuzzed file is one slice among good ones.
    aff = make_affine((0.9, 0.8, 2.0), (-10.0, 5.0, 30.0), rotation(5, 10, 15))
    files = fac.write_series(tmp / "ct", _ball((10, 9, 4), 3.5, 900, -900), aff, shuffle_names=False)
    raw = {f.name: f.read_bytes() for f in files}
    first = files[1].name
    seeds.append(Seed("dicom-slice", first, raw[first], companions={k: v for k, v in raw.items() if k != first},
                      folder=True))
    files_i = fac.write_series(tmp / "ct_impl", _ball((8, 8, 3), 2.5, 500, -500), aff, shuffle_names=False,
                               transfer_syntax=pydicom_uid("ImplicitVRLittleEndian"))
    seeds.append(Seed("dicom-implicit-file", files_i[0].name + ".dcm", files_i[0].read_bytes(),
                      companions={f.name + ".dcm": f.read_bytes() for f in files_i[1:]}))
    mf = fac.write_multiframe(tmp / "mf.dcm", _ball((8, 7, 4), 2.5, 700, -700), aff)
    seeds.append(Seed("dicom-multiframe", "mf.dcm", mf.read_bytes()))

    # NIfTI: plain and gzipped, float with scaling fields in play.
    vol = _ball((9, 8, 7), 3.0, 2.0, -1.0).astype(np.float32)
    img = nib.Nifti1Image(vol, make_affine((1.0, 1.5, 2.0), (3.0, -4.0, 5.0), rotation(0, 0, 20)))
    img.to_filename(str(tmp / "v.nii"))
    seeds.append(Seed("nifti", "v.nii", (tmp / "v.nii").read_bytes()))
    seeds.append(Seed("nifti-gz", "v.nii.gz", gzip.compress((tmp / "v.nii").read_bytes(), mtime=0)))
    lab = nib.Nifti1Image(_ball((8, 8, 8), 3.0, 3, 0).astype(np.uint8), np.eye(4))
    lab.header.set_intent("label")
    lab.to_filename(str(tmp / "lab.nii"))
    seeds.append(Seed("nifti-labels-noext", "labels_noext", (tmp / "lab.nii").read_bytes()))

    # NRRD (attached, raw and gzip encodings) and MetaImage.
    im = sitk.GetImageFromArray(_ball((7, 8, 9), 3.0, 100, 0).astype(np.int16))
    im.SetSpacing((0.5, 0.75, 1.5))
    im.SetOrigin((1.0, 2.0, 3.0))
    sitk.WriteImage(im, str(tmp / "v.nrrd"), useCompression=False)
    seeds.append(Seed("nrrd", "v.nrrd", (tmp / "v.nrrd").read_bytes(), text=True, native=True))
    sitk.WriteImage(im, str(tmp / "vz.nrrd"), useCompression=True)
    seeds.append(Seed("nrrd-gzip", "vz.nrrd", (tmp / "vz.nrrd").read_bytes(), native=True))
    sitk.WriteImage(im, str(tmp / "v.mha"), useCompression=False)
    seeds.append(Seed("mha", "v.mha", (tmp / "v.mha").read_bytes(), text=True, native=True))

    # DICOM SEG (highdicom) on its own source series; RTSTRUCT against a loaded reference.
    seeds.append(_seg_seed(tmp, aff))
    seeds.append(_rtstruct_seed(tmp, aff))

    # Meshes through mcube's writers.
    m = _octahedron()
    for ext in (".stl", ".ply", ".obj", ".3mf", ".glb"):
        p = write_mesh(m, tmp / f"m{ext}")
        seeds.append(Seed(f"mesh{ext}", f"m{ext}", Path(p).read_bytes(), kind="mesh", text=ext == ".obj"))
    seeds.append(Seed("mesh.stl-ascii", "a.stl", _ascii_stl(m), kind="mesh", text=True))
    seeds.append(Seed("mesh.ply-ascii", "a.ply", _ascii_ply(m), kind="mesh", text=True))
    return seeds


def pydicom_uid(name: str) -> str:
    import pydicom.uid

    return getattr(pydicom.uid, name)


def _seg_seed(tmp: Path, aff) -> Seed:
    import highdicom as hd
    import pydicom
    from pydicom.uid import generate_uid

    import dicom_factory as fac

    files = fac.write_series(tmp / "seg_src", np.zeros((10, 9, 3)), aff, shuffle_names=False)
    sources = []
    for f in files:
        ds = pydicom.dcmread(f)
        for key in ("PatientSex", "StudyTime", "StudyID", "PatientBirthDate", "AccessionNumber",
                    "ReferringPhysicianName"):
            if key not in ds:
                setattr(ds, key, "")
        sources.append(ds)
    mask = np.zeros((3, 9, 10), np.uint8)  # (frames, rows, cols)
    mask[0:2, 2:6, 3:8] = 1
    mask[1:3, 5:8, 1:4] = 2
    desc = [hd.seg.SegmentDescription(
        segment_number=n, segment_label=f"seg{n}",
        segmented_property_category=hd.sr.CodedConcept("85756007", "SCT", "Tissue"),
        segmented_property_type=hd.sr.CodedConcept("10200004", "SCT", "Liver"), algorithm_type="MANUAL")
        for n in (1, 2)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # highdicom questions the factory's one-part PatientName
        seg = hd.seg.Segmentation(
            source_images=sources, pixel_array=mask, segmentation_type=hd.seg.SegmentationTypeValues.BINARY,
            segment_descriptions=desc, series_instance_uid=generate_uid(), series_number=5,
            sop_instance_uid=generate_uid(), instance_number=1, manufacturer="mcube-test",
            manufacturer_model_name="t", software_versions="1", device_serial_number="1")
    seg.save_as(tmp / "seg.dcm")
    return Seed("dicom-seg", "seg.dcm", (tmp / "seg.dcm").read_bytes())


def _rtstruct_seed(tmp: Path, aff) -> Seed:
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence as Seq
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    import dicom_factory as fac
    from mcube.io.load import load_volume

    for_uid = generate_uid()
    files = fac.write_series(tmp / "rt_ref", np.zeros((12, 11, 4)), aff, shuffle_names=False,
                             frame_of_reference_uid=for_uid)
    sops = [str(pydicom.dcmread(f, stop_before_pixels=True).SOPInstanceUID) for f in files]
    ref = load_volume(tmp / "rt_ref")
    ds = Dataset()
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.481.3"
    ds.SOPInstanceUID = generate_uid()
    ds.Modality = "RTSTRUCT"
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.StructureSetLabel = "fuzz"
    fr = Dataset()
    fr.FrameOfReferenceUID = for_uid
    ds.ReferencedFrameOfReferenceSequence = Seq([fr])
    ssroi, roic = [], []
    for number, center, radius in ((1, (5.0, 5.0), 3.2), (4, (8.0, 7.0), 2.1)):
        s = Dataset()
        s.ROINumber, s.ROIName, s.ReferencedFrameOfReferenceUID = number, f"roi{number}", for_uid
        ssroi.append(s)
        c = Dataset()
        c.ReferencedROINumber = number
        c.ROIDisplayColor = [255, 0, number]
        items = []
        for k in (1, 2):
            a = np.linspace(0, 2 * np.pi, 9, endpoint=False)
            ijk = np.column_stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a), np.full(9, k)])
            xyz = ijk @ aff[:3, :3].T + aff[:3, 3]
            it = Dataset()
            it.ContourGeometricType = "CLOSED_PLANAR"
            it.NumberOfContourPoints = 9
            it.ContourData = [f"{v:.4f}" for v in xyz.ravel()]
            img = Dataset()
            img.ReferencedSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
            img.ReferencedSOPInstanceUID = sops[k]
            it.ContourImageSequence = Seq([img])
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
    ds.save_as(tmp / "rt.dcm", enforce_file_format=True)
    return Seed("rtstruct", "rt.dcm", (tmp / "rt.dcm").read_bytes(), kwargs={"reference": ref})


def _ascii_stl(m) -> bytes:
    lines = ["solid octa"]
    for f in m.faces:
        lines.append("  facet normal 0 0 0\n    outer loop")
        lines += [f"      vertex {x:.6g} {y:.6g} {z:.6g}" for x, y, z in m.vertices[f]]
        lines.append("    endloop\n  endfacet")
    lines.append("endsolid octa\n")
    return "\n".join(lines).encode()


def _ascii_ply(m) -> bytes:
    head = (f"ply\nformat ascii 1.0\nelement vertex {m.n_vertices}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {m.n_faces}\nproperty list uchar int vertex_indices\nend_header\n")
    body = "".join(f"{x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in m.vertices)
    body += "".join(f"3 {a} {b} {c}\n" for a, b, c in m.faces)
    return (head + body).encode()


def shared_seeds() -> list[Seed]:
    """Small real files from ../shared/data (none when it is absent)."""
    from mcube.io.load import load_volume

    if not SHARED.is_dir():
        return []
    seeds = []

    def add(label, rel, **kw):
        p = SHARED / rel
        if p.is_file():
            seeds.append(Seed(label, p.name if "." in p.name else p.name + ".dcm", p.read_bytes(), **kw))

    img = SHARED / "dcmqi" / "segmentations" / "23x38x3" / "image"
    if img.is_dir():
        files = sorted(img.iterdir())
        seeds.append(Seed("real-dicom-slice", files[1].name, files[1].read_bytes(),
                          companions={f.name: f.read_bytes() for f in files if f != files[1]}, folder=True))
    add("real-dicom-multiframe", "dcmqi/segmentations/23x38x3/multiframe/mf.dcm")
    add("real-dicom-ibsi", "ibsi-digital-phantom/dicom/image/phantom.dcm")
    add("real-seg", "dcmqi/segmentations/23x38x3/seg/label.seg")  # no .dcm: recognised by its bytes
    add("real-seg-ibsi", "ibsi-digital-phantom/dicom/mask/mask.dcm")
    add("real-nifti-gz", "ibsi-digital-phantom/nifti/mask/mask.nii.gz")
    add("real-nifti-labels", "totalsegmentator/example_seg_fast.nii.gz")
    add("real-nrrd", "pyradiomics/breast1_label.nrrd", native=True)
    add("real-nrrd-gz", "dcmqi/segmentations/23x38x3/nrrd/label.nrrd", native=True)
    rt = SHARED / "rtutils" / "mock_data"
    if (rt / "rt.dcm").is_file():
        try:
            ref = load_volume(rt)  # the two CT slices of the mock data
        except Exception:  # noqa: BLE001 - no usable reference: fuzz without it
            ref = None
        if ref is not None:
            seeds.append(Seed("real-rtstruct", "rt.dcm", (rt / "rt.dcm").read_bytes(), kwargs={"reference": ref}))
    return seeds


# ---------------------------------------------------------------------------
# mutation
# ---------------------------------------------------------------------------
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _position(rng: random.Random, n: int) -> int:
    # Headers are where parsers decide things: bias 3/4 of the edits to the first 1.5 KB.
    if n <= 1:
        return 0
    return rng.randrange(min(n, 1536)) if rng.random() < 0.75 else rng.randrange(n)


def mutate(data: bytes, rng: random.Random, text: bool = False) -> bytes:
    """One to four random edits of ``data``."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        n = len(b)
        op = rng.randrange(9 if text else 8)
        if n == 0:
            b += bytes(rng.randrange(256) for _ in range(8))
            continue
        pos = _position(rng, n)
        if op == 0:  # flip bits
            for _ in range(rng.randint(1, 8)):
                i = _position(rng, n)
                b[i] ^= 1 << rng.randrange(8)
        elif op == 1:  # one byte
            b[pos] = rng.choice([0, 0xFF, 0x7F, 0x80, rng.randrange(256)])
        elif op in (2, 3):  # an integer field
            width = rng.choice([2, 4, 4, 8])
            value = rng.choice(INTERESTING) * rng.choice([1, 1, -1])
            endian = rng.choice(["little", "big"]) if op == 3 else "little"
            chunk = (value % (1 << (8 * width))).to_bytes(width, endian)
            b[pos:pos + width] = chunk
        elif op == 4:  # delete a chunk
            del b[pos:pos + rng.randint(1, max(1, min(64, n // 4)))]
        elif op == 5:  # duplicate a chunk
            ln = rng.randint(1, max(1, min(256, n // 4)))
            b[pos:pos] = b[pos:pos + ln]
        elif op == 6:  # insert random bytes
            b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 32)))
        elif op == 7:  # truncate
            del b[rng.randrange(n):]
        else:  # text formats: replace a number token
            spans = [m.span() for m in _NUMBER.finditer(bytes(b[: 1 << 16]))]
            if spans:
                s, e = rng.choice(spans)
                b[s:e] = rng.choice(WEIRD_NUMBERS)
    return bytes(b)


def mutated(seed: Seed, i: int) -> bytes:
    """The ``i``-th mutated input of ``seed`` (deterministic)."""
    rng = random.Random(f"{seed.label}:{i}")
    data = mutate(seed.data, rng, seed.text)
    if seed.name.endswith(".gz") and rng.random() < 0.7:
        # Mutating compressed bytes mostly tests zlib's CRC: mutate the payload too.
        data = gzip.compress(mutate(gzip.decompress(seed.data), rng, seed.text), mtime=0)
    return data


# ---------------------------------------------------------------------------
# running one input
# ---------------------------------------------------------------------------
class _Timeout(BaseException):
    """Raised by the alarm when a reader overruns TIME_LIMIT_S (BaseException: not caught as an error)."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    def fire(signum, frame):
        raise _Timeout()

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _check_volume(v) -> None:
    from mcube.model import Volume

    assert isinstance(v, Volume), type(v)
    assert v.data.ndim == 3 and v.data.size > 0, v.data.shape
    assert np.all(np.isfinite(v.affine)), v.affine
    assert abs(np.linalg.det(v.affine[:3, :3])) > 0, v.affine
    if np.issubdtype(v.data.dtype, np.floating):
        assert np.isfinite(v.data).all(), "non-finite voxels left in a loaded volume"


def _check_mesh(m) -> None:
    from mcube.model import Mesh

    assert isinstance(m, Mesh), type(m)
    assert m.vertices.ndim == 2 and m.vertices.shape[1] == 3, m.vertices.shape
    assert m.faces.ndim == 2 and m.faces.shape[1] == 3, m.faces.shape
    assert np.isfinite(m.vertices).all(), "non-finite vertex coordinates"
    if m.faces.size:
        assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices), "face index out of range"


def feed(seed: Seed, data: bytes, work: Path) -> str:
    """Write ``data`` as ``seed`` describes and read it.

    Returns "ok", "ok-warned" (a volume whose loader recorded warnings, e.g.
    a corrupt slice skipped) or ``"<McubeError class>|<message shape>"`` (the
    message without names and numbers: which check refused the input).

    Anything else propagates (the caller records it as a bug).
    """
    from mcube.errors import McubeError
    from mcube.io.load import load_volume
    from mcube.io.mesh_read import read_mesh

    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for name, content in seed.companions.items():
        (work / name).write_bytes(content)
    target = work / seed.name
    target.write_bytes(data)
    try:
        with _time_limit(TIME_LIMIT_S), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if seed.kind == "mesh":
                result = read_mesh(target)
                for m in result if isinstance(result, list) else [result]:
                    _check_mesh(m)
            else:
                result = load_volume(work if seed.folder else target, **seed.kwargs)
                for v in result if isinstance(result, list) else [result]:
                    _check_volume(v)
                if any(v.meta.get("warnings") for v in (result if isinstance(result, list) else [result])):
                    return "ok-warned"
    except McubeError as exc:
        shape = re.sub(r"\d+", "#", str(exc).replace(str(target), "").replace(str(work), "").replace(seed.name, ""))
        return f"{type(exc).__name__}|{shape[:60]}"
    return "ok"


def feed_isolated(seed: Seed, data: bytes, work: Path) -> str:
    """:func:`feed` in a forked child, so a crash in native code (a segfault in
    a C++ reader) is reported as a failure instead of killing the test run.

    The child sends back "ok", an McubeError class name, or "!" plus the
    description of any other outcome; the parent kills it after
    ``TIME_LIMIT_S`` plus a margin if it hangs where Python's alarm cannot
    interrupt (inside native code).
    """
    import os
    import select

    import gc

    gc.freeze()  # the child's collector then leaves the parent's objects (and their pages) alone
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        os.close(rfd)
        try:
            try:
                msg = feed(seed, data, work)
            except _Timeout:
                msg = f"!took longer than {TIME_LIMIT_S:g} s"
            except AssertionError as exc:
                msg = f"!malformed result: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
            except BaseException as exc:  # noqa: BLE001
                text = str(exc).splitlines()[0][:200] if str(exc).strip() else ""
                msg = f"!{type(exc).__name__}: {text}"
            os.write(wfd, msg.encode("utf-8", "replace"))
        finally:
            os._exit(0)
    os.close(wfd)
    chunks = []
    deadline = time.monotonic() + TIME_LIMIT_S + 10
    while True:
        ready, _, _ = select.select([rfd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            os.kill(pid, signal.SIGKILL)
            chunks = [b"!hung in native code (killed)"]
            break
        chunk = os.read(rfd, 4096)
        if not chunk:
            break
        chunks.append(chunk)
    os.close(rfd)
    _, status = os.waitpid(pid, 0)
    msg = b"".join(chunks).decode("utf-8", "replace")
    if os.WIFSIGNALED(status) and not msg:
        msg = f"!crashed with signal {os.WTERMSIG(status)} ({signal.Signals(os.WTERMSIG(status)).name})"
    return msg or "!child exited without an answer"


@dataclass
class Failure:
    seed: str
    index: int
    error: str

    def __str__(self) -> str:
        return f"{self.seed} #{self.index}: {self.error}  (rebuild: mutated(seed, {self.index}))"


def fuzz(seeds: list[Seed], examples: int, work: Path, *, start: int = 0, isolate: bool | None = None,
         progress: Callable[[str, dict], None] | None = None) -> tuple[list[Failure], dict[str, dict]]:
    """Run ``examples`` mutations of every seed; returns failures and outcome counts per seed.

    ``isolate`` runs each input in a forked child (see :func:`feed_isolated`);
    None (default) does so for ``Seed.native`` seeds only.
    """
    failures: list[Failure] = []
    stats: dict[str, dict] = {}
    for seed in seeds:
        counts: dict[str, int] = {}
        shapes: set[str] = set()
        # The unmutated seed must load: otherwise every mutation tests nothing.
        outcome = feed(seed, seed.data, work / "w")
        assert outcome.startswith("ok"), f"seed {seed.label} does not load: {outcome}"
        for i in range(start, start + examples):
            t0 = time.perf_counter()
            try:
                if CAN_FORK and (seed.native if isolate is None else isolate):
                    outcome = feed_isolated(seed, mutated(seed, i), work / "w")
                    if outcome.startswith("!"):
                        failures.append(Failure(seed.label, i, outcome[1:]))
                        outcome = outcome[1:].split(":")[0][:40]
                else:
                    outcome = feed(seed, mutated(seed, i), work / "w")
            except _Timeout:
                outcome = "TIMEOUT"
                failures.append(Failure(seed.label, i, f"took longer than {TIME_LIMIT_S:g} s"))
            except AssertionError as exc:
                outcome = "BAD-RESULT"
                failures.append(Failure(seed.label, i, f"malformed result: {str(exc).splitlines()[0][:200]}"))
            except Exception as exc:  # noqa: BLE001 - exactly what we are looking for
                outcome = type(exc).__name__
                failures.append(Failure(seed.label, i, f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"))
            outcome, _, shape = outcome.partition("|")
            counts[outcome] = counts.get(outcome, 0) + 1
            shapes.add(outcome + shape)
            counts["_max_s"] = max(counts.get("_max_s", 0.0), round(time.perf_counter() - t0, 3))
        counts["_paths"] = len(shapes)
        stats[seed.label] = counts
        if progress:
            progress(seed.label, counts)
    return failures, stats


# ---------------------------------------------------------------------------
# the tests
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, Seed]:
    all_seeds = generated_seeds(tmp_path_factory.mktemp("seeds")) + shared_seeds()
    return {s.label: s for s in all_seeds}


def test_mutation_is_deterministic(seeds):
    s = seeds["nifti"]
    assert mutated(s, 3) == mutated(s, 3)
    assert len({mutated(s, i) for i in range(20)}) == 20
    assert all(mutated(s, i) != s.data for i in range(20))


VOLUME_SEEDS = ["dicom-slice", "dicom-implicit-file", "dicom-multiframe", "nifti", "nifti-gz",
                "nifti-labels-noext", "nrrd", "nrrd-gzip", "mha", "dicom-seg", "rtstruct"]
MESH_SEEDS = ["mesh.stl", "mesh.stl-ascii", "mesh.ply", "mesh.ply-ascii", "mesh.obj", "mesh.3mf", "mesh.glb"]
REAL_SEEDS = ["real-dicom-slice", "real-dicom-multiframe", "real-dicom-ibsi", "real-seg", "real-seg-ibsi",
              "real-nifti-gz", "real-nifti-labels", "real-nrrd", "real-nrrd-gz", "real-rtstruct"]


def _assert_no_failures(seed_labels, seeds, tmp_path, examples):
    chosen = [seeds[s] for s in seed_labels]
    failures, stats = fuzz(chosen, examples, tmp_path)
    assert not failures, "\n".join(map(str, failures[:15])) + f"\n({len(failures)} failures)"
    for label, counts in stats.items():
        # Mutations that all end the same way (every one refused by the same
        # check, or every one ignored) test one path only.
        assert counts["_paths"] >= 2, (label, counts)


@pytest.mark.slow
@pytest.mark.parametrize("label", VOLUME_SEEDS)
def test_fuzz_volume_readers(seeds, tmp_path, label):
    _assert_no_failures([label], seeds, tmp_path, EXAMPLES)


@pytest.mark.parametrize("label", MESH_SEEDS)
def test_fuzz_mesh_readers(seeds, tmp_path, label):
    _assert_no_failures([label], seeds, tmp_path, EXAMPLES)


@pytest.mark.shared
@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data is absent")
@pytest.mark.parametrize("label", REAL_SEEDS)
def test_fuzz_real_files(seeds, tmp_path, label):
    if label not in seeds:
        pytest.skip(f"{label}: file not in ../shared/data")
    _assert_no_failures([label], seeds, tmp_path, EXAMPLES // 2)


#: Inputs that once escaped as a bug, kept as regressions (seed, index): an MHA whose NDims
#: of 2**32 segfaulted ITK; an unknown VR raised from pydicom's lazy decoding in the DICOM
#: scan; a file meta UID that is not a transfer syntax; an RTSTRUCT sequence item cut short
#: (OSError); "nan" coordinates in an ASCII PLY; SEGs that made highdicom raise
#: BytesLengthException, AttributeError, IndexError and ValueError.
REGRESSIONS = [("mha", 62), ("dicom-slice", 0), ("dicom-implicit-file", 35), ("rtstruct", 6),
               ("rtstruct", 77), ("mesh.ply-ascii", 22), ("dicom-seg", 16), ("dicom-seg", 119),
               ("dicom-seg", 137), ("dicom-seg", 519)]


def test_regressions(seeds, tmp_path):
    failures = []
    for label, index in REGRESSIONS:
        found, _ = fuzz([seeds[label]], 1, tmp_path, start=index)
        failures += found
    assert not failures, "\n".join(map(str, failures))
