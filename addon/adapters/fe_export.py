"""The FE model of a scene: tet-mesh objects + hull objects -> ``core.fe_model.FEModel`` -> files.

Node sets are computed here from the hulls (paper eq. 8), so the exported sets always match
the hull objects the user sees, even if a hull was edited after meshing.
"""

import numpy as np

from ...core import hulls as core_hulls
from ...core.errors import SinewError
from ...core.fe_model import FEModel, Part, configure
from ...core.fibres import fibre_lines
from ..pipeline import stages
from . import appearance
from .meshdata import collection, mm_per_unit
from .scene_import import superior_of


def tet_objects(scene, names=None):
    found = [t for t in scene.objects if t.sinew.kind == "tet_mesh" and (names is None or t.sinew.muscle in names)]
    return sorted(found, key=lambda t: t.sinew.muscle)


def model_of(scene, name, names=None):
    """``(FEModel, dropped)`` from the scene's tet meshes (of the surfaces ``names``, default all),
    not yet set up (:func:`build_model` does that).

    Attachments to bones that have no tet mesh (failed earlier, or not in the data) are dropped
    and returned as ``[(part, bone)]`` so the caller can report them."""
    parts = []
    for t in tet_objects(scene, names):
        surface = scene.objects.get(t.sinew.muscle)
        nodes, tets = stages.tet_arrays(t, scene)
        hulls = stages.hull_arrays(surface, scene) if surface is not None else {}
        sets = core_hulls.node_sets(nodes, hulls, min_nodes=core_hulls.MIN_ATTACHMENT_NODES) if hulls else {}
        parts.append(Part(t.sinew.muscle, t.sinew.role, nodes, tets, node_sets=sets))
    if not parts:
        raise SinewError("no tet meshes in the scene: run Tetrahedralize first", stage="export")
    return FEModel.with_superior(name, parts, superior_of(scene)).without_missing_bones()


def build_model(scene, name, names=None, params=None):
    """``(FEModel, dropped)`` of :func:`model_of`, set up by ``core.fe_model.configure`` with
    ``params`` (default: the scene's parameters): interfaces, fibres, the bone step (its record and
    warnings in ``model.setup``)."""
    model, dropped = model_of(scene, name, names)
    if params is None:
        from ..properties import parameters_of

        params = parameters_of(scene)
    configure(model, params)
    return model, dropped


def show_fibres(scene, model, count):
    """One edge-only object per muscle with fibres, ``<muscle> fibres``, in the collection
    ``Fibres`` (replacing what an earlier export put there): ``count`` lines each."""
    import bpy

    coll = collection("Fibres", scene)
    for obj in list(coll.objects):
        bpy.data.objects.remove(obj)
    scale = mm_per_unit(scene)
    made = []
    for part in model.parts:
        if part.fibres is None or count <= 0:
            continue
        lines = fibre_lines(part.nodes, part.tets, part.fibres, count=count)
        if not lines:
            continue
        verts = np.concatenate(lines) / scale
        # an edge from each vertex to the next, but from a line's last to the next line's first
        ends = np.cumsum([len(line) for line in lines]) - 1
        starts = np.setdiff1d(np.arange(len(verts) - 1), ends)
        edges = np.column_stack([starts, starts + 1])
        mesh = bpy.data.meshes.new(f"{part.name} fibres")
        # what Mesh.from_pydata(verts, edges, []) does, from arrays (its lists took seconds)
        mesh.vertices.add(len(verts))
        mesh.edges.add(len(edges))
        mesh.vertices.foreach_set("co", verts.astype(np.float32).ravel())
        mesh.edges.foreach_set("vertices", edges.astype(np.int32).ravel())
        mesh.shade_flat()
        mesh.update(calc_edges=False, calc_edges_loose=True)
        obj = bpy.data.objects.new(f"{part.name} fibres", mesh)
        obj.sinew.kind, obj.sinew.role, obj.sinew.muscle = "fibres", "none", part.name
        obj["sinew_kind"], obj["sinew_muscle"] = "fibres", part.name
        appearance.assign(obj, "fibres")
        coll.objects.link(obj)
        made.append(obj)
    return made
