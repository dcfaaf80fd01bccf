"""`mcube view` without a browser: payloads, the server's refusals, export, the command (issue 19).

The browser tests (a real Chromium drawing the page) are in test_view_browser.py.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcube_env import MCUBE_PATH

from mcube.render import view
from mcube.stages.extract import extract_surface
from viewkit import Server, label_phantom, orientation_phantom, parse_meshes, write_nifti

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ct_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("view")
    path = write_nifti(orientation_phantom(), root / "phantom.nii")
    from mcube.io.load import load_volume

    model = view.prepare(load_volume(path), path)
    exports = root / "exports"
    exports.mkdir()
    srv = Server(model, exports)
    yield {"root": root, "path": path, "model": model, "server": srv, "exports": exports}
    srv.stop()


# ------------------------------------------------------------------ payloads
def test_pack_meshes_round_trip():
    m = extract_surface(orientation_phantom(), 300)
    centre = np.array([10.0, -20.0, 300.0])
    buf = view.pack_meshes([m, m], centre, {"iso": 300})
    head, parts = parse_meshes(buf)
    assert head["iso"] == 300 and len(parts) == 2
    pos, idx = parts[1]
    assert np.array_equal(idx, m.faces) and np.abs(pos + centre - m.vertices).max() < 1e-4
    assert all(p["pos"] % 4 == 0 and p["idx"] % 4 == 0 for p in head["parts"])


def test_coarse_step_budget():
    assert view.coarse_step((1.0742, 1.0742, 3.0), (512, 512, 134)) == (3, 3, 1)  # 3 mm slices keep theirs
    assert view.coarse_step((0.8, 0.8, 1.0), (512, 512, 300)) == (3, 3, 3)
    assert view.coarse_step((1, 1, 1), (100, 100, 100)) == (1, 1, 1)


def test_coarse_volume_is_the_same_solid():
    """Block means placed at the block centres: the coarse surface encloses the same volume, same place."""
    from mcube.model import Volume
    from phantoms import sphere_sdf, world_grid

    shape, aff = (200, 200, 160), np.diag([0.7, 0.7, 1.0, 1.0])
    aff[:3, 3] = (-70, -70, -80)
    field = (-sphere_sdf(world_grid(shape, aff), (3.0, -5.0, 2.0), 40.0) * 30).astype(np.int16)
    vol = Volume(field, aff)
    coarse, step = view.coarse_volume(vol)
    assert step == (2, 2, 2) or step[0] > 1
    full, small = extract_surface(vol, 0), extract_surface(coarse, 0)
    v_full, v_small = view.quick_figures(full)["volume_mm3"], view.quick_figures(small)["volume_mm3"]
    assert v_small == pytest.approx(v_full, rel=0.01)
    assert np.abs(small.vertices.mean(0) - full.vertices.mean(0)).max() < 0.2


def test_histogram_counts_every_voxel():
    vol = orientation_phantom()
    counts, edges = view.histogram(vol.data)
    assert counts.sum() == vol.data.size and edges[0] < -1000 < 800 < edges[-1]


def test_slice_edges_follow_the_affine():
    """The phantom's i axis runs to the patient's right: the axial slice is turned so L is on the right."""
    model = view.prepare(orientation_phantom(), "phantom.nii")
    buf = view.slice_payload(model, "axial")
    import json
    import struct

    n = struct.unpack("<I", buf[4:8])[0]
    head = json.loads(buf[8:8 + n])
    assert head["edges"] == {"right": "L", "left": "R", "bottom": "P", "top": "A"}
    img = np.frombuffer(buf, "<f4", head["width"] * head["height"], 8 + n).reshape(head["height"], head["width"])
    # The marker (patient's left) is in the right half of the image.
    bright = np.argwhere(img > 300)
    cols = bright[:, 1]
    assert cols.max() > 0.75 * head["width"] and cols.min() > 0.1 * head["width"]
    coronal = view.slice_payload(model, "coronal")
    n = struct.unpack("<I", coronal[4:8])[0]
    assert json.loads(coronal[8:8 + n])["edges"]["top"] == "S"


def test_presets_come_from_configs():
    from mcube.presets import load_preset

    info = view.info_payload(view.prepare(orientation_phantom(), "p.nii"))
    assert {p["name"]: p["iso"] for p in info["presets"]} == {n: float(load_preset(n)["iso"])
                                                              for n in ("bone", "skin", "soft_tissue")}
    assert info["iso"] == load_preset("bone")["iso"] and info["preset"] == "bone"


# -------------------------------------------------------------------- server
def test_token_required(ct_case):
    srv = ct_case["server"]
    for path in ("/", "/api/info", "/static/view.js", "/api/surface?iso=300", "/nothing"):
        status, _, body = srv.request("GET", path, token=False)
        assert status == 403, path
        assert b"series" not in body and b"phantom" not in body
    assert srv.request("GET", "/api/info", headers={"X-Mcube-Token": srv.token[:-1] + "x"}, token=False)[0] == 403
    assert srv.request("GET", f"/api/info?token={srv.token}", token=False)[0] == 403  # the query opens only the page
    # First load: the token in the query becomes an HttpOnly cookie, and the address loses it.
    status, headers, _ = srv.request("GET", f"/?token={srv.token}", token=False)
    assert status == 303 and headers["location"] == "/"
    cookie = headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and f"mcube_view_{srv.port}=" in cookie
    jar = cookie.split(";")[0]
    status, headers, page = srv.request("GET", "/", token=False, headers={"Cookie": jar})
    assert status == 200 and b"<title>phantom - mcube view</title>" in page
    assert "default-src 'none'" in headers["content-security-policy"] and headers["x-frame-options"] == "DENY"
    assert srv.request("GET", "/api/info", token=False, headers={"Cookie": jar})[0] == 200


@pytest.mark.parametrize("host", ["evil.example:{port}", "127.0.0.1:1", "localhost", "127.0.0.1.nip.io:{port}", ""])
def test_other_host_refused(ct_case, host):
    """DNS rebinding: a page of another name resolving to 127.0.0.1 sends its own Host."""
    srv = ct_case["server"]
    status, _, body = srv.request("GET", "/api/info", headers={"Host": host.format(port=srv.port)})
    assert status == 403 and b"Host" in body


def test_allowed_hosts_and_origins(ct_case):
    srv = ct_case["server"]
    for host in (f"localhost:{srv.port}", f"127.0.0.1:{srv.port}"):
        assert srv.request("GET", "/api/info", headers={"Host": host})[0] == 200
    for origin in ("http://evil.example", f"http://localhost:{srv.port + 1}", "null", f"https://127.0.0.1:{srv.port}"):
        status, _, body = srv.request("GET", "/api/info", headers={"Origin": origin})
        assert status == 403 and b"Origin" in body, origin
    assert srv.request("GET", "/api/info", headers={"Origin": f"http://127.0.0.1:{srv.port}"})[0] == 200


SECRET = "mcube-view-secret-marker"


@pytest.mark.parametrize("path", [
    "/static/../../../../etc/passwd", "/static/..%2f..%2f..%2fetc%2fpasswd", "/static/%2e%2e/%2e%2e/etc/passwd",
    "/static//etc/passwd", "/static/view.js/../../secret.txt", "/secret.txt", "/../secret.txt",
    "/static/..\\..\\secret.txt", "/static/vendor/../view.js", "/static/index.html/..", "/exports/",
    "/api/slice?plane=../../secret.txt", "/api/surface?iso=300&detail=../../secret.txt", "/api/export",
    "/static/three-bundle.min.js%00.txt", "//etc/passwd", "/static/LICENSE.three.txt/..%2F..%2F..%2Fsecret.txt",
])
def test_path_traversal_refused(ct_case, path):
    """Nothing beyond the packaged static files and the API: no request reaches the file system."""
    srv = ct_case["server"]
    (ct_case["root"] / "secret.txt").write_text(SECRET)
    (ct_case["exports"] / "secret.txt").write_text(SECRET)
    status, _, body = srv.request("GET", path)
    assert status in (400, 403, 404, 405), (path, status)
    assert SECRET.encode() not in body and b"root:" not in body


def test_static_files_and_licence(ct_case):
    srv = ct_case["server"]
    for name in ("view.js", "view.css", "three-bundle.min.js", "LICENSE.three.txt"):
        status, headers, body = srv.request("GET", f"/static/{name}")
        assert status == 200 and body and headers["x-content-type-options"] == "nosniff", name
    assert b"MIT License" in srv.request("GET", "/static/LICENSE.three.txt")[2]
    # The bundle fetches nothing: no absolute URL of any host in the page's code.
    for name in ("view.js", "three-bundle.min.js"):
        text = srv.request("GET", f"/static/{name}")[2].decode()
        assert "import(" not in text.replace("import()", "") or name == "three-bundle.min.js"
        assert "//unpkg" not in text and "cdn." not in text and "googleapis" not in text


def test_surface_and_figures(ct_case):
    srv, model = ct_case["server"], ct_case["model"]
    info = srv.json("/api/info")
    assert info["title"] == "phantom" and info["kind"] == "intensity" and info["range"][0] == -1000
    status, headers, buf = srv.request("GET", "/api/surface?iso=300&detail=full")
    assert status == 200 and headers["content-type"] == "application/octet-stream"
    head, [(pos, idx)] = parse_meshes(buf)
    ref = extract_surface(model.volume, 300)
    assert np.array_equal(idx, ref.faces) and np.abs(pos + np.array(info["centre"]) - ref.vertices).max() < 1e-3
    fig = srv.json("/api/figures?iso=300&detail=full")
    ball = 4 / 3 * np.pi * (25 ** 3 + 9 ** 3)
    # Binary -1000|800 data cut at 300 sits 0.7 voxel inside: a few % under the analytic balls.
    assert fig["volume_mm3"] == pytest.approx(ball, rel=0.08) and fig["parts"] == 2 and fig["print_ready"]
    assert srv.request("GET", "/api/surface?iso=nan")[0] == 400
    assert srv.request("GET", "/api/surface?iso=300&detail=huge")[0] == 400
    empty, _, buf = srv.request("GET", "/api/surface?iso=5000")
    head, [(pos, idx)] = parse_meshes(buf)
    assert empty == 200 and len(idx) == 0 and "no surface" in head["error"]


def test_export_equals_mcube_extract(ct_case, tmp_path):
    """The button's file is `mcube extract`'s at the same settings, and the command it shows reproduces it."""
    srv = ct_case["server"]
    status, res = srv.post_json("/api/export", {"iso": 250, "preset": "bone", "format": "stl",
                                                "path": "/etc/x", "name": "../../evil"})
    assert status == 200, res
    assert res["files"] == ["phantom_bone_iso250.stl", "phantom_bone_iso250.json"]
    assert res["command"].startswith("mcube extract ") and "--preset bone --iso 250" in res["command"]
    written = ct_case["exports"] / "phantom_bone_iso250.stl"
    assert written.is_file() and res["report"]["print_ready"]
    # Run the command it shows, into another folder.
    out = tmp_path / "again.stl"
    args = res["command"].split()[2:]
    args[args.index("-o") + 1] = str(out)
    cli = subprocess.run([sys.executable, "-m", "mcube", "extract", *args], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": MCUBE_PATH}, timeout=300)
    assert cli.returncode == 0, cli.stderr
    from mcube.io.mesh_read import read_mesh

    a, b = read_mesh(written), read_mesh(out)
    assert np.array_equal(a.faces, b.faces) and np.array_equal(a.vertices, b.vertices)
    # A second export never replaces the first; bad requests are refused.
    assert srv.post_json("/api/export", {"iso": 250, "preset": "bone"})[1]["files"][0] == "phantom_bone_iso250_2.stl"
    assert srv.post_json("/api/export", {"iso": 250, "format": "exe"})[0] == 400
    assert srv.post_json("/api/export", {"iso": "300; rm -rf /"})[0] == 400
    assert srv.post_json("/api/export", {"iso": 250, "preset": "../bone"})[0] == 400
    status, _, _ = srv.request("POST", "/api/export", body=b'{"iso": 250}', headers={"Content-Type": "text/plain"})
    assert status == 415
    assert sorted(p.name for p in ct_case["exports"].iterdir() if p.name != "secret.txt") == [
        "phantom_bone_iso250.json", "phantom_bone_iso250.stl", "phantom_bone_iso250_2.json",
        "phantom_bone_iso250_2.stl"]


def test_labels_listed_and_exported(tmp_path):
    path = write_nifti(label_phantom(), tmp_path / "seg.nii")
    from mcube.io.load import load_volume

    assert {s.label: s.name for s in view.prepare(load_volume(path), path).structures} == {
        1: "label_1", 3: "label_3", 5: "label_5"}  # a map that names nothing: no guessed anatomy
    (tmp_path / "seg.csv").write_text("1,spleen\n3,kidney_left\n5,liver\n")  # a table beside it names them
    model = view.prepare(load_volume(path), path)
    (tmp_path / "out").mkdir()
    srv = Server(model, tmp_path / "out")
    try:
        info = srv.json("/api/info")
        names = {s["label"]: s["name"] for s in info["structures"]}
        assert names == {1: "spleen", 3: "kidney_left", 5: "liver"}
        head, parts = parse_meshes(srv.request("GET", "/api/labels")[2])
        assert [p["label"] for p in head["parts"]] == [1, 3, 5] and all(len(i) for _, i in parts)
        figs = srv.json("/api/label-figures")
        assert figs["5"]["volume_mm3"] == pytest.approx(12 * 15 * 10 * 1.5 ** 3, rel=0.03)
        status, res = srv.post_json("/api/export", {"labels": [5, 1], "format": "3mf"})
        assert status == 200, res
        assert res["files"] == ["seg_labels.3mf", "seg_labels.json"] and "--labels 5,1" in res["command"]
        assert srv.post_json("/api/export", {"labels": [7]})[0] == 400
        assert srv.post_json("/api/export", {"labels": "all; ls"})[0] == 400
    finally:
        srv.stop()


# ------------------------------------------------------------------- command
def _start(*args, cwd):
    env = {**os.environ, "PYTHONPATH": MCUBE_PATH}
    return subprocess.Popen([sys.executable, "-m", "mcube", "view", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)


def test_command_prints_url_and_stops_on_sigint(ct_case, tmp_path):
    import psutil

    p = _start(ct_case["path"], "--no-browser", "--export-dir", tmp_path, cwd=tmp_path)
    try:
        first = p.stdout.readline().strip()
        assert first.startswith("http://127.0.0.1:") and "/?token=" in first and len(first.split("token=")[1]) >= 32
        children = psutil.Process(p.pid).children(recursive=True)
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 0
        err = p.stderr.read()
        assert "Traceback" not in err and "stopped" in err
        time.sleep(0.2)
        assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    finally:
        if p.poll() is None:
            p.kill()


@pytest.mark.parametrize("args, code", [
    (["missing.nii"], 3), (["{ct}", "--preset", "nope"], 2), (["{ct}", "--export-dir", "nowhere"], 7),
    (["{ct}", "--port", "{busy}"], 2),
])
def test_command_errors(ct_case, tmp_path, args, code):
    args = [a.format(ct=ct_case["path"], busy=ct_case["server"].port) for a in args]
    p = _start(*args, "--no-browser", cwd=tmp_path)
    out, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert err.startswith("mcube: error: ") and "Traceback" not in err and out == ""


def test_other_host_warns(ct_case, tmp_path):
    p = _start(ct_case["path"], "--no-browser", "--host", "0.0.0.0", cwd=tmp_path)
    try:
        assert p.stdout.readline().startswith("http://127.0.0.1:")
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 0
        assert "listening on 0.0.0.0" in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
