"""Colours that make the model readable at a glance (as the paper's Fig. 6).

Muscles red, bones ivory and semi-transparent, tendons purple, attachment hulls yellow.
Materials use the viewport colour (Solid/Workbench) and a Principled BSDF (Cycles/EEVEE).
"""
import bpy

COLOURS = {  # RGBA, linear
    "muscle": (0.70, 0.12, 0.10, 1.0),
    "bone": (0.85, 0.80, 0.68, 0.35),
    "tendon": (0.50, 0.20, 0.75, 1.0),
    "ligament": (0.35, 0.55, 0.80, 1.0),
    "cartilage": (0.45, 0.75, 0.75, 1.0),
    "attachment_hull": (1.00, 0.85, 0.05, 0.55),
    "tendon_hull": (0.55, 0.15, 0.85, 0.55),
    "cut_hull": (0.10, 0.75, 0.95, 0.55),
    "tet_mesh": (0.30, 0.60, 0.35, 1.0),
    "none": (0.6, 0.6, 0.6, 1.0),
}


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


def add_face_material(obj, key, face_indices):
    """Put ``key``'s material on the given faces (e.g. generated tendon faces)."""
    import numpy as np
    mesh = obj.data
    mat = material(key)
    if mat.name not in mesh.materials:
        mesh.materials.append(mat)
    slot = list(mesh.materials).index(mat)
    idx = np.zeros(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("material_index", idx)
    idx[np.asarray(face_indices, dtype=np.int64)] = slot
    mesh.polygons.foreach_set("material_index", idx)
