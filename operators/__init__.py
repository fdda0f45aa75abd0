"""Operators: one per pipeline stage on the selected objects, plus import/export."""
import bpy

from . import dataset_import, smooth

CLASSES = dataset_import.CLASSES + smooth.CLASSES

_IMPORT_MENUS = (dataset_import.menu_import,)


def register_menus():
    for draw in _IMPORT_MENUS:
        bpy.types.TOPBAR_MT_file_import.append(draw)


def unregister_menus():
    for draw in _IMPORT_MENUS:
        bpy.types.TOPBAR_MT_file_import.remove(draw)
