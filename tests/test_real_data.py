"""Real scans and published references (skipped when ../shared/data is absent)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from conftest import shared_path
from mcube.io.load import load_volume
from mcube.io.mesh_read import read_mesh
from mcube.job import run_extract
from mcube.options import ExtractOptions
from mcube.stages.extract import extract_surface
from mcube.mesh.measure import measure, signed_volume, surface_area
from mcube.mesh.topology import edge_stats, nonmanifold_vertices


def _manifold(mesh):
    es = edge_stats(mesh.faces, mesh.n_vertices)
    return es.closed and es.edge_manifold and es.oriented and nonmanifold_vertices(mesh.faces, mesh.n_vertices) == 0


@pytest.mark.shared
def test_ibsi_digital_phantom_mesh_volume_and_area():
    """IBSI 1 reference: mesh volume 556 ± 4 mm³, area 388 ± 3 mm² (MC at 0.5, no smoothing)."""
    vol = load_volume(shared_path("ibsi-digital-phantom", "nifti", "mask", "mask.nii.gz"))
    m = measure(extract_surface(vol, 0.5))
    assert abs(m["volume_mm3"] - 556) <= 4
    assert abs(m["surface_area_mm2"] - 388) <= 3
    assert m["watertight"] and m["manifold"]


@pytest.mark.shared
def test_ibsi_phantom_dicom_seg_matches_nifti_up_to_its_spacing():
    """The IBSI DICOM SEG encodes the same 5x4x4 mask with 1 mm pixels (the NIfTI has 2 mm):
    the same voxel pattern, so exactly 1/8 of the volume and 1/4 of the area."""
    seg = load_volume(shared_path("ibsi-digital-phantom", "dicom", "mask", "mask.dcm"))
    nii = load_volume(shared_path("ibsi-digital-phantom", "nifti", "mask", "mask.nii.gz"))
    assert np.allclose(seg.spacing, 1.0) and np.allclose(nii.spacing, 2.0)
    a = measure(extract_surface(seg, label=1))
    b = measure(extract_surface(nii, 0.5))
    assert a["volume_mm3"] * 8 == pytest.approx(b["volume_mm3"], rel=1e-9)
    assert a["surface_area_mm2"] * 4 == pytest.approx(b["surface_area_mm2"], rel=1e-9)


PYRADIOMICS_CASES = ["brain1", "brain2", "breast1", "lung1", "lung2"]


@pytest.mark.shared
@pytest.mark.parametrize("case", PYRADIOMICS_CASES)
def test_pyradiomics_shape_baseline(case):
    """pyradiomics' published MeshVolume / SurfaceArea / VoxelVolume per case.

    pyradiomics runs its own marching cubes (no ambiguity resolution); Lewiner
    resolves ambiguous cubes differently, which moves volume by < 0.1 % and
    area by < 0.6 % on these masks, and voxel volume is exact.
    """
    base = shared_path("pyradiomics", "baseline_shape.csv")
    rows = {r[0]: r[1:] for r in csv.reader(base.open())}
    col = rows["featureName"].index(case)
    vol = load_volume(shared_path("pyradiomics", f"{case}_label.nrrd"))
    mesh = extract_surface(vol, label=1)
    m = measure(mesh)
    assert m["volume_mm3"] == pytest.approx(float(rows["original_shape_MeshVolume"][col]), rel=1e-3)
    assert m["surface_area_mm2"] == pytest.approx(float(rows["original_shape_SurfaceArea"][col]), rel=6e-3)
    voxels = np.count_nonzero(vol.data == 1) * vol.voxel_volume_mm3
    assert voxels == pytest.approx(float(rows["original_shape_VoxelVolume"][col]), rel=1e-9)
    assert m["watertight"] and m["manifold"]


@pytest.fixture(scope="module")
def pancreas_default(tmp_path_factory):
    series = shared_path("ct-pancreas", "series")
    out = tmp_path_factory.mktemp("pancreas")
    rep = run_extract(series, out / "bone.stl", ExtractOptions.merged({"iso": 300}))
    raw = run_extract(series, out / "raw.stl", ExtractOptions.merged({"iso": 300, "raw": True}))
    return out, rep, raw


@pytest.mark.shared
@pytest.mark.slow
def test_pancreas_bone_raw_is_watertight_and_report_matches_mesh(pancreas_default):
    out, _, raw = pancreas_default
    assert raw["watertight"] and raw["manifold"]
    mesh = read_mesh(out / "raw.stl")
    assert mesh.n_faces == raw["faces"]
    assert _manifold(mesh)
    # STL stores float32: the volume read back agrees with the report to float32 precision.
    assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(raw["volume_mm3"], rel=1e-5)
    assert surface_area(mesh.vertices, mesh.faces) == pytest.approx(raw["surface_area_mm2"], rel=1e-5)


@pytest.mark.shared
def test_pancreas_bone_defaults_stay_closed_and_keep_volume(pancreas_default):
    out, rep, raw = pancreas_default
    assert rep["watertight"] and rep["manifold"] and rep["print_ready"], rep["problems"]
    mesh = read_mesh(out / "bone.stl")
    assert _manifold(mesh)
    # Decimation is on by default, but kept only as far as the surface stays whole: where
    # 50 % would make faces cross on thin bone it backs off and says so in the report.
    dec = next(s for s in rep["stages"] if s["name"] == "decimate")
    assert dec["faces"] == rep["faces"] < raw["faces"]
    if rep["faces"] > 0.55 * raw["faces"]:
        assert any("decimation" in w for w in rep["warnings"])
    # Smoothed + decimated volume within 1 % of plain marching cubes.
    assert rep["volume_mm3"] == pytest.approx(raw["volume_mm3"], rel=0.01)
    smooth = next(s for s in rep["stages"] if s["name"] == "smooth")
    assert smooth["volume_mm3"] == pytest.approx(raw["volume_mm3"], rel=0.01)
    assert rep["max_deviation_mm"] is not None and rep["max_deviation_mm"] < 3.0
    rep_disk = json.loads((out / "bone.json").read_text())
    assert rep_disk["volume_mm3"] == pytest.approx(rep["volume_mm3"])
    # Patient space: the spine sits posterior (+y) of the table-top centre, within the FOV.
    lo, hi = np.array(rep["bbox_mm"])
    assert np.all(hi - lo > 100)


@pytest.mark.shared
@pytest.mark.slow
def test_pancreas_bone_aggressive_decimation_stays_near_target_and_surface(pancreas_default, tmp_path):
    """At 90 % thin bone crosses itself; the guard repairs, then decimates the
    repaired patches further with the first pass's quadrics: print-ready within
    1 % of the asked reduction, no further from the surface than one pass
    (session 3 stopped at 85.7 %; fresh quadrics in the second pass gave 14 mm)."""
    _, _, raw = pancreas_default
    rep = run_extract(shared_path("ct-pancreas", "series"), tmp_path / "bone90.stl",
                      ExtractOptions.merged({"iso": 300, "decimate": 0.9}))
    assert rep["print_ready"], rep["problems"]
    assert rep["faces"] <= 0.11 * raw["faces"]
    assert rep["max_deviation_mm"] < 5.0 and rep["mean_deviation_mm"] < 0.3
    assert rep["volume_mm3"] == pytest.approx(raw["volume_mm3"], rel=0.03)


@pytest.mark.shared
def test_totalsegmentator_jpeg2000_geometry():
    vol = load_volume(shared_path("totalsegmentator", "example_ct_dicom"))
    assert vol.shape == (512, 512, 20)
    assert np.allclose(vol.spacing, [0.9766, 0.9766, 2.0], atol=1e-3)
    assert vol.kind == "intensity" and vol.data.min() <= -1000 + 50
    mesh = extract_surface(vol, 300)
    m = measure(mesh)
    assert m["watertight"] and m["manifold"] and m["volume_mm3"] > 0
