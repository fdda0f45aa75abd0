"""Roles, Run All and parameter presets."""

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..addon.pipeline import stages
from ..addon.properties import ROLE_ITEMS, parameters_of, set_parameters
from ..core import parameters as core_parameters
from ..core.errors import SinewError
from ..addon.preferences import apply_temp_folder, preferences
from .common import (
    NO_MESH_SELECTED,
    NOTHING_SELECTED,
    finish_run,
    poll_object_mode,
    poll_surfaces,
    progress_status,
    run_stage,
    selected_surfaces,
)


class SINEW_OT_set_role(bpy.types.Operator):
    """Set the anatomical role of all selected mesh objects"""

    bl_idname = "sinew.set_role"
    bl_label = "Set Role"
    bl_options = {"REGISTER", "UNDO"}

    role: bpy.props.EnumProperty(name="Role", items=ROLE_ITEMS, default="muscle")

    @classmethod
    def poll(cls, context):
        if not poll_object_mode(cls, context):
            return False
        if not any(o.type == "MESH" for o in context.selected_objects):
            cls.poll_message_set(NO_MESH_SELECTED)
            return False
        return True

    def execute(self, context):
        objects = selected_surfaces(context)
        if not objects:
            self.report({"ERROR"}, "Select one or more mesh objects")
            return {"CANCELLED"}
        for obj in objects:
            obj.sinew.role = self.role
        self.report({"INFO"}, f"{len(objects)} object(s) are now {self.role}")
        return {"FINISHED"}


class SINEW_OT_run_all(bpy.types.Operator):
    """Run every stage in order on the selected surfaces, in the background (Esc stops); stops at a failed stage"""

    bl_idname = "sinew.run_all"
    bl_label = "Run All"
    bl_options = {"REGISTER", "UNDO"}
    bl_description = (
        __doc__ + "; the stages before it stay applied (one undo step). Tendons only where a "
        "target is set. Reads each object with its modifiers and transform"
    )

    @classmethod
    def poll(cls, context):
        return poll_surfaces(cls, context)

    def execute(self, context):
        if not self._begin(context):
            return {"CANCELLED"}
        try:
            while (result := self._step(context)) is None:
                self._task.wait(0.1)
        finally:
            self._close()
        return result

    def invoke(self, context, event):
        if not self._begin(context):
            return {"CANCELLED"}
        result = self._step(context)
        if result is not None:
            self._close()
            return result
        wm = context.window_manager
        wm.progress_begin(0, len(stages.STAGES))
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        self.report({"INFO"}, "Run All in the background; Esc stops it")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            stage = self._task.stage
            self._task.cancel()
            self._end_modal(context)
            if not self._done:
                self.report({"WARNING"}, f"Run All cancelled during {stage}; nothing was changed")
                return {"CANCELLED"}
            self.report(
                {"WARNING"},
                f"Run All cancelled during {stage}; {', '.join(self._done)} stayed applied (undo reverts them)",
            )
            return {"FINISHED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        task = self._task
        context.window_manager.progress_update(len(self._done) + (task.work_done if task is not None else 0.0))
        if task is not None:
            context.workspace.status_text_set(f"Run All, {progress_status(task.stage, task)}")
        result = self._step(context)
        if result is None:
            return {"PASS_THROUGH"}
        self._end_modal(context)
        return result

    def _begin(self, context):
        from ..core.workers import Worker

        self._objects = selected_surfaces(context)
        if not self._objects:
            self.report({"ERROR"}, NOTHING_SELECTED)
            return False
        # one set of worker processes for all stages: each interpreter starts once
        apply_temp_folder(context)
        self._processes = [Worker() for _ in range(max(1, preferences(context).workers))]
        self._todo = iter(stages.STAGES)
        self._done, self._task = [], None
        return True

    def _step(self, context):
        """Advance the pipeline: None while a background stage runs, else the operator's result."""
        scene = context.scene
        if self._task is not None:
            if not self._task.done:
                return None
            task, self._task = self._task, None
            if finish_run(self, context, task.finish()) != {"FINISHED"}:
                return self._stopped(task.stage)
            self._done.append(task.stage)
        for record in self._todo:
            stage = record.name
            todo = [o for o in self._objects if record.applies_to(o, scene)]
            if not todo:
                continue
            if record.in_workers:
                task = stages.WorkerTask(stage, todo, scene, parameters_of(scene), processes=self._processes)
                if task.failures:
                    self.report({"ERROR"}, next(iter(task.failures.values())) + "; nothing was changed")
                    return self._stopped(stage)
                self._task = task.start()
                return None
            if run_stage(self, context, stage, todo) != {"FINISHED"}:
                return self._stopped(stage)
            self._done.append(stage)
        self.report({"INFO"}, f"Run All: {', '.join(self._done)} done")
        return {"FINISHED"}

    def _stopped(self, stage):
        if not self._done:
            return {"CANCELLED"}  # nothing changed yet
        self.report(
            {"ERROR"}, f"Run All stopped at {stage}; {', '.join(self._done)} stayed applied (undo reverts them)"
        )
        return {"FINISHED"}

    def _end_modal(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        self._close()

    def _close(self):
        for process in self._processes:
            process.close()


class SINEW_OT_detect_superior(bpy.types.Operator):
    """Set the scene's superior axis from the active tibia: its long axis, towards its wider end (the plateau)"""

    bl_idname = "sinew.detect_superior"
    bl_label = "Superior from Tibia"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not poll_object_mode(cls, context):
            return False
        obj = context.active_object
        if obj is None or obj.type != "MESH":
            cls.poll_message_set("Make the tibia (a mesh) the active object")
            return False
        return True

    def execute(self, context):
        import numpy as np
        from ..addon.adapters.meshdata import read_mesh
        from ..addon.adapters.scene_import import axis_name
        from ..core.tendons import superior_from_tibia

        obj = context.active_object
        try:
            vertices, _, _ = read_mesh(obj, context.scene)
            axis = superior_from_tibia(vertices)
        except SinewError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        name = axis_name(axis)
        angle = float(np.degrees(np.arccos(min(1.0, abs(axis).max()))))
        context.scene.sinew.superior = name
        self.report({"INFO"}, f"superior set to {name} from {obj.name} (its axis is {angle:.1f}° from {name})")
        return {"FINISHED"}


class SINEW_OT_save_preset(bpy.types.Operator, ExportHelper):
    """Save the pipeline parameters to a TOML preset (also accepted by `sinew run --params`)"""

    bl_idname = "sinew.save_preset"
    bl_label = "Save Parameters"
    filename_ext = ".toml"
    filter_glob: bpy.props.StringProperty(default="*.toml", options={"HIDDEN"})

    def execute(self, context):
        core_parameters.save_toml(self.filepath, parameters_of(context.scene))
        self.report({"INFO"}, f"saved parameters to {self.filepath}")
        return {"FINISHED"}


class SINEW_OT_load_preset(bpy.types.Operator, ImportHelper):
    """Load pipeline parameters from a TOML preset"""

    bl_idname = "sinew.load_preset"
    bl_label = "Load Parameters"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".toml"
    filter_glob: bpy.props.StringProperty(default="*.toml", options={"HIDDEN"})

    def execute(self, context):
        try:
            values = core_parameters.load_toml(self.filepath)
        except SinewError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        set_parameters(context.scene, values)
        self.report({"INFO"}, f"loaded parameters from {self.filepath}")
        return {"FINISHED"}


class SINEW_OT_reset_parameters(bpy.types.Operator):
    """Reset every pipeline parameter to the paper's defaults (Appendix B, Table 1)"""

    bl_idname = "sinew.reset_parameters"
    bl_label = "Reset to Defaults"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        set_parameters(context.scene, core_parameters.defaults())
        return {"FINISHED"}


CLASSES = (
    SINEW_OT_set_role,
    SINEW_OT_run_all,
    SINEW_OT_detect_superior,
    SINEW_OT_save_preset,
    SINEW_OT_load_preset,
    SINEW_OT_reset_parameters,
)
