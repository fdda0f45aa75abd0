"""Run the extension's command line inside the ``bpy`` module (what ``blender -b --command sinew`` does).

The repository is loaded as the package ``sinew`` and registered like an installed
extension; then the same ``addon.pipeline.cli.main`` that Blender's ``--command sinew`` calls runs.
"""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_extension():
    spec = importlib.util.spec_from_file_location("sinew", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["sinew"] = module
    spec.loader.exec_module(module)
    module.register()
    return module


def run(argv):
    """``cli.main(argv)``; Ctrl-C while the bpy module loads is one line too (exit 130)."""
    try:
        import bpy  # noqa: F401  (the bpy module must be imported before the extension)

        load_extension()
    except KeyboardInterrupt:
        print("[sinew] interrupted", file=sys.stderr)
        return 130
    from sinew.addon.pipeline import cli

    return cli.main(argv)


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
