"""The slice panel of `mcube view`: one axial, coronal or sagittal slice with its edge letters.

The page draws it in grey and traces the iso contour on it (marching squares
in the browser), so the slice shows where the surface cuts the scan.
"""
from __future__ import annotations

import json
import struct

import numpy as np

from ..errors import UsageError


def _pad4(n: int) -> int:
    return (n + 3) // 4 * 4


#: Screen axes of each plane in LPS (right, down): radiological axial (patient's
#: right on the image's left, anterior up), coronal seen from the front, sagittal
#: from the patient's left (anterior on the left).
PLANES = {"axial": ((1, 0, 0), (0, 1, 0)), "coronal": ((1, 0, 0), (0, 0, -1)), "sagittal": ((0, 1, 0), (0, 0, -1))}


def slice_payload(model, plane: str, position: float | None = None) -> bytes:
    """One index-space slice turned to its plane's screen axes, as MCS1 + JSON header + float32 pixels.

    The slice is the index plane whose normal is nearest the plane's normal
    (oblique grids are shown unresampled); the header names the LPS direction
    of each image edge, so the letters drawn are the truth even then.
    ``position``: 0-1 along the slice axis (default the middle).
    """
    if model.volume is None:
        raise UsageError("slices need a volume")
    if plane not in PLANES:
        raise UsageError(f"plane must be one of {', '.join(PLANES)}")
    vol = model.volume
    d = vol.direction
    right, down = (np.asarray(v, float) for v in PLANES[plane])
    normal = np.cross(right, down)
    ax_n = int(np.argmax(np.abs(d.T @ normal)))
    rest = [a for a in range(3) if a != ax_n]
    # Which remaining index axis runs most along the screen's right.
    ax_r = max(rest, key=lambda a: abs(d[:, a] @ right))
    ax_d = rest[0] if rest[1] == ax_r else rest[1]
    n = vol.shape[ax_n]
    k = n // 2 if position is None else int(round(min(max(float(position), 0.0), 1.0) * (n - 1)))
    img = np.take(vol.data, k, axis=ax_n)
    # img axes are the remaining index axes in order; make them (down, right).
    img = img.T if rest.index(ax_d) == 1 else img
    flip_r = d[:, ax_r] @ right < 0
    flip_d = d[:, ax_d] @ down < 0
    img = img[::-1 if flip_d else 1, ::-1 if flip_r else 1]
    sp = vol.spacing
    vr = d[:, ax_r] * (-1 if flip_r else 1)
    vd = d[:, ax_d] * (-1 if flip_d else 1)
    head = {"plane": plane, "index": k, "count": n, "width": int(img.shape[1]), "height": int(img.shape[0]),
            "pixel_mm": [float(sp[ax_r]), float(sp[ax_d])],
            "edges": {"right": _letter(vr), "left": _letter(-vr), "bottom": _letter(vd), "top": _letter(-vd)}}
    raw = json.dumps(head).encode()
    raw += b" " * (_pad4(len(raw)) - len(raw))
    pix = np.ascontiguousarray(img, dtype="<f4")
    return b"MCS1" + struct.pack("<I", len(raw)) + raw + pix.tobytes()


def _letter(v: np.ndarray) -> str:
    """The anatomical letter of the LPS direction ``v`` (its largest component)."""
    ax = int(np.argmax(np.abs(v)))
    return ("RL", "AP", "IS")[ax][int(v[ax] > 0)]
