"""``preview.png``: one picture a researcher can check a whole subject on.

Titled orthographic views side by side, superior axis up, at the same scale: from the
front (anterior), from the side (lateral), and a cut through the tet meshes (the posterior half
of every tet mesh seen from the front, each tet shaded a little differently so the elements
show), and, when the FE export made fibre lines (``fe_export.show_fibres``), a fourth: the
anterior render faded, with the muscles' fibre lines drawn over it (projected with numpy, no
render of its own), so they show through the muscle surfaces from origin to insertion. The
larger structures carry their names, a legend below gives the colours (``appearance.LEGEND``:
the scene's own colours), and the title names the dataset.

Rendered with Workbench (no GPU compute needed in the ``bpy`` module) at twice the size without
Blender's anti-aliasing, then averaged over 2 x 2 pixels: the same smooth edges as Workbench's
5-sample anti-aliasing in about half the time (the headless renderer redraws every triangle for
each sample). Colours go through the ``Standard`` view transform, so the pixels are the
palette's. Text is drawn with ``blf`` into an image buffer (``blf.bind_imbuf``: CPU only, works
headless); the picture is composed with numpy.

Directions: the manifests' frame is RAS-like (+z superior, +y anterior); the lateral side is
where the fibula lies from the tibia when both are in the scene, else the view is titled with
its axis (``Side (+x)``).
"""

import tempfile
from pathlib import Path

import blf
import bpy
import imbuf
import numpy as np
from mathutils import Matrix, Vector

from ...core import hulls as core_hulls
from ...core.dataset import TENDON_GROUP
from ...core.errors import SinewError
from ...core.mesh import cross
from ...core.tetmesh import TET_FACES, face_neighbour_pairs
from ..pipeline import stages
from . import appearance
from .meshdata import fill_mesh, read_mesh, read_vertices
from .scene_import import superior_of

#: objects shown in the outside views; tendon hulls are not: the tendon faces carry its colour
SHOWN_KINDS = ("surface", "attachment_hull", "cut_hull")
VIEW_SIZE = (440, 660)  # width, height of each view in pixels
TITLE_HEIGHT, HEADER_HEIGHT, LEGEND_HEIGHT = 34, 26, 40
LEGEND_SWATCH = (12, 18)  # bottom row and size of the legend's colour squares, pixels
MARGIN = 1.06  # the views' extent over the model's
MAX_LABELS = 8  # per view
MIN_LABEL_AREA = 0.04  # a structure is labelled when its outline covers this fraction of the view
SUPERSAMPLE = 2  # rendered at this many times the view size, then averaged
FIBRE_FADE = 0.45  # the fibre view's background: the anterior view, this much of it over white
FIBRE_ALPHA = 0.5  # one fibre line's opacity (where lines cross they darken)
#: lines per muscle in the fibre view (of the ``fibre_lines`` in Blender): 200 per muscle made the
#: lower leg's muscles one blue mass at 440 pixels
FIBRE_LINES = 50
#: the muscles' fibres alternate between these shades of the fibre colour, so neighbours part
FIBRE_SHADES = (1.0, 0.6)
TEXT = (0.1, 0.1, 0.1, 1.0)
BACKGROUND = 255


def _axis_label(vector):
    i = int(np.argmax(np.abs(vector)))
    return ("+" if vector[i] > 0 else "-") + "xyz"[i]


def view_frame(scene, surfaces):
    """``(superior, anterior, lateral, lateral title)``: unit vectors of the scene's frame."""
    up = superior_of(scene)
    axis = int(np.argmax(np.abs(up)))
    anterior = np.zeros(3)
    anterior[1 if axis == 2 else 2 if axis == 1 else 1] = 1.0  # RAS-like: +y anterior
    side = cross(anterior, up)
    title = f"Side ({_axis_label(side)})"
    centres = {}
    for o in surfaces:
        for bone in ("tibia", "fibula"):
            if bone in o.name.lower() and o.sinew.role == "bone":
                centres[bone] = np.mean([o.matrix_world @ Vector(c) for c in o.bound_box], axis=0)
    if len(centres) == 2:
        towards = centres["fibula"] - centres["tibia"]
        towards -= towards.dot(up) * up + towards.dot(anterior) * anterior
        if np.linalg.norm(towards) > 0:
            side, title = np.sign(towards @ side) * side, "Lateral"
    return up, anterior, side, title


class Camera:
    """An orthographic camera of the preview: looks along ``forward``, ``up`` up; maps world
    millimetres to pixels of its view."""

    def __init__(self, forward, up, centre, scale_mm, size):
        self.forward, self.up = np.asarray(forward, float), np.asarray(up, float)
        self.right = cross(self.forward, self.up)
        self.centre, self.scale_mm, self.size = np.asarray(centre, float), scale_mm, size

    def pixels(self, points_mm):
        """(n, 2) pixel coordinates, x from the left, y from the bottom."""
        rel = np.asarray(points_mm, float) - self.centre
        w, h = self.size
        mm_per_px = self.scale_mm / max(w, h)
        return np.column_stack([w / 2 + rel @ self.right / mm_per_px, h / 2 + rel @ self.up / mm_per_px])

    def make(self, scene, units_per_mm, depth_mm):
        data = bpy.data.cameras.new("Sinew preview")
        data.type = "ORTHO"
        data.ortho_scale = self.scale_mm * units_per_mm
        data.clip_end = depth_mm * 4 * units_per_mm
        camera = bpy.data.objects.new("Sinew preview", data)
        scene.collection.objects.link(camera)
        rotation = Matrix(np.stack([self.right, self.up, -self.forward], axis=1).tolist()).to_4x4()
        eye = (self.centre - self.forward * depth_mm * 1.5) * units_per_mm
        camera.matrix_world = Matrix.Translation(Vector(eye)) @ rotation
        return camera


def _load_pixels(path):
    """(h, w, 4) float32, rows from the bottom, values as stored (display-encoded)."""
    image = bpy.data.images.load(str(path))
    try:
        w, h = image.size
        pixels = np.empty(w * h * 4, dtype=np.float32)
        image.pixels.foreach_get(pixels)
        return pixels.reshape(h, w, 4)
    finally:
        bpy.data.images.remove(image)


def _save_pixels(pixels, path):
    image = bpy.data.images.new("Sinew preview", pixels.shape[1], pixels.shape[0], alpha=True)
    try:
        image.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).ravel())
        image.filepath_raw = str(path)
        image.file_format = "PNG"
        image.save()
    finally:
        bpy.data.images.remove(image)


def tendon_nodes(tet_obj, nodes, scene):
    """``(tendon, generated)`` node masks of a tet mesh: inside its surface's tendon hulls, and
    inside those of a generated tendon (the FE model's tendon node sets come from the same hulls)."""
    tendon, generated = np.zeros(len(nodes), dtype=bool), np.zeros(len(nodes), dtype=bool)
    surface = scene.objects.get(tet_obj.sinew.muscle)
    for key, h in stages.hull_objects(surface, scene) if surface is not None else ():
        if key == TENDON_GROUP:
            hv, hf, _ = read_mesh(h, scene)
            inside = core_hulls.points_inside(hv, hf, nodes)
            tendon |= inside
            if h.get("sinew_generated"):
                generated |= inside
    return tendon, generated


def _tet_cut(scene, anterior, plane):
    """Temporary mesh objects: each tet mesh's tets behind ``plane`` (along ``anterior``), their
    boundary faces coloured per tet (a colour attribute: the role's colour, tendon elements in
    their tendon colour, each tet a little lighter or darker). Returns the objects."""
    units = 1.0 / (1000.0 * scene.unit_settings.scale_length)
    made = []
    rng = np.random.default_rng(0)
    for t in [o for o in scene.objects if o.sinew.kind == "tet_mesh"]:
        nodes, tets = stages.tet_arrays(t, scene)
        corners = [nodes[tets[:, k]] for k in range(4)]
        centroids = (corners[0] + corners[1] + corners[2] + corners[3]) / 4  # .mean(axis=1), without the (k, 4, 3) copy
        keep = tets[centroids @ anterior <= plane]
        if not len(keep):
            continue
        _, boundary = face_neighbour_pairs(keep)
        faces = keep[:, TET_FACES].reshape(-1, 3)[boundary]
        owner = boundary // 4
        key = t.sinew.role if t.sinew.role in appearance.COLOURS else "none"
        colour = np.tile(np.array(appearance.COLOURS[key][:3]), (len(keep), 1))
        tendon, generated = tendon_nodes(t, nodes, scene)
        colour[tendon[keep].all(axis=1)] = appearance.COLOURS["tendon"][:3]
        colour[generated[keep].all(axis=1)] = appearance.COLOURS["generated_tendon"][:3]
        colour *= rng.uniform(0.8, 1.2, (len(keep), 1))
        mesh = bpy.data.meshes.new(f"{t.name} preview cut")
        fill_mesh(mesh, nodes * units, faces)
        attribute = mesh.color_attributes.new("sinew_preview", "FLOAT_COLOR", "CORNER")
        rgba = np.concatenate([np.clip(colour[owner], 0, 1), np.ones((len(owner), 1))], axis=1)
        attribute.data.foreach_set("color", np.repeat(rgba, 3, axis=0).astype(np.float32).ravel())
        mesh.color_attributes.active_color = attribute
        obj = bpy.data.objects.new(mesh.name, mesh)
        obj["sinew_preview_of"] = t.sinew.muscle
        scene.collection.objects.link(obj)
        made.append(obj)
    return made


def _render(scene, camera, shown, path, colour_type, units_per_mm, depth_mm):
    """Render ``shown`` through ``camera`` into ``path``; the scene is left as it was."""
    saved_hide = {o.name: o.hide_render for o in scene.objects}
    render, shading, view = scene.render, scene.display.shading, scene.view_settings
    # every setting the render changes, restored afterwards
    settings = [(scene, "camera"), (scene.display, "render_aa"), (render.image_settings, "file_format")]
    settings += [
        (render, a)
        for a in ("engine", "resolution_x", "resolution_y", "resolution_percentage", "filepath", "film_transparent")
    ]
    settings += [(shading, a) for a in ("light", "color_type", "show_cavity", "show_object_outline")]
    settings += [(view, a) for a in ("view_transform", "look", "exposure", "gamma")]
    saved = [getattr(owner, name) for owner, name in settings]
    cam = camera.make(scene, units_per_mm, depth_mm)
    try:
        names = {o.name for o in shown}
        for o in scene.objects:
            o.hide_render = o.name not in names
        scene.camera = cam
        render.engine = "BLENDER_WORKBENCH"
        render.resolution_x, render.resolution_y = (SUPERSAMPLE * n for n in camera.size)
        render.resolution_percentage = 100
        render.film_transparent = True
        render.image_settings.file_format = "PNG"
        shading.light = "STUDIO"
        shading.color_type = colour_type
        shading.show_cavity = True
        shading.show_object_outline = True
        scene.display.render_aa = "OFF"  # SUPERSAMPLE instead
        view.view_transform, view.look, view.exposure, view.gamma = "Standard", "None", 0.0, 1.0
        render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
    finally:
        for (owner, name), value in zip(settings, saved):
            setattr(owner, name, value)
        data = cam.data
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(data)
        for o in scene.objects:
            if o.name in saved_hide:
                o.hide_render = saved_hide[o.name]
    return _load_pixels(path)


def fibre_objects(scene):
    """The visible fibre-line objects (``fe_export.show_fibres``: ``<muscle> fibres``, in the
    collection ``Fibres``) whose muscle is in the scene."""
    return [
        o
        for o in scene.objects
        if o.type == "MESH"
        and o.get("sinew_kind") == "fibres"
        and o.visible_get()
        and scene.objects.get(o.get("sinew_muscle", "")) is not None
    ]


def fibre_segments(obj, units_per_mm, most=FIBRE_LINES):
    """(n, 2, 3) millimetre end points of the segments of at most ``most`` of the lines of a
    fibre-line object (every k-th line: ``show_fibres`` writes each line's vertices in order,
    an edge from each to the next)."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", co)
    edges = np.empty(len(mesh.edges) * 2, dtype=np.int64)
    mesh.edges.foreach_get("vertices", edges)
    edges = edges.reshape(-1, 2)
    world = np.array(obj.matrix_world)
    co = (co.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]) / units_per_mm
    starts = np.ones(len(co), dtype=bool)  # a vertex no edge reaches from the one before starts a line
    starts[edges.max(axis=1)[np.abs(edges[:, 0] - edges[:, 1]) == 1]] = False
    line = np.cumsum(starts) - 1
    every = max(1, int(np.ceil((line[-1] + 1) / most))) if len(line) else 1
    edges = edges[line[edges[:, 0]] % every == 0]
    return co[edges]


def line_coverage(camera, segments, alpha=FIBRE_ALPHA):
    """``(coverage, x, y)``: the (h, w) opacity of the lines ``segments`` (n, 2, 3 mm) drawn
    through ``camera``, over the part of the view they cross, whose top left pixel is (x, y).
    Each line is about one pixel wide, drawn at SUPERSAMPLE times the size (points every half
    sub-pixel, each covering 2 x 2 sub-pixels) and averaged down; where lines cross they darken
    (``1 - (1 - alpha)^lines``). Only the lines' part of the view: one muscle's lines cover a
    few percent of it, and the whole view per muscle was most of the fibre view's time."""
    w, h = camera.size
    s = SUPERSAMPLE
    if not len(segments):
        return np.zeros((0, 0), dtype=np.float32), 0, 0
    ends = camera.pixels(segments.reshape(-1, 3)).reshape(-1, 2, 2) * s
    steps = np.ceil(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1) / 0.5).astype(np.int64) + 1
    owner = np.repeat(np.arange(len(ends)), steps)
    t = (np.arange(len(owner)) - np.repeat(np.cumsum(steps) - steps, steps)) / np.repeat(
        np.maximum(steps - 1, 1), steps
    )
    points = ends[owner, 0] + t[:, None] * (ends[owner, 1] - ends[owner, 0])
    corner = np.floor(points - 0.5).astype(np.int64)
    # the view's pixels the points' 2 x 2 sub-pixels can reach, clipped to the view
    x0, y0 = (max(0, int(corner[:, k].min()) // s) for k in (0, 1))
    x1, y1 = (min(n, int(corner[:, k].max()) // s + 2) for k, n in ((0, w), (1, h)))
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 0), dtype=np.float32), 0, 0
    sw, sh = s * (x1 - x0), s * (y1 - y0)
    hits = []
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        x, y = corner[:, 0] + dx - s * x0, corner[:, 1] + dy - s * y0
        ok = (x >= 0) & (x < sw) & (y >= 0) & (y < sh)
        hits.append(owner[ok] * (sw * sh) + y[ok] * sw + x[ok])
    # each segment darkens a sub-pixel once (neighbouring segments of a line overlap at their ends)
    pixel = np.unique(np.concatenate(hits)) % (sw * sh)
    count = np.bincount(pixel, minlength=sw * sh).reshape(sh, sw)
    cover = 1.0 - (1.0 - alpha) ** count
    return cover.reshape(y1 - y0, s, x1 - x0, s).mean(axis=(1, 3)).astype(np.float32), x0, y0


def _labels(objects, camera, scene, samples=None):
    """``[(name, [(x, y), ...], area)]`` of the objects whose outline covers enough of the view,
    largest first; the spots lie on the object at its middle height, then higher and lower (an
    elongated structure offers several places for its name). ``samples``: object name -> the
    vertices looked at, filled as they are read (the views show the same objects)."""
    w, h = camera.size
    found = []
    samples = {} if samples is None else samples
    for o in objects:
        if o.name not in samples:
            vertices = read_vertices(o, scene)
            samples[o.name] = vertices[:: len(vertices) // 4000] if len(vertices) > 4000 else vertices
        vertices = samples[o.name]
        p = camera.pixels(vertices)
        p = p[(p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)]
        if len(p) < 3:
            continue
        area = float(np.prod(p.max(axis=0) - p.min(axis=0))) / (w * h)
        if area < MIN_LABEL_AREA:
            continue
        spots = []
        for q in (0.5, 0.35, 0.65, 0.2, 0.8):
            height = np.quantile(p[:, 1], q)
            band = p[np.abs(p[:, 1] - height) <= max(3.0, 0.03 * np.ptp(p[:, 1]))]
            spots.append(tuple(band[np.argmin(np.abs(band[:, 0] - np.median(band[:, 0])))]))
        found.append((o.get("sinew_preview_of", o.name), spots, area))
    return sorted(found, key=lambda item: -item[2])


class Canvas:
    """The picture being composed: pixels (rows from the bottom, 0-255) and the text to draw."""

    def __init__(self, width, height):
        self.pixels = np.full((height, width, 4), BACKGROUND, dtype=np.float32)
        self.texts = []  # (text, x, y, size)
        self.boxes = []  # label boxes placed so far: (x0, y0, x1, y1)

    def paste(self, image, x, y):
        """A rendered view (straight alpha, 0-1, SUPERSAMPLE times the size) over the white
        background, averaged down to its size."""
        alpha = image[..., 3:]
        over = image[..., :3] * 255.0 * alpha + BACKGROUND * (1 - alpha)
        h, w = over.shape[0] // SUPERSAMPLE, over.shape[1] // SUPERSAMPLE
        over = over[: h * SUPERSAMPLE, : w * SUPERSAMPLE].reshape(h, SUPERSAMPLE, w, SUPERSAMPLE, 3).mean(axis=(1, 3))
        self.pixels[y : y + h, x : x + w, :3] = over

    def fade(self, x, y, w, h, keep=FIBRE_FADE):
        """The region of size (w, h) at (x, y) faded towards the background (``keep`` of it left)."""
        region = self.pixels[y : y + h, x : x + w, :3]
        region[:] = BACKGROUND + (region - BACKGROUND) * keep

    def lines(self, x, y, coverage, rgb):
        """Lines of opacity ``coverage`` (h, w) in ``rgb`` (0-255) over the region at (x, y)."""
        h, w = coverage.shape
        region = self.pixels[y : y + h, x : x + w, :3]
        region[:] = region * (1 - coverage[..., None]) + np.asarray(rgb, dtype=np.float32) * coverage[..., None]

    def fill(self, x0, y0, x1, y1, rgb, alpha=1.0):
        region = self.pixels[y0:y1, x0:x1, :3]
        region[:] = region * (1 - alpha) + np.asarray(rgb, dtype=np.float32) * alpha

    def text(self, text, x, y, size):
        self.texts.append((text, x, y, size))

    def label(self, text, x, y, bounds, size=13):
        """A name with a light box behind it, centred on (x, y), inside ``bounds`` and clear of the
        other labels; returns whether it was placed."""
        blf.size(0, size)
        tw, th = blf.dimensions(0, text)
        x0, y0 = int(x - tw / 2 - 3), int(y - th / 2 - 3)
        x1, y1 = int(x0 + tw + 6), int(y0 + th + 7)
        bx0, by0, bx1, by1 = bounds
        if x0 < bx0 or y0 < by0 or x1 > bx1 or y1 > by1:
            shift = min(max(bx0 - x0, 0), bx1 - x1) if x0 < bx0 or x1 > bx1 else 0
            x0, x1 = x0 + shift, x1 + shift
            if x0 < bx0 or x1 > bx1 or y0 < by0 or y1 > by1:
                return False
        if any(x0 < b[2] and b[0] < x1 and y0 < b[3] and b[1] < y1 for b in self.boxes):
            return False
        self.boxes.append((x0, y0, x1, y1))
        self.fill(x0, y0, x1, y1, (255, 255, 255), 0.75)
        self.text(text, x0 + 3, y0 + 5, size)
        return True

    def save(self, path):
        """Write the pixels, then draw the text into them (blf into an image buffer, CPU only)."""
        _save_pixels(np.clip(self.pixels / 255.0, 0.0, 1.0), path)
        buffer = imbuf.load(str(path))
        try:
            with blf.bind_imbuf(0, buffer):
                for text, x, y, size in self.texts:
                    blf.size(0, size)
                    blf.color(0, *TEXT)
                    blf.position(0, x, y, 0)
                    blf.draw_buffer(0, text)
            imbuf.write(buffer, filepath=str(path))
        finally:
            buffer.free()


def render_view(scene, camera, objects, path):
    """One view of ``objects`` through ``camera`` as a PNG at ``path`` (no titles or legend)."""
    units_per_mm = 1.0 / (1000.0 * scene.unit_settings.scale_length)
    depth = 4 * camera.scale_mm
    canvas = Canvas(*camera.size)
    with tempfile.TemporaryDirectory(prefix="sinew-preview-") as tmp:
        canvas.paste(_render(scene, camera, objects, Path(tmp) / "view.png", "MATERIAL", units_per_mm, depth), 0, 0)
    canvas.save(path)
    return path


def title_of(scene, name):
    """``name · 11 structures · 3 generated tendons · 254,311 tets``."""
    surfaces = [o for o in scene.objects if o.sinew.kind == "surface"]
    generated = sum(1 for o in surfaces if "sinew_tendon_length_mm" in o)
    tets = sum(
        len(o.data["sinew_tets"]) // 4 for o in scene.objects if o.sinew.kind == "tet_mesh" and "sinew_tets" in o.data
    )
    parts = [name, f"{len(surfaces)} structures"]
    if generated:
        parts.append(f"{generated} generated tendon{'s' * (generated > 1)}")
    if tets:
        parts.append(f"{tets:,} tets")
    return " · ".join(parts)


def layout(scene, view_size=VIEW_SIZE):
    """``(views, units_per_mm, depth_mm)``: the outside views as ``[(title, Camera, objects)]``
    in the picture's order (the cut view, when there are tets, comes after them with the
    anterior view's camera). View ``i`` spans pixels ``i * width .. (i + 1) * width`` from the
    left and ``LEGEND_HEIGHT .. LEGEND_HEIGHT + height`` from the bottom."""
    surfaces = [o for o in scene.objects if o.type == "MESH" and o.sinew.kind == "surface" and o.visible_get()]
    shown = [o for o in scene.objects if o.type == "MESH" and o.sinew.kind in SHOWN_KINDS and o.visible_get()]
    if not shown:
        raise SinewError("nothing to render", stage="preview")
    units_per_mm = 1.0 / (1000.0 * scene.unit_settings.scale_length)
    up, anterior, side, side_title = view_frame(scene, surfaces)
    corners = np.array([o.matrix_world @ Vector(c) for o in shown for c in o.bound_box]) / units_per_mm
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    centre, depth = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    rel = corners - centre
    w, h = view_size
    extent_up = 2 * float(np.abs(rel @ up).max())
    extent_across = 2 * float(max(np.abs(rel @ side).max(), np.abs(rel @ anterior).max()))
    scale = MARGIN * max(extent_up * max(w, h) / h, extent_across * max(w, h) / w)
    views = [
        ("Anterior", Camera(-anterior, up, centre, scale, view_size), shown),
        (side_title, Camera(-side, up, centre, scale, view_size), shown),
    ]
    return views, units_per_mm, depth


def render(scene, path, *, view_size=VIEW_SIZE, name=None, fibres_ready=None):
    """The preview at ``path`` (written through a temporary name), titled with ``name`` (default:
    the scene's); returns ``path``. ``fibres_ready(wait)``, if given, is called before each
    view's render with ``wait=False`` (it may add fibre lines to the scene then, if it has them:
    the renders leave them out) and once the views are rendered with ``wait=True`` (the fibre
    lines are looked up when it returns): the batch's FE set-up, which makes them, runs in
    workers meanwhile, and its FE files start as soon as it is back."""
    path = Path(path)
    views, units_per_mm, depth = layout(scene, view_size)
    views = [(title, camera, objects, "MATERIAL") for title, camera, objects in views]
    anterior_camera = views[0][1]
    cut = _tet_cut(scene, -anterior_camera.forward, float(anterior_camera.centre @ -anterior_camera.forward))
    if cut:
        views.append(("Cut through the tets", anterior_camera, cut, "VERTEX"))
    samples = {}  # the labels' vertices, per object
    try:
        with tempfile.TemporaryDirectory(prefix="sinew-preview-") as tmp:
            rendered = []
            for i, (_, camera, objects, colour_type) in enumerate(views):
                if fibres_ready is not None:
                    fibres_ready(False)
                rendered.append(
                    _render(scene, camera, objects, Path(tmp) / f"view{i}.png", colour_type, units_per_mm, depth)
                )
        if fibres_ready is not None:
            fibres_ready(True)
        fibres = fibre_objects(scene)
        if fibres:  # drawn over the anterior view's render: no render of its own
            muscles = [scene.objects[o["sinew_muscle"]] for o in fibres]
            views.append(("Fibres (anterior)", anterior_camera, muscles, None))
        w, h = view_size
        width = w * len(views)
        height = TITLE_HEIGHT + HEADER_HEIGHT + h + LEGEND_HEIGHT
        canvas = Canvas(width, height)
        for i, (title, camera, objects, colour_type) in enumerate(views):
            x0 = i * w
            if colour_type is None:  # the fibre view, over the anterior view's render
                canvas.paste(rendered[0], x0, LEGEND_HEIGHT)
                canvas.fade(x0, LEGEND_HEIGHT, w, h)
                for k, obj in enumerate(fibres):
                    rgb = appearance.srgb(appearance.COLOURS["fibres"]) * FIBRE_SHADES[k % len(FIBRE_SHADES)]
                    coverage, x, y = line_coverage(camera, fibre_segments(obj, units_per_mm))
                    canvas.lines(x0 + x, LEGEND_HEIGHT + y, coverage, rgb)
            else:
                canvas.paste(rendered[i], x0, LEGEND_HEIGHT)
            canvas.text(title, x0 + 10, LEGEND_HEIGHT + h + 7, 17)
            candidates = [o for o in objects if o.sinew.kind == "surface" or o.get("sinew_preview_of")]
            placed = 0
            bounds = (x0 + 2, LEGEND_HEIGHT + 2, x0 + w - 2, LEGEND_HEIGHT + h - 2)
            for label, spots, _ in _labels(candidates, camera, scene, samples):
                if placed < MAX_LABELS and any(
                    canvas.label(label, x0 + x, LEGEND_HEIGHT + y, bounds) for x, y in spots
                ):
                    placed += 1
            if i:
                canvas.fill(x0, LEGEND_HEIGHT, x0 + 1, LEGEND_HEIGHT + h + HEADER_HEIGHT, (200, 200, 200))
    finally:
        for obj in cut:
            mesh = obj.data
            bpy.data.objects.remove(obj)
            bpy.data.meshes.remove(mesh)
    canvas.text(title_of(scene, name or scene.name), 10, height - TITLE_HEIGHT + 9, 20)
    x = 10
    for key, text in appearance.LEGEND + ((appearance.FIBRES_LEGEND,) if fibres else ()):
        canvas.fill(
            x,
            LEGEND_SWATCH[0],
            x + LEGEND_SWATCH[1],
            LEGEND_SWATCH[0] + LEGEND_SWATCH[1],
            appearance.srgb(appearance.COLOURS[key]),
        )
        blf.size(0, 14)
        canvas.text(text, x + 24, 15, 14)
        x += 24 + int(blf.dimensions(0, text)[0]) + 22
    tmp_path = path.with_name(f"{path.stem}.tmp.png")
    try:
        canvas.save(tmp_path)
        tmp_path.replace(path)
    finally:
        tmp_path.unlink(missing_ok=True)
    return path
