import bpy

from .common import run_stage


class SINEW_OT_smooth_surfaces(bpy.types.Operator):
    """Taubin-smooth the selected surfaces (paper 3.3); vertex order is kept"""
    bl_idname = "sinew.smooth_surfaces"
    bl_label = "Smooth Surfaces"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        return run_stage(self, context, "smooth")


CLASSES = (SINEW_OT_smooth_surfaces,)
