"""Machine settings in Edit > Preferences > Add-ons > Sinew (stored with Blender's preferences,
not in the .blend): how many worker processes, where they keep temporary files, which tet mesher
``auto`` means here. The model's parameters stay in the scene (``properties.py``)."""

import os
import tempfile
from dataclasses import dataclass

import bpy

#: the extension's package (``bl_ext.<repo>.sinew``, or ``sinew`` from a source checkout)
PACKAGE = __package__.rpartition(".")[0]
DEFAULT_WORKERS = max(1, (os.cpu_count() or 2) - 1)  # one core stays free for Blender's interface
MESHERS = (
    ("auto", "Automatic", "gmsh for clean closed surfaces, fTetWild where defects remain"),
    ("gmsh", "gmsh", "Always gmsh (HXT) on the surface remeshed to the sizing"),
    ("tetwild", "fTetWild", "Always fTetWild (pytetwild): slower, tolerant of defects"),
)


class SinewPreferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    workers: bpy.props.IntProperty(
        name="Workers",
        default=DEFAULT_WORKERS,
        min=1,
        max=64,
        description="Objects smoothed, given tendons, cleaned or meshed at the same time, each in its own "
        f"worker process (default: the cores less one, here {DEFAULT_WORKERS})",
    )
    temp_folder: bpy.props.StringProperty(
        name="Temporary Folder",
        subtype="DIR_PATH",
        default="",
        description="Where the worker processes keep their files while they run (empty: the system's temporary folder)",
    )
    mesher: bpy.props.EnumProperty(
        name="Mesher",
        items=MESHERS,
        default="auto",
        description="The tet mesher used where the scene's Mesher parameter is 'auto'",
    )

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        layout.prop(self, "workers")
        layout.prop(self, "temp_folder")
        layout.prop(self, "mesher")


@dataclass(frozen=True)
class Defaults:
    """The preferences' defaults, where the extension is loaded without Blender's add-on list
    (a source checkout run by tools/run_in_bpy.py)."""

    workers: int = DEFAULT_WORKERS
    temp_folder: str = ""
    mesher: str = "auto"


def preferences(context=None):
    addon = (context or bpy.context).preferences.addons.get(PACKAGE)
    return addon.preferences if addon is not None else Defaults()


def apply_temp_folder(context=None):
    """Point ``tempfile`` (and so the worker processes it starts) at the chosen folder."""
    folder = bpy.path.abspath(preferences(context).temp_folder)
    tempfile.tempdir = folder if folder and os.path.isdir(folder) else None


def mesher_for(backend, context=None):
    """The scene's tet backend, with ``auto`` resolved by the preferences' mesher."""
    return preferences(context).mesher if backend == "auto" else backend


CLASSES = (SinewPreferences,)
