"""Many labels at once: one mesh per label of a label map, with mask smoothing.

How it works
------------
* **One scan locates every label.** ``scipy.ndimage.find_objects`` returns the
  bounding box of each label value in a single pass over the (integer) label
  array; each label is then handled on its own padded crop, so 117 labels cost
  one full-volume pass plus the crops, not 117 full-volume comparisons.
* **Extraction is the single-surface stage.** Each crop becomes a small
  :class:`~mcube.model.Volume` whose affine is the full affine shifted by the
  crop offset, and :func:`~mcube.stages.extract.extract_surface` does the
  padding, tie handling, world transform and outward winding.
* **Parallel across labels, in threads.** Threads share the label map and
  the crops without copies. SciPy's Gaussian filter releases the GIL (two
  threads: 1.9x) but scikit-image's marching cubes does not (0.94x), and it
  is half of the CPU time (73 % unsmoothed), so two threads gain only about
  1.3x over one. Forked processes (``parallel="processes"``) were measured
  no faster on this 2-core machine and cost 35-45 % more CPU (fork, and the
  meshes - 107 MB for 100 labels - pickled back), and forking is unsafe from
  a multi-threaded caller, so threads are the default. Numbers in
  ``benchmarks/bench_labels.py``.

Mask smoothing (the terracing remedy)
-------------------------------------
Marching cubes on a binary mask gives staircase surfaces whose area is
8-9 % too high. Each label's binary mask is blurred with a Gaussian whose
sigma is given in millimetres and converted per axis with the voxel spacing
(default: one voxel along each axis), in float32 on the crop only.

Extracting the blurred mask at 0.5 has two known defects that this module
corrects:

* **Shrinkage.** The 0.5 level of a blurred convex body moves inward by about
  ``sigma**2 * curvature``: measured on TotalSegmentator's example, sigma = one
  voxel loses 3-5 % of the spleen or a kidney and 60-98 % of a rib. So the level is chosen
  per label so the mesh volume equals the voxel volume (``count x voxel size``)
  within :data:`VOLUME_RTOL` ("volume-matched level", ``preserve_volume``).
* **Overlap with neighbours.** Moving one label's level alone would push it
  into the label next to it. The extracted field is therefore

  ``phi = b_A - b_O - alpha * b_0``,  ``alpha = t / (1 - t)``

  where ``b_A``, ``b_O`` and ``b_0 = 1 - b_A - b_O`` are the blurred indicators
  of the label, of all *other* labels and of background, and ``t`` is the
  level against background. Against background (``b_O = 0``) the surface is
  ``b_A = t``; against other labels (``b_0 = 0``) it is ``b_A = b_O``, the
  shared interface, whatever ``t`` is. Since ``b_O`` of label A contains
  ``b_B``, ``phi_A > 0`` and ``phi_B > 0`` can never hold at the same point:
  two labels' regions are disjoint for any levels (up to the piecewise-linear
  approximation inside one cube). ``phi`` is linear in the blurred fields, so
  the linear interpolation of marching cubes keeps these properties on every
  cube edge. Unsmoothed (sigma 0) and ``t = 0.5`` this is exactly the usual
  mask-at-0.5 surface.

Small and thin structures
-------------------------
A blur can make a thin structure vanish (a 1-voxel-thick rib blurred by one
voxel peaks at 0.15). When the volume-matched level would leave
:data:`LEVEL_RANGE`, the sigma of that label is halved and the search
repeated, down to no smoothing at all; the sigma actually used is returned.
Structures of a handful of voxels cannot be matched even unsmoothed (a single
voxel gives an octahedron of 0.68 voxel at the lowest level allowed); their
mesh volume is what the lowest level gives and ``LabelMesh.level`` says so.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import EmptyResultError, InputFormatError, UsageError
from ..model import Mesh, Volume
from .extract import extract_surface

#: Default mask-smoothing sigma, in voxels along each axis.
DEFAULT_SIGMA_VOXELS = 1.0
#: Gaussian kernel half-width in sigmas (SciPy's ``truncate``).
TRUNCATE = 3.0
#: Allowed range of the level against background; outside it the sigma is halved.
LEVEL_RANGE = (0.2, 0.8)
#: Relative tolerance of the volume match (leaves room for the Taubin stage).
VOLUME_RTOL = 0.002
#: Marching-cubes evaluations per sigma in the level search.
MAX_LEVEL_STEPS = 8
#: Smallest sigma (voxels, largest axis) tried before giving up smoothing.
MIN_SIGMA_VOXELS = 0.2


@dataclass
class LabelMesh:
    """One label's mesh plus the voxel measurements the report needs.

    Attributes
    ----------
    mesh : Mesh
        World-space, outward, closed; ``label``, ``name``, ``color`` set.
    voxel_count : int
        Number of voxels carrying the label (exact).
    voxel_volume_mm3 : float
        ``voxel_count`` times the volume of one voxel.
    sigma_mm : tuple of float
        Gaussian sigma actually applied along each index axis, mm (0 = none).
    level : float
        Level against background that was extracted (0.5 = plain mask level).
    """

    mesh: Mesh
    voxel_count: int
    voxel_volume_mm3: float
    sigma_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    level: float = 0.5

    @property
    def label(self) -> int:
        return int(self.mesh.label)  # type: ignore[arg-type]

    @property
    def name(self) -> str | None:
        return self.mesh.name

    def report_entry(self) -> dict:
        """The label's fields for the report's ``labels`` list (mesh figures come from ``measure``)."""
        return {
            "label": self.label,
            "name": self.name,
            "color": list(self.mesh.color) if self.mesh.color is not None else None,
            "voxel_count": self.voxel_count,
            "voxel_volume_mm3": self.voxel_volume_mm3,
            "voxel_volume_ml": self.voxel_volume_mm3 / 1000.0,
            "mask_sigma_mm": [round(s, 6) for s in self.sigma_mm],
            "mask_level": round(self.level, 6),
        }


def voxel_size_mm3(affine: np.ndarray) -> float:
    """Volume of one voxel, exact for axis-aligned grids.

    For orthogonal index axes the product of the spacings is used (3 x 3 x 3
    gives exactly 27, so ``count x 27`` matches tools that multiply header
    zooms); sheared grids fall back to ``|det|``.
    """
    m = np.asarray(affine, dtype=np.float64)[:3, :3]
    sp = np.linalg.norm(m, axis=0)
    gram = (m.T @ m) / np.outer(sp, sp)
    if np.allclose(gram, np.eye(3), atol=1e-9):
        return float(sp[0] * sp[1] * sp[2])
    return float(abs(np.linalg.det(m)))


def label_array(data: np.ndarray) -> np.ndarray:
    """The label map as an integer array, without a copy when it already is one.

    Float label maps (common in NIfTI) are cast to the smallest unsigned or
    signed integer type that holds them, after checking, slab by slab, that
    every value is integral.
    """
    if data.dtype == bool:
        return data.view(np.uint8)
    if np.issubdtype(data.dtype, np.integer):
        return data
    if not np.issubdtype(data.dtype, np.floating):
        raise InputFormatError(f"label map has unsupported data type {data.dtype}; expected integer labels")
    lo, hi = np.inf, -np.inf
    for k in range(data.shape[2]):
        sl = data[:, :, k]
        if not np.all(np.isfinite(sl)) or np.any(sl != np.round(sl)):
            raise InputFormatError(
                "label map has non-integer values; pass an intensity or probability image with --iso instead"
            )
        lo, hi = min(lo, float(sl.min())), max(hi, float(sl.max()))
    for dt in (np.uint8, np.uint16, np.int16, np.int32):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return data.astype(dt)
    raise InputFormatError(f"label values {lo:g}…{hi:g} are out of range for a label map")


def locate_labels(labels: np.ndarray) -> dict[int, tuple[slice, slice, slice]]:
    """Bounding boxes of every positive label value, in one pass.

    Returns ``{label: (slice_i, slice_j, slice_k)}`` in increasing label order.
    Zero and negative values are background.
    """
    from scipy import ndimage

    return {i + 1: box for i, box in enumerate(ndimage.find_objects(labels)) if box is not None}


def touching_pairs(labels: np.ndarray) -> set[tuple[int, int]]:
    """Pairs ``(a, b)``, ``a < b``, of positive labels sharing a voxel face."""
    pairs: set[tuple[int, int]] = set()
    for ax in range(3):
        lead = (slice(None),) * ax
        a, b = labels[lead + (slice(0, -1),)], labels[lead + (slice(1, None),)]  # views
        hit = (a != b) & (a > 0) & (b > 0)
        if hit.any():
            x, y = a[hit].astype(np.int64), b[hit].astype(np.int64)
            lo, hi = np.minimum(x, y), np.maximum(x, y)
            pairs.update(map(tuple, np.unique(np.stack([lo, hi], 1), axis=0).tolist()))
    return pairs


def _sigma_mm(volume: Volume, smooth_mask_sigma_mm) -> np.ndarray:
    sp = volume.spacing
    if smooth_mask_sigma_mm is None:
        return DEFAULT_SIGMA_VOXELS * sp
    s = np.broadcast_to(np.asarray(smooth_mask_sigma_mm, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise UsageError(f"mask smoothing sigma must be >= 0 mm, got {smooth_mask_sigma_mm}")
    return s


def _padded_crop(labels: np.ndarray, box, margin) -> tuple[np.ndarray, np.ndarray]:
    """The label crop around ``box`` grown by ``margin``; beyond the array it is background.

    Returns ``(crop, origin)`` where ``origin`` is the index of ``crop[0, 0, 0]``
    in the full array (negative where padding was added).
    """
    lo = [s.start - m for s, m in zip(box, margin)]
    hi = [s.stop + m for s, m in zip(box, margin)]
    src = tuple(slice(max(a, 0), min(b, n)) for a, b, n in zip(lo, hi, labels.shape))
    crop = labels[src]
    pad = [(max(-a, 0), max(b - n, 0)) for a, b, n in zip(lo, hi, labels.shape)]
    if any(p != (0, 0) for p in pad):
        crop = np.pad(crop, pad, mode="constant", constant_values=0)
    return crop, np.asarray(lo, dtype=np.float64)


def _shifted(volume: Volume, origin: np.ndarray) -> np.ndarray:
    a = volume.affine.copy()
    a[:3, 3] = volume.affine[:3, :3] @ origin + volume.affine[:3, 3]
    return a


def _blur(mask: np.ndarray, sigma_vox: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    out = mask.astype(np.float32)
    if np.any(sigma_vox > 0):
        ndimage.gaussian_filter(out, sigma_vox, output=out, mode="constant", cval=0.0, truncate=TRUNCATE)
    return out


def _volume(mesh: Mesh) -> float:
    from ..mesh.measure import signed_volume

    return signed_volume(mesh.vertices, mesh.faces)


class _LevelField:
    """``phi(t) = b_A - b_O - t/(1-t) * b_0`` on one crop, extracted for any ``t``."""

    def __init__(self, crop, label, sigma_vox, affine, engine, neighbours=True):
        inside = crop == label
        self.b_a = _blur(inside, sigma_vox)
        # At t = 0.5 the b_O term vanishes (alpha = 1), so it is only built when levels move.
        other = (crop != label) & (crop > 0) if neighbours else None
        self.b_o = _blur(other, sigma_vox) if other is not None and other.any() else None
        self.affine, self.engine = affine, engine
        self.peak = float(self.b_a.max())

    def mesh(self, t: float) -> Mesh | None:
        alpha = t / (1.0 - t)
        # phi = (1 + alpha) b_A - (1 - alpha) b_O - alpha, written into one buffer.
        phi = self.b_a * np.float32(1.0 + alpha)
        if self.b_o is not None:
            phi -= self.b_o * np.float32(1.0 - alpha)
        phi -= np.float32(alpha)
        try:
            vol = Volume(phi, self.affine, kind="probability")
            return extract_surface(vol, 0.0, inside="above", engine=self.engine)
        except EmptyResultError:
            return None


def _match_level(field: _LevelField, target: float, grad_per_mm: float) -> tuple[Mesh | None, float, float, bool]:
    """Search the level whose mesh volume equals ``target``.

    The volume error ``e(t) = V(t) - target`` decreases with ``t``. The first
    step is Newton's with the slope predicted from the first mesh's area,
    ``dV/dt ~ -area / |grad b_A|``; then secant steps, kept inside the
    bracket known so far (bisection when they leave it). Returns
    ``(mesh, t, volume, matched)``; when the target is out of reach within
    :data:`LEVEL_RANGE`, the closest mesh found.
    """
    tol = VOLUME_RTOL * target
    t_min, t_max = LEVEL_RANGE
    lo, hi = t_min, t_max  # root bracket; an end is verified once evaluated
    lo_known = hi_known = False
    best = None

    def evaluate(t):
        nonlocal best
        m = field.mesh(t)
        v = _volume(m) if m is not None else 0.0
        if m is not None and (best is None or abs(v - target) < abs(best[2] - target)):
            best = (m, t, v)
        return m, v - target

    t_prev, m, e_prev = 0.5, *evaluate(0.5)
    if abs(e_prev) <= tol:
        return m, 0.5, e_prev + target, True
    if m is None:
        cand = t_min
    else:
        from ..mesh.measure import surface_area

        cand = 0.5 + e_prev * grad_per_mm / max(surface_area(m.vertices, m.faces), 1e-12)
    if e_prev > 0:  # too large: the root lies above 0.5
        lo, lo_known = 0.5, True
    else:
        hi, hi_known = 0.5, True
    for _ in range(MAX_LEVEL_STEPS):
        if not lo < cand < hi:
            # Outside the bracket: test an unverified end of the range first, else bisect.
            cand = lo if not lo_known else hi if not hi_known else 0.5 * (lo + hi)
        t = cand
        m, e = evaluate(t)
        if abs(e) <= tol:
            return m, t, e + target, True
        if (t == t_min and e < 0) or (t == t_max and e > 0):
            break  # the target is beyond the allowed range
        if e > 0:
            lo, lo_known = t, True
        else:
            hi, hi_known = t, True
        cand = t - e * (t - t_prev) / (e - e_prev) if e != e_prev else 0.5 * (lo + hi)
        t_prev, e_prev = t, e
    if best is None:
        return None, 0.5, 0.0, False
    m, t, v = best
    return m, t, v, abs(v - target) <= 5 * tol


def _extract_one(volume: Volume, labels: np.ndarray, label: int, box, sigma_mm: np.ndarray,
                 preserve_volume: bool, engine: str) -> LabelMesh:
    spacing = volume.spacing
    vsize = voxel_size_mm3(volume.affine)
    sigma_vox = sigma_mm / spacing
    margin = [int(math.ceil(TRUNCATE * s)) + 2 for s in sigma_vox]
    crop, origin = _padded_crop(labels, box, margin)
    affine = _shifted(volume, origin)
    count = int(np.count_nonzero(crop == label))
    target = count * vsize

    def finish(mesh: Mesh, sig_vox, level) -> LabelMesh:
        mesh.label = label
        mesh.name = volume.label_names.get(label)
        mesh.color = volume.label_colors.get(label)
        return LabelMesh(mesh, count, target, tuple(float(s) for s in sig_vox * spacing), float(level))

    if not preserve_volume and not np.any(sigma_vox > 0):
        sub = Volume(crop, affine, kind="labels")
        return finish(extract_surface(sub, label=label, engine=engine), sigma_vox, 0.5)

    best = None  # (volume error, mesh, sigma, level) of the closest attempt
    while True:
        field = _LevelField(crop, label, sigma_vox, affine, engine, neighbours=preserve_volume)
        if field.peak <= LEVEL_RANGE[0] and np.any(sigma_vox > 0):
            mesh, ok = None, False  # blurred below every allowed level: nothing to search
        elif preserve_volume:
            # Slope of the blurred mask across a flat edge: 1/(sigma sqrt(2 pi)) blurred,
            # 1/spacing raw (linear interpolation); blended for the first Newton step.
            s_mm, h_mm = float(np.mean(sigma_vox * spacing)), float(np.mean(spacing))
            grad = 1.0 / math.sqrt(2 * math.pi * s_mm**2 + h_mm**2)
            mesh, level, v, ok = _match_level(field, target, grad)
        else:
            mesh, level = field.mesh(0.5), 0.5
            ok = mesh is not None
            v = _volume(mesh) if ok else 0.0
        if mesh is not None:
            err = abs(v - target)
            if ok or best is None or err < best[0]:
                best = (err, mesh, sigma_vox, level)
        if ok or not np.any(sigma_vox > 0):
            break
        # Too thin for this blur: halve it, and stop smoothing below MIN_SIGMA_VOXELS.
        sigma_vox = sigma_vox / 2.0
        if sigma_vox.max() < MIN_SIGMA_VOXELS:
            sigma_vox = np.zeros(3)
    if best is None:  # unreachable for a present label: the unsmoothed field always crosses
        raise EmptyResultError(f"label {label} produced no surface")
    return finish(*best[1:])


def extract_labels(
    volume: Volume,
    labels: Sequence[int] | None = None,
    *,
    smooth_mask_sigma_mm: float | Sequence[float] | None = None,
    preserve_volume: bool = True,
    workers: int | None = None,
    parallel: str = "threads",
    engine: str = "fast",
) -> list[LabelMesh]:
    """Extract one closed mesh per label of a label map.

    Parameters
    ----------
    volume : Volume
        Label map (integer values, 0 = background; integral floats accepted).
    labels : sequence of int, optional
        Label values to extract, in the order wanted. Default: every positive
        label present, ascending.
    smooth_mask_sigma_mm : float or (3,) floats, optional
        Gaussian sigma in mm applied to each label's binary mask before
        extraction (one value for all axes, or one per index axis); converted
        to voxels with the spacing. Default: one voxel along each axis.
        ``0`` extracts the raw mask (terraced).
    preserve_volume : bool
        Choose each label's level so its mesh volume equals its voxel volume
        (see module notes). ``False`` extracts the (blurred) mask at 0.5.
    workers : int, optional
        Labels extracted in parallel. Default: the usable CPUs.
    parallel : {"threads", "processes"}
        How to run the workers. "processes" forks workers that inherit the
        label map (Linux only; call it from a single-threaded program).
    engine : {"skimage", "fast"}
        Marching-cubes implementation, passed to ``extract_surface``.

    Returns
    -------
    list of LabelMesh
        In the order of ``labels``; each mesh carries ``label``, ``name`` and
        ``color`` from ``volume.label_names`` / ``volume.label_colors``.

    Raises
    ------
    EmptyResultError
        The map has no labels, or a requested label is absent.
    UsageError
        Label 0 or a negative label requested, or a negative sigma.
    InputFormatError
        The data are not integer labels.
    """
    if parallel not in ("threads", "processes"):
        raise UsageError(f"parallel must be 'threads' or 'processes', got {parallel!r}")
    lab = label_array(volume.data)
    boxes = locate_labels(lab)
    if labels is None:
        wanted = list(boxes)
        if not wanted:
            raise EmptyResultError("the label map is empty (no voxel above 0); check the input file")
    else:
        wanted = [int(v) for v in labels]
        bad = [v for v in wanted if v <= 0]
        if bad:
            raise UsageError(f"labels must be positive (0 is background), got {bad[0]}")
        missing = [v for v in wanted if v not in boxes]
        if missing:
            found = ", ".join(str(v) for v in list(boxes)[:20]) + (", …" if len(boxes) > 20 else "")
            raise EmptyResultError(
                f"label{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing[:10]))} not present; "
                f"labels found: {found or 'none'}; pick one of those"
            )
    sigma_mm = _sigma_mm(volume, smooth_mask_sigma_mm)

    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(int(workers), len(wanted)))
    job = (volume, lab, boxes, sigma_mm, preserve_volume, engine)
    if workers == 1:
        return [_extract_one(volume, lab, v, boxes[v], sigma_mm, preserve_volume, engine) for v in wanted]
    # Largest crops first keeps the workers busy to the end; results go back in request order.
    order = sorted(range(len(wanted)), key=lambda i: -_box_size(boxes[wanted[i]]))
    todo = [wanted[i] for i in order]
    if _use_processes(parallel):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # Forked workers inherit the label map (no pickling); only meshes travel back.
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"),
                                 initializer=_init_worker, initargs=job) as pool:
            got = list(pool.map(_worker_one, todo))
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            got = list(pool.map(lambda v: _extract_one(volume, lab, v, boxes[v], *job[3:]), todo))
    done = dict(zip(order, got))
    return [done[i] for i in range(len(wanted))]


def _use_processes(parallel: str) -> bool:
    import multiprocessing as mp

    if parallel == "threads":
        return False
    if "fork" not in mp.get_all_start_methods():
        raise UsageError("parallel='processes' needs the fork start method (Linux); use 'threads'")
    return True


_JOB: tuple = ()


def _init_worker(*job) -> None:
    global _JOB
    _JOB = job


def _worker_one(v: int) -> LabelMesh:
    volume, lab, boxes, sigma_mm, preserve_volume, engine = _JOB
    return _extract_one(volume, lab, v, boxes[v], sigma_mm, preserve_volume, engine)


def _box_size(box) -> int:
    return int(np.prod([s.stop - s.start for s in box]))


def pair_overlap(a: Mesh, b: Mesh) -> dict:
    """How much two closed meshes overlap: the metric for "adjacent labels stay apart".

    Returns
    -------
    dict
        ``overlap_mm3``: volume of ``a ∩ b`` (exact boolean, manifold3d);
        ``overlap_fraction``: that volume over the smaller mesh's volume;
        ``overlap_thickness_mm``: mean thickness of the intersection,
        ``2 * volume / area`` (a thin lens between two surfaces).
    """
    import manifold3d as m3

    def to_manifold(m: Mesh):
        out = m3.Manifold(m3.Mesh64(np.ascontiguousarray(m.vertices, np.float64),
                                    np.ascontiguousarray(m.faces, np.uint64)))
        # A mesh manifold3d rejects would silently count as empty (no overlap).
        if out.status() != m3.Error.NoError:
            raise ValueError(f"pair_overlap needs closed 2-manifold meshes ({out.status()})")
        return out

    ma, mb = to_manifold(a), to_manifold(b)
    inter = ma ^ mb
    vol = float(inter.volume())
    area = float(inter.surface_area())
    smaller = min(_volume(a), _volume(b))
    return {
        "overlap_mm3": vol,
        "overlap_fraction": vol / smaller if smaller > 0 else 0.0,
        "overlap_thickness_mm": 2.0 * vol / area if area > 0 else 0.0,
    }
