"""Where the mcube these tests import lives, for the PYTHONPATH of child processes
(``python -m mcube ...``): they must run the same one.

Installed (CI: ``pip install ".[test]"``) that is site-packages, where pip
built the compiled kernels; in a checkout run with ``PYTHONPATH=src`` after
``python setup.py build_ext --inplace`` it is ``src/``. Putting ``src/``
first regardless would hand an installed run a copy without its kernels.
"""
from __future__ import annotations

from pathlib import Path

import mcube

#: The folder holding the imported ``mcube`` package.
MCUBE_PATH = str(Path(mcube.__file__).resolve().parents[1])

