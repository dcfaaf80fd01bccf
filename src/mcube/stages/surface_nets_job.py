"""A label map's structures through mcube's extract job with the surface-nets engine.

The prototype of ``mcube.pipeline.mesh_labels`` on :func:`label_surfaces`:
one pass makes every selected label's surface, then each structure goes
through the same post-processing, validation and report as before
(:func:`mcube.pipeline.finish_mesh`). An unsmoothed surface (``--raw``)
passes its cheap check (:meth:`LabelSurfaces.check`) so that the
self-intersection test is not run twice for nothing.
"""
from __future__ import annotations

import time

import numpy as np

from ..model import Mesh, Volume
from .surface_nets import label_surfaces


def mesh_labels_surface_nets(volume: Volume, targets, opts, *, normals: bool = True) -> list:
    """Results (mesh and report entry) for every label target, like ``mesh_labels``."""
    from ..pipeline import Result, finish_mesh

    t0 = time.perf_counter()
    surfaces = label_surfaces(volume, [t.label for t in targets], raw=opts.raw)
    per_label_s = (time.perf_counter() - t0) / max(len(targets), 1)
    present = set(int(v) for v in surfaces.labels)
    results = []
    for tgt in targets:
        if int(tgt.label) not in present:
            results.append(Result(Mesh(np.zeros((0, 3)), np.zeros((0, 3))),
                                  {"label": tgt.label, "name": tgt.name, "error": f"label {tgt.label} is absent"}))
            continue
        mesh = surfaces.mesh(int(tgt.label))
        stage = {"name": "extract", "seconds": round(per_label_s, 4), "faces": mesh.n_faces,
                 "volume_mm3": _volume(mesh), "engine": "surfacenets"}
        check = surfaces.check(int(tgt.label)) if surfaces.raw else None
        res = finish_mesh(mesh, [stage], opts, target=tgt, iso=0.5, inside="above",
                          voxel_volume_mm3=surfaces.voxel_volume_mm3(int(tgt.label)), normals_field=None,
                          label_map=True, normals=normals, check=check)
        res.report["voxel_count"] = int(surfaces.voxel_counts[surfaces.index(tgt.label)])
        results.append(res)
    return results


def _volume(mesh: Mesh) -> float:
    from ..mesh.measure import signed_volume

    return signed_volume(mesh.vertices, mesh.faces)
