import bpy
from bpy_extras.io_utils import ImportHelper

from ..addon.scene_import import import_dataset
from ..core.dataset import load_manifest
from ..core.errors import SinewError


class SINEW_OT_import_dataset(bpy.types.Operator, ImportHelper):
    """Import a sinew-dataset/1 manifest: surfaces with roles, attachments and tendons"""
    bl_idname = "sinew.import_dataset"
    bl_label = "Import Sinew Dataset"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context):
        try:
            dataset = load_manifest(self.filepath)
        except SinewError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if not dataset.objects:
            self.report({"ERROR"}, f"{dataset.name}: no object could be loaded; "
                        + "; ".join(dataset.problems.values()))
            return {"CANCELLED"}
        objects = import_dataset(dataset, context.scene)
        for problem in dataset.problems.values():
            self.report({"WARNING"}, problem)
        for obj in context.selected_objects:
            obj.select_set(False)
        for obj in objects:
            obj.select_set(True)
        context.view_layer.objects.active = objects[0]
        self.report({"INFO"}, f"{dataset.name}: imported {len(objects)} object(s), "
                    f"{len(dataset.problems)} skipped")
        return {"FINISHED"}


class SINEW_OT_add_phantom(bpy.types.Operator):
    """Add Sinew's procedural lower-leg phantom: three bones, three muscles with noise, an overlap,
    a self-intersecting fold and a missing tendon (the demo's input)"""
    bl_idname = "sinew.add_phantom"
    bl_label = "Add Phantom"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..core.phantom import make_phantom
        objects = import_dataset(make_phantom(), context.scene)
        for obj in context.selected_objects:
            obj.select_set(False)
        for obj in objects:
            obj.select_set(True)
        context.view_layer.objects.active = objects[0]
        self.report({"INFO"}, f"added the phantom: {len(objects)} objects")
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(SINEW_OT_import_dataset.bl_idname, text="Sinew Dataset (.json)")


CLASSES = (SINEW_OT_import_dataset, SINEW_OT_add_phantom)
