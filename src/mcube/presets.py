"""Presets: TOML files in ``configs/`` whose keys are :class:`ExtractOptions` fields."""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from .errors import UsageError


def _config_dir():
    """Installed: the package data ``mcube.configs``; from a source tree: ``configs/``."""
    try:
        return resources.files("mcube.configs")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "configs"


def list_presets() -> dict[str, str]:
    """Preset name -> description."""
    out = {}
    for entry in sorted(_config_dir().iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            out[entry.name[:-5]] = data.get("description", "")
    return out


def load_preset(name: str) -> dict:
    """The option values of preset ``name`` (without its description)."""
    entry = _config_dir() / f"{name}.toml"
    if not entry.is_file():
        raise UsageError(f"unknown preset {name!r}; available: {', '.join(list_presets())}")
    data = tomllib.loads(entry.read_text(encoding="utf-8"))
    data.pop("description", None)
    return data


def load_config_file(path: str | Path) -> dict:
    """Options from a user TOML file (same keys as a preset)."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"config file {p} does not exist")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"config file {p} is not valid TOML: {exc}") from None
    data.pop("description", None)
    return data
