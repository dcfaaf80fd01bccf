"""Write synthetic DICOM series for tests.

Everything here builds files from a *known* geometry so a loader can be
checked against it: ``data_ijk`` is indexed ``[i, j, k]`` = (column, row,
slice) like :class:`mcube.model.Volume`, and ``affine`` maps ``(i, j, k)``
to LPS millimetres. Slice ``k`` is written with

* ``ImageOrientationPatient`` = unit ``affine[:3, 0]`` then unit ``affine[:3, 1]``,
* ``PixelSpacing`` = ``(|affine[:3, 1]|, |affine[:3, 0]|)`` (row spacing first),
* ``ImagePositionPatient`` = ``affine[:3, 3] + k * affine[:3, 2]``

so a sheared third column is a gantry tilt, an uneven ``positions`` list is a
gap, and so on. Real values are stored as ``round((value - intercept) /
slope)``.

Main entry points
-----------------
write_series      one series, one file per slice (shuffled names, scrambled
                  InstanceNumber, optional compression, PHI markers, gaps...)
write_multiframe  one enhanced (multi-frame) CT/MR file
write_non_image   RTPLAN / RTSTRUCT / SEG / SR header-only objects
truncate_file     cut a file short (a corrupt slice)
mislabel_as_explicit  implicit-VR body under an explicit-VR file meta
phi_values        the identifier values a ``phi_marker`` puts in the headers
"""
from __future__ import annotations

import random
from pathlib import Path
from typing import Sequence

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import (
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    generate_uid,
)
from pydicom.valuerep import DSfloat

SOP_CLASS = {
    "CT": "1.2.840.10008.5.1.4.1.1.2",
    "MR": "1.2.840.10008.5.1.4.1.1.4",
    "PT": "1.2.840.10008.5.1.4.1.1.128",
    "ENHANCED_CT": "1.2.840.10008.5.1.4.1.1.2.1",
    "ENHANCED_MR": "1.2.840.10008.5.1.4.1.1.4.1",
    "RTPLAN": "1.2.840.10008.5.1.4.1.1.481.5",
    "RTSTRUCT": "1.2.840.10008.5.1.4.1.1.481.3",
    "RTDOSE": "1.2.840.10008.5.1.4.1.1.481.2",
    "SEG": "1.2.840.10008.5.1.4.1.1.66.4",
    "SR": "1.2.840.10008.5.1.4.1.1.88.11",
}

#: Birth date written when ``phi_marker`` is given (DA must be a date, so it
#: cannot carry the marker itself; tests look for this value instead).
PHI_BIRTH_DATE = "19230417"


def phi_values(marker: str) -> dict[str, str]:
    """Identifier attributes and the values ``phi_marker=marker`` writes.

    Keep ``marker`` short (<= 10 characters): AccessionNumber is an SH (16).
    """
    return {
        "PatientName": f"{marker}^JANE",
        "PatientID": f"{marker}PID",
        "PatientBirthDate": PHI_BIRTH_DATE,
        "AccessionNumber": f"{marker}ACC",
        "InstitutionName": f"{marker} General Hospital",
        "ReferringPhysicianName": f"{marker}^DOC",
    }


def _ds(values) -> list[DSfloat]:
    return [DSfloat(float(v), auto_format=True) for v in values]


def geometry_from_affine(affine: np.ndarray) -> tuple[list[float], list[float], np.ndarray, np.ndarray]:
    """(IOP, PixelSpacing, origin, step) that :func:`write_series` derives from ``affine``."""
    a = np.asarray(affine, dtype=np.float64)
    col_sp = float(np.linalg.norm(a[:3, 0]))  # spacing along a row (between columns)
    row_sp = float(np.linalg.norm(a[:3, 1]))  # spacing between rows
    iop = list(a[:3, 0] / col_sp) + list(a[:3, 1] / row_sp)
    return iop, [row_sp, col_sp], a[:3, 3].copy(), a[:3, 2].copy()


def _base_dataset(
    *,
    sop_class: str,
    modality: str,
    study_uid: str,
    series_uid: str,
    frame_of_reference_uid: str | None,
    phi_marker: str | None,
    series_description: str,
    series_number: int = 1,
) -> Dataset:
    ds = Dataset()
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = generate_uid()
    ds.Modality = modality
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    if frame_of_reference_uid:
        ds.FrameOfReferenceUID = frame_of_reference_uid
    ds.SeriesNumber = series_number
    ds.SeriesDescription = series_description
    ds.StudyDate = "20240102"
    ds.Manufacturer = "mcube-test"
    if phi_marker:
        for key, value in phi_values(phi_marker).items():
            setattr(ds, key, value)
    else:
        ds.PatientName = "ANON"
        ds.PatientID = "0"
    return ds


def _finish(ds: Dataset, path: Path, *, transfer_syntax: str | None, preamble: bool) -> Path:
    """Attach file meta, encode (compress) and write ``ds`` to ``path``."""
    ts = transfer_syntax or ExplicitVRLittleEndian
    if ts == pydicom.uid.ExplicitVRBigEndian:
        raise ValueError("big endian output is not supported by this factory")
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = "1.2.826.0.1.3680043.8.498.1"
    ds.file_meta = meta
    compressed = pydicom.uid.UID(ts).is_compressed
    if compressed and "PixelData" in ds:
        # generate_instance_uid=False: SOP UIDs identify slices in tests.
        ds.compress(ts, generate_instance_uid=False)
    else:
        ds.file_meta.TransferSyntaxUID = ts
    path.parent.mkdir(parents=True, exist_ok=True)
    if preamble:
        ds.save_as(path, enforce_file_format=True)
    else:
        # A bare dataset: no 128-byte preamble, no "DICM", no file meta.
        little = ts != pydicom.uid.ExplicitVRBigEndian
        implicit = ts == ImplicitVRLittleEndian
        del ds.file_meta
        pydicom.dcmwrite(path, ds, implicit_vr=implicit, little_endian=little)
    return path


def _stored(values_rc: np.ndarray, slope: float, intercept: float, stored_dtype) -> np.ndarray:
    dt = np.dtype(stored_dtype)
    stored = np.rint((np.asarray(values_rc, dtype=np.float64) - intercept) / slope)
    info = np.iinfo(dt)
    if stored.min() < info.min or stored.max() > info.max:
        raise ValueError(
            f"values {values_rc.min()}..{values_rc.max()} do not fit {dt} with "
            f"slope {slope} intercept {intercept}"
        )
    return stored.astype(dt)


def _set_pixels(ds: Dataset, stored: np.ndarray, bits_stored: int | None) -> None:
    """Pixel module for a (frames, rows, cols) or (rows, cols) stored array."""
    dt = stored.dtype
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = stored.shape[-2:]
    ds.BitsAllocated = dt.itemsize * 8
    ds.BitsStored = bits_stored or dt.itemsize * 8
    ds.HighBit = ds.BitsStored - 1
    ds.PixelRepresentation = 1 if dt.kind == "i" else 0
    ds.PixelData = np.ascontiguousarray(stored).astype(dt.newbyteorder("<")).tobytes()


def write_slice(
    path: str | Path,
    values_rc: np.ndarray,
    *,
    ipp: Sequence[float],
    iop: Sequence[float],
    pixel_spacing: Sequence[float],
    slope: float = 1.0,
    intercept: float = -1024.0,
    stored_dtype="uint16",
    bits_stored: int | None = None,
    modality: str = "CT",
    study_uid: str | None = None,
    series_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    instance_number: int = 1,
    phi_marker: str | None = None,
    series_description: str = "synthetic",
    image_type: Sequence[str] = ("ORIGINAL", "PRIMARY", "AXIAL"),
    transfer_syntax: str | None = None,
    preamble: bool = True,
    sop_instance_uid: str | None = None,
) -> Path:
    """Write one single-frame image.

    Parameters
    ----------
    values_rc : ndarray, shape (rows, cols)
        Real (rescaled) values, e.g. HU, in DICOM (row, column) order.
    ipp, iop, pixel_spacing
        ImagePositionPatient, ImageOrientationPatient, PixelSpacing (row, col).
    slope, intercept
        RescaleSlope/Intercept; stored = round((value - intercept) / slope).
    transfer_syntax : str, optional
        A pydicom UID; compressed syntaxes are encoded with ``Dataset.compress``.
    preamble : bool
        False writes a bare dataset without preamble, "DICM" or file meta.
    """
    path = Path(path)
    ds = _base_dataset(
        sop_class=SOP_CLASS.get(modality, SOP_CLASS["CT"]),
        modality=modality,
        study_uid=study_uid or generate_uid(),
        series_uid=generate_uid() if series_uid is None else series_uid,
        frame_of_reference_uid=frame_of_reference_uid or generate_uid(),
        phi_marker=phi_marker,
        series_description=series_description,
    )
    if sop_instance_uid:
        ds.SOPInstanceUID = sop_instance_uid
    ds.ImageType = list(image_type)
    ds.InstanceNumber = int(instance_number)
    ds.ImagePositionPatient = _ds(ipp)
    ds.ImageOrientationPatient = _ds(iop)
    ds.PixelSpacing = _ds(pixel_spacing)
    ds.SliceThickness = DSfloat(9.99)  # deliberately wrong: spacing must come from positions
    ds.RescaleSlope = DSfloat(float(slope), auto_format=True)
    ds.RescaleIntercept = DSfloat(float(intercept), auto_format=True)
    if modality == "CT":
        ds.RescaleType = "HU"
    _set_pixels(ds, _stored(values_rc, slope, intercept, stored_dtype), bits_stored)
    return _finish(ds, path, transfer_syntax=transfer_syntax, preamble=preamble)


def write_series(
    folder: str | Path,
    data_ijk: np.ndarray,
    affine: np.ndarray,
    *,
    rescale: tuple[float, float] = (1.0, -1024.0),
    slopes: Sequence[float] | None = None,
    intercepts: Sequence[float] | None = None,
    stored_dtype="uint16",
    bits_stored: int | None = None,
    series_uid: str | None = None,
    study_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    phi_marker: str | None = None,
    modality: str = "CT",
    name_fmt: str = "IM{:04d}",
    shuffle_names: bool = True,
    scramble_instance_numbers: bool = True,
    transfer_syntax: str | None = None,
    positions: Sequence[Sequence[float]] | None = None,
    omit: Sequence[int] = (),
    series_description: str = "synthetic",
    preamble: bool = True,
    seed: int = 0,
) -> list[Path]:
    """Write ``data_ijk`` as a single-frame series, one file per slice.

    Parameters
    ----------
    folder : path
        Created if missing. Several series may share one folder (give each a
        different ``name_fmt``).
    data_ijk : ndarray, shape (cols, rows, n_slices)
        Real values (after rescale) indexed [i, j, k].
    affine : ndarray (4, 4)
        Index -> LPS mm; see the module docstring for how it becomes headers.
    series_uid : str, optional
        Generated when None; ``""`` writes an empty SeriesInstanceUID (as
        some anonymisers leave it).
    rescale : (slope, intercept)
        Used for every slice unless ``slopes`` / ``intercepts`` give one per slice.
    stored_dtype : {"uint16", "int16", "uint8", ...}
        Storage type; ``bits_stored`` defaults to its full width.
    name_fmt : str
        File name pattern (no extension by default). With ``shuffle_names``
        the numbers are a random permutation of the slice order.
    scramble_instance_numbers : bool
        Give InstanceNumber a random permutation, so sorting by it is wrong.
    transfer_syntax : str, optional
        e.g. ``pydicom.uid.RLELossless``, ``JPEG2000Lossless``,
        ``JPEGLSLossless``, ``DeflatedExplicitVRLittleEndian``,
        ``ImplicitVRLittleEndian`` (default explicit VR little endian).
        JPEG 2000 needs at least 32 rows and columns (OpenJPEG's default
        six resolution levels); JPEG lossless (process 14) has no encoder.
    positions : sequence of xyz, optional
        Explicit ImagePositionPatient per slice (overrides the affine's third
        column, e.g. for uneven spacing).
    omit : sequence of int
        Slice indices not written (a gap).
    preamble : bool
        False writes bare datasets (no preamble / "DICM").

    Returns
    -------
    list of Path
        The files written, in slice (k) order.
    """
    folder = Path(folder)
    data = np.asarray(data_ijk)
    if data.ndim != 3:
        raise ValueError("data_ijk must be 3-D (cols, rows, slices)")
    n = data.shape[2]
    iop, ps, origin, step = geometry_from_affine(affine)
    rng = random.Random(seed)
    name_ids = list(range(n))
    inst_ids = list(range(1, n + 1))
    if shuffle_names:
        rng.shuffle(name_ids)
    if scramble_instance_numbers:
        rng.shuffle(inst_ids)
    series_uid = generate_uid() if series_uid is None else series_uid
    study_uid = study_uid or generate_uid()
    frame_of_reference_uid = frame_of_reference_uid or generate_uid()
    written = []
    for k in range(n):
        if k in set(omit):
            continue
        ipp = positions[k] if positions is not None else origin + k * step
        slope = slopes[k] if slopes is not None else rescale[0]
        intercept = intercepts[k] if intercepts is not None else rescale[1]
        written.append(
            write_slice(
                folder / name_fmt.format(name_ids[k]),
                data[:, :, k].T,
                ipp=ipp,
                iop=iop,
                pixel_spacing=ps,
                slope=slope,
                intercept=intercept,
                stored_dtype=stored_dtype,
                bits_stored=bits_stored,
                modality=modality,
                study_uid=study_uid,
                series_uid=series_uid,
                frame_of_reference_uid=frame_of_reference_uid,
                instance_number=inst_ids[k],
                phi_marker=phi_marker,
                series_description=series_description,
                transfer_syntax=transfer_syntax,
                preamble=preamble,
            )
        )
    return written


def write_multiframe(
    path: str | Path,
    data_ijk: np.ndarray,
    affine: np.ndarray,
    *,
    rescale: tuple[float, float] = (1.0, -1024.0),
    stored_dtype="uint16",
    modality: str = "CT",
    frame_order: Sequence[int] | None = None,
    phi_marker: str | None = None,
    series_uid: str | None = None,
    transfer_syntax: str | None = None,
) -> Path:
    """Write ``data_ijk`` as one enhanced multi-frame image.

    Positions go in PerFrameFunctionalGroupsSequence (PlanePositionSequence);
    orientation, pixel spacing and rescale in SharedFunctionalGroupsSequence.
    ``frame_order`` stores the slices in another order (frame f holds slice
    ``frame_order[f]``), as scanners sometimes do.
    """
    path = Path(path)
    data = np.asarray(data_ijk)
    n = data.shape[2]
    order = list(frame_order) if frame_order is not None else list(range(n))
    iop, ps, origin, step = geometry_from_affine(affine)
    ds = _base_dataset(
        sop_class=SOP_CLASS["ENHANCED_" + modality],
        modality=modality,
        study_uid=generate_uid(),
        series_uid=generate_uid() if series_uid is None else series_uid,
        frame_of_reference_uid=generate_uid(),
        phi_marker=phi_marker,
        series_description="synthetic enhanced",
    )
    ds.ImageType = ["ORIGINAL", "PRIMARY", "VOLUME", "NONE"]
    ds.InstanceNumber = 1
    ds.NumberOfFrames = n
    shared = Dataset()
    orient = Dataset()
    orient.ImageOrientationPatient = _ds(iop)
    shared.PlaneOrientationSequence = DicomSequence([orient])
    measures = Dataset()
    measures.PixelSpacing = _ds(ps)
    measures.SliceThickness = DSfloat(float(np.linalg.norm(step)), auto_format=True)
    shared.PixelMeasuresSequence = DicomSequence([measures])
    transform = Dataset()
    transform.RescaleSlope = DSfloat(float(rescale[0]), auto_format=True)
    transform.RescaleIntercept = DSfloat(float(rescale[1]), auto_format=True)
    transform.RescaleType = "HU" if modality == "CT" else "US"
    shared.PixelValueTransformationSequence = DicomSequence([transform])
    ds.SharedFunctionalGroupsSequence = DicomSequence([shared])
    per_frame = []
    for k in order:
        fg = Dataset()
        pos = Dataset()
        pos.ImagePositionPatient = _ds(origin + k * step)
        fg.PlanePositionSequence = DicomSequence([pos])
        content = Dataset()
        content.InStackPositionNumber = k + 1
        fg.FrameContentSequence = DicomSequence([content])
        per_frame.append(fg)
    ds.PerFrameFunctionalGroupsSequence = DicomSequence(per_frame)
    frames = np.stack([data[:, :, k].T for k in order])
    _set_pixels(ds, _stored(frames, rescale[0], rescale[1], stored_dtype), None)
    return _finish(ds, path, transfer_syntax=transfer_syntax, preamble=True)


def write_non_image(
    path: str | Path,
    modality: str = "RTPLAN",
    *,
    study_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    phi_marker: str | None = None,
) -> Path:
    """Write a header-only RTPLAN / RTSTRUCT / SEG / SR / RTDOSE object.

    Enough for discovery and classification, not a valid instance of the IOD.
    """
    ds = _base_dataset(
        sop_class=SOP_CLASS[modality],
        modality=modality,
        study_uid=study_uid or generate_uid(),
        series_uid=generate_uid(),
        frame_of_reference_uid=frame_of_reference_uid,
        phi_marker=phi_marker,
        series_description=f"synthetic {modality}",
    )
    if modality == "RTSTRUCT":
        ds.StructureSetLabel = "test"
    return _finish(ds, Path(path), transfer_syntax=None, preamble=True)


def truncate_file(path: str | Path, keep_fraction: float = 0.5) -> Path:
    """Cut ``path`` to ``keep_fraction`` of its size (header kept, pixels cut)."""
    path = Path(path)
    raw = path.read_bytes()
    path.write_bytes(raw[: max(1, int(len(raw) * keep_fraction))])
    return path


def mislabel_as_explicit(path: str | Path) -> Path:
    """Rewrite an implicit-VR file so its file meta claims explicit VR.

    Some exporters do this; decoders that trust the file meta then fail.
    """
    from pydicom.filebase import DicomFileLike
    from pydicom.filewriter import write_dataset, write_file_meta_info

    path = Path(path)
    ds = pydicom.dcmread(path)
    if ds.file_meta.TransferSyntaxUID != ImplicitVRLittleEndian:
        raise ValueError("mislabel_as_explicit needs an implicit VR little endian file")
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    with open(path, "wb") as fh:
        fh.write(bytes(128) + b"DICM")
        write_file_meta_info(DicomFileLike(fh), ds.file_meta, enforce_standard=True)
        body = DicomFileLike(fh)
        body.is_little_endian, body.is_implicit_VR = True, True
        write_dataset(body, ds)
    return path


def dicom_affine(ipp, iop, pixel_spacing, step) -> np.ndarray:
    """Reference affine from raw header values (the convention under test)."""
    iop = np.asarray(iop, dtype=np.float64)
    a = np.eye(4)
    a[:3, 0] = iop[:3] * float(pixel_spacing[1])
    a[:3, 1] = iop[3:] * float(pixel_spacing[0])
    a[:3, 2] = step
    a[:3, 3] = ipp
    return a
