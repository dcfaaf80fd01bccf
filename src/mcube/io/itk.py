"""NRRD (``.nrrd``, ``.nhdr``) and MetaImage (``.mha``, ``.mhd``) via SimpleITK.

ITK already expresses geometry in LPS (its NRRD reader converts a
``space: right-anterior-superior`` header), so the affine is simply
``direction * spacing`` with the origin as translation.

The voxels are not copied: ``GetArrayViewFromImage`` gives a read-only
``[k, j, i]`` view of ITK's buffer and its transpose is the ``[i, j, k]``
array, F-contiguous. The view would dangle once the SimpleITK image is
garbage-collected, so the returned array's base object keeps the image alive.

Multi-component (vector) pixels and 4-D images are treated as frame series,
exactly like 4-D NIfTI: ``frame=N`` picks one, ``frame="all"`` returns all
(e.g. the layers of a 3D Slicer segmentation with overlapping segments).
Component frames are copied to a contiguous array (a strided view of an
interleaved buffer would slow every later stage down).

3D Slicer ``.seg.nrrd`` segment metadata (``SegmentN_Name``,
``SegmentN_LabelValue``, ``SegmentN_Color``, ``SegmentN_Layer``) becomes
``label_names`` / ``label_colors`` and makes the volume a label map.
"""
from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputFormatError, InputNotFoundError
from ..model import Volume
from .common import affine_from_itk, check_affine, check_memory, infer_kind, replace_nonfinite, select_frames


class _BufferOwner:
    """Array-interface wrapper whose lifetime pins the SimpleITK image."""

    def __init__(self, view: np.ndarray, image) -> None:
        self.__array_interface__ = view.__array_interface__
        self._view = view
        self._image = image


def _itk_reason(exc: BaseException, noise: list[str] | None = None) -> str:
    """The informative last line of an ITK exception, without source locations.

    ITK's MetaImage reader ends its exceptions with an errno text ("Reason:
    No such file or directory") that says nothing about a file that exists;
    the first line it printed to stderr (``noise``) is the real reason.
    """
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    printed = [ln.strip() for ln in "".join(noise or []).splitlines() if ln.strip()]
    if printed and (not lines or lines[-1].startswith("Reason:")):
        return re.sub(r"^\w+: (\w+: )?", "", printed[0])[:200]
    if not lines:
        return type(exc).__name__
    line = lines[-1]
    line = re.sub(r"^\[\w+\]\s*", "", line)
    line = re.sub(r"^(sitk|itk)::ERROR:\s*", "", line)
    line = re.sub(r"^\w+\(0x[0-9a-f]+\):\s*", "", line)
    return line[:200]


def _check_metaimage_header(path: Path) -> None:
    """Refuse MetaImage headers that crash ITK's reader (the whole process).

    MetaIO segfaults or aborts on an ``NDims`` of -1, 65 or 2**32 (found by
    tests/test_fuzz.py); a crash cannot be caught, so the field is checked
    here first.
    """
    with open(path, "rb") as fh:
        head = fh.read(65536)
    for raw in head.split(b"\n"):
        key, _, value = raw.partition(b"=")
        key = key.strip().lower()
        if key == b"ndims":
            text = value.strip().decode("latin-1")
            if not (text.isdigit() and 1 <= int(text) <= 8):
                raise InputFormatError(f"{path.name}: corrupt MetaImage header (NDims = {text[:20]!r})")
        elif key == b"elementdatafile":
            break  # the end of the header


def _read(path: Path):
    import SimpleITK as sitk

    if not path.exists():
        raise InputNotFoundError(f"{path} does not exist")
    with open(path, "rb") as fh:
        is_nrrd = fh.read(4) == b"NRRD"
    if not is_nrrd:
        _check_metaimage_header(path)
    failure = None
    with _native_stderr() as noise:
        try:
            # Header first: refuse a volume that cannot fit before ITK allocates it.
            reader = sitk.ImageFileReader()
            reader.SetFileName(str(path))
            if not path.name.lower().endswith((".nrrd", ".nhdr", ".mha", ".mhd")):
                # ITK picks its reader by extension; a file recognised by content needs it named.
                reader.SetImageIO("NrrdImageIO" if is_nrrd else "MetaImageIO")
            reader.ReadImageInformation()
            size = list(reader.GetSize())
            itemsize = sitk.Image([1] * len(size), reader.GetPixelID()).GetSizeOfPixelComponent()
            itemsize *= reader.GetNumberOfComponents()
        except Exception as exc:  # SimpleITK raises RuntimeError with a multi-line ITK trace
            failure = exc
    if failure is not None:
        raise InputFormatError(f"{path.name}: cannot read the image ({_itk_reason(failure, noise)})") from None
    if any(n == 0 for n in size):
        raise InputFormatError(f"{path.name}: empty image (size {'x'.join(map(str, size))})")
    check_memory(size, itemsize, path.name)
    with _native_stderr() as noise:
        try:
            return reader.Execute()
        except Exception as exc:
            failure = exc
    raise InputFormatError(f"{path.name}: cannot read the image ({_itk_reason(failure, noise)})") from None


@contextlib.contextmanager
def _native_stderr() -> Iterator[list[str]]:
    """Capture what native code writes to file descriptor 2 while reading.

    ITK's MetaImage reader prints its parse errors straight to C++ ``cerr``
    ("ElementType required and not defined.") and then raises a generic
    exception; uncaptured, a CLI error became five lines. The captured text
    (one string, appended on exit) gives the reason instead.
    """
    import threading

    captured: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        # fd 2 is process-wide: swapping it from two threads at once could leave
        # it pointing at a deleted file. Worker threads (Dask) read uncaptured.
        yield captured
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2: nothing to capture
        yield captured
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            captured.append(tmp.read(65536).decode("utf-8", "replace"))


def load_itk(path, *, frame: int | str | None = None) -> Volume | list[Volume]:
    """Load an NRRD or MetaImage file as a Volume (or a list, for ``frame="all"``).

    Parameters
    ----------
    path : path-like
        ``.nrrd``, ``.nhdr``, ``.mha`` or ``.mhd`` (with its data file).
    frame : int or "all", optional
        Frame of a 4-D or multi-component image.

    Returns
    -------
    Volume or list of Volume
        ``meta["source"]`` is "nrrd" or "metaimage".

    Raises
    ------
    InputFormatError
        Unreadable file, 2-D or 5-D image, degenerate geometry.
    UsageError
        A multi-frame image without ``frame``.
    """
    path = Path(path)
    name = path.name
    image = _read(path)
    ndim = image.GetDimension()
    comps = image.GetNumberOfComponentsPerPixel()
    if ndim < 3 or ndim > 4 or (ndim == 4 and comps > 1):
        what = f"{ndim}-D image" + (f" with {comps} components per voxel" if comps > 1 else "")
        raise InputFormatError(f"{name}: {what}; mcube needs a 3-D volume (or a 4-D frame series)")
    direction = np.asarray(image.GetDirection(), dtype=np.float64).reshape(ndim, ndim)[:3, :3]
    affine = affine_from_itk(image.GetSpacing()[:3], direction, image.GetOrigin()[:3])
    check_affine(affine, name)

    import SimpleITK as sitk

    view = sitk.GetArrayViewFromImage(image)  # (t, k, j, i) / (k, j, i, c) / (k, j, i)
    pinned = np.asarray(_BufferOwner(view, image))
    source = "metaimage" if name.lower().endswith((".mha", ".mhd")) else "nrrd"
    segments = _slicer_segments(image)

    if ndim == 4:
        n_frames = pinned.shape[0]

        def frame_data(t: int) -> np.ndarray:
            return pinned[t].T
    elif comps > 1:
        n_frames = comps

        def frame_data(t: int) -> np.ndarray:
            return np.asfortranarray(pinned[..., t].T)
    else:
        n_frames = 1

        def frame_data(t: int) -> np.ndarray:
            return pinned.T

    def build(t: int) -> Volume:
        warnings: list[str] = []
        data = replace_nonfinite(frame_data(t), warnings)
        meta = {"source": source, "warnings": warnings}
        if n_frames > 1:
            meta.update(frame=t, n_frames=n_frames)
        # A multi-component .seg.nrrd stores one layer per component.
        frame_names, frame_colors = segments.get(t if comps > 1 else 0, ({}, {}))
        kind = "labels" if frame_names else infer_kind(data)
        if frame_names:
            meta["label_source"] = "the file's 3D Slicer segment metadata"
        return Volume(
            data=data,
            affine=affine.copy(),
            kind=kind,
            label_names=dict(frame_names),
            label_colors=dict(frame_colors),
            meta=meta,
        )

    return select_frames(n_frames, frame, build)


def _slicer_segments(image) -> dict[int, tuple[dict[int, str], dict[int, tuple[int, int, int]]]]:
    """Per layer: label names and colours from 3D Slicer .seg.nrrd metadata.

    Label values repeat across layers (each layer is its own label map), so
    the table is keyed by layer first.
    """
    table: dict[int, tuple[dict, dict]] = {}
    keys = set(image.GetMetaDataKeys())
    for key in keys:
        m = re.fullmatch(r"Segment(\d+)_LabelValue", key)
        if not m:
            continue
        prefix = f"Segment{m.group(1)}_"
        try:
            value = int(image.GetMetaData(key).strip())
            layer = int(image.GetMetaData(prefix + "Layer").strip()) if prefix + "Layer" in keys else 0
        except ValueError:
            continue
        names, colors = table.setdefault(layer, ({}, {}))
        names[value] = image.GetMetaData(prefix + "Name").strip() if prefix + "Name" in keys else f"Segment_{m.group(1)}"
        if prefix + "Color" in keys:
            try:
                rgb = [float(c) for c in image.GetMetaData(prefix + "Color").split()[:3]]
            except ValueError:
                rgb = []
            if len(rgb) == 3:
                colors[value] = tuple(int(round(min(max(c, 0.0), 1.0) * 255)) for c in rgb)
    return table
