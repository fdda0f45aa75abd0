"""Drag and drop onto the 3D viewport (Blender 4.1+ FileHandlers), and the FE model as a collection
exporter (Blender 4.2+: Collection properties > Exporters), where this Blender has them."""

import bpy

from .dataset_import import SINEW_OT_import_dataset, SINEW_OT_import_segmentation, SINEW_OT_import_surfaces
from .export import SINEW_OT_export_fe_model


class DropsOnViewport:
    """Files dropped elsewhere (the outliner, a text editor) are not Sinew's to take."""

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


class SINEW_FH_dataset(DropsOnViewport, bpy.types.FileHandler):
    bl_idname = "SINEW_FH_dataset"
    bl_label = "Sinew Dataset"
    bl_import_operator = SINEW_OT_import_dataset.bl_idname
    bl_file_extensions = ".json"


class SINEW_FH_surfaces(DropsOnViewport, bpy.types.FileHandler):
    bl_idname = "SINEW_FH_surfaces"
    bl_label = "Sinew Surfaces"
    bl_import_operator = SINEW_OT_import_surfaces.bl_idname
    bl_file_extensions = ".ply;.stl;.obj;.off"


class SINEW_FH_segmentation(DropsOnViewport, bpy.types.FileHandler):
    bl_idname = "SINEW_FH_segmentation"
    bl_label = "Sinew Segmentation"
    bl_import_operator = SINEW_OT_import_segmentation.bl_idname
    bl_file_extensions = ".nii;.gz;.nrrd"


#: collection exporters came with Blender 4.2's FileHandler.bl_export_operator
HAS_COLLECTION_EXPORTERS = "bl_export_operator" in bpy.types.FileHandler.bl_rna.properties
CLASSES = (SINEW_FH_dataset, SINEW_FH_surfaces, SINEW_FH_segmentation)
if HAS_COLLECTION_EXPORTERS:

    class SINEW_FH_fe_model(bpy.types.FileHandler):
        bl_idname = "SINEW_FH_fe_model"
        bl_label = "Sinew FE Model"
        bl_export_operator = SINEW_OT_export_fe_model.bl_idname
        bl_file_extensions = ".feb;.inp;.vtu"

    CLASSES += (SINEW_FH_fe_model,)
