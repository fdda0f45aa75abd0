"""Build the installable extension zips into dist/: one per Python and platform.

Blender 4.2.0 installs every bundled wheel of the platform whatever its Python tag (its
``bl_pkg.bl_extension_ops._extensions_wheel_filter_for_platform`` checks only the platform, and
``wheel_manager.wheel_list_deduplicate_as_skip_set`` then keeps the cp313 scipy over the cp311
one), so one zip cannot carry both Pythons' wheels for Blender 4.2 LTS. Hence two zips per
platform, each with true ``blender_version_min``/``max``:

    sinew-<version>-py311-<platform>.zip   Blender 4.2 LTS, 4.5 LTS, 5.0   (Python 3.11)
    sinew-<version>-py313-<platform>.zip   Blender 5.1, 5.2 LTS and later  (Python 3.13)

The bundled wheels are the requirements marked ``# bundled`` in requirements-py3XX.txt (and the
files they include), at their pinned versions: one line there adds or drops a package. Missing
wheels are downloaded from the package index into ./wheels (``pip download --python-version
--platform``, one call per wheel). numpy is never bundled: Blender ships it.

gmsh's wheel keeps its shared library in ``gmsh-X.data/data/lib/``, where pip installs it into
``<prefix>/lib`` but Blender leaves it (Blender maps only ``purelib``/``platlib``), and then
``gmsh.py`` cannot find it. The bundled gmsh wheel is therefore repacked with the library next to
``gmsh.py`` (build tag ``1sinew`` in its name marks the repacked file).
"""

import argparse
import base64
import hashlib
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WHEELS = ROOT / "wheels"
DIST = ROOT / "dist"
# Blender's own extension tool ships inside the bpy wheel and runs without a Blender binary
EXT_TOOL = next(Path(sysconfig.get_paths()["purelib"]).glob("bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))

# Python -> (blender_version_min, blender_version_max): max is the first Blender NOT supported.
# Blender 5.1.0 is the first on Python 3.13 (the bpy module on the package index is cp311 up to
# 5.0.1 and cp313 from 5.1.0 on). The 3.13 zip has no maximum: a later Blender on another Python
# is refused by Blender's own check of the wheels' Python tags.
PYTHONS = {"3.11": ("4.2.0", "5.1.0"), "3.13": ("5.1.0", None)}

# Extension platform -> pip platform tags accepted for it (bpy and Blender 4.2+ need glibc 2.28
# on Linux and macOS 11 on Apple silicon; pytetwild's macOS wheels are built for macOS 15).
PLATFORMS = {
    "linux-x64": [
        "manylinux_2_28_x86_64",
        "manylinux_2_27_x86_64",
        "manylinux_2_24_x86_64",
        "manylinux_2_17_x86_64",
        "manylinux2014_x86_64",
    ],
    "windows-x64": ["win_amd64"],
    "macos-arm64": [f"macosx_{major}_0_arm64" for major in range(15, 10, -1)],
}
REPACK_BUILD_TAG = "1sinew"


def bundled_requirements(python):
    """(name, version) of the requirements marked ``# bundled`` for this Python."""
    pins = []

    def read(path):
        for line in path.read_text().splitlines():
            if line.startswith("-r "):
                read(path.parent / line[3:].strip())
            elif m := re.match(r"([\w.-]+)==(\S+)\s+# bundled", line):
                pins.append((m[1], m[2]))

    read(ROOT / f"requirements-py{python.replace('.', '')}.txt")
    read(ROOT / "requirements-nodeps.txt")
    return pins


WHEEL_NAME = re.compile(
    r"(?P<name>[^-]+)-(?P<version>[^-]+)(-(?P<build>\d[^-]*))?"
    r"-(?P<py>[^-]+)-(?P<abi>[^-]+)-(?P<plat>[^-]+)\.whl$"
)


def wheel_fits(filename, name, version, python, platform):
    """Whether the wheel file is this package's release for this Python and platform, judged the
    way Blender 4.5+ judges at install time (bl_extension_ops._extensions_wheel_filter_for_this_system):
    an exact ``cpXY`` tag, ``py3``, or a stable-ABI (``abi3``) wheel for an older ``cpXY``."""
    m = WHEEL_NAME.match(filename)
    if not m or m["name"].lower() != name.replace("-", "_").lower() or m["version"] != version:
        return False
    if not any(tag in PLATFORMS[platform] for tag in m["plat"].split(".")):
        return False
    major, minor = map(int, python.split("."))
    for tag in m["py"].split("."):
        if tag == f"py{major}" or tag == f"cp{major}{minor}":
            return True
        if tag.startswith(f"cp{major}") and "abi3" in m["abi"].split(".") and int(tag[3:]) <= minor:
            return True
    return False


def find_wheel(name, version, python, platform):
    fits = [p for p in WHEELS.glob("*.whl") if wheel_fits(p.name, name, version, python, platform)]
    # the repacked file over the original; an exact cpXY wheel over an abi3 or py3 one
    fits.sort(key=lambda p: (REPACK_BUILD_TAG not in p.name, f"cp{python.replace('.', '')}" not in p.name))
    return fits[0] if fits else None


def download_wheel(name, version, python, platform, quiet):
    cp = "cp" + python.replace(".", "")
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "-q",
        "--no-deps",
        "--only-binary=:all:",
        "--python-version",
        python,
        "--implementation",
        "cp",
        "--abi",
        cp,
        "--abi",
        "abi3",
        "--abi",
        "none",
        "-d",
        str(WHEELS),
        f"{name}=={version}",
    ]
    for tag in PLATFORMS[platform]:
        cmd += ["--platform", tag]
    if not quiet:
        print(f"downloading {name}=={version} for Python {python} on {platform}")
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(
            f"no wheel of {name}=={version} for Python {python} on {platform} "
            f"(pip download: {out.stderr.strip().splitlines()[-1]})"
        )


def repack_gmsh(wheel):
    """The gmsh wheel with its shared library moved next to gmsh.py (see the module docstring)."""
    m = WHEEL_NAME.match(wheel.name)
    target = wheel.with_name(f"{m['name']}-{m['version']}-{REPACK_BUILD_TAG}-{m['py']}-{m['abi']}-{m['plat']}.whl")
    if target.exists():
        return target
    library = re.compile(r"[^/]+\.data/data/lib/(lib)?gmsh[-.\w]*\.(so|dylib|dll)[.\d]*$")
    records = []
    tmp = target.with_suffix(".tmp")
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        record_name = next(n for n in src.namelist() if n.endswith(".dist-info/RECORD"))
        dist_info = record_name.rsplit("/", 1)[0]
        for info in src.infolist():
            name = info.filename
            if name == record_name or name.endswith("/"):
                continue
            if ".data/" in name:
                if library.match(name):
                    name = name.rsplit("/", 1)[1]
                elif name.endswith(("/LICENSE.txt", "/CREDITS.txt")):  # the GPL asks for them
                    name = f"{dist_info}/{name.rsplit('/', 1)[1]}"
                else:
                    continue  # headers, docs, examples, the Julia API and the gmsh launcher script
            data = src.read(info)
            dst.writestr(name, data)
            digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            records.append(f"{name},sha256={digest},{len(data)}")
        records.append(f"{record_name},,")
        dst.writestr(record_name, "\n".join(records) + "\n")
    tmp.rename(target)
    return target


def bundled_wheels(python, platform, quiet):
    wheels = []
    for name, version in bundled_requirements(python):
        wheel = find_wheel(name, version, python, platform)
        if wheel is None:
            download_wheel(name, version, python, platform, quiet)
            wheel = find_wheel(name, version, python, platform)
            if wheel is None:
                raise SystemExit(f"pip did not produce a wheel of {name}=={version} for Python {python} on {platform}")
        if name == "gmsh":
            wheel = repack_gmsh(wheel)
        wheels.append(wheel)
    return wheels


def stage(python, quiet):
    """A copy of the extension's sources with the manifest for one Python and its wheels."""
    # a folder of this build's own: two builds at once (two test runs) must not share one
    staging = Path(tempfile.mkdtemp(prefix=f".stage-py{python.replace('.', '')}-", dir=DIST)) / "sinew"
    skip = {
        ".git",
        "wheels",
        "dist",
        "out",
        "tests",
        "bench",
        "tools",
        ".ci",
        ".pytest_cache",
        ".hypothesis",
        ".scratch",
        ".ruff_cache",
    }
    shutil.copytree(
        ROOT,
        staging,
        ignore=lambda d, names: [
            n for n in names if n == "__pycache__" or (Path(d) == ROOT and (n in skip or n.startswith(".venv")))
        ],
    )
    manifest_text = (ROOT / "blender_manifest.toml").read_text()
    manifest = tomllib.loads(manifest_text)
    (staging / "wheels").mkdir()
    rel = []
    for platform in manifest["platforms"]:
        for wheel in bundled_wheels(python, platform, quiet):
            (staging / "wheels" / wheel.name).hardlink_to(wheel)
            rel.append(f'  "./wheels/{wheel.name}",')
    version_min, version_max = PYTHONS[python]
    lines = [f'blender_version_min = "{version_min}"']
    if version_max:
        lines.append(f'blender_version_max = "{version_max}"')
    manifest_text = re.sub(r"(?m)^blender_version_min = .*$", "\n".join(lines), manifest_text)
    manifest_text = re.sub(
        r"(?m)^(platforms = .*)$", lambda m: m[1] + "\nwheels = [\n" + "\n".join(rel) + "\n]", manifest_text
    )
    (staging / "blender_manifest.toml").write_text(manifest_text)
    return staging


def wrap_in_folder(source, target, folder):
    """The zip with its files under one folder: Blender 4.2+ finds the manifest there as well,
    and Blender 4.1 and older then install the folder as an add-on whose register() says that
    it needs 4.2 (Blender's own build puts the files at the top, which the legacy installer
    refuses or spreads over its add-ons folder). ``target`` is written in full before it is put
    in place: a test run beside the build sees the old zip or the new one, never half of one."""
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(target, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            info.filename = f"{folder}/{info.filename}"
            dst.writestr(info, data, compress_type=info.compress_type)
    source.unlink()


def build(quiet):
    DIST.mkdir(exist_ok=True)
    WHEELS.mkdir(exist_ok=True)
    zips = []
    for python in PYTHONS:
        staging = stage(python, quiet)
        try:
            out = subprocess.run(
                [
                    sys.executable,
                    str(EXT_TOOL),
                    "build",
                    "--source-dir",
                    str(staging),
                    "--output-dir",
                    str(staging),
                    "--split-platforms",
                ],
                capture_output=True,
                text=True,
            )
            if out.returncode != 0:
                raise SystemExit(f"extension build failed:\n{out.stdout}\n{out.stderr}")
            for z in sorted(staging.glob("sinew-*.zip")):
                # sinew-0.1.0-linux_x64.zip -> sinew-0.1.0-py311-linux_x64.zip
                name, version, platform = z.name.split("-", 2)
                target = DIST / f"{name}-{version}-py{python.replace('.', '')}-{platform}"
                wrapped = staging.parent / target.name
                wrap_in_folder(z, wrapped, name)
                check = subprocess.run(
                    [sys.executable, str(EXT_TOOL), "validate", str(wrapped)], capture_output=True, text=True
                )
                if check.returncode != 0:
                    raise SystemExit(f"validation of {target.name} failed:\n{check.stdout}\n{check.stderr}")
                wrapped.replace(target)
                zips.append(target)
        finally:
            shutil.rmtree(staging.parent, ignore_errors=True)
    for old in set(DIST.glob("sinew-*.zip")) - set(zips):  # another version's
        old.unlink(missing_ok=True)
    if not quiet:
        for z in zips:
            print(f"{z.relative_to(ROOT)}  {z.stat().st_size / 1e6:.1f} MB")
    return zips


def linux_zip(python=f"{sys.version_info[0]}.{sys.version_info[1]}"):
    return next(DIST.glob(f"sinew-*-py{python.replace('.', '')}-linux_x64.zip"))


def install_into(blender):
    """Install the built zip into a real Blender's user extensions (for SINEW_BLENDER runs)."""
    python = subprocess.run(
        [blender, "-b", "--python-expr", "import sys; print('PY', *sys.version_info[:2])"],
        capture_output=True,
        text=True,
    ).stdout
    major, minor = re.search(r"^PY (\d+) (\d+)$", python, re.M).groups()
    subprocess.run(
        [
            blender,
            "-b",
            "--command",
            "extension",
            "install-file",
            "-r",
            "user_default",
            "-e",
            str(linux_zip(f"{major}.{minor}")),
        ],
        check=True,
    )


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--install-into", metavar="BLENDER")
    args = ap.parse_args()
    build(args.quiet)
    if args.install_into:
        install_into(args.install_into)
