"""A cut view of tet meshes: the tets on one side of a plane, so the inside of a volume mesh shows."""

import bpy
import numpy as np

from ..addon.adapters import appearance
from ..addon.pipeline import stages
from ..addon.adapters.meshdata import collection, new_mesh_object
from ..core.tetmesh import tet_boundary_faces
from .common import poll_object_mode

_AXES = {"X": 0, "Y": 1, "Z": 2}


class SINEW_OT_tet_cut_view(bpy.types.Operator):
    """Show the tets of the selected tet meshes on one side of a plane, in 'Tet Cut Views' (the mesh is hidden)"""

    bl_idname = "sinew.tet_cut_view"
    bl_label = "Cut View of Tets"
    bl_options = {"REGISTER", "UNDO"}

    axis: bpy.props.EnumProperty(name="Axis", default="Y", items=[(a, a, f"Cut across the {a} axis") for a in _AXES])
    position: bpy.props.FloatProperty(
        name="Position",
        default=0.5,
        min=0.0,
        max=1.0,
        subtype="FACTOR",
        description="Where the plane lies between the mesh's extremes",
    )

    @classmethod
    def poll(cls, context):
        if not poll_object_mode(cls, context):
            return False
        if not any(o.sinew.kind == "tet_mesh" for o in context.selected_objects):
            cls.poll_message_set("Select one or more tet meshes (Tetrahedralize makes them, in 'Tet Meshes')")
            return False
        return True

    def execute(self, context):
        scene = context.scene
        tet_objects = [o for o in context.selected_objects if o.sinew.kind == "tet_mesh"]
        if not tet_objects:
            self.report({"ERROR"}, "Select one or more tet meshes (made by Tetrahedralize)")
            return {"CANCELLED"}
        views = collection("Tet Cut Views", scene)
        for t in tet_objects:
            nodes, tets = stages.tet_arrays(t, scene)
            centre = nodes[tets].mean(axis=1)[:, _AXES[self.axis]]
            lo, hi = centre.min(), centre.max()
            keep = tets[centre <= lo + self.position * (hi - lo)]
            name = f"{t.name} cut"
            old = bpy.data.objects.get(name)
            if old is not None:
                bpy.data.objects.remove(old)
            if len(keep) == 0:
                continue
            view = new_mesh_object(name, scene, nodes, tet_boundary_faces(keep), views)
            view.sinew.kind = "tet_cut"
            view.sinew.muscle = t.sinew.muscle
            view.data["sinew_tets"] = keep.astype(np.int32).ravel()
            appearance.assign(view, t.sinew.role if t.sinew.role in appearance.COLOURS else "none")
            view.show_wire = True
            t.hide_set(True)
        self.report({"INFO"}, f"cut {len(tet_objects)} tet mesh(es) at {self.position:.0%} along {self.axis}")
        return {"FINISHED"}


CLASSES = (SINEW_OT_tet_cut_view,)
