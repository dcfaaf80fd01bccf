"""mcube: medical volumes to accurate, print-ready surface meshes.

The library API mirrors the pipeline stages::

    from mcube import load_volume, extract_surface, ExtractOptions, run_extract
    vol = load_volume("scan.nii.gz")          # Volume: data + index->LPS affine
    mesh = extract_surface(vol, 300)           # Mesh in LPS millimetres, outward

Heavy submodules are imported on first attribute access so that importing
mcube (and running ``mcube --help``) stays fast.
"""
from __future__ import annotations

__version__ = "0.1.0"

_LAZY = {
    "Volume": ("mcube.model", "Volume"),
    "Mesh": ("mcube.model", "Mesh"),
    "ExtractOptions": ("mcube.options", "ExtractOptions"),
    "load_volume": ("mcube.io.load", "load_volume"),
    "write_mesh": ("mcube.io.mesh_write", "write_mesh"),
    "read_mesh": ("mcube.io.mesh_read", "read_mesh"),
    "extract_surface": ("mcube.stages.extract", "extract_surface"),
    "measure": ("mcube.mesh.measure", "measure"),
    "check_mesh": ("mcube.mesh.check", "check_mesh"),
    "run_extract": ("mcube.job", "run_extract"),
    "McubeError": ("mcube.errors", "McubeError"),
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        value = getattr(importlib.import_module(mod), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mcube' has no attribute {name!r}")
