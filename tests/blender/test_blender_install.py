"""Installing the zips as a user does, in a fresh Blender user folder per case (a subprocess).

The zip for the other Python is refused at install time, and an installed Sinew whose bundled
wheel is missing says so in one line when enabled.
"""
import json
import os
import subprocess
import sys
import tempfile

import pytest
from conftest import REPO, built_zip

# runs in a child bpy: install ZIP (and optionally remove a bundled package), report as JSON
CHILD = r"""
import json, os, shutil, sys, glob
zip_path, remove = sys.argv[1], sys.argv[2]
import bpy
result = {"python": list(sys.version_info[:2]), "blender": list(bpy.app.version)}
try:
    result["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=not remove))
except RuntimeError as ex:
    result["install_error"] = str(ex)
result["installed"] = os.path.isdir(os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions",
                                                 "user_default", "sinew"))
if remove and "install" in result:
    # as if the zip had no wheel of this package for this platform and Python: Blender installs
    # the extension's wheels when it is enabled, from the extension's wheels/ folder
    wheels = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", "user_default", "sinew", "wheels")
    for path in glob.glob(os.path.join(wheels, remove + "-*.whl")):
        os.remove(path)
    # A real Blender's Python has only what Blender ships plus the extensions' wheels; the venv
    # running this bpy module also has the package, so its copy is hidden: the package is looked
    # up only where Blender puts the extensions' wheels.
    import importlib.abc, importlib.machinery
    site = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", ".local", "lib",
                        "python{}.{}".format(*sys.version_info[:2]), "site-packages")

    class ExtensionWheelsOnly(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name.partition(".")[0] != remove:
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, [site] if path is None else path)
            if spec is None:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return spec
    sys.meta_path.insert(0, ExtensionWheelsOnly())
    try:
        result["enable"] = sorted(bpy.ops.preferences.addon_enable(module="bl_ext.user_default.sinew"))
    except RuntimeError as ex:
        result["enable_error"] = str(ex)
    result["enabled"] = "bl_ext.user_default.sinew" in bpy.context.preferences.addons
print("RESULT " + json.dumps(result))
"""


def child(zip_path, remove=""):
    with tempfile.TemporaryDirectory(prefix="sinew-install-") as user:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(zip_path), remove], capture_output=True, text=True,
                              env={**os.environ, "BLENDER_USER_RESOURCES": user}, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(lines[-1][len("RESULT "):]), proc.stdout + proc.stderr


def test_the_zip_for_the_other_python_is_refused_in_one_line():
    this = f"py{sys.version_info[0]}{sys.version_info[1]}"
    other = "py313" if this == "py311" else "py311"
    zips = sorted((REPO / "dist").glob(f"sinew-*-{other}-linux_x64.zip"))
    if not zips:
        pytest.fail(f"dist/ has no {other} zip: tools/build.py builds both")
    result, output = child(zips[-1])
    # Blender's install operator prints the reason and installs nothing (it returns FINISHED)
    errors = [ln for ln in output.splitlines() if ln.startswith("ERROR sinew:")]
    assert len(errors) == 1, output[-3000:]
    limit = "minimum supported version (5.1.0)" if other == "py313" else "maximum supported version (5.1.0)"
    assert limit in errors[0], errors
    assert "Traceback" not in output, output[-3000:]
    assert not result["installed"], result


def test_a_missing_bundled_wheel_is_named_in_one_line_at_enable():
    result, output = child(built_zip(), remove="manifold3d")
    assert result["install"] == ["FINISHED"], result
    assert result["installed"], result
    error = result.get("enable_error", "").strip().removeprefix("Error: ")
    assert error.startswith("Sinew cannot start: its bundled package 'manifold3d' does not load in Blender"), error
    assert len(error.splitlines()) == 1 and f"Python {sys.version_info[0]}.{sys.version_info[1]}" in error
    assert not result["enabled"]
    # Blender prints the exception of register() with its frame; nothing from deeper imports
    assert "During handling" not in output and output.count("File \"") <= 2, output[-3000:]
