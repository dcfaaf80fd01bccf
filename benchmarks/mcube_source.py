"""Which mcube the benchmarks measure: the installed one when there is one
(``pip install .`` builds its compiled kernels), else this checkout's
``src/`` (build the kernels there first: ``python setup.py build_ext --inplace``).

:func:`use` makes it importable here; :func:`child_env` gives child
processes (``python -m mcube ...``) the same one.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def installed() -> bool:
    """Whether ``import mcube`` finds a package without help (an install, or PYTHONPATH)."""
    return importlib.util.find_spec("mcube") is not None


def use() -> None:
    if not installed():
        sys.path.insert(0, str(SRC))


def child_env(**extra: str) -> dict:
    env = dict(os.environ, **extra)
    if not installed():
        env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    return env
