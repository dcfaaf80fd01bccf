"""Analytic phantoms on arbitrary (anisotropic, oblique, mirrored) grids.

Every phantom is defined in world LPS millimetres, so the same object sampled
on different grids must give meshes that coincide in LPS.
"""
from __future__ import annotations

import math

import numpy as np


def rotation(ax_deg: float, ay_deg: float, az_deg: float) -> np.ndarray:
    a, b, c = (math.radians(v) for v in (ax_deg, ay_deg, az_deg))
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def make_affine(spacing, origin=(0.0, 0.0, 0.0), rot=None) -> np.ndarray:
    """Index -> LPS affine with direction matrix ``rot`` (default identity)."""
    a = np.eye(4)
    r = np.eye(3) if rot is None else np.asarray(rot, float)
    a[:3, :3] = r * np.asarray(spacing, float)
    a[:3, 3] = origin
    return a


def world_grid(shape, affine) -> np.ndarray:
    """LPS coordinates of every voxel centre, shape (*shape, 3)."""
    ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape], indexing="ij"), -1)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def centered_affine(shape, spacing, center, rot=None) -> np.ndarray:
    """An affine whose grid centre lands on ``center`` (LPS mm)."""
    a = make_affine(spacing, rot=rot)
    mid = (np.asarray(shape, float) - 1) / 2
    a[:3, 3] = np.asarray(center, float) - a[:3, :3] @ mid
    return a


# Signed distance-like fields: negative inside, positive outside, in mm.
def sphere_sdf(xyz, center, radius):
    return np.linalg.norm(xyz - np.asarray(center, float), axis=-1) - radius


def ellipsoid_field(xyz, center, radii):
    """Near-Euclidean distance to an ellipsoid (Quilez's k0*(k0-1)/k1 bound).

    Exact zero set; unit gradient at the surface to first order, so linear
    interpolation along grid edges behaves as it does on a true SDF.
    """
    r = np.asarray(radii, float)
    p = xyz - np.asarray(center, float)
    k0 = np.linalg.norm(p / r, axis=-1)
    k1 = np.linalg.norm(p / (r * r), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def torus_sdf(xyz, center, major, minor):
    p = xyz - np.asarray(center, float)
    q = np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2) - major
    return np.sqrt(q**2 + p[..., 2] ** 2) - minor


def ellipsoid_volume(radii):
    a, b, c = radii
    return 4.0 / 3.0 * math.pi * a * b * c


def ellipsoid_area(radii):
    """Knud Thomsen's approximation (relative error <= 1.06 %) - use exact for spheres."""
    a, b, c = radii
    p = 1.6075
    return 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)


def ellipsoid_area_exact(radii, n=2000):
    """Numerical surface area of an ellipsoid by quadrature over the parametrisation."""
    a, b, c = radii
    th = (np.arange(n) + 0.5) * math.pi / n
    ph = (np.arange(2 * n) + 0.5) * 2 * math.pi / (2 * n)
    T, P = np.meshgrid(th, ph, indexing="ij")
    st, ct, sp, cp = np.sin(T), np.cos(T), np.sin(P), np.cos(P)
    # |r_theta x r_phi|
    nx = b * c * st**2 * cp
    ny = a * c * st**2 * sp
    nz = a * b * st * ct
    return float(np.sum(np.sqrt(nx**2 + ny**2 + nz**2)) * (math.pi / n) * (2 * math.pi / (2 * n)))


def torus_volume(major, minor):
    return 2 * math.pi**2 * major * minor**2


def torus_area(major, minor):
    return 4 * math.pi**2 * major * minor


def l_shape_mask(xyz, corner, long=(40.0, 10.0, 10.0), foot=(10.0, 25.0, 10.0)):
    """An L: a bar along +x (L in LPS, toward patient left) and a foot along +y (posterior).

    Chiral in the sense that a mirror image along any axis is distinguishable
    by where the foot sits; used to catch left/right and other flips.
    """
    p = xyz - np.asarray(corner, float)
    bar = np.all((p >= 0) & (p <= np.asarray(long)), axis=-1)
    ft = np.all((p >= 0) & (p <= np.asarray(foot)), axis=-1)
    # A small knob on top (+z, superior) at the far end of the bar breaks the remaining symmetry.
    knob = np.all((p >= [30, 0, 10]) & (p <= [40, 10, 18]), axis=-1)
    return (bar | ft | knob).astype(np.uint8)
