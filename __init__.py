"""Sinew: segmented anatomical surfaces to finite-element tetrahedral models (Blender extension).

Registration of the whole extension happens here: each module of ``addon``, ``operators`` and
``panels`` exposes a ``CLASSES`` tuple; :func:`classes` joins them, :func:`register` registers
them in order and :func:`unregister` in reverse (as Molecular Nodes and the 3D-Print Toolbox do).
The Blender parts are imported when the extension is registered, not when this package is
imported, so ``core`` stays importable (and testable) without Blender.
"""

from pathlib import Path

# Read only by Blender 4.1 and older, which install the zip as a legacy add-on (its one folder,
# sinew/); Blender 4.2+ reads blender_manifest.toml and ignores this. It makes the add-on list
# show Sinew there, so that enabling it says in one line that it needs Blender 4.2.
bl_info = {
    "name": "Sinew (needs Blender 4.2 or newer)",
    "blender": (4, 2, 0),
    "category": "Mesh",
    "description": "Segmented muscle and bone surfaces to FE tetrahedral models; a Blender 4.2+ extension",
}
EXTENSION_INSTALL = "Edit > Preferences > Get Extensions > Install from Disk"
# import name of a bundled wheel's distribution where the two differ; gpytoolbox is bundled without
# its dependencies (scikit-image...), so only its C++ binding, the part core/tetmesh.py uses, imports
_IMPORT_NAMES = {"cgal": "CGAL", "gpytoolbox": "gpytoolbox_bindings"}


def bundled_packages():
    """Import names of the wheels this zip bundles for its platform (none in a source checkout).

    Read from the installed manifest: Blender's build writes the platform's wheels into its
    ``[build.generated]`` table, tools/build.py the Python's into ``wheels``.
    """
    import tomllib

    manifest = tomllib.loads((Path(__file__).parent / "blender_manifest.toml").read_text())
    wheels = manifest.get("build", {}).get("generated", {}).get("wheels", manifest.get("wheels", []))
    names = (Path(w).name.split("-")[0] for w in wheels)
    return [_IMPORT_NAMES.get(n.lower(), n) for n in dict.fromkeys(names)]


def missing_package_message():
    """One line naming the first bundled package that does not import here, or None.

    Blender installs the zip's wheels that match its platform and Python; a zip built for
    another Python or platform leaves them out, and the first import would fail deep in a stage.
    """
    import importlib
    import platform
    import sys

    import bpy

    for name in bundled_packages():
        try:
            importlib.import_module(name)
        except ImportError as ex:
            python = f"{sys.version_info[0]}.{sys.version_info[1]}"
            return (
                f"Sinew cannot start: its bundled package '{name}' does not load in Blender "
                f"{bpy.app.version_string} (Python {python}, {platform.system()} {platform.machine()}): {ex}. "
                f"Install the Sinew zip made for this Blender: sinew-*-py{python.replace('.', '')}-<platform>.zip "
                f"(Blender 4.2 to 5.0: py311; 5.1 and later: py313)."
            )
    return None


def install_problem():
    """One line saying why Sinew cannot run in this Blender, or None."""
    import bpy

    if bpy.app.version < (4, 2, 0):
        return (
            f"Sinew needs Blender 4.2 or newer (this is Blender {bpy.app.version_string}); "
            f"in Blender 4.2+ install the zip with {EXTENSION_INSTALL}."
        )
    if not __name__.startswith("bl_ext."):
        if Path(__file__).parent.parent.name != "addons":
            return None  # a source checkout loaded by tools/run_in_bpy.py: the venv has the packages
        return (
            f"Sinew is an extension, installed here as a legacy add-on (without its bundled "
            f"packages): remove it and install the zip with {EXTENSION_INSTALL}."
        )
    return missing_package_message()


_cli_handle = None


def classes():
    """Every class Sinew registers, in registration order."""
    from . import operators, panels
    from .addon import preferences, properties

    return preferences.CLASSES + properties.CLASSES + operators.CLASSES + panels.CLASSES


def register():
    """Properties, operators, panels, menus and the ``sinew`` command line."""
    global _cli_handle
    if message := install_problem():
        raise ImportError(message) from None
    import bpy

    from . import operators
    from .addon import properties
    from .addon.pipeline import cli

    for cls in classes():
        bpy.utils.register_class(cls)
    properties.register_properties()
    operators.register_menus()
    _cli_handle = bpy.utils.register_cli_command("sinew", cli.main)


def unregister():
    global _cli_handle
    import bpy

    from . import operators
    from .addon import properties

    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    operators.unregister_menus()
    properties.unregister_properties()
    for cls in reversed(classes()):
        bpy.utils.unregister_class(cls)
