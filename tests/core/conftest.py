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


def subdivided_surface(name, times):
    """A real surface after ``times`` midpoint subdivisions by trimesh (a library we did not
    write): 4x the triangles each time."""
    import trimesh

    v, f = real_surface(name)
    for _ in range(times):
        v, f = trimesh.remesh.subdivide(v, f)
    return v, f
