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
#: Engines: marching cubes (mcube's, scikit-image's) and multi-label surface nets.
ENGINES = ("fast", "skimage", "surfacenets")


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
    # scans and masks; for label maps the surface-nets engine's own constrained
    # smoothing (8), and none after per-label marching cubes, whose masks are
    # already smoothed by the Gaussian + volume-matched level (Taubin on top
    # shrinks thin labels such as ribs by 2-15 %, measured on TotalSegmentator's example).
    smooth: int | None = None
    pass_band: float = 0.1
    # Fraction of faces removed (VTK TargetReduction). None = automatic: 0.5,
    # except 0 for label maps meshed by surface nets, whose neighbouring labels
    # share their boundary vertices (decimating each label on its own would not).
    decimate: float | None = None
    target_faces: int | None = None
    max_error_mm: float | None = None
    raw: bool = False  # plain marching cubes: no cleanup, smoothing, decimation
    # Output
    space: str = "LPS"
    center: bool = False
    strict: bool = False
    normals: str = "mesh"  # "mesh" | "gradient" | "none"
    # None = automatic: "surfacenets" for label maps (one pass, shared
    # boundaries), "fast" (mcube's marching cubes) for scans and masks;
    # "skimage" for scikit-image's Lewiner marching cubes.
    engine: str | None = None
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
        if self.decimate is not None and not 0.0 <= self.decimate < 1.0:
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
        if self.engine is not None and self.engine not in ENGINES:
            raise UsageError(f"--engine must be {', '.join(ENGINES[:-1])} or {ENGINES[-1]}, got {self.engine!r}")
        if self.engine == "surfacenets" and (self.fill_holes or self.hollow_mm):
            raise UsageError("--fill-holes and --hollow turn each label into a mask meshed by marching cubes; "
                             "drop --engine surfacenets (or use --engine fast)")

    def label_engine(self) -> str:
        """The engine for a label map's labels: surface nets unless marching cubes is asked for
        (or needed: --fill-holes and --hollow work on per-label masks)."""
        if self.engine is not None:
            return self.engine
        return "fast" if (self.fill_holes or self.hollow_mm) else "surfacenets"

    def scalar_engine(self) -> str:
        """The engine for a scan or a mask (an isosurface): marching cubes."""
        if self.engine == "surfacenets":
            raise UsageError("--engine surfacenets meshes label maps; this input is an image to threshold "
                             "(for a 0/1 mask, add --kind labels)")
        return self.engine or "fast"

    def smooth_iterations(self, label_map: bool) -> int:
        """Taubin iterations after extraction (none after surface nets, which smooths as it extracts)."""
        if label_map and self.label_engine() == "surfacenets":
            return 0
        if self.smooth is not None:
            return int(self.smooth)
        return 0 if label_map else DEFAULT_SMOOTH

    def reduction(self, label_map: bool) -> float:
        """Fraction of faces the decimation removes."""
        if self.decimate is not None:
            return float(self.decimate)
        return 0.0 if label_map and self.label_engine() == "surfacenets" else DEFAULT_DECIMATE

    def to_dict(self) -> dict:
        return asdict(self)
