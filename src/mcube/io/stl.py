"""Binary STL writer and binary/ASCII STL reader.

Writing
    The whole file body is one NumPy structured array (normal, three
    vertices, attribute count: 50 bytes a facet) written in one call - about
    0.2 s per million facets on an idle machine. The 80-byte header reads
    ``mcube SPACE=LPS`` (or RAS; NUL-padded), the convention 3D Slicer uses,
    so tools can tell the patient space. Facet normals are computed from the winding, ``(B-A) x (C-A)``.

Binary detection guard
    PrusaSlicer and admesh call an STL ASCII when none of the 128 bytes after
    the 84-byte header is above 127. Real float data almost always has such a
    byte, but a mesh of small, "round" positive coordinates need not (three
    facets on a 0.5 mm grid in the positive octant are enough). When the
    first 128 bytes fail the test, the writer changes the *normal* of the
    first facet - never a vertex and never the attribute count, which some
    programs read as a colour: a zero x component is written as -0.0 (the
    sign bit makes byte 3 equal 0x80; -0.0 == 0.0), otherwise bit 7 of the
    lowest mantissa byte of x is set (at most 128 ulp, a < 2e-5 relative
    change of an advisory value that every slicer recomputes anyway).
    The result is deterministic and the geometry is untouched.

Reading
    Binary when the size matches ``84 + 50 * n`` (even when the header starts
    with "solid", as many exporters write), ASCII when the file starts with
    ``solid`` and has ``facet`` records; otherwise a truncated/corrupt file is
    an :class:`~mcube.errors.InputFormatError`. STL repeats every vertex in
    every facet; the reader merges identical float32 positions exactly
    (first-occurrence order), so a closed surface comes back closed.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFormatError
from ..model import Mesh
from .atomic import atomic_open
from .mesh_write import facet_normals, merge

STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])
assert STL_DTYPE.itemsize == 50


def stl_header(space: str) -> bytes:
    # NUL padding: tools that print the header (admesh) stop at the first NUL.
    return f"mcube SPACE={space}".encode("ascii").ljust(80, b"\0")


def stl_records(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The facet records of a mesh, with the binary-detection guard applied."""
    tri = vertices.astype(np.float32)[faces]
    rec = np.empty(len(faces), dtype=STL_DTYPE)
    rec["normal"] = facet_normals(tri)
    rec["vertices"] = tri
    rec["attr"] = 0
    guard_binary_detection(rec)
    return rec


def guard_binary_detection(rec: np.ndarray) -> None:
    """Make sure one of the first 128 body bytes exceeds 127 (see module notes)."""
    if len(rec) == 0:
        return
    body = rec.view(np.uint8)
    if body[:128].max() > 127:
        return
    nx = rec["normal"][0, 0]
    if nx == 0:
        rec["normal"][0, 0] = -0.0
    else:
        first = rec[:1].view(np.uint8)
        first[0] |= 0x80  # lowest mantissa byte of normal x (little-endian)


def write_stl(meshes: Sequence[Mesh], path, *, space: str = "LPS") -> None:
    """Write bodies (already in ``space``) merged into one binary STL."""
    vertices, faces, _, _ = merge(meshes)
    rec = stl_records(vertices, faces)
    with atomic_open(path, "wb") as fh:
        fh.write(stl_header(space))
        fh.write(np.uint32(len(rec)).tobytes())
        fh.write(memoryview(rec.view(np.uint8)))


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------
def merge_float32_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact duplicate merge of float32 points, first-occurrence order.

    Equivalent to ``np.unique(points, axis=0, return_inverse=True)`` on the
    float32 rows (+0.0 and -0.0 count as equal) but about 5x faster: the rows
    are compared as the bit patterns of their three float32 values, sorted
    with a two-key ``lexsort``.

    Returns
    -------
    unique : (U, 3) float32
    inverse : (N,) int64 with ``unique[inverse] == points``
    """
    pts = np.ascontiguousarray(points, dtype=np.float32) + np.float32(0.0)  # -0.0 -> +0.0
    n = len(pts)
    if n == 0:
        return pts.reshape(0, 3), np.zeros(0, np.int64)
    bits = pts.view(np.uint32)
    xy = (bits[:, 0].astype(np.uint64) << np.uint64(32)) | bits[:, 1]
    order = np.lexsort((bits[:, 2], xy))
    xs, zs = xy[order], bits[order, 2]
    new = np.empty(n, dtype=bool)
    new[0] = True
    new[1:] = (xs[1:] != xs[:-1]) | (zs[1:] != zs[:-1])
    group = np.cumsum(new) - 1  # sorted group id
    first = order[new]  # lexsort is stable: earliest occurrence of each group
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = rank[group]
    unique = np.empty((len(first), 3), dtype=np.float32)
    unique[rank] = pts[first]
    return unique, inverse


def _space_from_header(text: bytes) -> str:
    m = re.search(rb"SPACE=(LPS|RAS)", text, flags=re.IGNORECASE)
    return m.group(1).decode().upper() if m else "LPS"


def _mesh_from_triangles(tri: np.ndarray, space: str, name: str | None) -> Mesh:
    unique, inverse = merge_float32_points(tri.reshape(-1, 3))
    return Mesh(vertices=unique.astype(np.float64), faces=inverse.reshape(-1, 3), name=name, space=space)


def read_stl(path) -> Mesh:
    """Read a binary or ASCII STL into a Mesh with shared vertices."""
    path = Path(path)
    data = path.read_bytes()
    size = len(data)
    n = int(np.frombuffer(data, "<u4", 1, 80)[0]) if size >= 84 else -1
    expected = 84 + 50 * n
    looks_ascii = data[:1024].lstrip().lower().startswith(b"solid") and b"facet" in data[:4096].lower()
    if n >= 0 and size == expected:
        return _read_binary(data, n, path.name)
    if looks_ascii:
        return _read_ascii(data, path.name)
    if n >= 0 and size > expected and n > 0:
        return _read_binary(data, n, path.name)  # trailing bytes after the facets: tolerated
    if size < 84:
        raise InputFormatError(f"{path.name}: not an STL file ({size} bytes, too short for a binary header)")
    raise InputFormatError(
        f"{path.name}: truncated or corrupt binary STL: the header announces {n} facets "
        f"({expected} bytes) but the file has {size} bytes"
    )


def _read_binary(data: bytes, n: int, name: str) -> Mesh:
    rec = np.frombuffer(data, dtype=STL_DTYPE, count=n, offset=84)
    tri = rec["vertices"]
    if not np.all(np.isfinite(tri)):
        raise InputFormatError(f"{name}: the STL has NaN or infinite vertex coordinates")
    header = data[:80]
    return _mesh_from_triangles(tri, _space_from_header(header), None)


_VERTEX = re.compile(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)", re.IGNORECASE)


def _read_ascii(data: bytes, name: str) -> Mesh:
    first_line = data.lstrip().split(b"\n", 1)[0]
    coords = _VERTEX.findall(data)
    n_facets = len(re.findall(rb"\bendfacet\b", data, flags=re.IGNORECASE))
    if len(coords) == 0 or len(coords) != 3 * n_facets:
        raise InputFormatError(
            f"{name}: corrupt ASCII STL ({len(coords)} vertices for {n_facets} facets; need 3 per facet)"
        )
    try:
        tri = np.array(coords, dtype=np.float64).astype(np.float32)
    except ValueError:
        raise InputFormatError(f"{name}: corrupt ASCII STL (a vertex coordinate is not a number)") from None
    if not np.all(np.isfinite(tri)):
        raise InputFormatError(f"{name}: the STL has NaN or infinite vertex coordinates")
    solid_name = first_line[5:].strip().decode("utf-8", "replace") or None
    if solid_name and solid_name.upper().startswith("SPACE="):
        solid_name = None
    return _mesh_from_triangles(tri.reshape(-1, 3, 3), _space_from_header(first_line), solid_name)
