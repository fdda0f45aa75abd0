import bpy
from bpy_extras.io_utils import ExportHelper

from ..addon.adapters import fe_export
from ..addon.properties import parameters_of
from ..core.errors import SinewError
from ..core.export_files import write_file


class SINEW_OT_export_fe_model(bpy.types.Operator, ExportHelper):
    """Export the tet meshes of the scene as one FE model: FEBio .feb, Abaqus/CalculiX .inp or VTK .vtu"""

    bl_idname = "sinew.export_fe_model"
    bl_label = "Export FE Model"

    filename_ext = ".feb"
    filter_glob: bpy.props.StringProperty(default="*.feb;*.inp;*.vtu", options={"HIDDEN"})
    file_format: bpy.props.EnumProperty(
        name="Format",
        default="feb",
        items=[
            ("feb", "FEBio (.feb)", "FEBio 4.0: rigid bones, neo-Hookean soft tissue, attachments bound"),
            (
                "inp",
                "Abaqus/CalculiX (.inp)",
                "C3D4 elements, fixed bones and attachments, gravity step; for CalculiX or Abaqus by the "
                "export parameter .inp flavour",
            ),
            ("vtu", "VTK (.vtu)", "All tet meshes for ParaView, with object/role cell data"),
        ],
    )
    # set by a collection exporter (Collection properties > Exporters): only that collection's model
    collection: bpy.props.StringProperty(name="Collection", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        if not any(o.sinew.kind == "tet_mesh" for o in context.scene.objects):
            cls.poll_message_set("The scene has no tet mesh to export: run Tetrahedralize first")
            return False
        return True

    def check(self, context):
        self.filename_ext = "." + self.file_format
        return super().check(context)

    def execute(self, context):
        scene = context.scene
        names = None
        if self.collection:
            coll = bpy.data.collections.get(self.collection)
            members = list(coll.all_objects) if coll is not None else []
            names = {o.sinew.muscle for o in members if o.sinew.kind == "tet_mesh"} | {
                o.name for o in members if o.sinew.kind == "surface"
            }
            if not names:
                self.report({"ERROR"}, f"collection {self.collection!r} holds no Sinew surface or tet mesh")
                return {"CANCELLED"}
        try:
            params = parameters_of(scene)
            model, dropped = fe_export.build_model(scene, self.collection or scene.name, names, params)
            result = write_file(model, self.filepath, self.file_format, params["inp_flavour"])
        except SinewError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        for part, bone in dropped:
            self.report({"WARNING"}, f"{part}: attachment to {bone} dropped (no tet mesh of {bone})")
        for name, reason in result.left_out.items():
            self.report({"WARNING"}, f"{name} left out: {reason}")
        self.report({"INFO"}, f"wrote {result.nodes} nodes, {result.elements} elements to {self.filepath}")
        return {"FINISHED"}


def menu_export(self, context):
    self.layout.operator(SINEW_OT_export_fe_model.bl_idname, text="Sinew FE Model (.feb/.inp/.vtu)")


CLASSES = (SINEW_OT_export_fe_model,)
