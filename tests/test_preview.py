"""Offscreen previews (issue 8): silhouettes, orientation, scale, files and the CLI.

Silhouettes are checked against an independent orthographic projection: the
test defines each view's screen axes from anatomy (not from mcube.render.preview),
projects the vertices with the layout's scale and centre, and fills every
projected triangle with skimage.draw.polygon.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from PIL import Image

import phantoms as P
from mcube.errors import EmptyResultError, OutputError, UsageError
from mcube.model import Mesh, Volume
from mcube.render.preview import BACKGROUND, render_image, render_preview, render_report_meshes
from mcube.stages.extract import extract_surface

# (image-right, image-up) in LPS, from the definitions: anterior = seen from the
# front with patient left on image right; left lateral = seen from patient left,
# anterior on image left; superior = seen from above, anterior up.
AXES = {
    "anterior": ((1, 0, 0), (0, 0, 1)),
    "left": ((0, 1, 0), (0, 0, 1)),
    "superior": ((-1, 0, 0), (0, -1, 0)),
    "inferior": ((1, 0, 0), (0, -1, 0)),
    "posterior": ((-1, 0, 0), (0, 0, 1)),
    "right": ((0, -1, 0), (0, 0, 1)),
}


def _icosphere(center, radius, subdivisions=3, **kw) -> Mesh:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(s.vertices) + center, np.asarray(s.faces), **kw)


def _silhouette(img: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    return np.any(img[y0:y1, x0:x1] != BACKGROUND, axis=2)


def _expected(meshes, layout, view) -> np.ndarray:
    """Pixel centres covered by the projected triangles, filled by skimage.

    Only triangles facing the viewer are filled: the meshes are closed and
    outward, so the back faces project inside the front ones (half the work).
    """
    from skimage.draw import polygon

    right, up = (np.asarray(a, float) for a in AXES[view])
    toward = np.cross(right, up)
    vl = layout.view(view)
    x0, y0, x1, y1 = vl.box
    out = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    for m in meshes:
        v = m.vertices
        normal = np.cross(v[m.faces[:, 1]] - v[m.faces[:, 0]], v[m.faces[:, 2]] - v[m.faces[:, 0]])
        d = v - vl.center_mm
        col = vl.center_px[0] - x0 + d @ right / layout.mm_per_px
        row = vl.center_px[1] - y0 - d @ up / layout.mm_per_px
        for f in m.faces[normal @ toward > 0]:
            rr, cc = polygon(row[f], col[f], shape=out.shape)
            out[rr, cc] = True
    return out


def _iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def phantom_meshes():
    """An ellipsoid on an oblique mirrored grid plus the chiral L phantom."""
    shape = (40, 36, 30)
    a = P.centered_affine(shape, (1.4, 1.2, 1.6), (10.0, -5.0, 20.0), P.rotation(20, -15, 30) @ np.diag([1, 1, -1]))
    field = P.ellipsoid_field(P.world_grid(shape, a), (10, -5, 20), (18, 12, 15)).astype(np.float32)
    ell = extract_surface(Volume(field, a, kind="distance"))
    shape_l = (56, 36, 28)
    al = P.centered_affine(shape_l, (1.0, 1.0, 1.0), (-30.0, 0.0, -10.0))
    lmask = P.l_shape_mask(P.world_grid(shape_l, al), (-50.0, -12.0, -19.0))
    lmesh = extract_surface(Volume(lmask, al, kind="mask"), 0.5)
    return [ell.copy_with(name="ellipsoid", color=(90, 160, 230)), lmesh.copy_with(name="L", label=3)]


@pytest.mark.parametrize("supersample", [1, 2])
def test_silhouettes_match_independent_projection(phantom_meshes, supersample):
    img, layout = render_image(phantom_meshes, size=(900, 330), supersample=supersample)
    arr = np.asarray(img)
    assert arr.shape == (330, 900, 3)
    for view in ("anterior", "left", "superior"):
        got = _silhouette(arr, layout.view(view).box)
        want = _expected(phantom_meshes, layout, view)
        iou = _iou(got, want)
        # Pixel-centre coverage is exact (measured IoU 1.0); 2x2 supersampling adds a partial-pixel rim (0.98-0.99).
        assert iou > (0.999 if supersample == 1 else 0.95), (view, iou)
        assert want.sum() > 2000  # the objects are large enough for the ratio to mean something


def test_other_views_and_scale(phantom_meshes):
    views = ("posterior", "right", "inferior")
    img, layout = render_image(phantom_meshes, size=(900, 330), views=views, supersample=1)
    arr = np.asarray(img)
    for view in views:
        assert _iou(_silhouette(arr, layout.view(view).box), _expected(phantom_meshes, layout, view)) > 0.999
        # The layout's own projection helper agrees with the anatomical axes.
        right, up = (np.asarray(a, float) for a in AXES[view])
        vl = layout.view(view)
        pts = phantom_meshes[0].vertices[:50]
        mine = np.stack([vl.center_px[0] + (pts - vl.center_mm) @ right / layout.mm_per_px,
                         vl.center_px[1] - (pts - vl.center_mm) @ up / layout.mm_per_px], 1)
        assert np.allclose(layout.project(view, pts), mine)


def test_sphere_area_and_scale_bar():
    sphere = _icosphere(np.array([5.0, 10.0, -20.0]), 30.0, subdivisions=5, name="sphere")
    img, layout = render_image([sphere], size=(1200, 420), supersample=1)
    arr = np.asarray(img)
    for vl in layout.views:
        area_mm2 = _silhouette(arr, vl.box).sum() * layout.mm_per_px**2
        # Icosphere of radius 30: its outline is the circle to 0.1 %.
        assert area_mm2 == pytest.approx(math.pi * 30.0**2, rel=0.02), vl.name
    # The scale bar is a run of bar-coloured pixels as long as scale_bar_mm at the layout's scale.
    x0, y0, x1, y1 = layout.scale_bar_box
    row = arr[(y0 + y1) // 2]
    run = np.flatnonzero(np.all(row == (240, 240, 240), axis=1))
    assert run.size > 0
    length_px = run[-1] - run[0] + 1
    assert length_px == pytest.approx(layout.scale_bar_mm / layout.mm_per_px, abs=1.5)
    assert layout.scale_bar_mm in (1, 2, 5, 10, 20, 50, 100, 200, 500)


def _centroid(mask):
    r, c = np.nonzero(mask)
    return c.mean(), r.mean()


def test_markers_on_the_correct_side():
    """Big sphere at patient left (+x), medium anterior (-y), small superior (+z)."""
    left = _icosphere(np.array([45.0, 0, 0]), 12.0, name="left")
    ant = _icosphere(np.array([0, -45.0, 0]), 8.0, name="anterior")
    sup = _icosphere(np.array([0, 0, 45.0]), 5.0, name="superior")
    img, layout = render_image([left, ant, sup], supersample=1)
    arr = np.asarray(img)
    expected = {(v, m.name): _expected([m], layout, v)
                for v in ("anterior", "left", "superior") for m in (left, ant, sup)}

    def where(view, mesh):
        # Each marker alone, on the same layout: its silhouette's centroid.
        return _centroid(expected[view, mesh.name])

    for view in ("anterior", "left", "superior"):
        sil = _silhouette(arr, layout.view(view).box)
        for m in (left, ant, sup):
            exp = expected[view, m.name]
            # Every marker is drawn where the anatomy says (in these views none hides another).
            assert (sil & exp).sum() / exp.sum() > 0.99, (view, m.name)
    (lx, ly), (ax, ay), (sx, sy) = (where("anterior", m) for m in (left, ant, sup))
    assert lx > ax + 30  # patient left is on image right in the anterior view
    assert sy < ay - 30  # superior is up
    (lx, _), (ax, _), (_, sy2) = (where("left", m) for m in (left, ant, sup))
    assert ax < lx - 30  # left lateral: anterior on image left
    (lx, ly), (ax, ay), (sx, sy) = (where("superior", m) for m in (left, ant, sup))
    assert lx < sx - 30 and ay < sy - 30  # from above: patient left on image left, anterior up
    # The L phantom drawn by the renderer itself: the bar runs toward patient left, so in the
    # anterior view the knob (top of the bar's far end) sits right of the foot.
    shape = (50, 34, 26)
    a = P.centered_affine(shape, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), np.diag([-1.0, 1.0, 1.0]))  # mirrored index order
    lm = extract_surface(Volume(P.l_shape_mask(P.world_grid(shape, a), (-20.0, -12.0, -9.0)), a, kind="mask"), 0.5)
    img2, lay2 = render_image([lm], supersample=1)
    sil = _silhouette(np.asarray(img2), lay2.view("anterior").box)
    rows = np.flatnonzero(sil.any(axis=1))
    top = sil[rows[0]: rows[0] + 4]  # only the knob reaches the top rows
    bottom_cols = np.flatnonzero(sil[rows[-1] - 2])
    assert np.flatnonzero(top.any(axis=0)).mean() > bottom_cols.mean() + 20


def test_ras_mesh_draws_like_lps(phantom_meshes):
    lps = phantom_meshes[1]
    a, _ = render_image([lps], supersample=1)
    b, _ = render_image([lps.to_space("RAS")], supersample=1)
    assert np.array_equal(np.asarray(a), np.asarray(b))


def test_render_preview_file(tmp_path, phantom_meshes):
    out = render_preview(phantom_meshes, tmp_path / "p.png")
    assert out == tmp_path / "p.png"
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size == (1200, 420)
        arr = np.asarray(im.convert("RGB"))
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".mcube-tmp-")]
    covered = np.any(arr != BACKGROUND, axis=2).mean()
    assert 0.05 < covered < 0.8
    # Shaded, not flat: many distinct colours.
    packed = (arr[..., 0].astype(np.int32) << 16) | (arr[..., 1].astype(np.int32) << 8) | arr[..., 2]
    assert np.unique(packed).size > 200


def test_errors(tmp_path, phantom_meshes):
    with pytest.raises(EmptyResultError):
        render_image([Mesh(np.zeros((0, 3)), np.zeros((0, 3)))])
    with pytest.raises(UsageError, match="unknown view"):
        render_image(phantom_meshes, views=("frontal",))
    with pytest.raises(UsageError, match="too small"):
        render_image(phantom_meshes, size=(60, 60))


def _report_folder(tmp_path):
    """A report laid out as run_extract writes it: mesh files plus the JSON listing them."""
    from mcube.io.mesh_write import write_mesh

    right = _icosphere(np.array([-25.0, 0, 0]), 12.0, name="liver", label=5)  # patient right
    left = _icosphere(np.array([25.0, 0, 0]), 7.0, name="spleen", label=1)
    folder = tmp_path / "case"
    folder.mkdir()
    # One STL per structure (LPS), as `extract --labels` into a folder does ...
    write_mesh(right.copy_with(name=None), folder / "liver.stl")
    write_mesh(left.copy_with(name=None).to_space("RAS"), folder / "spleen.stl", space="RAS")
    rep = {"outputs": ["liver.stl", "spleen.stl"], "space": "LPS",
           "labels": [{"label": 5, "name": "liver", "file": "liver.stl"},
                      {"label": 1, "name": "spleen", "file": "spleen.stl"},
                      {"label": 9, "name": "absent", "error": "label 9 is empty"}]}
    (folder / "seg.json").write_text(json.dumps(rep))
    rep["report_path"] = str(folder / "seg.json")
    return rep, right, left


def test_report_preview_and_overwrite(tmp_path):
    from mcube.render.preview import report_meshes

    rep, right, left = _report_folder(tmp_path)
    meshes = report_meshes(rep)
    assert [(m.name, m.label, m.space) for m in meshes] == [("liver", 5, "LPS"), ("spleen", 1, "LPS")]
    # The RAS file comes back where the LPS original was.
    assert np.allclose(meshes[1].vertices.mean(axis=0), left.vertices.mean(axis=0), atol=1e-3)
    png = render_report_meshes(rep, tmp_path / "prev.png")
    assert png.is_file()
    with pytest.raises(OutputError):
        render_report_meshes(rep, png)
    render_report_meshes(rep["report_path"], png, overwrite=True)  # from the JSON on disk too
    img, lay = render_image(meshes, supersample=1)
    arr = np.asarray(img)
    # Patient right (liver) on image left in the anterior view; both silhouettes exact.
    cols = [_centroid(_expected([m], lay, "anterior"))[0] for m in meshes]
    assert cols[0] < cols[1] - 50
    assert _iou(_silhouette(arr, lay.view("anterior").box), _expected(meshes, lay, "anterior")) > 0.99
    assert [n for n, _ in lay.legend] == ["liver", "spleen"]
    with pytest.raises(UsageError):
        render_report_meshes(rep, tmp_path / "prev.jpg")


def test_cli_preview(tmp_path, phantom_meshes, capsys):
    from mcube.cli import main
    from mcube.io.mesh_write import write_mesh

    write_mesh(phantom_meshes[1], tmp_path / "l.stl")
    out = tmp_path / "l.png"

    def run(*args):
        with pytest.raises(SystemExit) as e:
            main(list(map(str, args)))
        return e.value.code

    assert run("preview", tmp_path / "l.stl", "-o", out, "--size", "600x240", "--views", "anterior,superior") == 0
    with Image.open(out) as im:
        assert im.size == (600, 240)
    assert run("preview", tmp_path / "l.stl", "-o", out) == 7  # exists, no --overwrite
    rep, _, _ = _report_folder(tmp_path)  # an extract report stands for the meshes it lists
    assert run("preview", rep["report_path"], "-o", tmp_path / "r.png") == 0
    with Image.open(tmp_path / "r.png") as im:
        covered = np.any(np.asarray(im.convert("RGB")) != BACKGROUND, axis=2)
    assert covered.mean() > 0.02
    assert run("preview", tmp_path / "missing.stl", "-o", tmp_path / "m.png") == 3
    assert run("preview", tmp_path / "l.stl", "-o", tmp_path / "x.png", "--views", "front") == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("mcube: error:") == 3


def test_huge_meshes_are_decimated_for_the_preview_only(monkeypatch, phantom_meshes):
    import mcube.render.preview as pv

    ell = phantom_meshes[0]
    full, lay = render_image([ell], supersample=1)
    monkeypatch.setattr(pv, "MAX_PREVIEW_FACES", ell.n_faces // 4)
    reduced = pv._reduce_for_preview([ell])
    assert reduced[0].n_faces <= ell.n_faces // 4 * 1.05 and ell.n_faces == phantom_meshes[0].n_faces
    small, lay2 = render_image([ell], supersample=1)
    assert lay2.mm_per_px == pytest.approx(lay.mm_per_px, rel=0.02)
    for v in ("anterior", "left", "superior"):
        a = _silhouette(np.asarray(full), lay.view(v).box)
        b = _silhouette(np.asarray(small), lay2.view(v).box)
        assert _iou(a, b) > 0.97, v


def test_stray_vertices_do_not_change_the_framing(phantom_meshes):
    ell = phantom_meshes[0]
    stray = ell.copy_with(vertices=np.vstack([ell.vertices, [[1e4, 1e4, 1e4]]]))
    _, a = render_image([ell], supersample=1)
    _, b = render_image([stray], supersample=1)
    assert a.mm_per_px == b.mm_per_px


# ----------------------------------------------------------------------------
# the C rasteriser and shading against plain numpy
# ----------------------------------------------------------------------------


def _raster_reference(xy, depth, faces, h, w):
    """Every pixel centre against every triangle, in face order, with the kernel's arithmetic."""
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    zbuf = np.full((h, w), -np.inf)
    fid = np.full((h, w), -1, np.int64)
    bary = np.zeros((h, w, 3))
    for f, (a, b, c) in enumerate(faces):
        (x0, y0), (x1, y1), (x2, y2) = xy[a], xy[b], xy[c]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if not abs(area) > 1e-12:
            continue
        inv = 1.0 / area
        dx, dy = cc - x0, rr - y0
        w1 = (dx * (y2 - y0) - dy * (x2 - x0)) * inv
        w2 = (dy * (x1 - x0) - dx * (y1 - y0)) * inv
        w0 = 1.0 - w1 - w2
        z = w0 * depth[a] + w1 * depth[b] + w2 * depth[c]
        box = ((cc >= math.ceil(min(x0, x1, x2))) & (cc <= math.floor(max(x0, x1, x2)))
               & (rr >= math.ceil(min(y0, y1, y2))) & (rr <= math.floor(max(y0, y1, y2))))
        hit = box & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9) & (z > zbuf)
        zbuf[hit], fid[hit] = z[hit], f
        bary[hit] = np.stack([w0, w1, w2], -1)[hit]
    return fid, bary


def test_rasterize_matches_numpy():
    from mcube.render.raster import rasterize

    rng = np.random.default_rng(9)
    n = 400
    xy = rng.uniform(-6, 50, (n, 2))
    xy[:150] = np.round(xy[:150])  # vertices on pixel centres: edges through centres
    depth = rng.normal(size=n)
    depth[:100] = 0.0  # equal depths: the first face keeps the pixel
    faces = rng.integers(0, n, (300, 3))
    faces[:10, 2] = faces[:10, 0]  # degenerate
    fid, bary = rasterize(xy, depth, faces, (40, 45))
    want_fid, want_bary = _raster_reference(xy, depth, faces, 40, 45)
    assert (fid >= 0).mean() > 0.5
    assert np.array_equal(fid, want_fid) and np.array_equal(bary, want_bary)
    # nothing to draw
    empty, _ = rasterize(xy, depth, faces[:0], (4, 5))
    assert (empty == -1).all()


def test_rasterize_clips_far_off_vertices():
    """A triangle with a corner ~1e20 pixels away covers its part of the image (and returns at once)."""
    from mcube.render.raster import rasterize

    xy = np.array([[2.0, 2.0], [1e20, 2.0], [2.0, 1e20], [-1e20, -1e20]])
    fid, _ = rasterize(xy, np.zeros(4), [[0, 1, 2]], (10, 12))
    covered = fid >= 0
    rr, cc = np.mgrid[0:10, 0:12]
    assert np.array_equal(covered, (rr >= 2) & (cc >= 2))
    fid, _ = rasterize(xy, np.zeros(4), [[3, 1, 2]], (10, 12))  # the whole image is inside
    assert (fid == 0).all()


def _shade_reference(fid, bary, faces, ncam, face_rgb, s, bg):
    light = np.array([-0.35, 0.45, 0.82])
    light /= np.linalg.norm(light)
    half = light + [0.0, 0.0, 1.0]
    half /= np.linalg.norm(half)
    h, w = fid.shape[0] // s, fid.shape[1] // s
    acc = np.zeros((h, w, 3))
    hit = np.zeros((h, w), bool)
    for sr in range(s):
        for sc in range(s):
            f = fid[sr::s, sc::s]
            b = bary[sr::s, sc::s]
            fv = faces[np.maximum(f, 0)]
            nrm = np.zeros((h, w, 3))
            for v in range(3):
                nrm += b[..., v:v + 1] * ncam[fv[..., v]]
            nx, ny, nz = nrm[..., 0], nrm[..., 1], nrm[..., 2]
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            flat = norm < 1e-12
            nx, ny, nz, norm = (np.where(flat, 0.0, nx), np.where(flat, 0.0, ny), np.where(flat, 1.0, nz),
                                np.where(flat, 1.0, norm))
            norm = np.where(nz < 0, -norm, norm)
            nx, ny, nz = nx / norm, ny / norm, nz / norm
            diffuse = nx * light[0] + ny * light[1] + nz * light[2]
            diffuse = np.where(0.0 > diffuse, 0.0, diffuse)
            x = nx * half[0] + ny * half[1] + nz * half[2]
            x = np.where(0.0 > x, 0.0, x)
            x2 = x * x
            x4 = x2 * x2
            x8 = x4 * x4
            x16 = x8 * x8
            spec = x8 * (x16 * x16)  # x ** 40 by squaring, as the kernel multiplies
            lit = 0.22 + 0.78 * diffuse
            col = face_rgb[np.maximum(f, 0)] * lit[..., None] + (60.0 * spec)[..., None]
            col = np.where(255.0 < col, 255.0, col)
            acc += np.where((f < 0)[..., None], np.asarray(bg, float), col)
            hit |= f >= 0
    out = (acc / (s * s) + 0.5).astype(np.int64)
    same = hit & np.all(out == bg, axis=2)
    out[same, 0] += 1
    return out.astype(np.uint8), hit


def test_shade_matches_numpy():
    from mcube.render.raster import rasterize, shade

    rng = np.random.default_rng(1)
    n = 300
    xy = rng.uniform(-2, 42, (n, 2))
    faces = rng.integers(0, n, (250, 3))
    fid, bary = rasterize(xy, rng.normal(size=n), faces, (40, 40))
    ncam = rng.normal(size=(n, 3))
    ncam[:20] = 0.0  # no direction: lit as facing the viewer
    rgb = rng.uniform(0, 255, (len(faces), 3))
    rgb[:5] = BACKGROUND  # covered pixels of the background's colour must still differ from it
    for s in (1, 2):
        out, cov = shade(fid, bary, faces, ncam, rgb, s, BACKGROUND)
        want, want_cov = _shade_reference(fid, bary, faces, ncam, rgb, s, BACKGROUND)
        assert np.array_equal(cov, want_cov) and np.array_equal(out, want)
        assert not np.all(out[cov] == BACKGROUND, axis=1).any()
