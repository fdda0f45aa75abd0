"""Registration of the whole extension: properties, operators, panels, menus, CLI command.

Each module exposes a ``CLASSES`` tuple; they are registered in order and unregistered in
reverse, as in Molecular Nodes and the 3D-Print Toolbox.
"""
import bpy

from .. import operators, panels
from . import cli, preferences, properties

CLASSES = preferences.CLASSES + properties.CLASSES + operators.CLASSES + panels.CLASSES
_cli_handle = None


def register():
    global _cli_handle
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.register_properties()
    operators.register_menus()
    _cli_handle = bpy.utils.register_cli_command("sinew", cli.main)


def unregister():
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    operators.unregister_menus()
    properties.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
