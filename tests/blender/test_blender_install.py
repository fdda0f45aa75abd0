"""Installing the zips as a user does, in a fresh Blender user folder per case (a subprocess).

The zip for the other Python is refused at install time, and an installed Sinew whose bundled
wheel is missing says so in one line when enabled.
"""

import json
import os
import subprocess
import sys
import tempfile
import zipfile

import pytest
from conftest import REPO, built_zip

# runs in a child bpy: install ZIP (and optionally remove a bundled package), report as JSON
CHILD = r"""
import json, os, shutil, sys, glob
zip_path, remove = sys.argv[1], sys.argv[2]
import bpy
result = {"python": list(sys.version_info[:2]), "blender": list(bpy.app.version)}
if remove == "legacy":
    # the zip given to the legacy add-on installer, as in Blender 4.1 and older
    result["install"] = sorted(bpy.ops.preferences.addon_install(filepath=zip_path))
    try:  # then its checkbox in the add-on list
        result["enable"] = sorted(bpy.ops.preferences.addon_enable(module="sinew"))
    except RuntimeError as ex:
        result["enable_error"] = str(ex)
    result["legacy_installed"] = sorted(os.listdir(os.path.join(os.environ["BLENDER_USER_RESOURCES"], "scripts",
                                                                "addons")))
    result["enabled"] = "sinew" in bpy.context.preferences.addons
    print("RESULT " + json.dumps(result))
    sys.exit(0)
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
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(zip_path), remove],
            capture_output=True,
            text=True,
            env={**os.environ, "BLENDER_USER_RESOURCES": user},
            timeout=300,
        )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(lines[-1][len("RESULT ") :]), proc.stdout + proc.stderr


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
    limit = "minimum supported version (5.1.0)" if other == "py313" else "less than the maximum version (5.1.0)"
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
    assert "During handling" not in output and output.count('File "') <= 2, output[-3000:]


def test_the_legacy_add_on_installer_gets_one_line():
    """Blender 4.1 and older only have this installer: the zip's one folder becomes an add-on whose
    enabling says what to do (on 4.1 the same register() says that Sinew needs 4.2)."""
    result, output = child(built_zip(), remove="legacy")
    assert result["legacy_installed"] == ["sinew"], result  # one folder, nothing spread over addons/
    error = result.get("enable_error", "").strip().removeprefix("Error: ")
    assert error.startswith("Sinew is an extension, installed here as a legacy add-on"), (error, output[-2000:])
    assert "Get Extensions > Install from Disk" in error and len(error.splitlines()) == 1
    assert not result["enabled"]


def test_two_builds_at_once_both_finish_with_whole_zips():
    """Two test runs (or a build beside one) build into the same dist/: neither may delete the
    other's staging or zips, and dist/ never holds half a zip."""
    builds = [
        subprocess.Popen(
            [sys.executable, str(REPO / "tools" / "build.py"), "--quiet"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for _ in range(2)
    ]
    outputs = [b.communicate(timeout=600)[0] for b in builds]
    assert [b.returncode for b in builds] == [0, 0], outputs
    zips = sorted((REPO / "dist").glob("sinew-*.zip"))
    assert len(zips) == 6, zips  # two Pythons, three platforms
    for z in zips:
        with zipfile.ZipFile(z) as archive:
            assert archive.testzip() is None, z
            assert "sinew/blender_manifest.toml" in archive.namelist(), z
    assert not [p.name for p in (REPO / "dist").iterdir() if p.name.startswith(".stage")]


def test_the_bundled_gmsh_loads_its_library_from_where_blender_put_it(sinew):
    """gmsh.py looks for its library next to itself or in ../lib; Blender leaves a wheel's
    .data/data/lib unmapped, hence the repacked wheel (tools/build.py). The venv's own gmsh
    would shadow the bundled one on import, so the bundled file is loaded by path."""
    import importlib.util
    import os

    site = (
        f"{os.environ['BLENDER_USER_RESOURCES']}/extensions/.local/lib/"
        f"python{sys.version_info[0]}.{sys.version_info[1]}/site-packages"
    )
    spec = importlib.util.spec_from_file_location("gmsh_bundled", f"{site}/gmsh.py")
    gmsh = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gmsh)
    assert os.path.dirname(gmsh.libpath) == site, gmsh.libpath
    gmsh.initialize(readConfigFiles=False)
    try:
        gmsh.model.occ.addBox(0, 0, 0, 1, 1, 1)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.model.mesh.generate(3)
        types, tags, _ = gmsh.model.mesh.getElements(3)
        assert len(tags) == 1 and len(tags[0]) > 0  # tetrahedra of the unit box
    finally:
        gmsh.finalize()
