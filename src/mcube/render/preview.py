"""Offscreen previews: orthographic views of meshes in patient space, as a PNG.

No display, GPU or OpenGL: a z-buffer rasteriser in C (loops per triangle
and pixel centre, :mod:`mcube.render.raster`), per-pixel interpolated vertex
normals (Phong shading with a headlight), 2x2 supersampling, and Pillow for
the text; this module lays out the views, the labels and the footer. An
848 k-face mesh renders three 400x356 views in about 0.5 CPU-seconds (the
rasteriser a quarter of it); beyond :data:`MAX_PREVIEW_FACES` a copy
decimated by mcube's own decimator is drawn.

Views are named by where the viewer stands, in LPS patient space
(x = patient left, y = posterior, z = superior)::

    anterior   from the front: patient's right on image left (radiological)
    posterior  from behind
    left       left lateral: anterior on image left
    right      right lateral
    superior   from above the head, anterior up
    inferior   from the feet, anterior up (the radiological axial convention)

Every view of one image shares one scale (mm per pixel), so the single scale
bar is valid for all of them. Each panel is titled and carries the anatomical
direction letters of its edges; the footer holds the scale bar and a legend
of the structures in their colours (``Mesh.color``, else a label palette).

Pixel convention: pixel ``(col, row)`` is covered when its centre - the
integer point ``(col, row)`` of :meth:`PreviewLayout.project` - is inside a
projected triangle (at supersampling, any of its sub-sample centres is).
"""
from __future__ import annotations

import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import EmptyResultError, UsageError
from ..model import Mesh
from .raster import rasterize, shade  # noqa: F401  (rasterize: re-exported)

#: Viewer's right and up directions (unit LPS vectors); toward the viewer is right x up.
VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "anterior": ((1, 0, 0), (0, 0, 1)),
    "posterior": ((-1, 0, 0), (0, 0, 1)),
    "left": ((0, 1, 0), (0, 0, 1)),
    "right": ((0, -1, 0), (0, 0, 1)),
    "superior": ((-1, 0, 0), (0, -1, 0)),
    "inferior": ((1, 0, 0), (0, -1, 0)),
}
TITLES = {"anterior": "anterior", "posterior": "posterior", "left": "left lateral", "right": "right lateral",
          "superior": "superior", "inferior": "inferior"}
DEFAULT_VIEWS = ("anterior", "left", "superior")
BACKGROUND = (28, 30, 34)
TEXT = (225, 228, 232)
SCALE_BAR = (240, 240, 240)
#: Sub-samples per pixel side. 2 removes most jaggies for 4x the fill cost.
SUPERSAMPLE = 2
#: Above this many faces the preview renders a decimated copy. Drawing costs
#: less than decimating at every size measured (4 M faces: 1.8 CPU-s and
#: 0.7 GB drawn whole, 5.3 s and 1 GB decimated to 3 M first), so this only
#: bounds the memory of giant inputs (12 M faces drawn whole: 1.7 GB).
MAX_PREVIEW_FACES = 12_000_000


@dataclass
class ViewLayout:
    """Where one view sits in the image and how world points map into it."""

    name: str
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 of the viewport (x1, y1 exclusive)
    right: np.ndarray
    up: np.ndarray
    center_mm: np.ndarray  # world point drawn at center_px
    center_px: tuple[float, float]  # (col, row) in image pixels


@dataclass
class PreviewLayout:
    """Geometry of a rendered preview (for callers that annotate or test it)."""

    size: tuple[int, int]
    mm_per_px: float
    views: list[ViewLayout]
    scale_bar_mm: float
    scale_bar_box: tuple[int, int, int, int]  # x0, y0, x1, y1 of the bar itself
    legend: list[tuple[str, tuple[int, int, int]]] = field(default_factory=list)

    def view(self, name: str) -> ViewLayout:
        return next(v for v in self.views if v.name == name)

    def project(self, name: str, xyz: np.ndarray) -> np.ndarray:
        """(N, 2) image pixel coordinates (col, row) of LPS points in view ``name``."""
        v = self.view(name)
        d = np.asarray(xyz, dtype=np.float64) - v.center_mm
        col = v.center_px[0] + d @ v.right / self.mm_per_px
        row = v.center_px[1] - d @ v.up / self.mm_per_px
        return np.stack([col, row], axis=1)


# --------------------------------------------------------------------- inputs
def _as_meshes(meshes) -> list[Mesh]:
    if isinstance(meshes, Mesh):
        meshes = [meshes]
    out = []
    for m in meshes:
        if isinstance(m, (list, tuple)):
            out.extend(_as_meshes(m))
        elif not m.is_empty:
            # RAS files show the same anatomy: draw everything in LPS.
            out.append(m.to_space("LPS") if m.space != "LPS" else m)
    return out


def _check_views(views: Sequence[str]) -> list[str]:
    views = [str(v).strip().lower() for v in views]
    unknown = [v for v in views if v not in VIEWS]
    if unknown or not views:
        raise UsageError(f"unknown view(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(VIEWS)}")
    return views


def _colors(meshes: list[Mesh]) -> list[tuple[int, int, int]]:
    from ..io.label_table import default_color

    out = []
    for i, m in enumerate(meshes):
        if m.color is not None:
            out.append(tuple(int(c) for c in m.color[:3]))
        else:
            out.append(default_color(m.label if m.label is not None and m.label > 0 else i + 1))
    return out


def _vertex_normals(m: Mesh) -> np.ndarray:
    if m.normals is not None and len(m.normals) == m.n_vertices:
        return np.asarray(m.normals, dtype=np.float64)
    from ..mesh.normals import mesh_normals

    return mesh_normals(m)


def _reduce_for_preview(meshes: list[Mesh]) -> list[Mesh]:
    """Decimate proportionally when the total is beyond :data:`MAX_PREVIEW_FACES` (a memory bound).

    mcube's own quadric decimator (:func:`mcube.stages.decimate.decimate`),
    without its final defect count: a preview needs the shape, not a
    print-ready mesh.
    """
    total = sum(m.n_faces for m in meshes)
    if total <= MAX_PREVIEW_FACES:
        return meshes
    from ..stages.decimate import decimate

    keep = MAX_PREVIEW_FACES / total
    out = []
    for m in meshes:
        target = max(4, int(m.n_faces * keep))
        out.append(decimate(m, target_faces=target, verify=False).mesh if m.n_faces > target else m)
    return out


# --------------------------------------------------------------------- layout
def _font(px: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=px)
    except (TypeError, OSError, ImportError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _direction_letter(v: np.ndarray) -> str:
    ax = int(np.argmax(np.abs(v)))
    return ("RL", "AP", "IS")[ax][int(v[ax] > 0)]


def _nice_length(limit_mm: float) -> float:
    """Largest 1, 2 or 5 x 10^k not above ``limit_mm``."""
    if limit_mm <= 0 or not math.isfinite(limit_mm):
        return 1.0
    k = math.floor(math.log10(limit_mm))
    for m in (5, 2, 1):
        if m * 10**k <= limit_mm:
            return float(m * 10**k)
    return float(10 ** (k - 1) * 5)


def _layout(vertices_lo, vertices_hi, views: list[str], size: tuple[int, int], font_px: int,
            n_legend_rows: int) -> tuple[PreviewLayout, int, int]:
    width, height = size
    header = font_px + 12
    footer = n_legend_rows * (font_px + 8) + 10
    margin = max(4, font_px // 2)
    panel_w = width // len(views)
    vp_w = panel_w - 2 * margin
    vp_h = height - header - footer - margin
    if vp_w < 16 or vp_h < 16:
        raise UsageError(f"preview size {width}x{height} is too small for {len(views)} view(s)")
    corners = np.array([[x, y, z] for x in (vertices_lo[0], vertices_hi[0]) for y in (vertices_lo[1], vertices_hi[1])
                        for z in (vertices_lo[2], vertices_hi[2])])
    center = (vertices_lo + vertices_hi) / 2
    mmpp = 0.0
    vls = []
    for i, name in enumerate(views):
        right, up = (np.asarray(a, dtype=np.float64) for a in VIEWS[name])
        du = np.ptp(corners @ right)
        dv = np.ptp(corners @ up)
        # 6 % of air around the objects so neighbouring views never touch.
        mmpp = max(mmpp, du / (0.94 * vp_w), dv / (0.94 * vp_h))
        x0 = i * panel_w + margin
        box = (x0, header, x0 + vp_w, header + vp_h)
        vls.append(ViewLayout(name, box, right, up, center, ((box[0] + box[2] - 1) / 2, (box[1] + box[3] - 1) / 2)))
    if mmpp <= 0:
        mmpp = 1.0  # a single point: any scale draws it
    bar_mm = _nice_length(0.3 * vp_w * mmpp)
    bar_px = max(1, int(round(bar_mm / mmpp)))
    by = height - footer + 8 + font_px // 2
    bar = (margin, by - 2, margin + bar_px, by + 2)
    return PreviewLayout((width, height), float(mmpp), vls, bar_mm, bar), header, footer


def _format_mm(v: float) -> str:
    return f"{v:g} mm" if v >= 1 else f"{v * 1000:g} µm"


# --------------------------------------------------------------------- render
def render_image(meshes, *, size: tuple[int, int] = (1200, 420), views: Sequence[str] = DEFAULT_VIEWS,
                 supersample: int = SUPERSAMPLE):
    """Render meshes to an in-memory image.

    Parameters
    ----------
    meshes : Mesh or sequence of Mesh
        World-space meshes (RAS meshes are converted to LPS first).
    size : (width, height)
        Image size in pixels.
    views : sequence of str
        Names from :data:`VIEWS`, drawn left to right.
    supersample : int
        Sub-samples per pixel side (1 = exact pixel-centre coverage).

    Returns
    -------
    image : PIL.Image.Image (RGB)
    layout : PreviewLayout

    Raises
    ------
    EmptyResultError
        No mesh has a face.
    UsageError
        Unknown view, or an image too small for the views.
    """
    from PIL import Image, ImageDraw

    views = _check_views(views)
    meshes = _reduce_for_preview(_as_meshes(meshes))
    if not meshes:
        raise EmptyResultError("nothing to preview: every mesh is empty")
    width, height = int(size[0]), int(size[1])
    s = max(1, int(supersample))
    colors = _colors(meshes)
    names = [m.name or (f"label {m.label}" if m.label is not None else f"structure {i + 1}")
             for i, m in enumerate(meshes)]
    font_px = max(9, min(18, round(height / 30)))
    font = _font(font_px)

    verts = np.concatenate([m.vertices for m in meshes])
    normals = np.concatenate([_vertex_normals(m) for m in meshes])
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes])[:-1]
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])
    face_rgb = np.repeat(np.asarray(colors, dtype=np.float64), [m.n_faces for m in meshes], axis=0)
    finite = np.isfinite(verts[:, 0]) & np.isfinite(verts[:, 1]) & np.isfinite(verts[:, 2])
    if not finite.all():
        # A corrupt vertex drops its faces rather than the whole preview.
        good = finite[faces].all(axis=1)
        faces, face_rgb = faces[good], face_rgb[good]
        verts = np.where(finite[:, None], verts, 0.0)
        if not good.any():
            raise EmptyResultError("nothing to preview: no face has finite coordinates")
    # Frame what the faces use: stray unreferenced vertices must not shrink the drawing.
    used = np.zeros(len(verts), dtype=bool)
    used[faces.ravel()] = True
    lo, hi = verts[used].min(axis=0), verts[used].max(axis=0)

    legend_items = list(zip(names, colors))
    rows = _legend_rows(legend_items, font, width, bar_space=width // 4, max_rows=3)
    layout, header, footer = _layout(lo, hi, views, (width, height), font_px, rows)
    layout.legend = legend_items

    canvas = np.empty((height, width, 3), dtype=np.uint8)
    canvas[:] = BACKGROUND
    for vl in layout.views:
        x0, y0, x1, y1 = vl.box
        toward = np.cross(vl.right, vl.up)
        d = verts - vl.center_mm
        # Sub-sample centres of pixel (c, r): c + (m + 0.5) / s - 0.5, m = 0..s-1.
        col = ((vl.center_px[0] - x0) + d @ vl.right / layout.mm_per_px + 0.5) * s - 0.5
        row = ((vl.center_px[1] - y0) - d @ vl.up / layout.mm_per_px + 0.5) * s - 0.5
        fid, bary = rasterize(np.stack([col, row], 1), d @ toward, faces, ((y1 - y0) * s, (x1 - x0) * s))
        ncam = np.stack([normals @ vl.right, normals @ vl.up, normals @ toward], axis=1)
        out, _ = shade(fid, bary, faces, ncam, face_rgb, s, BACKGROUND)
        canvas[y0:y1, x0:x1] = out

    image = Image.fromarray(canvas, "RGB")
    draw = ImageDraw.Draw(image)
    _draw_labels(draw, layout, font, font_px, header)
    _draw_footer(draw, layout, font, font_px, footer, rows)
    return image, layout


def _text_w(font, text: str) -> int:
    box = font.getbbox(text)
    return int(box[2] - box[0])


def _legend_rows(items, font, width: int, bar_space: int, max_rows: int) -> int:
    x, rows = bar_space, 1
    for name, _ in items:
        need = 18 + _text_w(font, name) + 16
        if x + need > width - 8:
            if rows == max_rows:
                break
            rows, x = rows + 1, bar_space
        x += need
    return rows


def _draw_labels(draw, layout: PreviewLayout, font, font_px: int, header: int) -> None:
    for vl in layout.views:
        x0, _, x1, _ = vl.box
        ty = (header - font_px) // 2 - 1
        # Edge letters: what lies toward the panel's left and right edges, and up.
        left, right, top = _direction_letter(-vl.right), _direction_letter(vl.right), _direction_letter(vl.up)
        title = f"{TITLES[vl.name]} ({top} up)"
        draw.text(((x0 + x1) / 2 - _text_w(font, title) / 2, ty), title, fill=TEXT, font=font)
        dim = (150, 156, 164)
        draw.text((x0 + 2, ty), left, fill=dim, font=font)
        draw.text((x1 - 2 - _text_w(font, right), ty), right, fill=dim, font=font)
        if vl.box[0] > layout.views[0].box[0]:
            # A separator in the margin between panels (outside every viewport).
            sx = x0 - (x0 - layout.views[layout.views.index(vl) - 1].box[2]) // 2 - 1
            draw.line([(sx, 4), (sx, vl.box[3])], fill=(58, 61, 68), width=1)


def _draw_footer(draw, layout: PreviewLayout, font, font_px: int, footer: int, rows: int) -> None:
    width, height = layout.size
    bx0, by0, bx1, by1 = layout.scale_bar_box
    draw.rectangle([bx0, by0, bx1 - 1, by1 - 1], fill=SCALE_BAR)
    for x in (bx0, bx1 - 1):
        draw.rectangle([x, by0 - 3, x, by1 + 2], fill=SCALE_BAR)
    label = _format_mm(layout.scale_bar_mm)
    draw.text((bx1 + 8, by0 - font_px // 2 - 1), label, fill=TEXT, font=font)
    x_start = max(width // 4, bx1 + 16 + _text_w(font, label))
    x, row = x_start, 0
    y_top = height - footer + 4
    shown = 0
    items = layout.legend
    for name, rgb in items:
        need = 18 + _text_w(font, name) + 16
        if x + need > width - 8:
            row += 1
            x = x_start
            if row >= rows:
                break
        y = y_top + row * (font_px + 8)
        draw.rectangle([x, y + 2, x + 12, y + 14], fill=tuple(rgb))
        draw.text((x + 18, y), name, fill=TEXT, font=font)
        x += need
        shown += 1
    if shown < len(items):
        more = f"+{len(items) - shown} more"
        draw.text((width - 8 - _text_w(font, more), y_top + (rows - 1) * (font_px + 8)), more, fill=TEXT, font=font)


def render_preview(meshes, path: str | os.PathLike, *, size: tuple[int, int] = (1200, 420),
                   views: Sequence[str] = DEFAULT_VIEWS) -> Path:
    """Render standard views of ``meshes`` into a PNG file (written atomically).

    Parameters
    ----------
    meshes : Mesh or sequence of Mesh
    path : path-like
        The PNG to write (replaced if it exists; callers check overwrite).
    size : (width, height)
    views : sequence of str
        See :data:`VIEWS`; default anterior, left lateral, superior.

    Returns
    -------
    Path
    """
    from ..io.atomic import atomic_write_bytes

    image, _ = render_image(meshes, size=size, views=views)
    buf = io.BytesIO()
    image.save(buf, format="PNG", compress_level=6)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


# --------------------------------------------------------------------- reports
def report_meshes(report: dict | str | os.PathLike) -> list[Mesh]:
    """The meshes a report lists, named and coloured from its label entries.

    Parameters
    ----------
    report : dict or path
        A report as returned by :func:`mcube.job.run_extract` (its
        ``report_path`` locates the files) or the path of a report JSON.
        Output paths are relative to the report's folder. Every mcube mesh
        format records its patient space, so RAS outputs are drawn in LPS.
    """
    from ..errors import InputFormatError, InputNotFoundError
    from ..io.mesh_read import read_mesh
    from ..io.label_table import default_color

    if not isinstance(report, dict):
        rp = Path(report)
        if not rp.is_file():
            raise InputNotFoundError(f"report {rp} not found")
        try:
            report = json.loads(rp.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError):
            raise InputFormatError(f"{rp.name} is not a JSON report") from None
        if not isinstance(report, dict):
            raise InputFormatError(f"{rp.name} is not an mcube report")
        report["report_path"] = str(rp)
    folder = Path(report["report_path"]).parent if report.get("report_path") else Path(".")
    outputs = report.get("outputs") or []
    if not outputs:
        raise EmptyResultError("the report lists no mesh files to preview")
    entries = report.get("labels") if isinstance(report.get("labels"), list) else [report]
    by_file: dict[str, list[dict]] = {}
    for e in entries:
        if e.get("file") and "error" not in e:
            by_file.setdefault(Path(e["file"]).name, []).append(e)
    meshes: list[Mesh] = []
    for out in outputs:
        p = Path(out)
        p = p if p.is_absolute() else folder / p.name
        got = read_mesh(p)
        got = got if isinstance(got, list) else [got]
        info = by_file.get(p.name, [])
        for i, m in enumerate(got):
            e = info[i] if len(info) == len(got) else (info[0] if len(info) == 1 and len(got) == 1 else {})
            label = m.label if m.label is not None else e.get("label")
            name = m.name or e.get("name") or (p.stem if len(got) == 1 else f"{p.stem} {i + 1}")
            color = m.color
            if color is None and label is not None and int(label) > 0:
                color = default_color(int(label))
            meshes.append(m.to_space("LPS").copy_with(name=name, label=label, color=color))
    return meshes


def render_report_meshes(report: dict | str | os.PathLike, path: str | os.PathLike, overwrite: bool = False, *,
                         size: tuple[int, int] = (1200, 420), views: Sequence[str] = DEFAULT_VIEWS) -> Path:
    """Preview the meshes an extract report lists (``mcube extract --preview``).

    Raises
    ------
    OutputError
        ``path`` exists and ``overwrite`` is False, or cannot be written.
    """
    from ..io.atomic import check_writable

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise UsageError(f"preview must be a .png file, got {path.name}")
    check_writable(path, overwrite)
    return render_preview(report_meshes(report), path, size=size, views=views)
