"""Encode planar contours as a DICOM RT Structure Set (RTSTRUCT) on a reference image series.

This module only builds and saves the DICOM dataset: it takes contours that
are already in the reference's patient space, one list of closed polygons per
slice of the reference, and knows nothing of meshes, masks or how the
contours were made (:mod:`mcube.contours` is the job that makes them, with
:mod:`mcube.mesh.sections` and :mod:`mcube.mesh.polygons`).

The file
--------
RT Structure Set IOD: Patient and General Study modules copied from the
reference (the structure set belongs to that patient's study; the values are
never logged or put in messages), RT Series with a new Series Instance UID,
Frame of Reference, General Equipment, Structure Set (Referenced Frame of
Reference -> Study -> Series -> every image of the reference), ROI Contour
(ROIDisplayColor, ContourImageSequence per contour, ``CLOSED_PLANAR``
contours), RT ROI Observations, SOP Common with a new SOP Instance UID,
UTF-8 character set. Implicit VR Little Endian, the transfer syntax every
DICOM reader supports and the one without the 64 KB limit explicit VR puts on
a DS element (long contours exceed it).

Holes are whatever the caller passes: keyholed polygons (one per region, the
default of :func:`mcube.contours.write_rtstruct`) or separate contours.

dciodvfy (dicom3tools)
----------------------
The written file passes with no error. Its warnings on the pancreas case,
and why two remain:

* *Series Number* missing (needed for a DICOMDIR): was ours, fixed - the RT
  series is numbered :data:`SERIES_NUMBER_OFFSET` + the reference's Series
  Number (1000 without one), so it sorts after its CT in a viewer.
* *Study ID* missing (needed for a DICOMDIR): the Study ID is copied from the
  reference, and the pancreas CT's own Study ID is empty (dciodvfy warns on
  the CT's slices too). The structure set joins that study, so it must not
  invent a Study ID its CT does not carry. Type 2: empty is valid.
* The same for any other Patient or Study attribute the reference lacks
  (a synthetic CT without a Study Time gives a *Study Time* warning): it is
  written empty, as the reference has it.
* *Retired Person Name form* of Patient's Name: the name is copied verbatim
  from the reference (``Pancreas-CT-CB_001`` has no ``^`` component
  separators; dciodvfy says the same of the CT). Rewriting it would make the
  structure set disagree with its images on who the patient is.
"""
from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import GeometryError, UsageError
from ..model import Volume

RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
#: RTReferencedStudySequence's ReferencedSOPClassUID: Study Component Management, by convention.
STUDY_SOP_CLASS = "1.2.840.10008.3.1.2.3.1"
#: Coordinates are written with this many decimals (0.1 um).
DECIMALS = 4
#: The RT series is numbered this plus the reference's Series Number.
SERIES_NUMBER_OFFSET = 1000


@dataclass
class RoiContours:
    """One ROI to write: its closed polygons (P, 3), LPS mm, per reference slice index."""

    name: str
    color: tuple[int, int, int]
    contours: dict[int, list[np.ndarray]] = field(default_factory=dict)


def structure_set_label(text: str | None) -> str:
    """StructureSetLabel (an SH: 16 characters at most); ``UsageError`` when longer."""
    label = str(text or "mcube")
    if len(label) > 16:
        raise UsageError(f"the structure set label may have 16 characters at most, got {len(label)}")
    return label


def roi_names(names: Sequence[str | None]) -> list[str]:
    """ROI Names (LO: 64 characters, no backslash or control characters), unique ignoring case."""
    taken: set[str] = set()
    return [_unique(_roi_name(n, i), taken) for i, n in enumerate(names, start=1)]


def write_structure_set(rois: Sequence[RoiContours], ref: Volume, hdr, path: str | Path, *,
                        label: str = "mcube", image_class: str | None = None) -> None:
    """Write ``rois`` as an RTSTRUCT on the reference series (atomically).

    Parameters
    ----------
    rois : sequence of RoiContours
        Contours keyed by slice index ``k`` of ``ref``; every key must be a
        slice with a SOP Instance UID.
    ref : Volume
        The reference series as loaded (``meta``: ``sop_instance_uids``,
        ``frame_numbers``, ``study_uid``, ``frame_of_reference_uid``,
        ``series_uid``).
    hdr : pydicom Dataset
        Header of one reference image: the Patient and Study attributes come
        from it.
    path : path
        Output file; its folder must exist.
    label : str
        StructureSetLabel.
    image_class : str, optional
        SOP Class UID of the reference images (default: ``hdr``'s, else CT).
    """
    image_class = image_class or str(hdr.get("SOPClassUID", "") or "1.2.840.10008.5.1.4.1.1.2")
    uids = list(ref.meta.get("sop_instance_uids") or [None] * ref.shape[2])
    frames = ref.meta.get("frame_numbers") or [None] * len(uids)
    ds = _dataset(list(rois), ref, hdr, image_class, uids, frames, structure_set_label(label))
    _save(ds, Path(path))


def _roi_name(name: str | None, n: int) -> str:
    # ROIName is an LO: 64 characters, no backslash or control characters.
    text = " ".join(str(name or f"ROI_{n}").replace("\\", "/").split())
    return text[:64] or f"ROI_{n}"


def _unique(name: str, taken: set[str]) -> str:
    out, i = name, 2
    while out.lower() in taken:
        out = f"{name[:60]}_{i}"
        i += 1
    taken.add(out.lower())
    return out


def _int(value) -> int:
    try:
        return max(int(value), 0)
    except (TypeError, ValueError):
        return 0


def _contour_bytes(points: np.ndarray) -> bytes:
    flat = np.round(np.asarray(points, dtype=np.float64).ravel(), DECIMALS)
    if not np.all(np.abs(flat) < 1e7):
        raise GeometryError("contour coordinates beyond 10 km: the structure is not in the reference's space")
    flat[flat == 0] = 0.0  # no "-0.0000"
    text = ("\\".join([f"%.{DECIMALS}f"] * flat.size)) % tuple(flat.tolist())
    raw = text.encode("ascii")
    return raw + b" " if len(raw) % 2 else raw


def _dataset(rois: list[RoiContours], ref: Volume, hdr, image_class: str, uids, frames, label_text: str):
    from pydicom.dataelem import DataElement
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence as Seq
    from pydicom.uid import generate_uid

    from .. import __version__

    now = datetime.datetime.now()
    date, time = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    ds = Dataset()
    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.InstanceCreationDate, ds.InstanceCreationTime = date, time
    ds.SOPClassUID = RTSTRUCT_SOP_CLASS
    ds.SOPInstanceUID = generate_uid()
    # Patient and General Study modules: the structure set joins the reference's study.
    for key in ("PatientName", "ReferringPhysicianName"):
        value = hdr.get(key)
        setattr(ds, key, str(value) if value is not None else "")
    for key in ("PatientID", "PatientBirthDate", "PatientSex", "StudyDate", "StudyTime", "StudyID",
                "AccessionNumber"):
        value = hdr.get(key)
        setattr(ds, key, str(value) if value is not None else "")
    ds.StudyInstanceUID = str(ref.meta["study_uid"])
    # Frame of Reference module (required in the IOD since DICOM 2019 when contours are present).
    ds.FrameOfReferenceUID = str(ref.meta["frame_of_reference_uid"])
    ds.PositionReferenceIndicator = str(hdr.get("PositionReferenceIndicator", "") or "")
    # RT Series and General Equipment.
    ds.Modality = "RTSTRUCT"
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = SERIES_NUMBER_OFFSET + _int(hdr.get("SeriesNumber"))
    ds.SeriesDate, ds.SeriesTime = date, time
    ds.SeriesDescription = "mcube contours"
    ds.OperatorsName = ""
    ds.Manufacturer = "mcube"
    ds.SoftwareVersions = str(__version__)
    # Structure Set.
    ds.StructureSetLabel = label_text
    ds.StructureSetDate, ds.StructureSetTime = date, time
    for_uid = str(ref.meta["frame_of_reference_uid"])
    image_ref = {}
    for k, uid in enumerate(uids):
        if uid is None:
            continue
        item = Dataset()
        item.ReferencedSOPClassUID = image_class
        item.ReferencedSOPInstanceUID = str(uid)
        if frames[k] is not None:
            item.ReferencedFrameNumber = int(frames[k])
        image_ref[k] = item
    series = Dataset()
    series.SeriesInstanceUID = str(ref.meta.get("series_uid") or hdr.get("SeriesInstanceUID", ""))
    series.ContourImageSequence = Seq(list(image_ref.values()))
    study = Dataset()
    study.ReferencedSOPClassUID = STUDY_SOP_CLASS
    study.ReferencedSOPInstanceUID = ds.StudyInstanceUID
    study.RTReferencedSeriesSequence = Seq([series])
    frame = Dataset()
    frame.FrameOfReferenceUID = for_uid
    frame.RTReferencedStudySequence = Seq([study])
    ds.ReferencedFrameOfReferenceSequence = Seq([frame])
    ss_rois, roi_contours, observations = [], [], []
    for number, roi in enumerate(rois, start=1):
        item = Dataset()
        item.ROINumber = number
        item.ReferencedFrameOfReferenceUID = for_uid
        item.ROIName = roi.name
        item.ROIGenerationAlgorithm = "AUTOMATIC"
        ss_rois.append(item)
        rc = Dataset()
        rc.ROIDisplayColor = list(roi.color)
        contours = []
        for k in sorted(roi.contours):
            for poly in roi.contours[k]:
                c = Dataset()
                c.ContourNumber = len(contours) + 1
                ref_img = Dataset()
                ref_img.ReferencedSOPClassUID = image_class
                ref_img.ReferencedSOPInstanceUID = image_ref[k].ReferencedSOPInstanceUID
                if "ReferencedFrameNumber" in image_ref[k]:
                    ref_img.ReferencedFrameNumber = image_ref[k].ReferencedFrameNumber
                c.ContourImageSequence = Seq([ref_img])
                c.ContourGeometricType = "CLOSED_PLANAR"
                c.NumberOfContourPoints = int(poly.shape[0])
                # Pre-encoded DS text: pydicom's per-value DS objects cost ~30 us each (16 s for
                # the 311 k coordinates of a 5-ROI abdominal set). Under implicit VR no VR is
                # stored, so these bytes are exactly the DS element a reader sees; "OB" only
                # makes pydicom write them verbatim (a "UN" would be converted back to DS).
                c.add(DataElement(0x30060050, "OB", _contour_bytes(poly), already_converted=True))
                contours.append(c)
        if contours:
            rc.ContourSequence = Seq(contours)
        rc.ReferencedROINumber = number
        roi_contours.append(rc)
        obs = Dataset()
        obs.ObservationNumber = number
        obs.ReferencedROINumber = number
        obs.RTROIInterpretedType = ""
        obs.ROIInterpreter = ""
        observations.append(obs)
    ds.StructureSetROISequence = Seq(ss_rois)
    ds.ROIContourSequence = Seq(roi_contours)
    ds.RTROIObservationsSequence = Seq(observations)
    return ds


def _save(ds, path: Path) -> None:
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ImplicitVRLittleEndian

    from .atomic import atomic_open

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ImplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    meta.ImplementationVersionName = "MCUBE"
    ds.file_meta = meta
    with atomic_open(path, "wb") as fh:
        ds.save_as(fh, enforce_file_format=True)
