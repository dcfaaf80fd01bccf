"""What the `mcube view` page shows, as payloads: binary meshes, histogram, slices, labels.

This module knows nothing about HTTP (the server is :mod:`mcube.serve`, at the
CLI edge); it turns a loaded input into the bytes and small dicts the page
asks for, and runs the export through :func:`mcube.job.run_extract`.

What is shown when (README, "mcube view")
-----------------------------------------
* Intensity inputs (CT, MR), masks, probabilities, distance fields: the plain
  marching-cubes surface at the slider's iso (``mcube extract --raw``). While
  the slider is dragged, a *coarse* surface from a block-averaged copy of the
  volume of about :data:`COARSE_VOXELS` voxels (:func:`coarse_step`: the finest
  axes are coarsened first, so 3 mm slices keep theirs); on release the *full*
  surface. Volumes under :data:`COARSE_MIN_VOXELS` are always
  shown in full.
* Label maps, DICOM SEG, RTSTRUCT: one mesh per structure, built once by
  :func:`label_meshes` (the same extraction ``mcube extract --labels`` starts
  from) and toggled in the page.
* Figures: faces, volume and area with every surface; parts and print-readiness
  from :func:`mcube.mesh.check.check_mesh` of the full surface, computed after
  it is on screen (:func:`check_figures`).

Mesh wire format (:func:`pack_meshes`)
--------------------------------------
``b"MCV1"``, uint32 header length, a UTF-8 JSON header padded with spaces to a
multiple of 4 bytes, then for each part its vertices (float32 x, y, z, LPS mm
relative to the ``centre`` of :func:`info_payload`, so float32 keeps 0.1 um
precision far from the scanner origin) and its triangles (uint32, counter-
clockwise seen from outside). The header lists every part's ``nv``, ``nf`` and
byte offsets. All little-endian.
"""
from __future__ import annotations

import json
import math
import shlex
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import EmptyResultError, UsageError
from ..model import Mesh, Volume

#: Volumes smaller than this are extracted in full even while dragging.
COARSE_MIN_VOXELS = 6_000_000
#: Voxels of the coarse volume shown while dragging: ~100 k faces for a CT's
#: bone, which the page receives and draws within the latency budget (README).
COARSE_VOXELS = 4_000_000
#: Presets offered as buttons for intensity inputs (values come from configs/).
VIEW_PRESETS = ("bone", "skin", "soft_tissue")
#: Export formats the page offers (``mcube extract`` writes them all).
EXPORT_FORMATS = ("stl", "3mf", "ply", "obj", "glb")
HIST_BINS = 256
MAGIC = b"MCV1"


@dataclass
class Structure:
    """One toggleable structure of a label input (label map value, SEG segment, RTSTRUCT ROI)."""

    label: int
    name: str
    color: tuple[int, int, int]
    volume: Volume | None = None  # per-structure mask (SEG/RTSTRUCT); None: a value of the label map


@dataclass
class ViewModel:
    """A loaded input plus what the page needs to show it.

    Build with :func:`prepare`. ``volume`` is None for per-structure inputs
    (SEG, RTSTRUCT), whose masks are in ``structures``.
    """

    input_path: Path
    title: str
    volume: Volume | None
    kind: str
    structures: list[Structure]
    load_options: dict  # ExtractOptions fields the loader needed (series, reference, frame, ...)
    preset: str | None
    iso: float | None
    inside: str | None
    coarse: Volume | None = None
    coarse_step: tuple[int, int, int] = (1, 1, 1)
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _cache: OrderedDict = field(default_factory=OrderedDict)  # (iso, detail) -> (mesh, header)
    _figs: OrderedDict = field(default_factory=OrderedDict)  # (iso, detail) -> figures
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _labels: list[Mesh] | None = None

    @property
    def is_labels(self) -> bool:
        return bool(self.structures)

    @property
    def reference(self) -> Volume:
        """A volume with the input's grid (the label map, or the first structure's crop)."""
        return self.volume if self.volume is not None else self.structures[0].volume


# ------------------------------------------------------------------ prepare
def prepare(loaded: Volume | list[Volume], input_path: str | Path, *, preset: str | None = None,
            iso: float | None = None, load_options: dict | None = None, label_table: str | None = None) -> ViewModel:
    """Wrap a loaded input (:func:`mcube.io.load.load_volume`) for viewing.

    Parameters
    ----------
    loaded : Volume or list of Volume
        A list is per-structure masks (SEG segments, RTSTRUCT ROIs).
    input_path : path
        Shown (by its file or folder name only, as reports do) and given to the export.
    preset, iso : optional
        Starting iso: ``iso``, else the preset's, else a default for the value kind
        (bone for CT, Otsu's threshold for other intensities).
    load_options : dict
        :class:`mcube.options.ExtractOptions` fields the loader was given; the
        export and its command line repeat them.
    """
    from ..io.common import input_stem
    from ..presets import load_preset

    input_path = Path(input_path)
    opts = {k: v for k, v in (load_options or {}).items() if v is not None}
    if label_table:
        opts["label_table"] = str(label_table)
    title = input_stem(input_path)
    if isinstance(loaded, list):
        if loaded and "frame" in loaded[0].meta:
            raise UsageError("mcube view shows one frame of a 4-D image: give --frame N")
        structures = []
        for i, v in enumerate(loaded):
            lab = int(v.meta.get("label", i + 1))
            structures.append(Structure(lab, str(v.meta.get("name") or f"structure_{lab}"),
                                        _rgb(v.meta.get("color"), lab), v))
        model = ViewModel(input_path, title, None, "structures", structures, opts, None, None, None)
    elif loaded.kind == "labels":
        model = ViewModel(input_path, title, loaded, "labels", _label_structures(loaded, label_table), opts,
                          None, None, None)
        if not model.structures:
            raise EmptyResultError("the label map holds no label above 0; check that this is the right file")
    else:
        p = load_preset(preset) if preset else {}
        if iso is None:
            iso = p.get("iso")
        inside = p.get("inside")
        if iso is None and loaded.kind == "intensity":
            iso = _default_iso(loaded)
            if _is_ct(loaded) and preset is None:
                preset, inside = "bone", load_preset("bone").get("inside")  # the export repeats bone's settings
        from ..stages.extract import resolve_iso

        iso, inside = resolve_iso(loaded, iso, inside)
        model = ViewModel(input_path, title, loaded, loaded.kind, [], opts, preset, float(iso), inside)
        model.coarse, model.coarse_step = coarse_volume(loaded)
    ref = model.reference
    model.centre = ref.index_to_world(((np.asarray(ref.shape, float) - 1) / 2)[None])[0] if model.volume is not None \
        else _structures_centre(model.structures)
    return model


def _rgb(color, label: int) -> tuple[int, int, int]:
    from ..io.label_table import default_color

    if color is None:
        return default_color(label)
    return tuple(int(c) for c in list(color)[:3])


def _label_structures(volume: Volume, label_table: str | None) -> list[Structure]:
    from ..labels import names_for, present_labels

    table = names_for(volume, label_table)
    return [Structure(int(lab), table.name(int(lab)), _rgb(table.color(int(lab)), int(lab)))
            for lab in present_labels(volume.data)]


def _structures_centre(structures: list[Structure]) -> np.ndarray:
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for s in structures:
        corners = np.array([[a, b, c] for a in (0, s.volume.shape[0] - 1) for b in (0, s.volume.shape[1] - 1)
                            for c in (0, s.volume.shape[2] - 1)], float)
        w = s.volume.index_to_world(corners)
        lo, hi = np.minimum(lo, w.min(0)), np.maximum(hi, w.max(0))
    return (lo + hi) / 2


def _is_ct(volume: Volume) -> bool:
    """CT by its modality, or by values reaching air (about -1000 HU) and bone."""
    lo, hi = float(volume.data.min()), float(volume.data.max())
    return volume.meta.get("modality") == "CT" or (lo <= -500 and hi >= 300)


def _default_iso(volume: Volume) -> float:
    """Bone for CT (values reaching air at about -1000 HU), else Otsu's threshold of the histogram."""
    from ..presets import load_preset

    if _is_ct(volume):
        return float(load_preset("bone")["iso"])
    counts, edges = histogram(volume.data)
    centres = (edges[:-1] + edges[1:]) / 2
    w = counts.astype(float).cumsum()
    m = (counts * centres).cumsum()
    between = (m[-1] * w - m * w[-1]) ** 2 / np.maximum(w * (w[-1] - w), 1e-12)
    return float(centres[int(np.argmax(between))])


def coarse_step(spacing, shape, budget: int = COARSE_VOXELS) -> tuple[int, int, int]:
    """Block size of the coarse volume: finest axis (in mm) coarsened first, until ``budget`` voxels remain.

    The pancreas CT (1.07 x 1.07 x 3 mm, 512 x 512 x 134) gets (3, 3, 1):
    3.2 x 3.2 x 3 mm; a 0.8 x 0.8 x 1 mm 512 x 512 x 300 CT gets (3, 3, 3).
    """
    step = [1, 1, 1]
    while math.prod(n // s for n, s in zip(shape, step)) > budget:
        a = min((ax for ax in range(3) if shape[ax] // (step[ax] + 1) >= 4),
                key=lambda ax: (step[ax] * spacing[ax], ax), default=None)
        if a is None:
            break
        step[a] += 1
    return tuple(step)


def coarse_volume(volume: Volume) -> tuple[Volume | None, tuple[int, int, int]]:
    """The volume block-averaged to about :data:`COARSE_VOXELS` voxels, for the surface shown while dragging.

    Block means, not every n-th voxel, so thin bone does not alias away. The
    mean of voxels ``s a`` to ``s a + s - 1`` sits at index ``s a + (s - 1) / 2``;
    the affine says so.
    """
    data = volume.data
    if data.size < COARSE_MIN_VOXELS:
        return None, (1, 1, 1)
    step = coarse_step(volume.spacing, data.shape)
    if step == (1, 1, 1):
        return None, step
    n = [(size // s) * s for size, s in zip(data.shape, step)]
    acc = None
    # One strided slice per block corner, summed in float32: no 6-D reshape copy.
    for di in range(step[0]):
        for dj in range(step[1]):
            for dk in range(step[2]):
                part = data[di:n[0]:step[0], dj:n[1]:step[1], dk:n[2]:step[2]].astype(np.float32)
                acc = part if acc is None else np.add(acc, part, out=acc)
    acc *= 1.0 / (step[0] * step[1] * step[2])
    if np.issubdtype(data.dtype, np.integer):
        acc = np.rint(acc, out=acc).astype(data.dtype)
    m = np.diag([*step, 1]).astype(float)
    m[:3, 3] = [(s - 1) / 2 for s in step]
    return volume.with_data(acc, affine=volume.affine @ m), step


# ---------------------------------------------------------------- histogram
def histogram(data: np.ndarray, bins: int = HIST_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Voxel counts over the value range: (counts (bins,), edges (bins + 1,))."""
    lo, hi = float(data.min()), float(data.max())
    if np.issubdtype(data.dtype, np.integer) and hi - lo < 1 << 20:
        # bincount of the shifted values, slab by slab (bincount casts to int64:
        # whole-volume that is 8 bytes per voxel of temporaries).
        counts = np.zeros(int(hi - lo) + 1, dtype=np.int64)
        step = max(1, (1 << 22) // max(data.shape[0] * data.shape[1], 1))
        for k in range(0, data.shape[2], step):
            slab = data[:, :, k:k + step].astype(np.int32).ravel(order="K")
            slab -= int(lo)
            counts += np.bincount(slab, minlength=counts.size)
        edges = np.linspace(lo - 0.5, hi + 0.5, bins + 1)
        which = np.minimum(((np.arange(counts.size) + 0.5) / counts.size * bins).astype(int), bins - 1)
        return np.bincount(which, weights=counts, minlength=bins), edges
    sample = data[::2, ::2, ::2] if data.size > 8_000_000 else data
    finite = sample[np.isfinite(sample)]
    if hi <= lo:
        hi = lo + 1.0
    return np.histogram(finite, bins=bins, range=(lo, hi))


def info_payload(model: ViewModel) -> dict:
    """The page's start-up data (JSON): geometry, histogram, presets, structures, export settings."""
    from ..presets import load_preset

    ref = model.reference
    out = {
        "title": model.title,
        "kind": model.kind,
        "shape": list(ref.shape) if model.volume is not None else None,
        "spacing_mm": [round(float(s), 6) for s in ref.spacing],
        "centre": [float(c) for c in model.centre],
        "formats": list(EXPORT_FORMATS),
        "export_format": "3mf" if model.is_labels else "stl",
        "slices": model.volume is not None,
    }
    if model.is_labels:
        out["structures"] = [{"label": s.label, "name": s.name, "color": list(s.color)} for s in model.structures]
        return out
    data = model.volume.data
    counts, edges = histogram(data)
    lo, hi = float(edges[0]), float(edges[-1])
    integer = bool(np.issubdtype(data.dtype, np.integer) or data.dtype == bool)
    presets = []
    if model.kind == "intensity":
        for name in VIEW_PRESETS:
            p = load_preset(name)
            presets.append({"name": name, "iso": float(p["iso"]), "inside": p.get("inside", "above")})
    out.update({
        "iso": model.iso, "inside": model.inside, "preset": model.preset,
        "range": [math.ceil(lo) if integer else lo, math.floor(hi) if integer else hi],
        "step": 1 if integer else (hi - lo) / 1000,
        "histogram": {"counts": counts.astype(float).tolist(), "edges": [float(edges[0]), float(edges[-1])]},
        "presets": presets,
        "coarse_step": list(model.coarse_step),
        "modality": model.volume.meta.get("modality") if isinstance(model.volume.meta.get("modality"), str) else None,
    })
    return out


# ------------------------------------------------------------------ meshes
def pack_meshes(meshes: list[Mesh], centre, header: dict) -> bytes:
    """Meshes in the wire format above (header gets ``parts``)."""
    centre = np.asarray(centre, dtype=np.float64)
    blobs, parts, offset = [], [], 0
    for m in meshes:
        pos = (m.vertices - centre).astype("<f4", copy=False)
        idx = m.faces.astype("<u4", copy=False)
        parts.append({"label": m.label, "nv": int(m.n_vertices), "nf": int(m.n_faces)})
        blobs += [pos, idx]
    head = dict(header, parts=parts)
    text = json.dumps(head, separators=(",", ":"))
    # Offsets depend on the header's length, which depends on the offsets' digits: settle it in two rounds.
    for _ in range(3):
        base = 8 + _pad4(len(text.encode()))
        offset = base
        for part, i in zip(parts, range(0, len(blobs), 2)):
            part["pos"], part["idx"] = offset, offset + blobs[i].nbytes
            offset += blobs[i].nbytes + blobs[i + 1].nbytes
        new = json.dumps(head, separators=(",", ":"))
        if len(new) == len(text):
            text = new
            break
        text = new
    raw = text.encode()
    raw += b" " * (_pad4(len(raw)) - len(raw))
    out = bytearray(MAGIC + struct.pack("<I", len(raw)) + raw)
    for b in blobs:
        if b.size:
            out += memoryview(np.ascontiguousarray(b)).cast("B")
    return bytes(out)


def _pad4(n: int) -> int:
    return (n + 3) // 4 * 4


def quick_figures(mesh: Mesh) -> dict:
    """Faces, vertices, volume (mm3) and area (mm2): cheap enough for every surface sent."""
    from ..mesh.measure import signed_volume, surface_area

    return {"faces": mesh.n_faces, "vertices": mesh.n_vertices,
            "volume_mm3": float(signed_volume(mesh.vertices, mesh.faces)) if mesh.n_faces else 0.0,
            "area_mm2": float(surface_area(mesh.vertices, mesh.faces)) if mesh.n_faces else 0.0}


def check_figures(mesh: Mesh) -> dict:
    """Parts and print-readiness of a shown surface (the full check of ``mcube check``)."""
    from ..mesh.check import check_mesh

    if mesh.is_empty:
        return {"parts": 0, "print_ready": False, "problems": ["no surface"]}
    c = check_mesh(mesh)
    return {"parts": int(c.shells), "cavities": int(c.cavities), "print_ready": bool(c.print_ready),
            "problems": list(c.problems), "watertight": c.boundary_edges == 0 and c.nonmanifold_edges == 0}


def surface(model: ViewModel, iso: float, detail: str = "full") -> tuple[Mesh, dict]:
    """The shown surface at ``iso``: (mesh, header with its timing). Cached (the last few)."""
    if model.is_labels:
        raise UsageError("this input is a set of labels; it has no iso surface")
    if detail not in ("coarse", "full"):
        raise UsageError(f"detail must be coarse or full, got {detail!r}")
    if detail == "coarse" and model.coarse is None:
        detail = "full"
    key = (float(iso), detail)
    with model._lock:
        if key in model._cache:
            model._cache.move_to_end(key)
            return model._cache[key]
        from ..stages.extract import extract_surface

        t0 = time.perf_counter()
        vol = model.coarse if detail == "coarse" else model.volume
        error = None
        try:
            mesh = extract_surface(vol, float(iso), inside=model.inside, engine="fast")
        except EmptyResultError as exc:
            mesh, error = Mesh(np.zeros((0, 3)), np.zeros((0, 3))), str(exc)
        head = {"iso": float(iso), "detail": detail, "faces": mesh.n_faces,
                "seconds": {"extract": round(time.perf_counter() - t0, 4)}}
        if error:
            head["error"] = error
        model._cache[key] = (mesh, head)
        while len(model._cache) > 4:  # an 850 k-face surface is 30 MB
            model._cache.popitem(last=False)
        return mesh, head


def surface_figures(model: ViewModel, iso: float, detail: str = "full") -> dict:
    """Figures of the surface :func:`surface` gives: quick ones for a coarse surface, the full check otherwise.

    Asked for by the page once the surface is on screen, so the figures never
    delay the surface (the check of an 850 k-face CT surface takes ~0.5 s).
    """
    mesh, head = surface(model, iso, detail)
    key = (float(iso), head["detail"])
    with model._lock:
        if key in model._figs:
            return model._figs[key]
    t0 = time.perf_counter()
    out = quick_figures(mesh) if head["detail"] == "coarse" else {**quick_figures(mesh), **check_figures(mesh)}
    out.update(iso=float(iso), detail=head["detail"], seconds=round(time.perf_counter() - t0, 4))
    with model._lock:
        model._figs[key] = out
        while len(model._figs) > 64:
            model._figs.popitem(last=False)
    return out


def label_meshes(model: ViewModel) -> list[Mesh]:
    """One mesh per structure, built once; the one place the label engine is called.

    Label maps go through :func:`mcube.stages.labels_extract.extract_labels`
    with ``mcube extract``'s defaults (mask smoothing, volume-matched levels),
    so what is shown is what ``--labels`` exports before its mesh stages; SEG
    segments and RTSTRUCT ROIs are masks extracted at 0.5. (Issue #17 replaces
    the label engine; only this function changes then.)
    """
    if not model.is_labels:
        raise UsageError("this input has no labels; it is shown by its iso surface")
    with model._lock:
        if model._labels is not None:
            return model._labels
        meshes: list[Mesh] = []
        if model.volume is not None:
            from ..stages.labels_extract import extract_labels

            by = {s.label: s for s in model.structures}
            for lm in extract_labels(model.volume, list(by)):
                s = by[lm.label]
                meshes.append(lm.mesh.copy_with(label=s.label, name=s.name, color=s.color))
        else:
            from ..stages.extract import extract_surface

            for s in model.structures:
                try:
                    m = extract_surface(s.volume, 0.5, inside="above", engine="fast")
                except EmptyResultError:
                    m = Mesh(np.zeros((0, 3)), np.zeros((0, 3)))
                meshes.append(m.copy_with(label=s.label, name=s.name, color=s.color))
        model._labels = meshes
        return meshes


def labels_payload(model: ViewModel) -> bytes:
    """Every structure's mesh in one buffer; the header carries per-structure figures."""
    meshes = label_meshes(model)
    figures = {str(m.label): quick_figures(m) for m in meshes}
    return pack_meshes(meshes, model.centre, {"detail": "labels", "figures": figures})


def labels_figures(model: ViewModel) -> dict:
    """Per-structure parts and print-readiness (label -> figures), checked once."""
    with model._lock:
        if "labels" in model._figs:
            return model._figs["labels"]
    out = {str(m.label): {**quick_figures(m), **check_figures(m)} for m in label_meshes(model)}
    with model._lock:
        model._figs["labels"] = out
    return out


# ------------------------------------------------------------------- slices
from .view_slice import slice_payload  # noqa: E402,F401 - the page's slice with its edge letters


# ------------------------------------------------------------------- export
def export_options(model: ViewModel, *, iso: float | None = None, preset: str | None = None,
                   labels: list[int] | None = None) -> tuple[list[dict], list[str]]:
    """Option layers for :class:`mcube.options.ExtractOptions` and the matching ``mcube extract`` flags."""
    from ..presets import load_preset

    layers, flags = [], []
    if preset:
        layers.append(load_preset(preset))  # refuses unknown names (UsageError)
        flags += ["--preset", preset]
    mine = dict(model.load_options)
    for key, flag in (("series", "--series"), ("reference", "--reference"), ("frame", "--frame"),
                      ("kind", "--kind"), ("label_table", "--label-table")):
        if key in mine:
            flags += [flag, str(mine[key])]
    for key, flag in (("spacing", "--spacing"), ("origin", "--origin")):
        if key in mine:
            flags += [flag, ",".join(f"{v:g}" for v in mine[key])]
    if model.is_labels:
        ids = [s.label for s in model.structures] if labels is None else [int(v) for v in labels]
        known = {s.label for s in model.structures}
        bad = [v for v in ids if v not in known]
        if not ids or bad:
            raise UsageError(f"labels to export must be among {sorted(known)}; got {ids}")
        spec = "all" if sorted(ids) == sorted(known) else ",".join(str(v) for v in ids)
        mine["labels"] = spec
        flags += ["--labels", spec]
    else:
        if iso is None or not math.isfinite(float(iso)):
            raise UsageError("export needs a finite iso")
        mine["iso"] = float(iso)
        flags += ["--iso", f"{float(iso):g}"]
        if model.inside and not preset and model.inside != ("below" if model.kind == "distance" else "above"):
            mine["inside"] = model.inside
            flags += ["--inside", model.inside]
    layers.append(mine)
    return layers, flags


def export(model: ViewModel, export_dir: str | Path, *, fmt: str = "stl", iso: float | None = None,
           preset: str | None = None, labels: list[int] | None = None) -> dict:
    """Write the shown surface (or structures) through ``mcube extract``'s pipeline into ``export_dir``.

    The file name is made here from the input's name and the iso (never taken
    from the page) and never replaces a file: ``_2``, ``_3``... are appended.
    Returns ``{"report": ..., "files": [names], "command": "mcube extract ..."}``.
    """
    from ..job import run_extract
    from ..options import ExtractOptions

    fmt = str(fmt).lower().lstrip(".")
    if fmt not in EXPORT_FORMATS:
        raise UsageError(f"format must be one of {', '.join(EXPORT_FORMATS)}")
    layers, flags = export_options(model, iso=iso, preset=preset, labels=labels)
    opts = ExtractOptions.merged(*layers)
    folder = Path(export_dir).resolve()
    stem = model.title
    if model.is_labels:
        base = f"{stem}_labels"
    else:
        base = f"{stem}_{preset + '_' if preset else ''}iso{float(iso):g}".replace("-", "m")
    multi_folder = model.is_labels and fmt in ("stl", "ply")
    for n in range(1, 1000):
        name = base if n == 1 else f"{base}_{n}"
        target = folder / name if multi_folder else folder / f"{name}.{fmt}"
        if not target.exists() and not target.with_suffix(".json").exists():
            break
    else:
        raise UsageError(f"too many exports named {base} in {folder}")
    # The reports go where `mcube extract -o` puts them by default (beside the
    # mesh, or inside the folder), so the command shown needs no --report.
    output = str(target) + "/" if multi_folder else target
    rep = run_extract(model.input_path, output, opts, overwrite=False, fmt="." + fmt)
    written = [Path(p) for p in rep.get("outputs", [])]
    report = Path(rep["report_path"])
    files = [str((target / p.name if multi_folder else folder / p.name).relative_to(folder)) for p in written]
    files.append(str(report.resolve().relative_to(folder)))
    command = " ".join(["mcube", "extract", shlex.quote(str(model.input_path)), *map(shlex.quote, flags),
                        "-o", shlex.quote(str(output))])
    summary = {k: rep.get(k) for k in ("volume_mm3", "surface_area_mm2", "faces", "components", "print_ready",
                                       "problems", "max_deviation_mm", "watertight")}
    if "labels" in rep:
        summary["labels"] = [{k: e.get(k) for k in ("label", "name", "volume_mm3", "faces", "print_ready", "file")}
                             for e in rep["labels"]]
    return {"files": files, "command": command, "report": summary, "export_dir": str(folder)}
