"""`mcube view` in a real browser: Debian's chromium, headless, over the DevTools protocol (issue 19).

Skipped when no chromium is installed (.ci/run installs it). What is checked:
the page loads without errors and draws a surface (not a blank canvas) with the
marker ball on the patient's left drawn on the viewer's right in the anterior
view, and the orientation marker's L on the right; moving the slider changes
the surface and the figures; the Export button writes the file; label maps
list their structures and toggle them; and the latency from a slider move to
the new surface on screen, on the pancreas CT (<= 300 ms) and a 512x512x300
CT-like volume (<= 600 ms).
"""
from __future__ import annotations

import io
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcube_env import MCUBE_PATH

from browser import Browser, find_chromium
from viewkit import MARKER_CENTRE, Server, label_phantom, orientation_phantom, write_nifti

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(find_chromium() is None, reason="no chromium (apt-get install chromium)")]

MOVE = ("(async () => { const p = mcubeView.nextSurface(); const s = document.getElementById('iso');"
        " s.value = %s; s.dispatchEvent(new Event('%s')); return await p; })()")


def _image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


@pytest.fixture(scope="module")
def browser():
    with Browser(size=(1200, 800)) as b:
        yield b


@pytest.fixture(scope="module")
def phantom_page(browser, tmp_path_factory):
    root = tmp_path_factory.mktemp("viewb")
    path = write_nifti(orientation_phantom(), root / "phantom.nii")
    from mcube.io.load import load_volume
    from mcube.render import view

    exports = root / "exports"
    exports.mkdir()
    srv = Server(view.prepare(load_volume(path), path), exports)
    browser.goto(srv.url)
    browser.wait_for("window.mcubeView && window.mcubeView.figures && window.mcubeView.figures.detail === 'full'",
                     timeout=120)
    yield {"browser": browser, "server": srv, "exports": exports}
    srv.stop()


def _canvas_box(b) -> tuple[int, int, int, int]:
    r = b.evaluate("JSON.stringify(document.querySelector('#view3d canvas').getBoundingClientRect())")
    r = json.loads(r)
    return int(r["x"]), int(r["y"]), int(r["width"]), int(r["height"])


def test_page_loads_and_draws_the_surface(phantom_page):
    b = phantom_page["browser"]
    assert b.console_errors() == []
    assert b.evaluate("document.title") == "phantom - mcube view"
    assert b.evaluate("mcubeView.shown.detail") == "full" and b.evaluate("mcubeView.shown.faces") > 1000
    assert b.evaluate("document.getElementById('f-ready').textContent") == "yes"
    assert b.evaluate("document.getElementById('f-parts').textContent") == "2"
    b.evaluate("mcubeView.setView('anterior')")
    time.sleep(0.3)
    img = _image(b.screenshot())
    x0, y0, w, h = _canvas_box(b)
    view3d = img[y0:y0 + h, x0:x0 + w]
    bg = np.array([28, 30, 34])
    surface = np.abs(view3d - bg).sum(-1) > 30
    surface[h - 120:, :120] = False  # the orientation marker's corner
    assert surface.mean() > 0.02, "the 3-D view is blank"
    # Lit, not flat: the shading varies over the surface.
    assert view3d[surface].std(axis=0).max() > 10
    # Anterior view: the patient's left is on the viewer's right. The marker ball
    # (45 mm to the patient's left) widens the silhouette on the right only.
    cols = np.flatnonzero(surface.any(axis=0))
    centre_col = b.evaluate("mcubeView.project([0, 0, 0])[0]")
    marker_col = b.evaluate(f"mcubeView.project({MARKER_CENTRE.tolist()})[0]")
    assert marker_col > centre_col + 40
    right, left = cols.max() - centre_col, centre_col - cols.min()
    assert right > 1.5 * left, (left, right)
    # The marker's pixels are where the projection says: bone-coloured at its centre.
    mr = int(b.evaluate(f"mcubeView.project({MARKER_CENTRE.tolist()})[1]"))
    assert surface[mr, int(marker_col)]
    # Orientation marker letters: L right of R, S above I, in the anterior view.
    lx = b.evaluate("mcubeView.markerScreen('L')")
    rx = b.evaluate("mcubeView.markerScreen('R')")
    sx, ix = b.evaluate("mcubeView.markerScreen('S')"), b.evaluate("mcubeView.markerScreen('I')")
    assert lx[0] > rx[0] + 20 and sx[1] < ix[1] - 20


def test_posterior_view_puts_the_left_on_the_left(phantom_page):
    b = phantom_page["browser"]
    b.evaluate("mcubeView.setView('posterior')")
    time.sleep(0.2)
    assert b.evaluate(f"mcubeView.project({MARKER_CENTRE.tolist()})[0]") < b.evaluate("mcubeView.project([0,0,0])[0]") - 40
    assert b.evaluate("mcubeView.markerScreen('L')")[0] < b.evaluate("mcubeView.markerScreen('R')")[0] - 20
    b.evaluate("mcubeView.setView('anterior')")


def test_slider_changes_surface_and_figures(phantom_page):
    b = phantom_page["browser"]
    before = b.evaluate("JSON.stringify(mcubeView.figures)")
    faces0 = b.evaluate("mcubeView.shown.faces")
    figs = b.evaluate("(async () => { const f = mcubeView.nextFigures(); const s = document.getElementById('iso');"
                      " s.value = 700; s.dispatchEvent(new Event('change')); return await f; })()")
    # (The phantom is binary: every iso between its two values gives the same faces, moved.)
    assert b.evaluate("mcubeView.shown.iso") == 700 and b.evaluate("mcubeView.shown.faces") == faces0
    assert figs["volume_mm3"] < 0.97 * json.loads(before)["volume_mm3"] and figs["iso"] == 700
    assert b.evaluate("document.getElementById('iso-num').value") == "700"
    vol_text = b.evaluate("document.getElementById('f-volume').textContent")
    assert vol_text.endswith("mL") and vol_text != ""
    e = b.evaluate(MOVE % (300, "change"))
    assert e["iso"] == 300 and e["detail"] == "full"


def test_export_button_writes_the_file(phantom_page):
    b, exports = phantom_page["browser"], phantom_page["exports"]
    b.evaluate("document.getElementById('export').click()")
    b.wait_for("window.mcubeView.lastExport", timeout=300)
    res = b.evaluate("mcubeView.lastExport")
    assert res["files"][0] == "phantom_bone_iso300.stl" and (exports / "phantom_bone_iso300.stl").is_file()
    shown = b.evaluate("document.getElementById('export-out').textContent")
    assert "mcube extract" in shown and "--iso 300" in shown and "print-ready" in shown


def test_labels_toggle(browser, tmp_path):
    path = write_nifti(label_phantom(), tmp_path / "seg.nii")
    (tmp_path / "seg.csv").write_text("1,spleen\n3,kidney_left\n5,liver\n")  # the names, beside the map
    from mcube.io.load import load_volume
    from mcube.render import view

    srv = Server(view.prepare(load_volume(path), path), tmp_path)
    try:
        browser.goto(srv.url)
        browser.wait_for("window.mcubeView && window.mcubeView.labelFigures", timeout=120)
        items = browser.evaluate("[...document.querySelectorAll('#labels li')].map(li => li.textContent)")
        assert items == ["1 spleen", "3 kidney_left", "5 liver"]
        v_all = browser.evaluate("document.getElementById('f-volume').textContent")
        browser.evaluate("document.querySelector('#labels input[data-label=\"5\"]').click()")
        assert browser.evaluate("mcubeView.shown.labels") == [1, 3]
        assert browser.evaluate("document.getElementById('f-volume').textContent") != v_all
        assert browser.console_errors() == []
    finally:
        srv.stop()


# ------------------------------------------------------------------- latency
def measure_latency(b: Browser, url: str, isos) -> list[dict]:
    """Slider moves (an input event each, as a drag sends) -> the surface drawn; after the first full surface."""
    b.goto(url)
    b.wait_for("window.mcubeView && window.mcubeView.figures && window.mcubeView.figures.detail === 'full'",
               timeout=300)
    out = []
    for v in isos:
        out.append(b.evaluate(MOVE % (v, "input"), timeout=120))
        time.sleep(0.25)
    out.append(b.evaluate(MOVE % (isos[-1], "change"), timeout=120))  # release: the full surface
    return out


def start_view(path, *extra) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONPATH": MCUBE_PATH}
    p = subprocess.Popen([sys.executable, "-m", "mcube", "view", str(path), "--no-browser", *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return p, p.stdout.readline().strip()


def _check_latency(b, path, limit_ms, extra=()):
    p, url = start_view(path, *extra)
    try:
        assert url.startswith("http://"), p.stderr.read()
        res = measure_latency(b, url, (250, 350, 200, 400, 320, 280, 450))
    finally:
        p.terminate()
        p.wait(30)
    drags = [r["ms"] for r in res[:-1]]
    print(f"\n{path.name}: slider -> frame ms {[round(x) for x in drags]}, median {statistics.median(drags):.0f}; "
          f"full surface on release {res[-1]['ms']:.0f} ms ({res[-1]['faces']} faces)")
    assert all(r["detail"] == "coarse" for r in res[:-1]) and res[-1]["detail"] == "full"
    assert statistics.median(drags) <= limit_ms, drags


@pytest.mark.shared
def test_latency_pancreas(browser, shared):
    _check_latency(browser, shared("ct-pancreas", "series"), 300)


def test_latency_512x512x300(browser, tmp_path):
    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_extract import ct_like

    path = tmp_path / "ct512x300.npy"
    np.save(path, ct_like((512, 512, 300)))
    _check_latency(browser, path, 600, ("--spacing", "0.8,0.8,1.0"))
