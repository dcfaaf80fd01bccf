"""Find the cases of a batch under a root folder, from headers only.

A *case* is one DICOM image series (grouped by SeriesInstanceUID however its
files are nested) or one NIfTI/NRRD/MHA file. RTSTRUCT, SEG and other
non-image DICOM objects are not cases: in a patient folder holding a CT and
its structure set, the CT is the case.

Case ids come from relative paths only - never from anything inside the
files - so they cannot leak patient identifiers that the folder names do not
already hold: ``patient01/ct`` (a series in that folder), ``patient02/seg``
(``patient02/seg.nii.gz``). When one folder holds several image series,
each id gets a suffix made from a hash of its SeriesInstanceUID
(``patient03/mixed-1a2b3c4d``): short, stable across runs, and not the UID.
"""
from __future__ import annotations

import hashlib
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputNotFoundError, UsageError
from ..io.atomic import TMP_PREFIX
from ..io.common import BASE_BYTES, WORK_BYTES_PER_VOXEL

log = logging.getLogger("mcube")

#: File-name endings of single-file volumes that are cases on their own
#: (longest first, so ``.nii.gz`` wins over ``.gz``).
VOLUME_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd")



@dataclass
class Case:
    """One unit of batch work.

    Attributes
    ----------
    case_id : str
        Relative, ``/``-separated id; also the output sub-folder.
    input : Path
        What to load: the file, or the folder of a DICOM series.
    rel_input : str
        ``input`` relative to the batch root (``.`` for the root itself).
    fmt : {"dicom", "nifti", "nrrd", "mha"}
    series_uid : str or None
        The series to load when ``input`` holds more than one image series
        (otherwise None, and the loader finds the only one).
    n_files : int
    voxels : int or None
        From the header; None when the header could not be read (the case
        then runs and fails in the loader with the loader's own message).
    bytes_per_voxel : int
    """

    case_id: str
    input: Path
    rel_input: str
    fmt: str
    series_uid: str | None = None
    n_files: int = 1
    voxels: int | None = None
    bytes_per_voxel: int = 2
    files: list[Path] = field(default_factory=list, repr=False)

    @property
    def est_bytes(self) -> int | None:
        """Estimated peak memory of the case (None when unknown)."""
        if self.voxels is None:
            return None
        return int(self.voxels * (self.bytes_per_voxel + WORK_BYTES_PER_VOXEL) + BASE_BYTES)


@dataclass
class Discovery:
    """Everything found under a root."""

    root: Path
    cases: list[Case]
    n_non_image: int = 0  # RTSTRUCT, SEG, ... found beside the images
    n_unreadable: int = 0  # look like DICOM, header unparsable
    n_filtered: int = 0  # cases dropped by --pattern


def volume_suffix(name: str) -> str | None:
    """The volume suffix ``name`` ends with (case-insensitive), or None."""
    low = name.lower()
    return next((s for s in VOLUME_SUFFIXES if low.endswith(s)), None)


def glob_regex(pattern: str) -> re.Pattern:
    """Compile a glob relative to the root into a regex on ``/`` paths.

    ``*`` and ``?`` stay within one path component, ``[...]`` is a
    character class and ``**`` spans any number of components (zero
    included), as in :meth:`pathlib.Path.glob`.
    """
    parts = [p for p in pattern.replace("\\", "/").strip("/").split("/") if p not in ("", ".")]
    if not parts:
        raise UsageError(f"--pattern {pattern!r} is empty; give a glob relative to ROOT, e.g. '*/seg.nii.gz'")
    rx = ""
    for n, part in enumerate(parts):
        last = n == len(parts) - 1
        if part == "**":
            rx += ".*" if last else "(?:.*/)?"
        else:
            rx += _segment_regex(part) + ("" if last else "/")
    return re.compile(rx + r"\Z")


def _segment_regex(seg: str) -> str:
    out, i = [], 0
    while i < len(seg):
        c = seg[i]
        close = -1
        if c == "[":
            # "[]..." and "[!]...": a leading "]" is part of the class, as in fnmatch
            close = seg.find("]", i + (3 if seg[i + 1 : i + 2] == "!" else 2))
        if c == "*":
            out.append("[^/]*")
        elif c == "?":
            out.append("[^/]")
        elif close > 0:
            body = seg[i + 1 : close]
            if body.startswith("!"):
                body = "^" + body[1:]
            out.append("[" + body.replace("\\", "\\\\") + "]")
            i = close
        else:
            out.append(re.escape(c))
        i += 1
    return "".join(out)


def _selected(case: Case, rx: re.Pattern) -> bool:
    """A case matches when its input, a folder above it, or one of its files does."""
    if case.rel_input == ".":
        candidates = []
    else:
        parts = case.rel_input.split("/")
        candidates = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    if case.fmt == "dicom":
        prefix = "" if case.rel_input == "." else case.rel_input + "/"
        candidates += [prefix + f for f in (_rel(p, case.input) for p in case.files) if f]
    return any(rx.match(c) for c in candidates)


def _rel(path: Path, base: Path) -> str | None:
    try:
        rel = Path(os.path.relpath(path, base))
    except ValueError:
        return None
    return None if str(rel).startswith("..") else rel.as_posix()


def series_suffix(series_uid: str) -> str:
    """Short stable tag of a series: 8 hex digits of SHA-256 of its UID."""
    return hashlib.sha256(series_uid.encode("utf-8")).hexdigest()[:8]


def _walk(root: Path, exclude: list[Path]):
    """(folder, file names) for every folder under root, following links once."""
    seen: set[str] = set()
    excluded = {os.path.realpath(p) for p in exclude}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen or real in excluded:
            dirnames[:] = []  # a link cycle, or the batch's own output folder
            continue
        seen.add(real)
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        yield Path(dirpath), sorted(f for f in filenames if not f.startswith("."))


def discover_cases(root: str | os.PathLike, pattern: str | None = None, *,
                   exclude: list[Path] | tuple = ()) -> Discovery:
    """List the cases under ``root``.

    Parameters
    ----------
    root : path
        Folder to search (recursively, following symbolic links).
    pattern : str, optional
        Glob relative to ``root`` (``*/seg.nii.gz``, ``patient0*``,
        ``**/ct``); a case is kept when its input path, a folder above it or
        one of its DICOM files matches.
    exclude : list of Path
        Folders not searched (the batch's output folder, when inside root).

    Returns
    -------
    Discovery
        Cases sorted by id.

    Raises
    ------
    InputNotFoundError
        ``root`` does not exist.
    UsageError
        ``root`` is a file.
    """
    from ..io.dicom_scan import scan_dicom

    root = Path(root)
    if not root.exists():
        raise InputNotFoundError(f"{root} does not exist")
    if not root.is_dir():
        raise UsageError(f"{root} is a file; `mcube batch` takes a folder of cases (use `mcube extract` for one file)")
    root = root.absolute()
    file_cases: list[Case] = []
    series: dict[str, dict] = {}
    n_non_image = n_unreadable = 0
    for folder, names in _walk(root, list(exclude)):
        others = False
        for name in names:
            if name.startswith(TMP_PREFIX):
                continue
            suffix = volume_suffix(name)
            if suffix is None:
                others = True
                continue
            path = folder / name
            rel = path.relative_to(root).as_posix()
            voxels, bpv = _header_size(path, suffix)
            file_cases.append(Case(
                case_id=rel[: -len(suffix)] if len(rel) > len(suffix) else rel,
                input=path, rel_input=rel, fmt=_fmt(suffix), voxels=voxels, bytes_per_voxel=bpv,
                files=[path],
            ))
        if not others:
            continue
        try:
            scan = scan_dicom(folder, recursive=False)
        except Exception as exc:  # noqa: BLE001 - an unlistable folder is skipped, not fatal
            log.warning("skipped folder %s: %s", _rel(folder, root), exc)
            continue
        n_non_image += len(scan.non_image)
        n_unreadable += len(scan.unreadable)
        for s in scan.series:
            series.setdefault(s.series_uid, []).append({
                "files": list(s.files), "rows": s.rows, "cols": s.cols, "slices": s.n_slices,
                "sops": [h.sop_instance_uid for h in s.headers],
            })

    dicom_cases = _dicom_cases(root, series)
    cases = _unique_ids(dicom_cases + file_cases)
    n_all = len(cases)
    if pattern:
        rx = glob_regex(pattern)
        cases = [c for c in cases if _selected(c, rx)]
    cases.sort(key=lambda c: c.case_id)
    return Discovery(root=root, cases=cases, n_non_image=n_non_image, n_unreadable=n_unreadable,
                     n_filtered=n_all - len(cases))


def _series_groups(series: dict[str, list[dict]]) -> list[tuple[str, dict]]:
    """One (uid, files...) group per case.

    A series whose files are spread over several folders is one case, unless
    the folders hold the *same* instances (equal SOPInstanceUIDs): then they
    are copies of one series, and each copy is a case of its own.
    """
    groups = []
    for uid, parts in series.items():
        sops = [sop for part in parts for sop in part["sops"] if sop]
        if len(parts) > 1 and len(set(sops)) < len(sops):
            groups += [(uid, part) for part in parts]
            continue
        merged = {"files": [f for part in parts for f in part["files"]], "rows": parts[0]["rows"],
                  "cols": parts[0]["cols"], "slices": sum(part["slices"] for part in parts)}
        groups.append((uid, merged))
    return groups


def _dicom_cases(root: Path, series: dict[str, list[dict]]) -> list[Case]:
    groups = _series_groups(series)
    folders = [Path(os.path.commonpath([str(f.parent) for f in g["files"]])) for _, g in groups]
    per_folder: dict[Path, int] = {}
    for folder in folders:
        per_folder[folder] = per_folder.get(folder, 0) + 1
    cases = []
    for n, ((uid, g), folder) in enumerate(zip(groups, folders)):
        rel = folder.relative_to(root).as_posix()
        base = (root.name or "series") if rel == "." else rel
        if per_folder[folder] > 1:
            base = f"{base}-{series_suffix(uid)}"
        # The loader searches the folder recursively: name the series whenever
        # another image series lives at or below it.
        crowded = any(
            m != n and other_uid != uid and any(_rel(f, folder) for f in other["files"])
            for m, (other_uid, other) in enumerate(groups)
        )
        voxels = g["rows"] * g["cols"] * g["slices"] if g["rows"] and g["cols"] else None
        cases.append(Case(
            case_id=base, input=folder, rel_input=rel, fmt="dicom", series_uid=uid if crowded else None,
            n_files=len(g["files"]), voxels=voxels, bytes_per_voxel=2, files=list(g["files"]),
        ))
    return cases


def _unique_ids(cases: list[Case]) -> list[Case]:
    """Make ids unique: ``a/ct.nii.gz`` beside ``a/ct.nrrd`` become ``a/ct_nii_gz``, ``a/ct_nrrd``.

    A DICOM series keeps its plain id when it shares it with files (the
    files are renamed); ids stay derived from relative paths only.
    """
    groups: dict[str, list[Case]] = {}
    for c in cases:
        groups.setdefault(c.case_id, []).append(c)
    taken = set(groups)
    for cid, group in groups.items():
        if len(group) == 1:
            continue
        keep = next((c for c in group if c.fmt == "dicom"), None)
        for c in group:
            if c is keep:
                continue
            parent, _, name = c.rel_input.rpartition("/")
            new = (parent + "/" if parent else "") + name.replace(".", "_")
            if new in taken:
                new = f"{new}-{series_suffix(c.rel_input)}"
            taken.add(new)
            c.case_id = new
    return cases


def _fmt(suffix: str) -> str:
    return {".nii.gz": "nifti", ".nii": "nifti", ".nrrd": "nrrd", ".nhdr": "nrrd"}.get(suffix, "mha")


# ---------------------------------------------------------------------------
# header sizes (memory estimate) - cheap reads, never the voxel data
# ---------------------------------------------------------------------------
_MET_BYTES = {"MET_CHAR": 1, "MET_UCHAR": 1, "MET_SHORT": 2, "MET_USHORT": 2, "MET_INT": 4, "MET_UINT": 4,
              "MET_LONG": 8, "MET_ULONG": 8, "MET_LONG_LONG": 8, "MET_ULONG_LONG": 8, "MET_FLOAT": 4,
              "MET_DOUBLE": 8}
_NRRD_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
               "int": 4, "uint": 4, "int32": 4, "uint32": 4, "longlong": 8, "ulonglong": 8, "int64": 8,
               "uint64": 8, "float": 4, "double": 8, "signed char": 1, "unsigned char": 1,
               "unsigned short": 2, "unsigned int": 4}


def _header_size(path: Path, suffix: str) -> tuple[int | None, int]:
    """(voxels of one 3-D frame, bytes per voxel) from the file header."""
    try:
        if suffix in (".nii", ".nii.gz"):
            import nibabel as nib

            from ..io.nifti import quiet_nibabel

            with quiet_nibabel():  # its header-fix chatter would garble the batch log
                img = nib.load(str(path))
            shape = img.header.get_data_shape()
            return _prod3(shape), max(1, img.header.get_data_dtype().itemsize)
        fields = _text_header(path, suffix)
        if suffix in (".nrrd", ".nhdr"):
            sizes = [int(v) for v in fields["sizes"].split()]
            return _prod3(sizes[-3:] if len(sizes) > 3 and sizes[0] <= 4 else sizes), \
                _NRRD_BYTES.get(fields.get("type", "short").strip().lower(), 4)
        dims = [int(v) for v in fields["dimsize"].split()]
        return _prod3(dims), _MET_BYTES.get(fields.get("elementtype", "MET_SHORT").strip().upper(), 4)
    except Exception:  # noqa: BLE001 - unknown size: the loader will say what is wrong
        return None, 2


def _prod3(shape) -> int:
    dims = [int(d) for d in shape][:3]
    n = 1
    for d in dims:
        n *= max(1, d)
    return n


def _text_header(path: Path, suffix: str) -> dict[str, str]:
    """Key/value lines of an NRRD or MetaImage header (first 64 KB)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    sep = ":" if suffix in (".nrrd", ".nhdr") else "="
    fields = {}
    for raw in head.split(b"\n"):
        line = raw.decode("latin-1").strip()
        if not line and suffix in (".nrrd", ".nhdr"):
            break  # a blank line ends an NRRD header
        if sep in line and not line.startswith("#"):
            key, _, value = line.partition(sep)
            fields[key.strip().lower().rstrip(":")] = value.strip().lstrip("=").strip()
        if suffix in (".mha", ".mhd") and line.lower().startswith("elementdatafile"):
            break
    return fields
