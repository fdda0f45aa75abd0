"""preview.png of the real lower leg (issue 18 item 6): titled views, a legend in the scene's
colours, the generated tendons in their own colour where they are, the same colours in the scene,
and the muscles' fibres as lines (issue 15 item 3)."""

import json
from importlib import import_module

import bpy
import numpy as np
import pytest
from conftest import MODULE, SCENES

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"
COARSE = (
    "smooth_iterations = 100\n[tetmesh]\nmuscle_cell_size = 6.0\nmuscle_facet_size = 6.0\n"
    "bone_cell_size = 12.0\nbone_facet_size = 12.0\n"
)


def addon(name):
    where = "pipeline" if name in ("cli", "stages", "batch") else "adapters"
    return import_module(f"{MODULE}.addon.{where}.{name}")


def hue_saturation(rgb):
    """Hue in degrees and saturation (HSV) of 0-255 pixels (..., 3)."""
    rgb = np.asarray(rgb, dtype=np.float64) / 255.0
    hi, lo = rgb.max(axis=-1), rgb.min(axis=-1)
    span = np.where(hi > lo, hi - lo, 1.0)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    hue = np.select([hi == r, hi == g], [((g - b) / span) % 6, (b - r) / span + 2], (r - g) / span + 4) * 60
    return hue, np.where(hi > 0, (hi - lo) / np.where(hi > 0, hi, 1.0), 0.0)


def like(pixels, key):
    """Pixels of the colour ``key`` as rendered: its hue within 15 degrees, saturated."""
    appearance = addon("appearance")
    want, _ = hue_saturation(appearance.srgb(appearance.COLOURS[key]))
    hue, saturation = hue_saturation(pixels[..., :3])
    return (np.abs((hue - want + 180) % 360 - 180) < 15) & (saturation > 0.45) & (pixels[..., :3].max(axis=-1) > 60)


@pytest.fixture(scope="module")
def leg_run(sinew, tmp_path_factory):
    root = tmp_path_factory.mktemp("preview")
    params = root / "coarse.toml"
    params.write_text(COARSE)
    out = root / "out"
    code = addon("cli").main(["run", str(LOWER_LEG), "--out", str(out), "--params", str(params), "--workers", "2"])
    report = json.loads((out / "report.json").read_text())
    assert code == 0, {k: v["error"] for k, v in report["objects"].items() if v["error"]}
    image = bpy.data.images.load(str(out / "preview.png"))
    w, h = image.size
    pixels = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    bpy.ops.wm.open_mainfile(filepath=str(out / "vhf_lower_leg_l.blend"))  # the scene the preview showed
    return report, np.round(pixels.reshape(h, w, 4) * 255)  # rows from the bottom


def test_four_views_and_a_legend_of_the_scene_colours(leg_run):
    report, pixels = leg_run
    preview, appearance = addon("preview"), addon("appearance")
    w, h = preview.VIEW_SIZE
    assert pixels.shape[:2] == (preview.TITLE_HEIGHT + preview.HEADER_HEIGHT + h + preview.LEGEND_HEIGHT, 4 * w)
    y0, size = preview.LEGEND_SWATCH
    legend = pixels[y0 : y0 + size, :, :3]
    for key, _ in appearance.LEGEND + (appearance.FIBRES_LEGEND,):  # each swatch: a square of exactly its colour
        exact = (legend == appearance.srgb(appearance.COLOURS[key])).all(axis=-1)
        assert exact.sum() >= size * size, key
    views = pixels[preview.LEGEND_HEIGHT : preview.LEGEND_HEIGHT + h]
    for i in range(3):
        view = views[:, i * w : (i + 1) * w]
        assert like(view, "muscle").sum() > 2000, i
        assert like(view, "generated_tendon").sum() > 200, i  # three generated tendons in every view
    outside = views[:, : 2 * w]
    assert like(outside, "attachment_hull").sum() > 100
    bone = np.abs(outside[..., :3] - appearance.srgb((0.85, 0.80, 0.68))).max(axis=-1) < 40
    assert bone.sum() > 2000
    assert report["timings_s"]["output_preview"] > 0


def test_the_generated_tendons_are_green_where_they_are(leg_run):
    """Project the generated tendon faces with the preview's own cameras (the cut view has the
    anterior one): green pixels lie on them and run most of their length (the rest hides behind
    muscles and bones)."""
    _, pixels = leg_run
    preview, stages = addon("preview"), addon("stages")
    scene = bpy.context.scene
    views, _, _ = preview.layout(scene)
    w, h = preview.VIEW_SIZE
    generated = [o for o in scene.objects if o.sinew.kind == "surface" and "sinew_tendon_length_mm" in o]
    assert sorted(o.name for o in generated) == [
        "gastrocnemius_lateral_head_l",
        "gastrocnemius_medial_head_l",
        "soleus_l",
    ]
    for i, (title, camera, _) in enumerate(views + [("Cut through the tets", views[0][1], None)]):
        view = pixels[preview.LEGEND_HEIGHT : preview.LEGEND_HEIGHT + h, i * w : (i + 1) * w]
        mask = np.zeros((h, w), dtype=bool)
        for obj in generated:
            vertices, faces, _ = stages.read_mesh(obj, scene)
            index = np.empty(len(obj.data.polygons), dtype=np.int32)
            obj.data.polygons.foreach_get("material_index", index)
            slot = [m.name for m in obj.data.materials].index("Sinew generated tendon")
            xy = np.round(camera.pixels(vertices[np.unique(faces[index == slot])])).astype(int)
            xy = xy[(xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)]
            mask[xy[:, 1], xy[:, 0]] = True
        from scipy.ndimage import binary_dilation

        near = binary_dilation(mask, iterations=4)
        green = like(view, "generated_tendon")
        rows = np.flatnonzero(green.any(axis=1))
        tendon_rows = np.flatnonzero(mask.any(axis=1))
        assert green.sum() > 1000 and np.ptp(rows) > 0.6 * np.ptp(tendon_rows), (title, green.sum())
        assert green[~near].sum() < 0.02 * green.sum(), title  # green only where a generated tendon is


def test_the_scene_has_the_preview_colours(leg_run):
    scene = bpy.context.scene
    appearance = addon("appearance")
    soleus = scene.objects["soleus_l"]
    names = [m.name for m in soleus.data.materials]
    assert names[0] == "Sinew muscle" and "Sinew generated tendon" in names
    generated = bpy.data.materials["Sinew generated tendon"]
    assert tuple(generated.diffuse_color) == pytest.approx(appearance.COLOURS["generated_tendon"])
    hulls = [o for o in scene.objects if o.sinew.kind == "tendon_hull" and o.sinew.muscle == "soleus_l"]
    assert hulls and all(h.get("sinew_generated") for h in hulls)
    assert scene.objects["tibia_l"].data.materials[0].name == "Sinew bone"


def test_the_fibre_view_draws_each_muscles_fibres_inside_the_muscles(leg_run):
    """The fourth view: the anterior view faded, the fibre lines of every muscle over it in the
    fibre colour, only inside the muscles' outlines (projected with the anterior camera), and
    running down most of their height; the other views have no fibre colour."""
    from scipy.ndimage import binary_dilation, binary_fill_holes

    _, pixels = leg_run
    preview, stages = addon("preview"), addon("stages")
    scene = bpy.context.scene
    fibres = [o for o in scene.objects if o.sinew.kind == "fibres"]
    muscles = sorted(o.name for o in scene.objects if o.sinew.kind == "surface" and o.sinew.role == "muscle")
    assert sorted(o.sinew.muscle for o in fibres) == muscles and len(muscles) == 7
    assert preview.title_of(scene, "x").startswith("x · 11 structures")  # fibre lines are no structure
    views, _, _ = preview.layout(scene)
    camera = views[0][1]
    w, h = preview.VIEW_SIZE
    band = pixels[preview.LEGEND_HEIGHT : preview.LEGEND_HEIGHT + h]
    view = band[:, 3 * w : 4 * w]
    outline = np.zeros((h, w), dtype=bool)
    for name in muscles:
        xy = np.round(camera.pixels(stages.read_mesh(scene.objects[name], scene)[0])).astype(int)
        xy = xy[(xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)]
        outline[xy[:, 1], xy[:, 0]] = True
    outline = binary_dilation(binary_fill_holes(binary_dilation(outline, iterations=2)), iterations=3)
    blue = like(view, "fibres")
    assert blue.sum() > 5000, blue.sum()
    assert blue[~outline].sum() < 0.02 * blue.sum()
    rows = np.flatnonzero(blue.any(axis=1))
    assert np.ptp(rows) > 0.8 * np.ptp(np.flatnonzero(outline.any(axis=1)))
    for i in range(3):
        assert like(band[:, i * w : (i + 1) * w], "fibres").sum() < 20, i
    # faded: no muscle red at full strength is left in the fibre view
    assert like(view, "muscle").sum() < 0.05 * like(band[:, :w], "muscle").sum()
