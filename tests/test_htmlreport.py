"""The batch HTML report (issue 8): every case row and thumbnail, sorting, offline, escaping.

The page is checked twice: parsed as HTML here, and loaded in headless
Chromium (skipped when /usr/bin/chromium is absent), where an injected script
records each image's decoded width and the row order after clicking a
column heading, then ``--dump-dom`` returns the live DOM.
"""
from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mcube.render.html import THUMB_WIDTH, write_html_report
from mcube.io.mesh_write import write_mesh
from mcube.model import Mesh

CHROMIUM = Path("/usr/bin/chromium")


def _sphere(center, radius) -> Mesh:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return Mesh(np.asarray(s.vertices) + center, np.asarray(s.faces))


def _case(outdir: Path, case: str, mesh_list: list[tuple[str, Mesh]], vol_ml: float, labels=None) -> dict:
    """A finished case as run_batch leaves it: meshes and report in OUTDIR/<case>/, plus its manifest row."""
    folder = outdir / case
    folder.mkdir(parents=True)
    for name, m in mesh_list:
        write_mesh(m, folder / f"{name}.stl")
    rep = {"outputs": [f"{n}.stl" for n, _ in mesh_list], "space": "LPS"}
    if labels:
        rep["labels"] = [{"label": i + 1, "name": n, "file": f"{n}.stl"} for i, (n, _) in enumerate(mesh_list)]
    (folder / "img.json").write_text(json.dumps(rep))
    return {"case": case, "input": f"{case}/img.nii.gz", "status": "ok", "error": "",
            "outputs": [f"{case}/{n}.stl" for n, _ in mesh_list], "report": f"{case}/img.json", "seconds": 1.0,
            "volume_ml": vol_ml, "surface_area_mm2": 100.0 * vol_ml, "faces": sum(m.n_faces for _, m in mesh_list),
            "watertight": True, "print_ready": case != "case_d", "n_labels": len(labels) if labels else None,
            "labels": labels}


@pytest.fixture
def batch_out(tmp_path):
    out = tmp_path / "out"
    rows = [
        _case(out, "case_b", [("bone", _sphere([0, 0, 0], 20))], 33.51),
        _case(out, "case_a", [("liver", _sphere([-30, 0, 0], 15)), ("spleen", _sphere([30, 0, 0], 8))], 16.28,
              labels=[{"label": 1, "name": "liver", "file": "case_a/liver.stl", "volume_ml": 14.1,
                       "surface_area_mm2": 2827.0, "faces": 1280, "watertight": True, "error": ""},
                      {"label": 2, "name": "spleen", "file": "case_a/spleen.stl", "volume_ml": 2.1,
                       "surface_area_mm2": 804.0, "faces": 1280, "watertight": True, "error": ""}]),
        {"case": "case_c", "input": "case_c/ct", "status": "failed", "outputs": [], "report": "",
         "error": "no DICOM <script>alert(1)</script> & slices", "volume_ml": None, "surface_area_mm2": None,
         "faces": None, "watertight": None, "n_labels": None, "labels": None},
        _case(out, "case_d", [("big", _sphere([0, 0, 0], 40))], 268.08),
    ]
    # case_d's mesh is corrupt on disk: the report must still be written, with "no preview".
    (out / "case_d" / "big.stl").write_bytes(b"solid broken\nfacet normal 0 0 1\n")
    return out, rows


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.rows, self.imgs, self.scripts, self.links, self.in_script = [], [], 0, [], False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and "data-case" in a:
            self.rows.append(a["data-case"])
        elif tag == "img":
            self.imgs.append(a)
        elif tag == "script":
            self.scripts += 1
            if "src" in a:
                self.links.append(a["src"])
        elif tag == "link" and "href" in a:
            self.links.append(a["href"])


def test_report_static(batch_out):
    out, rows = batch_out
    path = write_html_report(out, rows)
    assert path == out / "report.html"
    text = path.read_text(encoding="utf-8")
    p = _Collect()
    p.feed(text)
    assert p.rows == ["case_b", "case_a", "case_c", "case_d"]
    # Self-contained: no external script, stylesheet or image URL.
    assert p.links == [] and not re.search(r"""(src|href)=["']https?:""", text)
    assert len(p.imgs) == 2  # the two readable cases
    for img in p.imgs:
        assert img["src"].startswith("data:image/png;base64,")
        png = Image.open(io.BytesIO(base64.b64decode(img["src"].split(",", 1)[1])))
        assert png.size == (int(img["width"]), int(img["height"])) and png.width == THUMB_WIDTH
    for case in ("case_b", "case_a"):
        assert (out / case / "preview.png").is_file()
    assert not (out / "case_d" / "preview.png").exists()
    # The error text is escaped, not markup.
    assert "<script>alert(1)</script>" not in text and "&lt;script&gt;alert(1)&lt;/script&gt; &amp; slices" in text
    assert "33.510" in text and "268.080" in text and "no preview" in text
    # issue #18.8: a print-ready column, per case and per label
    heads = re.findall(r'<th scope="col"[^>]*>([^<]*)</th>', text)
    assert "Print-ready" in heads
    col = heads.index("Print-ready")
    row_b = re.search(r'<tr class="ok" data-case="case_b">(.*?)</tr>', text).group(1)
    assert re.findall(r"<td[^>]*>(.*?)</td>", row_b)[col] == "yes"
    row_d = re.search(r'<tr class="ok" data-case="case_d">(.*?)</tr>', text).group(1)
    assert re.findall(r"<td[^>]*>(.*?)</td>", row_d)[col] == "no"
    # Previews are reused when newer than the report.
    mtime = (out / "case_b" / "preview.png").stat().st_mtime_ns
    write_html_report(out, rows)
    assert (out / "case_b" / "preview.png").stat().st_mtime_ns == mtime


_PROBE = """<script>
window.addEventListener('load', function () {
  var order = function () {
    return Array.prototype.map.call(document.querySelectorAll('#cases > tbody > tr'), function (r) {
      return r.getAttribute('data-case'); }).join(',');
  };
  document.querySelectorAll('img').forEach(function (i) {
    i.setAttribute('data-nw', i.naturalWidth); i.setAttribute('data-done', i.complete); });
  var heads = document.querySelectorAll('#cases > thead th');
  var vol = Array.prototype.filter.call(heads, function (h) { return h.textContent.indexOf('Volume') === 0; })[0];
  var name = Array.prototype.filter.call(heads, function (h) { return h.textContent === 'Case'; })[0];
  vol.click(); document.body.setAttribute('data-vol-asc', order());
  vol.click(); document.body.setAttribute('data-vol-desc', order());
  name.click(); document.body.setAttribute('data-case-asc', order());
  document.body.setAttribute('data-probe', 'ran');
});
</script></body>"""


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="headless Chromium not installed (apt-get install chromium)")
def test_report_in_headless_chromium(batch_out, tmp_path):
    out, rows = batch_out
    path = write_html_report(out, rows)
    probe = path.with_name("probe.html")
    probe.write_text(path.read_text(encoding="utf-8").replace("</body>", _PROBE), encoding="utf-8")
    profile = tempfile.mkdtemp(prefix="chromium-", dir=tmp_path)
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
           "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    shutil.rmtree(profile, ignore_errors=True)
    dom = res.stdout
    assert 'data-probe="ran"' in dom, res.stderr[-2000:]
    p = _Collect()
    p.feed(dom)
    assert sorted(p.rows) == ["case_a", "case_b", "case_c", "case_d"]
    imgs = [i for i in p.imgs if i.get("class") == "thumb"]
    assert len(imgs) == 2
    # Decoded by the browser at their real size.
    assert all(i.get("data-done") == "true" and int(i["data-nw"]) == THUMB_WIDTH for i in imgs), imgs

    def attr(name):
        return re.search(rf'{name}="([^"]*)"', dom).group(1).split(",")

    # Numeric sort (16.28 < 33.51 < 268.08, not text order), failed case (no volume) last both ways.
    assert attr("data-vol-asc") == ["case_a", "case_b", "case_d", "case_c"]
    assert attr("data-vol-desc") == ["case_d", "case_b", "case_a", "case_c"]
    assert attr("data-case-asc") == ["case_a", "case_b", "case_c", "case_d"]


def test_batch_html_flag_writes_the_report(tmp_path):
    """`run_batch(..., html=True)`: one page row per manifest row, a thumbnail for each finished case."""
    import nibabel as nib

    from mcube.batch.run import run_batch
    from mcube.options import ExtractOptions

    root = tmp_path / "in"
    root.mkdir()
    grid = np.stack(np.meshgrid(*[np.arange(24.0)] * 3, indexing="ij"), -1)
    for name, r in (("small", 5.0), ("large", 9.0)):
        mask = (np.linalg.norm(grid - 11.5, axis=-1) < r).astype(np.uint8)
        nib.save(nib.Nifti1Image(mask, np.diag([-1.0, -1.0, 1.0, 1.0])), root / f"{name}.nii.gz")
    out = tmp_path / "out"
    res = run_batch(root, out, ExtractOptions(raw=True, kind="mask"), workers=1, progress=False, html=True)
    page = (out / "report.html").read_text(encoding="utf-8")
    p = _Collect()
    p.feed(page)
    assert sorted(p.rows) == sorted(r["case"] for r in res.rows) and len(p.rows) == 2
    ok = [r for r in res.rows if r["status"] == "ok"]
    assert len([i for i in p.imgs if i.get("class") == "thumb"]) == len(ok)
    for r in ok:
        assert (out / r["case"] / "preview.png").is_file()
        assert f"{r['volume_ml']:,.3f}" in page
    for r in res.rows:
        if r["status"] == "failed":
            assert _esc_text(r["error"]) in page


def _esc_text(s: str) -> str:
    import html

    return html.escape(s, quote=True)
