"""What every stage operator does: selected surfaces -> ``stages.compute`` -> apply or cancel."""
import json

from ..addon import stages
from ..addon.properties import parameters_of


NOTHING_SELECTED = "Select one or more Sinew surface objects (mesh objects with a role)"


def selected_surfaces(context):
    return [o for o in context.selected_objects if o.type == "MESH" and o.sinew.kind == "surface"]


def run_stage(operator, context, stage, objects=None):
    """Run ``stage`` on the selected surfaces; nothing changes unless every object succeeds."""
    scene = context.scene
    objects = selected_surfaces(context) if objects is None else objects
    if not objects:
        operator.report({"ERROR"}, NOTHING_SELECTED)
        return {"CANCELLED"}
    params = parameters_of(scene)
    expected = stages.expected_seconds(stage, objects, params)
    if expected is not None and expected > 30:  # shown in the status bar and the info log
        operator.report({"INFO"}, f"{stage}: about {expected:.0f} s expected for {len(objects)} object(s)")
    wm = context.window_manager
    wm.progress_begin(0, len(objects))
    try:
        run = stages.compute(stage, objects, scene, params, workers=scene.sinew.workers,
                             progress=lambda i, n: wm.progress_update(i))
    finally:
        wm.progress_end()
    return finish_run(operator, context, run)


def finish_run(operator, context, run):
    """Apply a stage's outcomes if every object succeeded, else report and change nothing."""
    scene = context.scene
    stage = run.stage
    if run.failures:
        first = next(iter(run.failures.values()))
        more = f" (and {len(run.failures) - 1} more)" if len(run.failures) > 1 else ""
        operator.report({"ERROR"}, f"{first}{more}; nothing was changed")
        return {"CANCELLED"}
    for outcome in run.outcomes:
        outcome.apply(scene, stage)
    scene.sinew.last_report = json.dumps({"stage": stage, "objects": run.records(), "warnings": run.warnings()},
                                         default=float)
    for warning in run.warnings():
        operator.report({"WARNING"}, warning)
    operator.report({"INFO"}, f"{stage}: {len(run.outcomes)} object(s) done")
    return {"FINISHED"}
