"""Run admesh (a real STL consumer) on a mesh and parse its verdict.

admesh welds an STL's float32 corners exactly, checks the facets and reports
what it had to repair; a mesh that opens as one part with nothing fixed is one
a slicer takes as is. Tests skip when ``/usr/bin/admesh`` is absent.
"""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

ADMESH = shutil.which("admesh")

needs_admesh = pytest.mark.skipif(ADMESH is None, reason="admesh not installed")

_FIELDS = {
    "parts": r"Number of parts\s*:\s*(\d+)",
    "degenerate_facets": r"Degenerate facets\s*:\s*(\d+)",
    "edges_fixed": r"Edges fixed\s*:\s*(\d+)",
    "facets_removed": r"Facets removed\s*:\s*(\d+)",
    "facets_added": r"Facets added\s*:\s*(\d+)",
    "facets_reversed": r"Facets reversed\s*:\s*(\d+)",
    "backwards_edges": r"Backwards edges\s*:\s*(\d+)",
    "normals_fixed": r"Normals fixed\s*:\s*(\d+)",
    "volume_mm3": r"Volume\s*:\s*([-\d.eE+]+)",
}
# "Original" and "Final" columns of the facet table.
_TABLE = {
    "facets": r"Number of facets\s*:\s*(\d+)\s+(\d+)",
    "disconnected_facets": r"Total disconnected facets\s*:\s*(\d+)\s+(\d+)",
}


def write_stl(mesh, path: Path) -> Path:
    """Binary STL through the project writer, or a minimal local one when it is absent."""
    try:
        from mcube.io.mesh_write import write_mesh
    except ImportError:
        write_mesh = None
    if write_mesh is not None:
        return write_mesh(mesh, path)
    v, f = mesh.vertices, mesh.faces
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    rec = np.zeros(len(f), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"], rec["v"] = n, tri
    with open(path, "wb") as fh:
        fh.write(b"mcube test STL".ljust(80, b" "))
        fh.write(np.uint32(len(f)).tobytes())
        fh.write(rec.tobytes())
    return Path(path)


def admesh_report(stl_path: Path) -> dict:
    """admesh's counts for an STL: parts, degenerate/disconnected facets, what it fixed.

    ``disconnected_facets`` and ``facets`` are the "Original" column (before
    admesh's repairs); ``*_final`` keys hold the "Final" column.
    """
    if ADMESH is None:
        pytest.skip("admesh not installed")
    out = subprocess.run([ADMESH, str(stl_path)], capture_output=True, text=True, timeout=120).stdout
    rep: dict = {}
    for key, pat in _FIELDS.items():
        m = re.search(pat, out)
        if m is None:
            raise AssertionError(f"admesh output has no {key!r}:\n{out}")
        rep[key] = float(m.group(1)) if key == "volume_mm3" else int(m.group(1))
    for key, pat in _TABLE.items():
        m = re.search(pat, out)
        if m is None:
            raise AssertionError(f"admesh output has no {key!r}:\n{out}")
        rep[key], rep[key + "_final"] = int(m.group(1)), int(m.group(2))
    return rep


def opens_as_single_manifold_part(rep: dict) -> bool:
    """One part, and admesh had nothing to connect, repair, add, remove or flip."""
    return (rep["parts"] == 1 and rep["disconnected_facets"] == 0 and rep["degenerate_facets"] == 0
            and rep["edges_fixed"] == 0 and rep["facets_removed"] == 0 and rep["facets_added"] == 0
            and rep["facets_reversed"] == 0 and rep["backwards_edges"] == 0)
