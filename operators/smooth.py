import bpy

from .stages import StageOperator


class SINEW_OT_smooth_surfaces(StageOperator, bpy.types.Operator):
    """Taubin-smooth the selected surfaces (paper 3.3); vertex order is kept"""
    bl_idname = "sinew.smooth_surfaces"
    bl_label = "Smooth Surfaces"
    stage = "smooth"


CLASSES = (SINEW_OT_smooth_surfaces,)
