"""Shared fixtures: where the real data lives, and skipping when it is absent."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, skipping the test when it is not there."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not available: {p}")
    return p


@pytest.fixture
def shared(request):
    """``shared("folder", "file")``: a path under ../shared/data, the test skipped when it is absent.

    A test that uses it must say so (``@pytest.mark.shared``), so that
    ``-m "not shared"`` leaves out every test needing the real data.
    """
    if request.node.get_closest_marker("shared") is None:
        pytest.fail(f"{request.node.name} uses ../shared/data: mark it @pytest.mark.shared")
    return shared_path


@pytest.fixture(scope="module")
def bone_mesh():
    """The CT-like bone surface at iso 300 (tests/meshes.py): shells, a fin, ~1100 noise specks."""
    from meshes import ct_like_bone
    from mcube.stages.extract import extract_surface

    return extract_surface(ct_like_bone(), 300)


@pytest.fixture(scope="module")
def terraced_sphere():
    """(mesh, radius, centre) of a binary-mask sphere on an anisotropic oblique grid."""
    from meshes import terraced_sphere_case

    return terraced_sphere_case()
