"""The README's walk-through (*First model in Blender*), as the clicks it describes, headless.

    .venv/bin/python docs/walkthrough.py [IMAGES_DIR]   # the bpy module; default docs/images

Imports docs/example/example_leg.json with File > Import > Sinew Dataset, runs each stage's
button of the Sinew tab in order on the selection the import made, the cut view and the export,
and renders the scene after the steps the README shows (docs/images/walkthrough-*.png). With
the extension installed (tests/blender/test_docs_walkthrough.py) the same :func:`run` is called;
run as a script, the extension is loaded from this checkout.
"""

import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "example" / "example_leg.json"
IMAGES = ROOT / "docs" / "images"
IMAGE_SIZE = (360, 480)  # width, height: small pictures (< 150 kB)

#: (README's words for the click, operator of bpy.ops.sinew, its arguments, image after it)
STEPS = (
    ("File > Import > Sinew Dataset (.json)", "import_dataset", {"filepath": str(EXAMPLE)}, "walkthrough-1-import.png"),
    ("Smooth Surfaces", "smooth_surfaces", {}, None),
    ("Build Attachment Hulls", "build_hulls", {}, "walkthrough-2-hulls.png"),
    ("Generate Missing Tendons", "generate_tendons", {}, "walkthrough-3-tendon.png"),
    ("Remove Self-Intersections", "remove_self_intersections", {}, None),
    ("Remove Overlaps", "remove_overlaps", {}, None),
    ("Tetrahedralize", "tetrahedralize", {}, None),
    ("Cut View of Tets", "tet_cut_view", {}, "walkthrough-4-tets.png"),
    ("File > Export > Sinew FE Model (.feb/.inp/.vtu)", "export_fe_model", {"file_format": "inp"}, None),
)


@contextmanager
def viewport():
    """The context of the background window's 3D viewport, where the Sinew tab's buttons run."""
    import bpy

    win = bpy.context.window_manager.windows[0]
    area = next(a for a in win.screen.areas if a.type == "VIEW_3D")
    region = next(r for r in area.regions if r.type == "WINDOW")
    with bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region):
        yield


def camera_for(scene, preview, size=IMAGE_SIZE):
    """The pictures' camera: from the front and a little from the side, framing the imported
    surfaces (the same for every picture)."""
    import numpy as np

    views, _, _ = preview.layout(scene, size)
    front, side = views[0][1], views[1][1]
    forward = front.forward + 0.6 * side.forward
    return preview.Camera(forward / np.linalg.norm(forward), front.up, front.centre, front.scale_mm, size)


def render_scene(scene, path, preview, camera):
    """The objects the viewport shows, as a PNG (``preview``: the extension's addon.adapters.preview)."""
    shown = [o for o in scene.objects if o.type == "MESH" and o.visible_get() and o.sinew.kind != "original"]
    return preview.render_view(scene, camera, shown, path)


def run(package="sinew", images=None, work=None, log=print):
    """Every step on a fresh scene; returns ``{operator: result}``. ``package``: the extension's
    module; ``images``: folder for the pictures (None: none rendered); ``work``: folder for the
    export (default: a temporary one)."""
    from importlib import import_module

    import bpy

    preview = import_module(f"{package}.addon.adapters.preview")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    work = Path(work or tempfile.mkdtemp(prefix="sinew-walkthrough-"))
    results, camera = {}, None
    for words, operator, arguments, image in STEPS:
        if operator == "tet_cut_view":  # the README: select the tet meshes, then Cut View of Tets
            for o in scene.objects:
                o.select_set(o.sinew.kind == "tet_mesh")
        if operator == "export_fe_model":
            arguments = dict(arguments, filepath=str(work / "example_leg.inp"))
        with viewport():
            results[operator] = getattr(bpy.ops.sinew, operator)(**arguments)
        log(f"{words}: {results[operator]}")
        if operator == "tet_cut_view":  # and hide the surfaces' collection to see the cut
            bpy.context.view_layer.layer_collection.children["example_leg"].hide_viewport = True
        if image and images is not None:
            camera = camera or camera_for(scene, preview)
            render_scene(scene, Path(images) / image, preview, camera)
        if operator == "tet_cut_view":
            bpy.context.view_layer.layer_collection.children["example_leg"].hide_viewport = False
            for o in scene.objects:
                o.select_set(o.sinew.kind == "surface")
    return results


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "tools"))
    import bpy  # noqa: F401  (before the extension)
    from run_in_bpy import load_extension

    load_extension()
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else IMAGES
    folder.mkdir(parents=True, exist_ok=True)
    run(images=folder)
