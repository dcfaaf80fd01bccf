"""Run PrusaSlicer's console (a real STL/OBJ/3MF consumer) on a file and parse what it read.

``prusa-slicer --info FILE`` loads the file as a print job would and prints,
per object, its facet count, whether it is manifold, its volume and its
bounding box; ``--export-3mf`` writes back what it loaded (object names
included). Tests skip when ``prusa-slicer`` is not on the PATH (Debian:
``apt-get install prusa-slicer``; the console commands need no display).
"""
from __future__ import annotations

import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest

PRUSA = shutil.which("prusa-slicer")

needs_prusaslicer = pytest.mark.skipif(PRUSA is None, reason="prusa-slicer not installed")


def _run(args: list[str]) -> str:
    if PRUSA is None:
        pytest.skip("prusa-slicer not installed")
    p = subprocess.run([PRUSA, "--loglevel", "1", *args], capture_output=True, timeout=300)
    out = p.stdout.decode("utf-8", "replace")
    if p.returncode != 0:
        raise AssertionError(f"prusa-slicer {' '.join(args)} failed ({p.returncode}):\n{out}\n"
                         f"{p.stderr.decode('utf-8', 'replace')[-2000:]}")
    return out


def prusa_info(path: Path) -> list[dict]:
    """One dict per object PrusaSlicer loaded: facets, manifold, volume_mm3, parts, min/max corner."""
    objects = []
    for block in re.split(r"^\[", _run(["--info", str(path)]), flags=re.M)[1:]:
        kv = dict(re.findall(r"^(\w+) = (.*)$", block, flags=re.M))
        if "number_of_facets" not in kv:
            continue  # a log line, not an object
        objects.append({
            "facets": int(kv["number_of_facets"]),
            "manifold": kv.get("manifold", "").strip() == "yes",
            "volume_mm3": float(kv["volume"]),
            "parts": int(kv.get("number_of_parts", "0").strip() or 0),
            "min": [float(kv[f"min_{a}"]) for a in "xyz"],
            "max": [float(kv[f"max_{a}"]) for a in "xyz"],
        })  # fmt: skip
    return objects


def prusa_loaded_objects(path: Path, tmp: Path) -> list[dict]:
    """Per object PrusaSlicer loaded: its ``name`` and the ``repairs`` it made (from the 3MF it writes back).

    ``repairs`` holds PrusaSlicer's own counters for the object's first
    volume: edges_fixed, degenerate_facets, facets_removed, facets_reversed,
    backwards_edges (all 0 for a file it takes as is).
    """
    out = tmp / "prusa_reexport.3mf"
    _run(["--export-3mf", "-o", str(out), str(path)])
    with zipfile.ZipFile(out) as zf:
        config = zf.read("Metadata/Slic3r_PE_model.config").decode("utf-8")
    objects = []
    for obj in re.findall(r"<object\b.*?</object>", config, flags=re.S):
        m = re.search(r'<metadata type="object" key="name" value="([^"]*)"', obj)
        mesh = re.search(r"<mesh ([^>]*)/>", obj)
        repairs = {k: int(v) for k, v in re.findall(r'(\w+)="(\d+)"', mesh.group(1))} if mesh else {}
        objects.append({"name": m.group(1) if m else None, "repairs": repairs})
    return objects
