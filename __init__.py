"""Sinew: segmented anatomical surfaces to finite-element tetrahedral models (Blender extension).

The Blender parts are imported when the extension is registered, not when this package is
imported, so ``core`` stays importable (and testable) without Blender.
"""
from pathlib import Path

# import name of a bundled wheel's distribution where the two differ
_IMPORT_NAMES = {"cgal": "CGAL"}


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
            return (f"Sinew cannot start: its bundled package '{name}' does not load in Blender "
                    f"{bpy.app.version_string} (Python {python}, {platform.system()} {platform.machine()}): {ex}. "
                    f"Install the Sinew zip made for this Blender: sinew-*-py{python.replace('.', '')}-<platform>.zip "
                    f"(Blender 4.2 to 5.0: py311; 5.1 and later: py313).")
    return None


def register():
    if message := missing_package_message():
        raise ImportError(message) from None
    from .addon import register as register_addon
    register_addon()


def unregister():
    from .addon import unregister as unregister_addon
    unregister_addon()
