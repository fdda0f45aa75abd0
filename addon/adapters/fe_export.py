"""The FE model of a scene: tet-mesh objects + hull objects -> ``core.fe_model.FEModel`` -> files.

Node sets are computed here from the hulls (paper eq. 8), so the exported sets always match
the hull objects the user sees, even if a hull was edited after meshing.
"""
from ...core import hulls as core_hulls
from ...core.errors import SinewError
from ...core.export_calculix import write_inp
from ...core.export_febio import write_feb
from ...core.export_vtu import write_vtu
from ...core.fe_model import FEModel, Part
from ..pipeline import stages
from .scene_import import superior_of

WRITERS = {"feb": write_feb, "inp": write_inp, "vtu": write_vtu}


def tet_objects(scene, names=None):
    found = [t for t in scene.objects if t.sinew.kind == "tet_mesh" and (names is None or t.sinew.muscle in names)]
    return sorted(found, key=lambda t: t.sinew.muscle)


def build_model(scene, name, names=None):
    """``(FEModel, dropped)`` from the scene's tet meshes (of the surfaces ``names``, default all).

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


def export(model, path, fmt):
    if fmt not in WRITERS:
        raise SinewError(f"unknown export format {fmt!r} (one of {', '.join(WRITERS)})", stage="export")
    return WRITERS[fmt](path, model)
