import bpy

from .stages import BackgroundStage


class SINEW_OT_smooth_surfaces(BackgroundStage, bpy.types.Operator):
    """Taubin-smooth the selected surfaces (paper 3.3); vertex order is kept. Runs in the background:
    Esc cancels"""
    bl_idname = "sinew.smooth_surfaces"
    bl_label = "Smooth Surfaces"
    stage = "smooth"


CLASSES = (SINEW_OT_smooth_surfaces,)
