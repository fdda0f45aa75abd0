"""``preview.png``: a headless render a reviewer can check a whole subject on.

Workbench (no GPU compute needed in the ``bpy`` module) with material colours: muscles red,
bones ivory and semi-transparent, tendon faces purple, attachment hulls yellow, tendon hulls
violet. Two orthographic views side by side, superior axis up: from behind and to the side
(where the calf muscles and their tendons are) and from the opposite side (where most
attachments to the tibia and fibula are).
"""
import bpy
import numpy as np
from mathutils import Matrix, Vector

from ...core.errors import SinewError
from .scene_import import superior_of

SHOWN_KINDS = ("surface", "attachment_hull", "tendon_hull", "cut_hull")
RESOLUTION = (900, 1400)  # of each view


def _view_direction(superior):
    """A horizontal viewing direction (posterior-lateral for a +z-superior, +y-anterior frame)."""
    ref = np.array([-0.5, -1.0, 0.0]) if abs(superior[2]) > 0.9 else np.array([0.0, -0.5, -1.0])
    d = ref - ref.dot(superior) * superior
    return d / np.linalg.norm(d)


def _load_pixels(path):
    image = bpy.data.images.load(str(path))
    try:
        w, h = image.size
        pixels = np.empty(w * h * 4, dtype=np.float32)
        image.pixels.foreach_get(pixels)
        return pixels.reshape(h, w, 4)
    finally:
        bpy.data.images.remove(image)


def render(scene, path, *, resolution=RESOLUTION):
    """Both views side by side in one PNG at ``path`` (written through a temporary name)."""
    tmp = [path.with_name(f"{path.stem}.view{i}.tmp.png") for i in (0, 1)]
    try:
        for i, out in enumerate(tmp):
            render_view(scene, out, flip=bool(i), resolution=resolution)
        both = np.concatenate([_load_pixels(t) for t in tmp], axis=1)
        image = bpy.data.images.new("Sinew preview", both.shape[1], both.shape[0], alpha=True)
        try:
            image.pixels.foreach_set(both.ravel())
            image.filepath_raw = str(tmp[0])
            image.file_format = "PNG"
            image.save()
        finally:
            bpy.data.images.remove(image)
        tmp[0].replace(path)
    finally:
        for t in tmp:
            t.unlink(missing_ok=True)
    return path


def render_view(scene, path, *, flip=False, resolution=RESOLUTION):
    shown = [o for o in scene.objects if o.type == "MESH" and o.sinew.kind in SHOWN_KINDS
             and o.visible_get()]
    if not shown:
        raise SinewError("nothing to render", stage="preview")
    hidden = {o.name: o.hide_render for o in scene.objects}
    for o in scene.objects:
        o.hide_render = o not in shown
    corners = np.array([o.matrix_world @ Vector(c) for o in shown for c in o.bound_box])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    up = superior_of(scene)
    view = _view_direction(up)
    forward = view if flip else -view  # the direction the camera looks in
    right = np.cross(forward, up)
    rotation = Matrix(np.stack([right, up, -forward], axis=1).tolist()).to_4x4()

    cam_data = bpy.data.cameras.new("Sinew preview")
    cam_data.type = "ORTHO"
    extent_up = float(np.abs((corners - centre) @ up).max()) * 2
    extent_right = float(np.abs((corners - centre) @ right).max()) * 2
    aspect = resolution[0] / resolution[1]
    cam_data.ortho_scale = 1.08 * max(extent_up * aspect if aspect > 1 else extent_up, extent_right / aspect
                                      if aspect <= 1 else extent_right)
    cam_data.clip_end = size * 4
    camera = bpy.data.objects.new("Sinew preview", cam_data)
    scene.collection.objects.link(camera)
    camera.matrix_world = Matrix.Translation(Vector(centre - forward * size * 1.5)) @ rotation

    render_settings = scene.render
    saved = (scene.camera, render_settings.engine, render_settings.resolution_x, render_settings.resolution_y,
             render_settings.filepath)
    try:
        scene.camera = camera
        render_settings.engine = "BLENDER_WORKBENCH"
        render_settings.resolution_x, render_settings.resolution_y = resolution
        render_settings.resolution_percentage = 100
        render_settings.image_settings.file_format = "PNG"
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "MATERIAL"
        shading.show_cavity = True
        shading.show_object_outline = True
        scene.display.render_aa = "5"  # 8 took 1.6x as long for no visible difference at this size
        render_settings.filepath = str(path)
        bpy.ops.render.render(write_still=True)
    finally:
        (scene.camera, render_settings.engine, render_settings.resolution_x, render_settings.resolution_y,
         render_settings.filepath) = saved
        bpy.data.objects.remove(camera)
        bpy.data.cameras.remove(cam_data)
        for o in scene.objects:
            if o.name in hidden:
                o.hide_render = hidden[o.name]
    return path
