"""Build the installable extension zips into dist/ (one per platform, Blender's --split-platforms).

Wheels named in blender_manifest.toml are downloaded from PyPI into ./wheels when missing,
using the package, version and platform tag in each file name.
"""
import argparse
import re
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Blender's own extension tool ships inside the bpy wheel and runs without a Blender binary
EXT_TOOL = Path(sysconfig.get_paths()["purelib"]) / "bpy/5.0/scripts/addons_core/bl_pkg/cli/blender_ext.py"
DIST = ROOT / "dist"


def ensure_wheels(quiet):
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    for rel in manifest["wheels"]:
        path = ROOT / rel
        if path.exists():
            continue
        m = re.match(r"(?P<name>[^-]+)-(?P<version>[^-]+)-(?P<py>[^-]+)-[^-]+-(?P<plat>.+)\.whl$", path.name)
        platform = m["plat"].split(".")[0]
        if not quiet:
            print(f"downloading {path.name}")
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
                        "--python-version", "3.11", "--platform", platform, "-d", str(path.parent),
                        f"{m['name']}=={m['version']}"], check=True)
        if not path.exists():
            raise SystemExit(f"pip did not produce {path.name}")


def build(quiet):
    ensure_wheels(quiet)
    DIST.mkdir(exist_ok=True)
    for old in DIST.glob("sinew-*.zip"):
        old.unlink()
    out = subprocess.run([sys.executable, str(EXT_TOOL), "build", "--source-dir", str(ROOT),
                          "--output-dir", str(DIST), "--split-platforms"], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"extension build failed:\n{out.stdout}\n{out.stderr}")
    zips = sorted(DIST.glob("sinew-*.zip"))
    for z in zips:
        check = subprocess.run([sys.executable, str(EXT_TOOL), "validate", str(z)], capture_output=True, text=True)
        if check.returncode != 0:
            raise SystemExit(f"validation of {z.name} failed:\n{check.stdout}\n{check.stderr}")
    if not quiet:
        for z in zips:
            print(f"{z.relative_to(ROOT)}  {z.stat().st_size / 1e6:.1f} MB")
    return zips


def linux_zip():
    return next(DIST.glob("sinew-*linux_x64.zip"))


def install_into(blender):
    """Install the built zip into a real Blender's user extensions (for SINEW_BLENDER runs)."""
    subprocess.run([blender, "-b", "--command", "extension", "install-file", "-r", "user_default", "-e",
                    str(linux_zip())], check=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--install-into", metavar="BLENDER")
    args = ap.parse_args()
    build(args.quiet)
    if args.install_into:
        install_into(args.install_into)
