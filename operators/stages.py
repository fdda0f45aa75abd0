"""One operator per pipeline stage, acting on the selected surfaces (paper Fig. 1 order)."""
import bpy

from ..addon import stages
from ..addon.properties import parameters_of
from ..addon.preferences import apply_temp_folder, preferences
from .common import NOTHING_SELECTED, finish_run, poll_surfaces, run_stage, selected_surfaces

#: said in every stage's tooltip: what a stage reads and what becomes of the modifiers
READS = (". Reads each object as the viewport shows it (modifiers and transform applied); where the stage "
         "replaces the mesh, those modifiers are removed")


class StageOperator:
    """An operator running one pipeline stage (``stage``) on the selected surfaces."""
    stage = None
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return poll_surfaces(cls, context, cls.stage)

    def execute(self, context):
        apply_temp_folder(context)
        return run_stage(self, context, self.stage)


class BackgroundStage(StageOperator):
    """A long stage as a modal operator: worker processes do the work while a timer polls them, the
    interface stays live, Esc kills the workers and changes nothing. Scripts (``execute``) block."""

    def invoke(self, context, event):
        objects = selected_surfaces(context, self.stage)
        if not objects:
            self.report({"ERROR"}, NOTHING_SELECTED)
            return {"CANCELLED"}
        scene = context.scene
        apply_temp_folder(context)
        self._task = stages.WorkerTask(self.stage, objects, scene, parameters_of(scene),
                                       workers=preferences(context).workers)
        if self._task.failures:
            self.report({"ERROR"}, next(iter(self._task.failures.values())) + "; nothing was changed")
            return {"CANCELLED"}
        self._task.start()
        wm = context.window_manager
        wm.progress_begin(0, len(self._task.jobs))
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        self.report({"INFO"}, f"{self.bl_label}: {len(self._task.jobs)} object(s) in the background; Esc cancels")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._task.cancel()
            self._end(context)
            self.report({"WARNING"}, f"{self.bl_label} cancelled; nothing was changed")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.window_manager.progress_update(self._task.finished_count)
        if not self._task.done:
            return {"PASS_THROUGH"}
        self._end(context)
        return finish_run(self, context, self._task.finish())

    def _end(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()


class SINEW_OT_build_hulls(StageOperator, bpy.types.Operator):
    """Turn the attachment and tendon vertex groups of the selected surfaces into grown convex hulls (paper 3.8)"""
    bl_idname = "sinew.build_hulls"
    bl_label = "Build Attachment Hulls"
    stage = "hulls"


class SINEW_OT_generate_tendons(BackgroundStage, bpy.types.Operator):
    """Extrude each selected muscle's bottom to its foot bone, tagged as tendon with an attachment (paper 3.4)"""
    bl_idname = "sinew.generate_tendons"
    bl_label = "Generate Missing Tendons"
    stage = "tendon"


class SINEW_OT_remove_self_intersections(BackgroundStage, bpy.types.Operator):
    """Repair the selected surfaces, remove their inverted folds and degenerate triangles (paper 3.5)"""
    bl_idname = "sinew.remove_self_intersections"
    bl_label = "Remove Self-Intersections"
    stage = "self_intersections"


class SINEW_OT_remove_overlaps(StageOperator, bpy.types.Operator):
    """Subtract a grown copy of each later selected object from each earlier one, bones last (paper 3.6)"""
    bl_idname = "sinew.remove_overlaps"
    bl_label = "Remove Overlaps"
    stage = "overlaps"


class SINEW_OT_tetrahedralize(BackgroundStage, bpy.types.Operator):
    """Tet-mesh each selected surface with its role's sizing into 'Tet Meshes' (paper 3.7, Table 1)"""
    bl_idname = "sinew.tetrahedralize"
    bl_label = "Tetrahedralize"
    stage = "tetmesh"


CLASSES = (SINEW_OT_build_hulls, SINEW_OT_generate_tendons, SINEW_OT_remove_self_intersections,
           SINEW_OT_remove_overlaps, SINEW_OT_tetrahedralize)
