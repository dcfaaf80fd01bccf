"""The two data types every stage speaks: :class:`Volume` and :class:`Mesh`.

Conventions (see README, "Coordinates"):

* ``Volume.data`` is indexed ``[i, j, k]`` where ``i`` runs along a row
  (DICOM columns), ``j`` down the rows and ``k`` across slices - the same
  order as nibabel and as the columns of ``Volume.affine``.
* ``Volume.affine`` maps homogeneous voxel indices to world millimetres in
  **LPS** (DICOM patient space): ``xyz = affine @ [i, j, k, 1]``. The affine
  holds spacing, direction cosines and origin; it may be oblique and may have
  a negative determinant (a mirrored index order). Nothing downstream assumes
  it is diagonal.
* ``Mesh.vertices`` are world millimetres in the space named by
  ``Mesh.space`` ("LPS" unless the user asked for RAS at write time), and
  triangles are wound counter-clockwise seen from outside (outward normals,
  positive signed volume for a closed mesh).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

#: What the voxel values mean; decides the default isovalue and how the
#: volume may be resampled or padded.
ValueKind = Literal["intensity", "labels", "mask", "probability", "distance"]
VALUE_KINDS = ("intensity", "labels", "mask", "probability", "distance")

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class Volume:
    """A 3-D voxel array with its index-to-LPS affine.

    Parameters
    ----------
    data : ndarray, shape (I, J, K)
        Voxel values in their native dtype (int16 CT stays int16).
    affine : ndarray, shape (4, 4)
        Index ``(i, j, k)`` to LPS millimetres.
    kind : {"intensity", "labels", "mask", "probability", "distance"}
        What the values mean.
    label_names : dict[int, str], optional
        Names of label values (label maps, DICOM SEG, RTSTRUCT).
    label_colors : dict[int, tuple[int, int, int]], optional
        RGB 0-255 colours of label values, when the source defines them.
    meta : dict
        Non-identifying provenance (modality, series UID, source format,
        warnings). Never patient identity: loaders must not put names, IDs,
        dates of birth or accession numbers here.
    """

    data: np.ndarray
    affine: np.ndarray
    kind: ValueKind = "intensity"
    label_names: dict[int, str] = field(default_factory=dict)
    label_colors: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.affine = np.asarray(self.affine, dtype=np.float64)
        if self.affine.shape != (4, 4):
            raise ValueError(f"affine must be 4x4, got {self.affine.shape}")
        if self.data.ndim != 3:
            raise ValueError(f"Volume data must be 3-D, got shape {self.data.shape}")
        if self.kind not in VALUE_KINDS:
            raise ValueError(f"kind must be one of {VALUE_KINDS}, got {self.kind!r}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.data.shape)  # type: ignore[return-value]

    @property
    def spacing(self) -> np.ndarray:
        """Length in mm of one step along each index axis."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def voxel_volume_mm3(self) -> float:
        return float(abs(np.linalg.det(self.affine[:3, :3])))

    @property
    def direction(self) -> np.ndarray:
        """Unit direction cosines of the index axes (columns), LPS."""
        return self.affine[:3, :3] / self.spacing

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """Map an (N, 3) array of (fractional) indices to LPS millimetres."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_index(self, xyz: np.ndarray) -> np.ndarray:
        inv = np.linalg.inv(self.affine)
        xyz = np.asarray(xyz, dtype=np.float64)
        return xyz @ inv[:3, :3].T + inv[:3, 3]

    def with_data(self, data: np.ndarray, **changes) -> "Volume":
        """A copy sharing geometry and metadata, with new voxel values."""
        return replace(self, data=data, **changes)


@dataclass
class Mesh:
    """A triangle mesh in world millimetres.

    Parameters
    ----------
    vertices : ndarray, shape (N, 3), float64
    faces : ndarray, shape (M, 3), int64
        Counter-clockwise seen from outside.
    normals : ndarray, shape (N, 3), optional
        Unit per-vertex normals, outward.
    label : int, optional
        Label value this mesh was extracted from (label maps).
    name : str, optional
        Structure name (label table, SEG segment label, RTSTRUCT ROI name).
    color : tuple[int, int, int], optional
        RGB 0-255.
    space : {"LPS", "RAS"}
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    label: int | None = None
    name: str | None = None
    color: tuple[int, int, int] | None = None
    space: str = "LPS"

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def is_empty(self) -> bool:
        return self.n_faces == 0

    def copy_with(self, **changes) -> "Mesh":
        """A copy with some fields replaced (identity fields carried over)."""
        return replace(self, **changes)

    def to_space(self, space: str) -> "Mesh":
        """Express the mesh in "LPS" or "RAS" (a proper rotation: winding kept)."""
        space = space.upper()
        if space not in ("LPS", "RAS"):
            raise ValueError(f"space must be LPS or RAS, got {space!r}")
        if space == self.space:
            return self
        flip = np.array([-1.0, -1.0, 1.0])
        normals = None if self.normals is None else self.normals * flip
        return replace(self, vertices=self.vertices * flip, normals=normals, space=space)
