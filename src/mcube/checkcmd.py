"""`mcube check`: read meshes, validate, print a table or JSON, return the exit code."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def run_check(paths: list[Path], *, json_out: bool = False) -> int:
    from .mesh.check import check_mesh
    from .io.mesh_read import read_mesh

    results = []
    for p in paths:
        mesh = read_mesh(p)
        bodies = mesh if isinstance(mesh, list) else [mesh]
        for i, body in enumerate(bodies):
            res = check_mesh(body)
            d = res.to_dict()
            d["file"] = str(p)
            if len(bodies) > 1:
                d["body"] = body.name or i
            results.append(d)
    ok = all(r["print_ready"] for r in results)
    if json_out:
        typer.echo(json.dumps(results if len(results) > 1 else results[0], indent=2, default=str))
    else:
        for r in results:
            who = r["file"] + (f" [{r['body']}]" if "body" in r else "")
            status = "PRINT-READY" if r["print_ready"] else "NOT PRINT-READY"
            typer.echo(f"{who}: {status}")
            for k in ("faces", "vertices", "shells", "volume_mm3", "area_mm2", "bbox_mm"):
                if k in r:
                    v = r[k]
                    typer.echo(f"  {k:14s} {v:.3f}" if isinstance(v, float) else f"  {k:14s} {v}")
            for prob in r.get("problems", []):
                typer.echo(f"  problem: {prob}")
    from .errors import ValidationError

    return 0 if ok else ValidationError.exit_code
