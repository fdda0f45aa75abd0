import bpy
from bpy_extras.io_utils import ImportHelper

from ..addon.properties import ROLE_ITEMS
from ..addon.adapters.scene_import import import_dataset, renamed
from ..core.dataset import ROLES, Dataset, SurfaceObject, load_manifest, parse_axis
from ..core.errors import SinewError
from ..core.mesh import as_surface
from ..core.surface_io import read_surface
from .common import poll_object_mode


def select_only(context, objects):
    """Make the imported objects the selection, the first one active (ready for the stages)."""
    for obj in context.selected_objects:
        obj.select_set(False)
    for obj in objects:
        obj.select_set(True)
    context.view_layer.objects.active = objects[0]


def dropped_paths(operator):
    """The files of a drop or a multiple selection (``directory`` + ``files``), else ``filepath``."""
    from pathlib import Path

    return [Path(operator.directory) / f.name for f in operator.files if f.name] or [Path(operator.filepath)]


class SINEW_OT_import_dataset(bpy.types.Operator, ImportHelper):
    """Import sinew-dataset/1 manifests (.json): surfaces with roles, attachments and tendons"""

    bl_idname = "sinew.import_dataset"
    bl_label = "Import Sinew Dataset"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})
    files: bpy.props.CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        return poll_object_mode(cls, context)

    def invoke(self, context, event):
        if self.directory or self.properties.is_property_set("filepath"):  # dropped: nothing to ask
            return self.execute(context)
        return super().invoke(context, event)

    def execute(self, context):
        imported = []
        for path in dropped_paths(self):
            try:
                dataset = load_manifest(path)
            except SinewError as err:
                self.report({"ERROR"}, str(err))
                continue
            if not dataset.objects:
                self.report(
                    {"ERROR"}, f"{dataset.name}: no object could be loaded; " + "; ".join(dataset.problems.values())
                )
                continue
            objects = import_dataset(dataset, context.scene)
            for problem in dataset.problems.values():
                self.report({"WARNING"}, problem)
            if renamed(objects):
                self.report({"WARNING"}, renamed(objects))
            imported += objects
            self.report({"INFO"}, f"{dataset.name}: imported {len(objects)} object(s), {len(dataset.problems)} skipped")
        if not imported:
            return {"CANCELLED"}
        select_only(context, imported)
        return {"FINISHED"}


class SINEW_OT_add_phantom(bpy.types.Operator):
    """Add the demo's lower-leg phantom: 3 bones, 3 noisy muscles, an overlap, a fold and a missing tendon"""

    bl_idname = "sinew.add_phantom"
    bl_label = "Add Phantom"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return poll_object_mode(cls, context)

    def execute(self, context):
        from ..core.phantom import make_phantom

        objects = import_dataset(make_phantom(), context.scene)
        select_only(context, objects)
        self.report({"INFO"}, f"added the phantom: {len(objects)} objects")
        return {"FINISHED"}


class SINEW_OT_import_surfaces(bpy.types.Operator, ImportHelper):
    """Import PLY/OBJ/STL/OFF triangle surfaces as Sinew objects with a role, keeping the files' vertex order"""

    bl_idname = "sinew.import_surfaces"
    bl_label = "Import Surfaces"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.ply;*.obj;*.stl;*.off", options={"HIDDEN"})
    files: bpy.props.CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    role: bpy.props.EnumProperty(name="Role", items=[r for r in ROLE_ITEMS if r[0] in ROLES], default="muscle")
    units: bpy.props.EnumProperty(
        name="File Units",
        default="mm",
        items=[("mm", "Millimetres", ""), ("cm", "Centimetres", ""), ("m", "Metres", "")],
    )

    @classmethod
    def poll(cls, context):
        return poll_object_mode(cls, context)

    def invoke(self, context, event):
        if self.directory or self.properties.is_property_set("filepath"):  # dropped: ask role and units
            return self.invoke_popup(context)
        return super().invoke(context, event)

    def execute(self, context):
        import os
        from pathlib import Path

        scale = {"mm": 1.0, "cm": 10.0, "m": 1000.0}[self.units]
        paths = dropped_paths(self)
        items = []
        try:  # read every file before creating anything: one bad file changes nothing
            for path in paths:
                name = Path(os.path.basename(path)).stem
                v, f = read_surface(path, name=name)
                v, f = as_surface(v * scale, f, name=name, stage="import")
                items.append(SurfaceObject(name, self.role, v, f))
        except SinewError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        objects = import_dataset(
            Dataset("Surfaces", parse_axis(context.scene.sinew.superior), items),
            context.scene,
            collection_name="Surfaces",
        )
        if renamed(objects):
            self.report({"WARNING"}, renamed(objects))
        select_only(context, objects)
        self.report({"INFO"}, f"imported {len(objects)} surface(s) as {self.role}")
        return {"FINISHED"}


class SINEW_OT_import_segmentation(bpy.types.Operator, ImportHelper):
    """Import a label map (NIfTI, 3D Slicer .seg.nrrd): one object per label, with role and attachments"""

    bl_idname = "sinew.import_segmentation"
    bl_label = "Import Segmentation"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.nii;*.nii.gz;*.nrrd", options={"HIDDEN"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})

    def execute(self, context):
        from ..addon.properties import parameters_of
        from ..core.dataset import output_names
        from ..core.labelmap import load_labelmap_dataset

        try:
            dataset = load_labelmap_dataset(self.filepath, params=parameters_of(context.scene)).dataset
        except SinewError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if not dataset.objects:
            self.report(
                {"ERROR"}, f"{dataset.name}: no structure could be extracted; " + "; ".join(dataset.problems.values())
            )
            return {"CANCELLED"}
        objects = import_dataset(dataset.renamed(output_names(dataset.names)), context.scene)
        for problem in dataset.problems.values():
            self.report({"WARNING"}, problem)
        select_only(context, objects)
        self.report({"INFO"}, f"{dataset.name}: {len(objects)} structure(s) imported, {len(dataset.problems)} skipped")
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(SINEW_OT_import_dataset.bl_idname, text="Sinew Dataset (.json)")
    self.layout.operator(SINEW_OT_import_surfaces.bl_idname, text="Sinew Surfaces (.ply/.obj/.stl/.off)")
    self.layout.operator(SINEW_OT_import_segmentation.bl_idname, text="Segmentation (.nii.gz/.seg.nrrd)")


CLASSES = (SINEW_OT_import_dataset, SINEW_OT_add_phantom, SINEW_OT_import_surfaces, SINEW_OT_import_segmentation)
