"""One operator per pipeline stage (``addon.pipeline.stages.STAGES``), acting on the selected surfaces."""

import bpy

from ..addon.pipeline import stages
from ..addon.properties import parameters_of
from ..addon.preferences import apply_temp_folder, preferences
from .common import NOTHING_SELECTED, finish_run, poll_surfaces, progress_status, run_stage, selected_surfaces

#: said in every stage's tooltip: what a stage reads and what becomes of the modifiers
READS = (
    ". Reads each object as the viewport shows it (modifiers and transform applied); where the stage "
    "replaces the mesh, those modifiers are removed"
)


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
        self._task = stages.WorkerTask(
            self.stage, objects, scene, parameters_of(scene), workers=preferences(context).workers
        )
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
        context.window_manager.progress_update(len(self._task.jobs) * self._task.work_done)
        context.workspace.status_text_set(progress_status(self.bl_label, self._task))
        if not self._task.done:
            return {"PASS_THROUGH"}
        self._end(context)
        return finish_run(self, context, self._task.finish())

    def _end(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)


def stage_operator(stage):
    """The operator of one :class:`stages.Stage` record: ``sinew.<operator>``, in the background
    (modal, Esc cancels) where the stage runs in worker processes."""
    base = BackgroundStage if stage.in_workers else StageOperator
    return type(
        f"SINEW_OT_{stage.operator}",
        (base, bpy.types.Operator),
        {
            "__doc__": stage.description,
            "bl_idname": f"sinew.{stage.operator}",
            "bl_label": stage.label,
            "stage": stage.name,
        },
    )


#: one operator per stage, in pipeline order (also this module's SINEW_OT_<operator> names)
CLASSES = tuple(stage_operator(stage) for stage in stages.STAGES)
globals().update({cls.__name__: cls for cls in CLASSES})
