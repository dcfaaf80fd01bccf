"""Short human-readable summaries for the terminal (the JSON report has everything)."""
from __future__ import annotations


def _mesh_line(r: dict) -> str:
    flags = []
    flags.append("watertight" if r.get("watertight") else "OPEN")
    flags.append("manifold" if r.get("manifold") else "NON-MANIFOLD")
    if r.get("print_ready") is False:
        flags.append("not print-ready: " + "; ".join(r.get("problems", [])))
    dev = r.get("max_deviation_mm")
    dev_s = f", max dev {dev:.2f} mm" if isinstance(dev, (int, float)) else ""
    return (f"{r['volume_ml']:.2f} mL ({r['volume_mm3']:.0f} mm³), area {r['surface_area_mm2']:.0f} mm², "
            f"{r['faces']} faces, {r['components']} component(s){dev_s}, {', '.join(flags)}")


def summarize(rep: dict) -> str:
    lines = []
    for w in rep.get("warnings", []):
        lines.append(f"warning: {w}")
    if "labels" in rep:
        for r in rep["labels"]:
            name = r.get("name") or f"label {r.get('label')}"
            lines.append(f"{name}: " + (r["error"] if "error" in r else _mesh_line(r)))
    else:
        lines.append(_mesh_line(rep))
    lines.append(f"wrote {', '.join(rep['outputs'])} and {rep.get('report_path', 'report')} "
                 f"({rep['space']} mm) in {rep['seconds']:.1f} s")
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
