"""Blender tests: the real ``bpy`` module, with Sinew installed from the built zip as a user would.

``BLENDER_USER_RESOURCES`` points at a temporary folder so nothing lands in the home folder.
"""
import os
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
SCENES = SHARED / "data" / "scenes"
DATA = SHARED / "data" / "du_visible_human_female_left_leg"
MODULE = "bl_ext.user_default.sinew"

_USER_RESOURCES = tempfile.mkdtemp(prefix="sinew-blender-user-")
os.environ["BLENDER_USER_RESOURCES"] = _USER_RESOURCES

import bpy  # noqa: E402  (after BLENDER_USER_RESOURCES is set)


def built_zip():
    zips = sorted((REPO / "dist").glob("sinew-*-linux_x64.zip"))
    if not zips:
        subprocess.run([sys.executable, str(REPO / "tools" / "build.py"), "--quiet"], check=True)
        zips = sorted((REPO / "dist").glob("sinew-*-linux_x64.zip"))
    return zips[-1]


@pytest.fixture(scope="session")
def sinew():
    """The installed and enabled extension package (``bl_ext.user_default.sinew``)."""
    result = bpy.ops.extensions.package_install_files(filepath=str(built_zip()), repo="user_default",
                                                      enable_on_install=True)
    assert result == {"FINISHED"}
    assert MODULE in bpy.context.preferences.addons
    import importlib
    return importlib.import_module(MODULE)


@contextmanager
def viewport():
    """Context of the 3D viewport of the (background) window, so operators and undo poll."""
    win = bpy.context.window_manager.windows[0]
    area = next(a for a in win.screen.areas if a.type == "VIEW_3D")
    region = next(r for r in area.regions if r.type == "WINDOW")
    with bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region):
        yield


@pytest.fixture
def scene(sinew):
    """A fresh default scene with an undo stack (read_homefile initialises it)."""
    bpy.ops.wm.read_homefile(use_empty=False)
    with viewport():
        for obj in list(bpy.data.objects):
            bpy.data.objects.remove(obj)
        bpy.ops.ed.undo_push(message="clean scene")
        yield bpy.context.scene


def call(operator, **props):
    """Call an operator as the interface does: run it, then push its undo step.

    (The interface pushes the step after an undoable operator finishes; ``bpy.ops`` calls with
    ``undo=True`` crash the background ``bpy`` module, so the step is pushed explicitly.)
    """
    with viewport():
        result = operator(**props)
        if result == {"FINISHED"} and "UNDO" in operator.bl_options:
            bpy.ops.ed.undo_push(message=operator.idname_py())
    return result


def mesh_coordinates(obj):
    import numpy as np
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def select(scene, names):
    """Select exactly the objects with these names."""
    for o in scene.objects:
        o.select_set(o.name in names)


def group_members(obj, name):
    index = obj.vertex_groups[name].index
    return sorted(v.index for v in obj.data.vertices if any(g.group == index for g in v.groups))
