"""ExtractOptions: every knob of the pipeline, with documented defaults.

Precedence: built-in defaults < preset (``configs/NAME.toml``) < ``--config
FILE`` < explicit CLI flags. Only keys named here are accepted in presets and
config files, so a typo fails loudly instead of being ignored.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from .errors import UsageError

#: Default mesh post-processing, chosen by measurement (see README "Defaults").
DEFAULT_SMOOTH = 15
DEFAULT_DECIMATE = 0.5


@dataclass
class ExtractOptions:
    # What to extract
    iso: float | None = None
    inside: str | None = None  # "above" | "below"; default by value kind
    kind: str | None = None  # override the loader's value kind
    label: int | None = None  # one label of a label map -> one mesh
    labels: str | None = None  # "all", "1,5,7", "liver,spleen" -> one mesh per label
    label_table: str | None = None
    # Loader
    frame: int | str | None = None  # int or "all" for 4-D images
    series: str | None = None  # DICOM SeriesInstanceUID
    spacing: tuple[float, float, float] | None = None  # .npy
    origin: tuple[float, float, float] | None = None  # .npy
    reference: str | None = None  # CT folder for RTSTRUCT
    # Volume-level stages
    fill_holes: bool = False
    hollow_mm: float | None = None
    mask_smooth_mm: float | None = None  # Gaussian sigma for label masks; None = stage default
    # Mesh stages
    keep_largest: bool = False
    min_volume_mm3: float = 0.0
    # Taubin iterations (one = a lambda and a mu pass). None = automatic: 15 for
    # scans and masks; 0 for label maps, whose masks are already smoothed by
    # the Gaussian + volume-matched level (Taubin on top shrinks thin labels
    # such as ribs by 2-15 %, measured on TotalSegmentator's example).
    smooth: int | None = None
    pass_band: float = 0.1
    decimate: float = DEFAULT_DECIMATE  # fraction of faces removed (VTK TargetReduction)
    target_faces: int | None = None
    max_error_mm: float | None = None
    raw: bool = False  # plain marching cubes: no cleanup, smoothing, decimation
    # Output
    space: str = "LPS"
    center: bool = False
    strict: bool = False
    normals: str = "mesh"  # "mesh" | "gradient" | "none"
    engine: str = "fast"  # mcube's numba marching cubes; "skimage" for scikit-image's Lewiner
    deviation: bool = True  # report max/mean deviation from the raw surface

    @classmethod
    def names(cls) -> set[str]:
        return {f.name for f in fields(cls)}

    @classmethod
    def merged(cls, *layers: dict) -> "ExtractOptions":
        """Defaults overlaid by each dict in turn (None values are skipped)."""
        values: dict = {}
        for layer in layers:
            for key, val in (layer or {}).items():
                if key not in cls.names():
                    raise UsageError(f"unknown option {key!r}; known: {', '.join(sorted(cls.names()))}")
                if val is not None:
                    values[key] = val
        opts = cls(**values)
        opts.validate()
        return opts

    def validate(self) -> None:
        if self.inside not in (None, "above", "below"):
            raise UsageError(f"--inside must be 'above' or 'below', got {self.inside!r}")
        if not 0.0 <= self.decimate < 1.0:
            raise UsageError(f"--decimate must be in [0, 1) (fraction of faces removed), got {self.decimate}")
        if self.smooth is not None and self.smooth < 0:
            raise UsageError(f"--smooth must be >= 0, got {self.smooth}")
        if self.target_faces is not None and self.target_faces < 4:
            raise UsageError("--target-faces must be at least 4")
        if self.max_error_mm is not None and self.max_error_mm <= 0:
            raise UsageError("--max-error must be > 0 mm")
        if self.hollow_mm is not None and self.hollow_mm <= 0:
            raise UsageError("--hollow must be a wall thickness > 0 mm")
        if self.label is not None and self.labels is not None:
            raise UsageError("give either --label N (one mesh) or --labels LIST (one mesh per label), not both")
        if self.space.upper() not in ("LPS", "RAS"):
            raise UsageError(f"--space must be lps or ras, got {self.space!r}")
        self.space = self.space.upper()
        if self.normals not in ("mesh", "gradient", "none"):
            raise UsageError(f"--normals must be mesh, gradient or none, got {self.normals!r}")
        if self.engine not in ("skimage", "fast", "surfacenets"):
            raise UsageError(f"--engine must be skimage, fast or surfacenets, got {self.engine!r}")

    def smooth_iterations(self, label_map: bool) -> int:
        if self.smooth is not None:
            return int(self.smooth)
        return 0 if label_map else DEFAULT_SMOOTH

    def to_dict(self) -> dict:
        return asdict(self)
