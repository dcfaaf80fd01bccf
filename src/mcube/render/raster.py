"""The previews' pixels: a z-buffer rasteriser and Phong shading, in C.

No display, GPU or OpenGL: :func:`rasterize` loops per triangle over the
pixel centres inside its bounding box (barycentric inside test, nearest
face kept per pixel), :func:`shade` interpolates the vertex normals per
sub-sample (Phong shading with a headlight) and averages ``s x s``
sub-samples into one pixel. Both are plain C loops (src/mcube/native/
raster.c): the same loops batched in NumPy were ~20x slower (10 s for
three views of a 1.3 M-face mesh at 2x2 supersampling).

Pixel convention: pixel ``(col, row)`` is covered when its centre - the
integer point ``(col, row)`` - is inside a projected triangle.
"""
from __future__ import annotations

import numpy as np

from ..native import F64, I64, U8, i64, kernel

__all__ = ["rasterize", "shade"]

_raster = kernel("raster_triangles", [F64, F64, I64, i64, i64, i64, F64, I64, F64])
_shade = kernel("raster_shade", [I64, F64, I64, F64, F64, F64, F64, I64, i64, i64, i64, U8, U8])


def rasterize(xy: np.ndarray, depth: np.ndarray, faces: np.ndarray, shape: tuple[int, int]):
    """Z-buffer triangles onto pixel centres.

    Parameters
    ----------
    xy : ndarray (N, 2)
        Vertex positions in pixels (col, row); pixel centres are integers.
    depth : ndarray (N,)
        Larger is nearer the viewer.
    faces : ndarray (M, 3)
    shape : (height, width)

    Returns
    -------
    face_id : ndarray (H, W) int64
        Nearest face covering each pixel centre, -1 where none (of equally
        near faces, the first).
    bary : ndarray (H, W, 3) float64
        Barycentric weights of that face's vertices at the centre.
    """
    h, w = int(shape[0]), int(shape[1])
    zbuf = np.full(h * w, -np.inf)
    fid = np.full(h * w, -1, dtype=np.int64)
    bary = np.zeros((h * w, 3))
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    _raster(np.ascontiguousarray(xy, dtype=np.float64), np.ascontiguousarray(depth, dtype=np.float64),
            f, f.shape[0], h, w, zbuf, fid, bary)
    return fid.reshape(h, w), bary.reshape(h, w, 3)


def shade(fid: np.ndarray, bary: np.ndarray, faces: np.ndarray, normals_cam: np.ndarray, face_rgb: np.ndarray,
          s: int, background: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB image (H/s, W/s, 3) and its coverage mask from the sub-sample buffers.

    Parameters
    ----------
    fid, bary : the (H, W) face ids and (H, W, 3) weights from :func:`rasterize`
    faces : ndarray (M, 3)
    normals_cam : ndarray (N, 3)
        Vertex normals in camera axes (right, up, toward the viewer).
    face_rgb : ndarray (M, 3)
        Base colour of each face, 0-255.
    s : int
        Sub-samples per pixel side.
    background : (r, g, b)
        Colour of uncovered sub-samples; a covered pixel never comes out
        exactly this colour (silhouettes are measured on it).
    """
    # Camera axes (right, up, toward viewer): a headlight from the upper left.
    light = np.array([-0.35, 0.45, 0.82])
    light /= np.linalg.norm(light)
    half = light + [0.0, 0.0, 1.0]
    half /= np.linalg.norm(half)
    s = int(s)
    h, w = fid.shape[0] // s, fid.shape[1] // s
    out = np.empty((h, w, 3), dtype=np.uint8)
    cov = np.empty((h, w), dtype=np.bool_)
    _shade(np.ascontiguousarray(fid, dtype=np.int64).reshape(-1), np.ascontiguousarray(bary, dtype=np.float64),
           np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3),
           np.ascontiguousarray(normals_cam, dtype=np.float64), np.ascontiguousarray(face_rgb, dtype=np.float64),
           light, half, np.asarray(background, dtype=np.int64), s, h, w, out, cov.view(np.uint8))
    return out, cov
