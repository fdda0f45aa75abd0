"""What every stage operator does: selected surfaces -> ``stages.compute`` -> apply or cancel.

Also the ``poll`` checks shared by the operators: each says why an operator is greyed out
(``poll_message_set``, shown in the button's tooltip and raised by ``bpy.ops`` calls).
"""

import json

from ..addon.pipeline import stages
from ..addon.preferences import preferences
from ..addon.properties import parameters_of

NOTHING_SELECTED = "Select one or more Sinew surface objects (mesh objects with a role)"
NO_MESH_SELECTED = "The selection holds no mesh object: select the surface meshes to process"
NOT_OBJECT_MODE = "Switch to Object Mode first (the stages read and replace whole meshes)"
NO_ROLE = (
    "None of the selected surfaces has a role: set bone, muscle, tendon, ligament or cartilage (Set Role of Selected)"
)


def selected_surfaces(context, stage=None):
    """The selected Sinew surfaces; with ``stage``, those it runs on (Generate Missing Tendons: the
    ones with a bone to grow a tendon to, as Run All and the batch do)."""
    surfaces = [o for o in context.selected_objects if o.type == "MESH" and o.sinew.kind == "surface"]
    return surfaces if stage is None else [o for o in surfaces if stages.stage_of(stage).applies_to(o, context.scene)]


def poll_object_mode(cls, context):
    if context.mode != "OBJECT":
        cls.poll_message_set(NOT_OBJECT_MODE)
        return False
    return True


def poll_surfaces(cls, context, stage=None):
    """True when the selection holds a surface the stage can run on, else False with the reason."""
    if not poll_object_mode(cls, context):
        return False
    selected = context.selected_objects
    if not selected:
        cls.poll_message_set(NOTHING_SELECTED)
        return False
    if not any(o.type == "MESH" for o in selected):
        cls.poll_message_set(NO_MESH_SELECTED)
        return False
    surfaces = selected_surfaces(context)
    if not surfaces:
        cls.poll_message_set(
            "The selected meshes are Sinew results (hulls, tet meshes, originals), not "
            "surfaces: select the surface objects"
        )
        return False
    if stage is None:
        return True
    stage = stages.stage_of(stage)
    if stage.needs_role and all(o.sinew.role == "none" for o in surfaces):
        cls.poll_message_set(NO_ROLE)
        return False
    if not any(stage.applies_to(o, context.scene) for o in surfaces):
        cls.poll_message_set(stage.not_applicable)
        return False
    return True


def run_stage(operator, context, stage, objects=None):
    """Run ``stage`` on the selected surfaces; nothing changes unless every object succeeds."""
    scene = context.scene
    objects = selected_surfaces(context, stage) if objects is None else objects
    if not objects:
        operator.report({"ERROR"}, NOTHING_SELECTED)
        return {"CANCELLED"}
    params = parameters_of(scene)
    expected = stages.stage_of(stage).expected_seconds(objects, params)
    if expected is not None and expected > 30:  # shown in the status bar and the info log
        operator.report({"INFO"}, f"{stage}: about {expected:.0f} s expected for {len(objects)} object(s)")
    wm = context.window_manager
    wm.progress_begin(0, len(objects))
    try:
        run = stages.compute(
            stage,
            objects,
            scene,
            params,
            workers=preferences(context).workers,
            progress=lambda i, n, running=None, work=None: wm.progress_update(i if work is None else n * work),
        )
    finally:
        wm.progress_end()
    return finish_run(operator, context, run)


def progress_status(label, task):
    """The status bar's line while a background stage runs: ``Smooth Surfaces: 3/11 done,
    soleus_l 40 %`` (the objects in the workers, with their own progress where the stage has it)."""
    running = ", ".join(
        f"{name} {100 * x:.0f} %" if task.record.reports_progress else name for name, x in task.running.items()
    )
    return f"{label}: {task.finished_count}/{len(task.jobs)} done" + (f", {running}" if running else "")


def set_stage_state(scene, stage, state, message):
    """Record a stage's state (``done`` / ``failed``) and its one-line report for the panel."""
    states = json.loads(scene.sinew.stage_states or "{}")
    states[stage] = {"state": state, "message": message}
    scene.sinew.stage_states = json.dumps(states)


def stage_states(scene):
    """``{stage: {"state": "done" | "failed", "message": ...}}``; a stage not in it has not run."""
    return json.loads(scene.sinew.stage_states or "{}")


def finish_run(operator, context, run):
    """Apply a stage's outcomes if every object succeeded, else report and change nothing."""
    scene = context.scene
    stage = run.stage
    if run.failures:
        first = next(iter(run.failures.values()))
        more = f" (and {len(run.failures) - 1} more)" if len(run.failures) > 1 else ""
        operator.report({"ERROR"}, f"{first}{more}; nothing was changed")
        set_stage_state(scene, stage, "failed", f"{first}{more}")
        return {"CANCELLED"}
    for outcome in run.outcomes:
        outcome.apply(scene, stage)
    scene.sinew.last_report = json.dumps(
        {"stage": stage, "objects": run.records(), "warnings": run.warnings()}, default=float
    )
    for warning in run.warnings():
        operator.report({"WARNING"}, warning)
    done = f"{len(run.outcomes)} object(s) done in {run.seconds:.1f} s"
    set_stage_state(scene, stage, "done", done + (f", {len(run.warnings())} warning(s)" if run.warnings() else ""))
    operator.report({"INFO"}, f"{stage}: {done}")
    return {"FINISHED"}
