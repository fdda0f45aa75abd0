"""Colours that make the model readable at a glance (as the paper's Fig. 6), the same in the
Blender scene and in ``preview.png``.

Muscles red, bones ivory and semi-transparent, existing tendons (the manifest's tendon regions,
tendon objects) purple, generated tendons lime green, attachment hulls yellow; tet meshes in their
object's colour. The hues are far
apart on purpose: a translucent yellow hull over a red muscle looks orange, so no structure is
orange; the generated tendon's green stays green under a yellow hull. Materials use the viewport
colour (Solid/Workbench) and a Principled BSDF (Cycles/EEVEE).
"""

import bpy
import numpy as np

COLOURS = {  # RGBA, linear
    "muscle": (0.70, 0.12, 0.10, 1.0),
    "bone": (0.85, 0.80, 0.68, 0.35),
    "tendon": (0.50, 0.20, 0.75, 1.0),
    "generated_tendon": (0.30, 0.80, 0.05, 1.0),
    "ligament": (0.35, 0.55, 0.80, 1.0),
    "cartilage": (0.45, 0.75, 0.75, 1.0),
    "attachment_hull": (1.00, 0.85, 0.05, 0.55),
    "tendon_hull": (0.55, 0.15, 0.85, 0.55),
    "generated_tendon_hull": (0.30, 0.80, 0.05, 0.45),
    "cut_hull": (0.10, 0.20, 0.90, 0.55),
    "fibres": (0.0, 0.20, 0.60, 1.0),  # blue, opposite the muscle's red: reads across it and on white
    "none": (0.6, 0.6, 0.6, 1.0),
}

#: (colour key, label) of preview.png's legend, in its order
LEGEND = (
    ("bone", "Bone"),
    ("muscle", "Muscle"),
    ("tendon", "Existing tendon"),
    ("generated_tendon", "Generated tendon"),
    ("attachment_hull", "Attachment hull"),
)

#: the legend entry of preview.png's fibre view, shown when there are fibres
FIBRES_LEGEND = ("fibres", "Fibres")

#: the face regions a surface is coloured by (``set_region_materials``)
REGION_KEYS = ("tendon", "generated_tendon")


def srgb(rgba):
    """A linear colour as 8-bit display values (what a PNG of it holds), RGB."""
    c = np.clip(np.asarray(rgba[:3], dtype=np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def material(key):
    name = f"Sinew {key.replace('_', ' ')}"
    mat = bpy.data.materials.get(name)
    if mat is None:
        rgba = COLOURS[key]
        mat = bpy.data.materials.new(name)
        mat.diffuse_color = rgba
        if mat.node_tree is None:  # Blender < 5.0 creates materials without nodes
            mat.use_nodes = True
        bsdf = mat.node_tree.nodes.get("Principled BSDF")
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = rgba
            bsdf.inputs["Alpha"].default_value = rgba[3]
            bsdf.inputs["Roughness"].default_value = 0.6
        if rgba[3] < 1.0:
            mat.surface_render_method = "BLENDED"
    return mat


def assign(obj, key):
    """Give ``obj`` the Sinew material ``key`` as its only material slot."""
    mesh = obj.data
    mat = material(key)
    if len(mesh.materials) == 0:
        mesh.materials.append(mat)
    else:
        mesh.materials[0] = mat
    obj.color = COLOURS[key]


def set_region_materials(obj, regions):
    """Colour faces by region: ``{key of REGION_KEYS: face indices}``; every other face gets the
    object's own material (slot 0). Slots are added as needed."""
    mesh = obj.data
    idx = np.zeros(len(mesh.polygons), dtype=np.int32)
    for key in REGION_KEYS:
        faces = np.asarray(regions.get(key, ()), dtype=np.int64)
        if not len(faces):
            continue
        mat = material(key)
        if mat.name not in mesh.materials:
            mesh.materials.append(mat)
        idx[faces] = list(mesh.materials).index(mat)
    mesh.polygons.foreach_set("material_index", idx)
    mesh.update()


def faces_within(faces, inside):
    """Indices of the faces whose three vertices are all ``inside`` (a vertex mask)."""
    return np.flatnonzero(np.asarray(inside)[np.asarray(faces, dtype=np.int64)].all(axis=1))
