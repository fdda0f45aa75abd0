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


# The Blender tests that `./sinew test` also runs against the second bpy (5.2.3, Python 3.13):
# install and enable, every operator once, the batch on the phantom and one real scene. The rest
# would repeat the bpy 5.0.1 run. Listed here (not decorated in place) so the list is one place.
EVERY_BLENDER = {
    "test_blender_foundation.py": [
        "test_registers_and_unregisters_twice",  # install from the zip, enable, disable
        "test_import_real_manifest",  # import_dataset
        "test_superior_axis_from_the_tibia",  # detect_superior
        "test_roles_and_parameter_presets",  # set_role, save/load/reset presets
        "test_batch_command_on_real_manifest",  # the batch on a real scene (lower leg)
    ],
    "test_blender_pipeline.py": [
        "test_stages_in_order_on_the_phantom",  # add_phantom and every stage operator, export
        "test_cut_view_shows_the_inside_of_a_tet_mesh",  # tet_cut_view
    ],
    "test_blender_real_operators.py": [
        "test_import_surfaces_and_remove_self_intersections_of_the_acetabulum",  # import_surfaces
    ],
    "test_blender_ux.py": [
        "test_poll_says_why_an_operator_is_greyed_out",
        "test_preferences_hold_the_machine_settings",
        "test_dropping_a_manifest_and_surfaces_on_the_viewport",
        "test_fe_model_is_a_collection_exporter",
        "test_stages_read_the_evaluated_mesh_and_apply_its_modifiers",
    ],
    "test_blender_workers.py": ["test_run_all_stops_at_the_failing_stage_and_keeps_the_earlier_ones"],  # run_all
    "test_blender_phantom_batch.py": ["test_batch_on_the_phantom"],
    "test_blender_install.py": [
        "test_the_zip_for_the_other_python_is_refused_in_one_line",
        "test_a_missing_bundled_wheel_is_named_in_one_line_at_enable",
        "test_the_legacy_add_on_installer_gets_one_line",
        "test_the_bundled_gmsh_loads_its_library_from_where_blender_put_it",
    ],
}


def pytest_collection_modifyitems(config, items):
    collected = {(item.path.name, item.originalname) for item in items}
    for item in items:
        if item.originalname in EVERY_BLENDER.get(item.path.name, ()):
            item.add_marker(pytest.mark.every_blender)
    # a renamed test must not silently drop out of the second Blender's run
    files = {name for name, _ in collected}
    missing = [
        f"{f}::{t}" for f, tests in EVERY_BLENDER.items() if f in files for t in tests if (f, t) not in collected
    ]
    narrowed = config.getoption("-k") or config.getoption("--deselect") or any("::" in a for a in config.args)
    if missing and not narrowed:
        raise pytest.UsageError(f"EVERY_BLENDER in tests/blender/conftest.py names missing tests: {missing}")


def built_zip():
    """The Linux zip for this Python (py311 for bpy 5.0, py313 for bpy 5.2), built if missing."""
    pattern = f"sinew-*-py{sys.version_info[0]}{sys.version_info[1]}-linux_x64.zip"
    zips = sorted((REPO / "dist").glob(pattern))
    if not zips:
        subprocess.run([sys.executable, str(REPO / "tools" / "build.py"), "--quiet"], check=True)
        zips = sorted((REPO / "dist").glob(pattern))
    return zips[-1]


@pytest.fixture(scope="session")
def sinew():
    """The installed and enabled extension package (``bl_ext.user_default.sinew``)."""
    result = bpy.ops.extensions.package_install_files(
        filepath=str(built_zip()), repo="user_default", enable_on_install=True
    )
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
    """A fresh default scene with an undo stack (read_homefile initialises it), and Sinew's
    preferences at their defaults."""
    bpy.ops.wm.read_homefile(use_empty=False)
    prefs = bpy.context.preferences.addons[MODULE].preferences
    for name in ("workers", "temp_folder", "mesher"):  # machine settings outlive the scene: reset
        prefs.property_unset(name)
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
