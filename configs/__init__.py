"""Preset TOML files, installed as package data (see pyproject.toml)."""
