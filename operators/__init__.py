"""Operators: one per pipeline stage on the selected objects, plus import/export."""

import bpy

from . import dataset_import, export, file_handlers, scene_tools, stages, tet_view

CLASSES = (
    dataset_import.CLASSES
    + stages.CLASSES
    + export.CLASSES
    + scene_tools.CLASSES
    + tet_view.CLASSES
    + file_handlers.CLASSES
)

for cls in CLASSES:  # the tooltip: one line, from the first docstring line
    if issubclass(cls, stages.StageOperator):
        cls.bl_description = cls.__doc__ + stages.READS
        if issubclass(cls, stages.BackgroundStage):
            cls.bl_description += ". Runs in the background: Esc cancels"

_MENUS = (
    (bpy.types.TOPBAR_MT_file_import, dataset_import.menu_import),
    (bpy.types.TOPBAR_MT_file_export, export.menu_export),
)


def register_menus():
    for menu, draw in _MENUS:
        menu.append(draw)


def unregister_menus():
    for menu, draw in _MENUS:
        menu.remove(draw)
