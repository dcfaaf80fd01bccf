"""Short human-readable summaries for the terminal (the JSON report has everything)."""
from __future__ import annotations

import os

#: Up to this many structures get a line each; more are summarised by counts.
MAX_LINES = 10


def _deviation(r: dict) -> str:
    """What the deviation figures are, said with them (the report's is against the extracted
    surface, smoothing included; an error bound is the decimation's own, against its input).
    Nothing when no mesh stage changed the extracted surface."""
    dev = r.get("max_deviation_mm")
    stages = r.get("stages", [])
    changed = any(s.get("name") not in ("extract", "validate", "deviation") for s in stages)
    extracted = "surface-nets" if stages and stages[0].get("engine") == "surfacenets" else "marching-cubes"
    out = f", at most {dev:.2f} mm from the {extracted} surface" if isinstance(dev, (int, float)) and changed else ""
    bound = (r.get("options") or {}).get("max_error_mm")
    dec = next((s for s in stages if s.get("name") == "decimate"), None)
    if bound and dec is not None and dec.get("max_error_mm") is not None:
        out += f" (decimation within {dec['max_error_mm']:.3g} mm of the smoothed surface, bound {bound:g} mm)"
    return out


def _mesh_line(r: dict) -> str:
    flags = ["watertight" if r.get("watertight") else "OPEN", "manifold" if r.get("manifold") else "NON-MANIFOLD"]
    if r.get("print_ready") is False:
        flags.append("not print-ready: " + "; ".join(r.get("problems", [])))
    elif r.get("print_ready"):
        flags.append("print-ready")
    return (f"{r['volume_ml']:.2f} mL ({r['volume_mm3']:.0f} mm³), area {r['surface_area_mm2']:.0f} mm², "
            f"{r['faces']} faces, {r['components']} part(s){_deviation(r)}; {', '.join(flags)}")


def _where(paths: list[str]) -> str:
    """The written files with their folder: each path when few, else the folder and a count."""
    if len(paths) <= 3:
        return ", ".join(paths)
    folders = {os.path.dirname(p) or "." for p in paths}
    exts = sorted({os.path.splitext(p)[1] for p in paths})
    where = next(iter(folders)) if len(folders) == 1 else "several folders"
    return f"{len(paths)} {'/'.join(exts)} files in {where}{os.sep}"


def summarize(rep: dict) -> str:
    lines = [f"warning: {w}" for w in rep.get("warnings", [])]
    if "labels" in rep:
        entries = rep["labels"]
        if len(entries) <= MAX_LINES:
            for r in entries:
                name = r.get("name") or f"label {r.get('label')}"
                lines.append(f"{name}: " + (r["error"] if "error" in r else _mesh_line(r)))
        else:
            failed = [r for r in entries if "error" in r]
            meshed = [r for r in entries if "error" not in r]
            bad = [r for r in meshed if not r.get("print_ready")]
            lines.append(f"{len(meshed)} structure(s) meshed, {len(meshed) - len(bad)} print-ready"
                         + (f", {len(failed)} without a surface" if failed else ""))
            for r in (bad + failed)[:5]:
                name = r.get("name") or f"label {r.get('label')}"
                lines.append(f"  {name}: " + (r["error"] if "error" in r else "; ".join(r.get("problems", []))))
            if len(bad) + len(failed) > 5:
                lines.append(f"  ... and {len(bad) + len(failed) - 5} more; names and figures are in the report")
    else:
        lines.append(_mesh_line(rep))
    written = rep.get("output_paths") or rep.get("outputs", [])
    extra = f"; preview {rep['preview']}" if rep.get("preview") else ""
    lines.append(f"wrote {_where(written)} ({rep['space']} mm), report {rep.get('report_path', 'report')}{extra} "
                 f"in {rep['seconds']:.1f} s")
    return "\n".join(lines)


def format_info(d: dict) -> str:
    lines = []
    for k, v in d.items():
        if isinstance(v, list) and v and isinstance(v[0], dict):
            lines.append(f"{k}:")
            for item in v:
                lines.append("  - " + ", ".join(f"{a}={b}" for a, b in item.items()))
        elif isinstance(v, dict):
            lines.append(f"{k}:")
            for a, b in v.items():
                lines.append(f"  {a}: {b}")
        else:
            lines.append(f"{k}: {v}")
    return "\n".join(lines)
