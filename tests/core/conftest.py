import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data" / "du_visible_human_female_left_leg"
SCENES = SHARED / "data" / "scenes"


@pytest.fixture(autouse=True)
def _core_runs_without_bpy():
    """Headless core: nothing in these tests may pull in Blender."""
    yield
    assert "bpy" not in sys.modules, "a core test imported bpy"


@pytest.fixture(scope="session")
def phantom():
    from core.phantom import make_phantom

    return make_phantom()


def real_surface(name):
    from core.surface_io import read_surface

    return read_surface(DATA / f"{name}.ply")
