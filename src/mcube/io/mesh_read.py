"""Read a mesh file back (for ``mcube check`` and round-trip tests).

``read_mesh`` dispatches on the extension to the reader in the format's
module (STL binary/ASCII, PLY ASCII/binary, OBJ, 3MF, GLB). Mesh files come
from anywhere, so every parsing failure - truncated data, bad numbers,
malformed XML/JSON, indices out of range - becomes one
:class:`~mcube.errors.InputFormatError` line naming the file, never a
traceback.

The readers are mcube's own: trimesh's and meshio's are 1.2-15x slower
(trimesh's GLB and unmerged STL aside), and none returns the same meshes
everywhere (STL without shared vertices unless merged, then 3.8x; OBJ split
at every normal seam; GLB colours quantised and the space dropped); lib3mf
reads 3MF faster but refuses packages without their OPC parts. Numbers: each format module's
docstring and ``benchmarks/bench_formats.py``.
"""
from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np

from ..errors import InputFormatError, InputNotFoundError, McubeError, ResourceError
from ..model import Mesh

READERS = {
    ".stl": ("stl", "read_stl"),
    ".ply": ("ply", "read_ply"),
    ".obj": ("obj", "read_obj"),
    ".3mf": ("threemf", "read_3mf"),
    ".glb": ("glb", "read_glb"),
}


def read_mesh(path: str | os.PathLike) -> Mesh | list[Mesh]:
    """Read an STL, PLY, OBJ, 3MF or GLB file.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    Mesh or list of Mesh
        One Mesh for STL and PLY (STL's repeated vertices merged exactly); one
        per object for OBJ, 3MF and GLB files holding several. ``space`` is
        taken from the file's ``SPACE=`` marker when present (else LPS).

    Raises
    ------
    InputNotFoundError
        The file does not exist.
    InputFormatError
        Unknown extension, or a corrupt/truncated/unsupported file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f"{path} does not exist" if not path.exists() else f"{path} is not a file")
    ext = path.suffix.lower()
    if ext not in READERS:
        raise InputFormatError(f"{path.name}: unknown mesh format {ext or '(no extension)'!r}; supported: {', '.join(READERS)}")
    module_name, func_name = READERS[ext]
    reader = getattr(importlib.import_module(f"{__package__}.{module_name}"), func_name)
    try:
        result = reader(path)
    except McubeError:
        raise
    except MemoryError:
        raise ResourceError(f"not enough memory to read {path.name}") from None
    except Exception as exc:  # untrusted file: any parser failure is the file's fault
        detail = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise InputFormatError(f"{path.name}: corrupt or unsupported {ext[1:].upper()} file ({detail})") from None
    for mesh in result if isinstance(result, list) else [result]:
        # "nan"/"inf" parse as floats in every text format (and are bit patterns in
        # binary ones); such a vertex poisons every measurement downstream.
        bad = mesh.vertices.size - int(np.count_nonzero(np.isfinite(mesh.vertices)))
        if bad:
            raise InputFormatError(f"{path.name}: {bad} vertex coordinate(s) are NaN or infinite; the file is corrupt")
    return result
