"""A self-contained HTML page for a batch: ``OUTDIR/report.html``.

One row per case: a preview thumbnail, status, volume, surface area, faces,
watertight and the error of failed cases; per-label rows of label maps fold
out under their case. Columns sort on a click (a few lines of inline
JavaScript, no CDN, no network): the page works offline and can be mailed on
its own, because each thumbnail is embedded as a base64 PNG. The full-size
preview of each case is also written to ``OUTDIR/<case>/preview.png`` (and
reused when newer than the case's report, so ``--resume`` does not redraw
finished cases).

Only what the manifest holds goes into the page: case ids, file names and
measurements - no header values of the inputs.
"""
from __future__ import annotations

import base64
import html
import logging
import os
from pathlib import Path
from typing import Sequence

from ..io.atomic import atomic_write_text

log = logging.getLogger("mcube")

PREVIEW_NAME = "preview.png"
PREVIEW_SIZE = (900, 315)
THUMB_WIDTH = 360

_CSS = """
body{font:14px/1.4 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#1d1f23;background:#fafafa}
h1{font-size:20px;margin:0 0 4px}
p.summary{margin:0 0 16px;color:#555}
table{border-collapse:collapse;background:#fff;box-shadow:0 1px 3px rgba(0,0,0,.12)}
th,td{padding:6px 10px;border-bottom:1px solid #e3e3e3;text-align:left;vertical-align:middle}
th{background:#2b2f36;color:#fff;cursor:pointer;user-select:none;white-space:nowrap;position:sticky;top:0}
th[aria-sort=ascending]::after{content:" \\25B2"}
th[aria-sort=descending]::after{content:" \\25BC"}
td.num{text-align:right;font-variant-numeric:tabular-nums}
tr.failed td{background:#fff1f0}
span.status{font-weight:600}
tr.ok span.status{color:#17803d}
tr.failed span.status{color:#c0262d}
td.err{max-width:420px;color:#8a1c1c;font-size:13px}
img.thumb{display:block;width:360px;height:auto;background:#1c1e22;border-radius:3px}
details table{box-shadow:none;margin-top:4px}
details td,details th{padding:2px 8px;font-size:12px;background:#fff;color:#1d1f23;cursor:default;position:static}
.noprev{color:#888;font-size:12px}
"""

# Sort on data-v: numbers numerically, everything else as text; empty values last either way.
_JS = """
(function(){
  var table=document.getElementById('cases'), body=table.tBodies[0];
  var heads=table.tHead.rows[0].cells;
  function key(row,i){var v=row.cells[i].getAttribute('data-v');return v===null?row.cells[i].textContent:v;}
  for(var i=0;i<heads.length;i++){(function(i){
    if(heads[i].hasAttribute('data-nosort'))return;
    heads[i].addEventListener('click',function(){
      var asc=heads[i].getAttribute('aria-sort')!=='ascending';
      for(var j=0;j<heads.length;j++)heads[j].removeAttribute('aria-sort');
      heads[i].setAttribute('aria-sort',asc?'ascending':'descending');
      var num=heads[i].getAttribute('data-type')==='num';
      var rows=Array.prototype.slice.call(body.rows);
      rows.sort(function(a,b){
        var x=key(a,i),y=key(b,i);
        if(x===''&&y==='')return 0; if(x==='')return 1; if(y==='')return -1;
        var c=num?(parseFloat(x)-parseFloat(y)):x.localeCompare(y,undefined,{numeric:true});
        return asc?c:-c;});
      rows.forEach(function(r){body.appendChild(r);});
    });})(i);}
  Array.prototype.forEach.call(document.querySelectorAll('img.thumb'),function(img){
    img.addEventListener('error',function(){var s=document.createElement('span');
      s.className='noprev';s.textContent='preview unreadable';img.replaceWith(s);});});
})();
"""

COLUMNS = [  # header, data type, sortable
    ("Preview", "text", False),
    ("Case", "text", True),
    ("Status", "text", True),
    ("Volume (mL)", "num", True),
    ("Surface area (mm²)", "num", True),
    ("Faces", "num", True),
    ("Watertight", "text", True),
    ("Print-ready", "text", True),
    ("Labels", "num", True),
    ("Error", "text", True),
]


def _esc(v) -> str:
    return html.escape("" if v is None else str(v), quote=True)


def _fmt(v, digits: int) -> str:
    if v is None or v == "":
        return ""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return _esc(v)
    return f"{x:,.{digits}f}" if digits else f"{int(round(x)):,}"


def case_preview(outdir: Path, row: dict, *, size: tuple[int, int] = PREVIEW_SIZE) -> Path | None:
    """``OUTDIR/<case>/preview.png`` for a finished case (rendered unless up to date); None if impossible.

    A case whose meshes cannot be read or drawn gets no preview and a log
    line; the page shows "no preview" for it instead of failing the report.
    """
    from ..errors import McubeError
    from .preview import render_preview, report_meshes

    outputs = row.get("outputs") or []
    if row.get("status") != "ok" or not outputs or not row.get("report"):
        return None
    report = outdir / row["report"]
    target = report.parent / PREVIEW_NAME
    try:
        if target.is_file() and report.is_file() and target.stat().st_mtime >= report.stat().st_mtime:
            return target
        render_preview(report_meshes(report), target, size=size)
        return target
    except McubeError as exc:
        log.warning("%s: no preview (%s)", row.get("case"), exc)
    except (OSError, ValueError, MemoryError) as exc:
        log.warning("%s: no preview (%s)", row.get("case"), type(exc).__name__)
    return None


def _thumbnail(png: Path) -> tuple[str, int, int] | None:
    """A base64 PNG data URI at THUMB_WIDTH, with its pixel size."""
    import io

    from PIL import Image

    try:
        with Image.open(png) as im:
            im = im.convert("RGB")
            if im.width > THUMB_WIDTH:
                h = max(1, round(im.height * THUMB_WIDTH / im.width))
                im = im.resize((THUMB_WIDTH, h), Image.Resampling.LANCZOS)
            buf = io.BytesIO()
            im.save(buf, format="PNG", optimize=True)
            w, h = im.size
    except (OSError, ValueError):
        return None
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii"), w, h


def _labels_cell(labels: list[dict] | None) -> str:
    if not labels:
        return '<td class="num" data-v=""></td>'
    rows = "".join(
        f"<tr><td>{_esc(e.get('label'))}</td><td>{_esc(e.get('name'))}</td>"
        f"<td class=\"num\">{_fmt(e.get('volume_ml'), 3)}</td>"
        f"<td class=\"num\">{_fmt(e.get('surface_area_mm2'), 1)}</td>"
        f"<td class=\"num\">{_fmt(e.get('faces'), 0)}</td><td>{_yes_no(e.get('watertight'))}</td>"
        f"<td>{_yes_no(e.get('print_ready'))}</td>"
        f"<td>{_esc(e.get('error'))}</td></tr>"
        for e in labels
    )
    inner = ("<table><thead><tr><th>id</th><th>name</th><th>mL</th><th>mm²</th><th>faces</th><th>watertight</th>"
             f"<th>print-ready</th><th>error</th></tr></thead><tbody>{rows}</tbody></table>")
    return f'<td class="num" data-v="{len(labels)}"><details><summary>{len(labels)}</summary>{inner}</details></td>'


def _yes_no(v) -> str:
    return "" if v is None or v == "" else ("yes" if v in (True, "True", "true", 1) else "no")


def _row_html(outdir: Path, row: dict, preview: Path | None) -> str:
    status = str(row.get("status") or "")
    cls = status if status in ("ok", "failed", "interrupted", "pending") else "other"
    cells = []
    thumb = _thumbnail(preview) if preview is not None else None
    if thumb is not None:
        uri, w, h = thumb
        rel = os.path.relpath(preview, outdir).replace(os.sep, "/")
        cells.append(f'<td><a href="{_esc(rel)}"><img class="thumb" src="{uri}" width="{w}" height="{h}" '
                     f'alt="preview of {_esc(row.get("case"))}"></a></td>')
    else:
        cells.append('<td><span class="noprev">no preview</span></td>')
    cells.append(f'<td data-v="{_esc(row.get("case"))}">{_esc(row.get("case"))}'
                 f'<br><small>{_esc(row.get("input"))}</small></td>')
    cells.append(f'<td data-v="{_esc(status)}"><span class="status">{_esc(status)}</span></td>')
    for key, digits in (("volume_ml", 3), ("surface_area_mm2", 1), ("faces", 0)):
        v = row.get(key)
        cells.append(f'<td class="num" data-v="{"" if v is None else _esc(v)}">{_fmt(v, digits)}</td>')
    for key in ("watertight", "print_ready"):
        yn = _yes_no(row.get(key))
        cells.append(f'<td data-v="{yn}">{yn}</td>')
    cells.append(_labels_cell(row.get("labels")))
    cells.append(f'<td class="err" data-v="{_esc(row.get("error"))}">{_esc(row.get("error"))}</td>')
    return f'<tr class="{cls}" data-case="{_esc(row.get("case"))}">{"".join(cells)}</tr>'


def write_html_report(outdir: str | os.PathLike, manifest_rows: Sequence[dict], *, previews: bool = True,
                      title: str | None = None) -> Path:
    """Write ``OUTDIR/report.html`` for a batch (and each case's ``preview.png``).

    Parameters
    ----------
    outdir : path
        The batch output folder (manifest row paths are relative to it).
    manifest_rows : sequence of dict
        ``manifest.json`` "cases" rows: case, input, status, error, outputs,
        report, volume_ml, surface_area_mm2, faces, watertight, labels.
    previews : bool
        Render missing or stale previews of finished cases (False: embed
        only those already on disk).
    title : str, optional
        Page heading (default "mcube batch: <folder name>").

    Returns
    -------
    Path
        The report file (written atomically).
    """
    outdir = Path(outdir)
    rows = list(manifest_rows)
    body = []
    for row in rows:
        preview = case_preview(outdir, row) if previews else _existing_preview(outdir, row)
        body.append(_row_html(outdir, row, preview))
    counts: dict[str, int] = {}
    for r in rows:
        counts[str(r.get("status"))] = counts.get(str(r.get("status")), 0) + 1
    summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
    heads = "".join(
        f'<th scope="col" data-type="{t}"{"" if s else " data-nosort"}>{_esc(h)}</th>' for h, t, s in COLUMNS
    )
    heading = title or f"mcube batch: {outdir.resolve().name}"
    page = (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{_esc(heading)}</title><meta name=\"viewport\" content=\"width=device-width\">"
        f"<style>{_CSS}</style></head><body>"
        f"<h1>{_esc(heading)}</h1><p class=\"summary\">{len(rows)} case(s): {_esc(summary)}. "
        "Click a column heading to sort; click a preview for the full-size image.</p>"
        f"<table id=\"cases\"><thead><tr>{heads}</tr></thead><tbody>\n" + "\n".join(body) +
        f"\n</tbody></table><script>{_JS}</script></body></html>\n"
    )
    path = outdir / "report.html"
    atomic_write_text(path, page)
    return path


def _existing_preview(outdir: Path, row: dict) -> Path | None:
    if not row.get("report"):
        return None
    p = (outdir / row["report"]).parent / PREVIEW_NAME
    return p if p.is_file() else None
