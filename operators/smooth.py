import bpy

from .stages import BackgroundStage


class SINEW_OT_smooth_surfaces(BackgroundStage, bpy.types.Operator):
    """Taubin-smooth the selected surfaces, keeping their vertex order (paper 3.3)"""
    bl_idname = "sinew.smooth_surfaces"
    bl_label = "Smooth Surfaces"
    stage = "smooth"


CLASSES = (SINEW_OT_smooth_surfaces,)
