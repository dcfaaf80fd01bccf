"""Print-ready, end to end on real data: `mcube check` and admesh agree the meshes are whole."""
from __future__ import annotations

import pytest

from admesh import admesh_report, opens_as_single_manifold_part
from conftest import shared_path
from mcube.mesh.check import check_mesh
from mcube.io.mesh_read import read_mesh
from mcube.job import run_extract
from mcube.options import ExtractOptions
from mcube.presets import load_preset

CASES = {
    # name: (path parts, options)
    "headsq-skin": (("headsq", "headsq_quarter_64x64x93.nrrd"), {"iso": 500, "keep_largest": True}),
    "headsq-bone": (("headsq", "headsq_quarter_64x64x93.nrrd"), {"iso": 1150}),
    "pancreas-bone": (("ct-pancreas", "series"), {"iso": 300}),
    "totalseg-ct-bone": (("totalsegmentator", "example_ct.nii.gz"), {"iso": 300}),
    "totalseg-labels": (("totalsegmentator", "example_seg_fast.nii.gz"), {"labels": "all"}),
    "ibsi-mask": (("ibsi-digital-phantom", "nifti", "mask", "mask.nii.gz"), {}),
}


@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.parametrize("preset", ["default", "print"])
@pytest.mark.parametrize("case", list(CASES))
def test_real_meshes_pass_check_and_admesh(case, preset, tmp_path):
    parts, opts = CASES[case]
    src = shared_path(*parts)
    layers = [load_preset("print")] if preset == "print" else []
    out = tmp_path / "out"
    multi = "labels" in opts
    rep = run_extract(src, (str(out) + "/") if multi else out / "m.stl", ExtractOptions.merged(*layers, opts))
    entries = rep["labels"] if multi else [rep]
    for e in entries:
        assert e["print_ready"], (e.get("name"), e["problems"])
    for name in rep["outputs"]:
        path = out / name
        mesh = read_mesh(path)
        res = check_mesh(mesh)
        assert res.print_ready, (path, res.problems)
    if not multi:
        _admesh_agrees(out / rep["outputs"][0], entries[0], single=opts.get("keep_largest", False))


def _admesh_agrees(path, entry, single: bool):
    a = admesh_report(path)
    assert a["disconnected_facets"] == 0 and a["degenerate_facets"] == 0
    assert a["edges_fixed"] == 0 and a["facets_removed"] == 0 and a["facets_added"] == 0
    assert a["facets_reversed"] == 0 and a["backwards_edges"] == 0
    assert a["parts"] == entry["components"]
    assert a["volume_mm3"] == pytest.approx(entry["volume_mm3"], rel=1e-3)
    if single and entry["components"] == 1:
        assert opens_as_single_manifold_part(a)
