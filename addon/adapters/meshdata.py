"""Blender meshes <-> ``core`` arrays, in millimetres and world space.

Units: ``core`` works in millimetres. One Blender unit is ``scene.unit_settings.scale_length``
metres, so a coordinate in Blender units times ``mm_per_unit(scene)`` is millimetres. Import
divides by it (a default metre scene gets real-size objects: a 400 mm tibia is 0.4 units);
a scene set up with scale 0.001 keeps the millimetre numbers as they are.
Object transforms (parents included) are applied on read (``matrix_world``) and undone on
write, so objects keep their transforms and nothing assumes identity matrices.

Modifiers: the stages read what the viewport shows, the evaluated mesh (a Remesh or Smooth the
user added is part of the input). A stage that replaces the surface first makes the evaluated mesh
the object's data and removes the modifiers it applied (``apply_modifiers``), in the stage's undo
step, and says so; otherwise they would apply a second time on top of the result.
"""

from contextlib import contextmanager

import bpy
import numpy as np

from ...core.dataset import ATTACHMENT_PREFIX, TENDON_GROUP  # noqa: F401  (the stages import them from here)
from ...core.errors import SinewError
from ...core.mesh import to_local, to_world_mm
from ...core.repair import CUT_PREFIX  # noqa: F401  (caps where the scan's field of view cut a structure)


def mm_per_unit(scene):
    return scene.unit_settings.scale_length * 1000.0


def _matrix(obj):
    return np.array(obj.matrix_world, dtype=np.float64)


def active_modifiers(obj):
    """Names of the modifiers the viewport shows on ``obj`` (those the stages read through)."""
    return [m.name for m in obj.modifiers if m.show_viewport]


@contextmanager
def source_mesh(obj, evaluated=True):
    """The mesh the stages read: the evaluated one (modifiers applied) where ``obj`` has active
    modifiers, else ``obj.data`` itself (no copy)."""
    if not (evaluated and active_modifiers(obj)):
        yield obj.data
        return
    shown = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    try:
        yield shown.to_mesh()
    finally:
        shown.to_mesh_clear()


def apply_modifiers(obj):
    """Make the evaluated mesh ``obj``'s data and remove the modifiers; their names (none: nothing done)."""
    applied = active_modifiers(obj)
    if not applied:
        return []
    depsgraph = bpy.context.evaluated_depsgraph_get()
    baked = bpy.data.meshes.new_from_object(
        obj.evaluated_get(depsgraph), preserve_all_data_layers=True, depsgraph=depsgraph
    )
    old = obj.data
    obj.data = baked
    baked.name = old.name
    if old.users == 0:
        bpy.data.meshes.remove(old)
    obj.modifiers.clear()  # the hidden ones too: they were not part of what the stage read
    return applied


def read_mesh(obj, scene, *, evaluated=True):
    """World-space ``(vertices mm (n,3), triangles (m,3), triangulated polygon count)`` of the
    evaluated mesh (``evaluated=False``: of ``obj.data``, as for tet meshes whose tets index it).

    Quads and n-gons are triangulated (Blender's loop triangles); the count is reported.
    """
    if obj.type != "MESH":
        raise SinewError(f"is a {obj.type.lower()}, not a mesh", obj=obj.name)
    with source_mesh(obj, evaluated) as mesh:
        return _read(obj, scene, mesh)


# Bulk access in Blender's own types (float32 coordinates, int32 indices) is a copy; any other
# buffer type goes element by element: the coordinates of 22k vertices as float64 took 2.9 ms,
# as float32 0.8 ms. The face corners' vertices go through the ``.corner_vert`` attribute (Blender
# 3.6 and later): 0.05 ms for 132k corners, against 9-12 ms through ``mesh.loops``.
CORNER_VERTICES = ".corner_vert"


def _coordinates(mesh):
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def _corners(mesh):
    """``(data, property)`` that hold each face corner's vertex: the ``.corner_vert``
    attribute, or in a Blender without it ``mesh.loops`` (the same numbers, one corner at a time)."""
    attribute = mesh.attributes.get(CORNER_VERTICES)
    if attribute is not None and attribute.domain == "CORNER":
        return attribute.data, "value"
    return mesh.loops, "vertex_index"


def _corner_vertices(mesh):
    """The vertex of each face corner (int64), in the mesh's corner order."""
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    data, name = _corners(mesh)
    data.foreach_get(name, corners)
    return corners.astype(np.int64)


def _read(obj, scene, mesh):
    co = _coordinates(mesh)
    if len(mesh.loops) == 3 * len(mesh.polygons):  # every face has 3 corners or more: all triangles
        tris = _corner_vertices(mesh).reshape(-1, 3)
        triangulated = 0
    else:
        sizes = np.empty(len(mesh.polygons), dtype=np.int32)
        mesh.polygons.foreach_get("loop_total", sizes)
        mesh.calc_loop_triangles()
        tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tris)
        tris = tris.reshape(-1, 3).astype(np.int64)
        triangulated = int((sizes > 3).sum())
    return _world_mm(obj, scene, co), tris, triangulated


def _world_mm(obj, scene, co):
    return to_world_mm(co, _matrix(obj), mm_per_unit(scene))


def stored_frame(obj, scene):
    """``(matrix, mm per unit)`` of ``obj``: what :func:`core.mesh.as_stored` needs to give the
    coordinates the scene will hand back for a surface written to ``obj``."""
    return _matrix(obj), mm_per_unit(scene)


def read_vertices(obj, scene):
    """``read_mesh(obj, scene, evaluated=False)[0]`` without reading the faces: world-space
    millimetre vertices of ``obj.data``."""
    return _world_mm(obj, scene, _coordinates(obj.data))


def write_coordinates(obj, scene, vertices_mm):
    """Same topology, new positions: keeps vertex groups, materials, UVs."""
    mesh = obj.data
    if len(vertices_mm) != len(mesh.vertices):
        raise SinewError("vertex count changed; cannot write coordinates in place", obj=obj.name)
    local = _to_local(obj, scene, vertices_mm)
    mesh.vertices.foreach_set("co", local.astype(np.float32).ravel())
    mesh.update()


def _to_local(obj, scene, vertices_mm):
    return to_local(vertices_mm, _matrix(obj), mm_per_unit(scene))


def fill_mesh(mesh, vertices_local, faces):
    """Replace a mesh's geometry with triangles, vectorised."""
    mesh.clear_geometry()
    v = np.ascontiguousarray(vertices_local, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.int32)
    mesh.vertices.add(len(v))
    mesh.vertices.foreach_set("co", v.ravel())
    mesh.loops.add(f.size)
    data, name = _corners(mesh)
    data.foreach_set(name, f.ravel())
    mesh.polygons.add(len(f))
    # a face's corners run from its start to the next face's (Blender 4.0 on: no sizes to set)
    mesh.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    mesh.validate(verbose=False)


def write_mesh(obj, scene, vertices_mm, faces):
    """New topology in the object's own frame. Vertex groups are emptied: callers re-derive them."""
    fill_mesh(obj.data, _to_local(obj, scene, vertices_mm), faces)


def new_mesh_object(name, scene, vertices_mm, faces, collection):
    """A mesh object with identity transform holding world-space millimetre data."""
    mesh = bpy.data.meshes.new(name)
    fill_mesh(mesh, np.asarray(vertices_mm) / mm_per_unit(scene), faces)
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    return obj


def vertex_groups(obj):
    """``{group name: int64 vertex indices}`` for Sinew's groups (attachments, tendon, cuts)."""
    wanted = {
        g.index: g.name
        for g in obj.vertex_groups
        if g.name.startswith((ATTACHMENT_PREFIX, CUT_PREFIX)) or g.name == TENDON_GROUP
    }
    members = {name: [] for name in wanted.values()}
    if not wanted:
        return {}
    with source_mesh(obj) as mesh:  # the vertices read_mesh reads
        for v in mesh.vertices:  # Blender exposes memberships only per vertex
            for g in v.groups:
                name = wanted.get(g.group)
                if name is not None and g.weight > 0:
                    members[name].append(v.index)
    return {name: np.asarray(idx, dtype=np.int64) for name, idx in members.items()}


def set_vertex_group(obj, name, indices):
    group = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
    group.remove(list(range(len(obj.data.vertices))))
    idx = np.asarray(indices, dtype=np.int64)
    if len(idx):
        group.add(idx.tolist(), 1.0, "REPLACE")
    return group


def collection(name, scene, *, hidden=False):
    coll = bpy.data.collections.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
        scene.collection.children.link(coll)
        if hidden:
            coll.hide_viewport = True
            coll.hide_render = True
    return coll


def keep_original(obj, scene, stage):
    """Hidden copy of ``obj`` in the 'Originals' collection, once per object (the first input)."""
    originals = collection("Originals", scene, hidden=True)
    name = f"{obj.name} (original)"
    if name in originals.objects:
        return originals.objects[name]
    copy = obj.copy()
    copy.data = obj.data.copy()
    copy.name = name
    copy.sinew.kind = "original"
    copy.parent = None
    copy.matrix_world = obj.matrix_world
    originals.objects.link(copy)
    copy["sinew_original_of"] = obj.name
    copy["sinew_stage"] = stage
    return copy
