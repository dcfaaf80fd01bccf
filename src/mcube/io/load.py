"""Open any supported volume: one entry point, dispatching on what the path is.

``load_volume`` decides the reader from the path:

* ``.nii``, ``.nii.gz`` -> :func:`mcube.io.nifti.load_nifti`
* ``.nrrd``, ``.nhdr``, ``.mha``, ``.mhd`` -> :func:`mcube.io.itk.load_itk`
* ``.npy`` -> :func:`mcube.io.npy.load_npy` (needs ``spacing``)
* a folder, or a DICOM file (``.dcm``/``.ima``, no extension, or any name
  whose content has the ``DICM`` marker) -> by its Modality: SEG ->
  ``mcube.io.dicomseg.load_seg``, RTSTRUCT -> ``mcube.io.rtstruct.load_rtstruct``,
  anything else -> ``mcube.io.dicom.load_dicom``.

Files whose extension is missing or unknown are recognised by their first
bytes (NIfTI, gzip, NRRD, MetaImage, NumPy, DICOM), because DICOM files are
often named by UID ("1.2.840...5") and scanners export NIfTI without suffix.

The helpers every reader shares are in :mod:`mcube.io.common`; the readers
import their libraries when called, so importing this module is cheap.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from ..errors import InputFormatError, InputNotFoundError, UsageError
from ..model import Volume
from .common import check_kind, normalise_frame

SUPPORTED = ".nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, .npy, a DICOM folder or DICOM file"

def _sniff(path: Path) -> str | None:
    """Format from the first bytes, for files without a telling extension."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(560)
    except OSError as exc:
        raise InputNotFoundError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(head) >= 132 and head[128:132] == b"DICM":
        return "dicom"
    if head[:2] == b"\x1f\x8b":
        return "nifti"  # gzip: the only compressed single-file format we read
    if len(head) >= 348 and head[344:348] in (b"n+1\x00", b"ni1\x00"):
        return "nifti"
    if len(head) >= 8 and head[4:8] in (b"n+2\x00", b"ni2\x00"):
        return "nifti"
    if head.startswith(b"NRRD000"):
        return "itk"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    text = head[:200].lower()
    if b"objecttype" in text and b"=" in text:
        return "itk"
    # DICOM without the 128-byte preamble (old ACR-NEMA style exports): group
    # 0x0008 tags in explicit or implicit little endian at offset 0.
    if head[:2] in (b"\x08\x00", b"\x02\x00") and len(head) >= 8:
        return "dicom"
    return None


def _format_of(path: Path) -> str | None:
    name = path.name.lower()
    if path.is_dir():
        return "dicom-dir"
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith((".nrrd", ".nhdr", ".mha", ".mhd")):
        return "itk"
    if name.endswith(".npy"):
        return "npy"
    if name.endswith((".dcm", ".dicom", ".ima")):
        return "dicom"
    return _sniff(path)


def dicom_modality(path: Path) -> str:
    """The Modality of one DICOM file (upper case; "" when absent)."""
    import pydicom

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, specific_tags=["Modality"], force=True)
        return str(getattr(ds, "Modality", "") or "").upper()  # decoded lazily: may raise too
    except Exception as exc:  # pydicom raises many types on broken files
        raise InputFormatError(f"{path.name} is not a readable DICOM file ({type(exc).__name__})") from None


def load_volume(
    path: str | os.PathLike,
    *,
    frame: int | str | None = None,
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
    series_uid: str | None = None,
    kind: str | None = None,
    reference=None,
) -> Volume | list[Volume]:
    """Load a volume from any supported file or folder.

    Parameters
    ----------
    path : path-like
        File or DICOM folder.
    frame : int or "all", optional
        Which frame of a 4-D image; ``"all"`` returns a list of Volumes.
    spacing, origin : sequence of 3 floats, optional
        Voxel size and position (mm, LPS) of a ``.npy`` array; refused for
        formats that carry their own geometry.
    series_uid : str, optional
        Which series of a DICOM folder holding several.
    kind : str, optional
        Override the inferred value kind (intensity, labels, mask,
        probability, distance).
    reference : optional
        Reference image (folder or Volume) for an RTSTRUCT, passed through.

    Returns
    -------
    Volume or list of Volume
        ``meta["source"]`` names the format and ``meta["warnings"]`` lists
        anything the reader fixed or assumed.

    Raises
    ------
    InputNotFoundError
        The path does not exist.
    InputFormatError
        Unknown or unreadable format.
    UsageError
        Options that do not apply to this input.
    """
    path = Path(path)
    kind = check_kind(kind)
    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    fmt = _format_of(path)
    if fmt is None:
        raise InputFormatError(f"{path.name}: unknown volume format; supported: {SUPPORTED}")
    if fmt != "npy" and (spacing is not None or origin is not None):
        raise UsageError("--spacing/--origin only apply to .npy input (other formats carry their own geometry)")
    if series_uid is not None and fmt not in ("dicom", "dicom-dir"):
        raise UsageError("--series only applies to DICOM input")

    if fmt == "nifti":
        from .nifti import load_nifti

        result = load_nifti(path, frame=frame)
    elif fmt == "itk":
        from .itk import load_itk

        result = load_itk(path, frame=frame)
    elif fmt == "npy":
        from .npy import load_npy

        result = load_npy(path, spacing=spacing, origin=origin, frame=frame)
    else:
        modality = "" if fmt == "dicom-dir" else dicom_modality(path)
        if modality == "SEG":
            from .dicomseg import load_seg

            result = load_seg(path)
        elif modality == "RTSTRUCT":
            from .rtstruct import load_rtstruct

            result = load_rtstruct(path, load_reference(path, reference))
        else:
            from .dicom import load_dicom

            result = load_dicom(path, series_uid=series_uid)
        if frame is not None and not isinstance(result, list):
            if normalise_frame(frame) not in (0, "all"):
                raise UsageError("--frame applies to 4-D images; this DICOM input is 3-D")
            if normalise_frame(frame) == "all":
                result = [result]

    for vol in result if isinstance(result, list) else [result]:
        vol.meta.setdefault("source", fmt.replace("-dir", ""))
        vol.meta.setdefault("warnings", [])
        if kind is not None:
            vol.kind = kind
        _name_labels(vol, path)
    return result


_OWN_TABLES = {"seg": "the SEG's segment labels", "rtstruct": "the RTSTRUCT's ROI names"}


def _name_labels(vol: Volume, path: Path) -> None:
    """Say where the label names came from; look beside the file when it carries none."""
    if vol.label_names:
        vol.meta.setdefault("label_source", _OWN_TABLES.get(vol.meta["source"], "the file itself"))
        return
    if vol.kind != "labels" or path.is_dir():
        return
    from .label_table import sidecar_table
    from .common import input_stem

    table, warning = sidecar_table(path, input_stem(path))
    if warning:
        vol.meta["warnings"].append(warning)
    if table is not None:
        vol.label_names, vol.label_colors = dict(table.names), dict(table.colors)
        vol.meta["label_source"] = table.source


def load_reference(rtstruct_path: str | os.PathLike, reference) -> Volume | None:
    """The image an RTSTRUCT was drawn on, as a Volume.

    ``reference`` is a loaded Volume (returned as it is), a DICOM folder or
    file (the series the RTSTRUCT references is picked among those found),
    or a NIfTI/NRRD/MHA image on the same grid. ``None`` stays None (the
    RTSTRUCT reader then says that a reference is needed).
    """
    if reference is None or isinstance(reference, Volume):
        return reference
    from .dicom import load_dicom
    from .dicom_scan import is_dicom, scan_dicom
    from .rtstruct import choose_reference_series

    path = Path(reference)
    if not path.exists():
        raise InputNotFoundError(f"reference {path} not found")
    if path.is_file() and not is_dicom(path):
        vol = load_volume(path)
        if isinstance(vol, list):
            raise UsageError(f"reference {path} is 4-D; give a 3-D image series")
        return vol
    scan = scan_dicom(path)
    if not scan.series:
        raise InputNotFoundError(f"no DICOM image series in reference {path}")
    uid = choose_reference_series(rtstruct_path, scan, path)
    return load_dicom(path, series_uid=uid, scan=scan)
