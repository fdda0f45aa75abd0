"""The ``Sinew`` tab in the 3D viewport sidebar: the stages in pipeline order and the last report."""

import json

import bpy

from ..addon.pipeline.stages import STAGE_BY_NAME, STAGES
from ..core import parameters as core_parameters
from ..operators.common import stage_states


STATE_ICONS = {"done": "CHECKMARK", "failed": "CANCEL"}


def draw_parameters(layout, scene, stage):
    """The stage's parameters in Blender's style (label column, value column, no keyframe dots)."""
    props = scene.sinew.parameters
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column()
    section = None
    for p in core_parameters.PARAMETERS:
        if p.stage != stage:
            continue
        group = p.name.split("_")[0] if stage == "tetmesh" else None
        if group in ("muscle", "bone") and group != section:
            section = group
            col = layout.column()
            col.label(text="Soft Tissue" if group == "muscle" else "Bones")
        col.prop(props, p.name)


def draw_stage_state(layout, scene, stage):
    """Not run / done / failed, with the stage's last one-line report."""
    state = stage_states(scene).get(stage)
    if state is None:
        layout.label(text="Not run", icon="RADIOBUT_OFF")
        return
    col = layout.column(align=True)
    col.label(text=state["state"].capitalize(), icon=STATE_ICONS[state["state"]])
    col.label(text=state["message"])


class SinewPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Sinew"


class SINEW_PT_main(SinewPanel, bpy.types.Panel):
    bl_label = "Sinew"
    bl_idname = "SINEW_PT_main"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        row = layout.row(align=True)
        row.operator("sinew.import_dataset", icon="IMPORT")
        row.operator("sinew.add_phantom", text="Phantom", icon="OUTLINER_OB_ARMATURE")
        row.operator("sinew.export_fe_model", text="Export", icon="EXPORT")
        obj = context.active_object
        if obj is not None and obj.type == "MESH":
            box = layout.box()
            box.use_property_split = True
            box.use_property_decorate = False
            box.label(text=obj.name, icon="OBJECT_DATA")
            if obj.sinew.kind == "surface":
                box.prop(obj.sinew, "role")
                box.prop(obj.sinew, "tendon_towards")
            else:
                box.label(
                    text=f"{obj.sinew.bl_rna.properties['kind'].enum_items[obj.sinew.kind].name} "
                    f"of {obj.sinew.muscle}" + (f" on {obj.sinew.bone}" if obj.sinew.bone else "")
                )
            row = box.row(align=True)
            row.operator_menu_enum("sinew.set_role", "role", text="Set Role of Selected")
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        row = col.row(align=True)
        row.prop(scene.sinew, "superior")
        row.operator("sinew.detect_superior", text="", icon="EMPTY_SINGLE_ARROW")
        col.prop(scene.sinew, "keep_originals")
        draw_parameters(col, scene, "limits")
        # the stage order at a glance: each stage's state
        states = stage_states(scene)
        grid = layout.column(align=True)
        for number, stage in enumerate(STAGES, 1):
            state = states.get(stage.name, {}).get("state")
            grid.label(
                text=f"{number}. {stage.panel_label}: {state or 'not run'}", icon=STATE_ICONS.get(state, "RADIOBUT_OFF")
            )
        layout.operator("sinew.run_all", icon="PLAY")
        row = layout.row(align=True)
        row.operator("sinew.load_preset", text="Load", icon="FILEBROWSER")
        row.operator("sinew.save_preset", text="Save", icon="FILE_TICK")
        row.operator("sinew.reset_parameters", text="Defaults", icon="LOOP_BACK")


def _stage_panel(index, record):
    stage = record.name

    def draw(self, context):
        self.layout.operator(f"sinew.{record.operator}", icon=record.icon)
        if stage == "tetmesh":
            self.layout.operator("sinew.tet_cut_view", icon="MOD_BEVEL")
        draw_stage_state(self.layout.box(), context.scene, stage)
        if stage == "tendon":
            self.layout.prop_search(context.scene.sinew, "tendon_target", context.scene, "objects")
            draw_generated_tendons(self.layout, context.scene)
        draw_parameters(self.layout, context.scene, stage)

    # the first stage's panel is open, the others closed: the sidebar shows the order, not 27 fields
    return type(
        f"SINEW_PT_stage_{stage}",
        (SinewPanel, bpy.types.Panel),
        {
            "bl_label": f"{index + 1}. {record.panel_label}",
            "bl_idname": f"SINEW_PT_stage_{stage}",
            "bl_parent_id": "SINEW_PT_main",
            "bl_order": index,
            "bl_options": set() if index == 0 else {"DEFAULT_CLOSED"},
            "draw": draw,
        },
    )


def draw_generated_tendons(layout, scene):
    """Each generated tendon with its length and the gap left to its bone."""
    rows = [o for o in scene.objects if "sinew_tendon_length_mm" in o]
    if not rows:
        return
    col = layout.box().column(align=True)
    for o in rows:
        col.label(
            text=f"{o.name} → {o['sinew_tendon_target']}: {o['sinew_tendon_length_mm']:.1f} mm, "
            f"gap {o['sinew_tendon_gap_mm']:.1f} mm",
            icon="CON_TRACKTO",
        )


class SINEW_PT_report(SinewPanel, bpy.types.Panel):
    bl_label = "Report"
    bl_idname = "SINEW_PT_report"
    bl_parent_id = "SINEW_PT_main"
    bl_order = 100
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        text = context.scene.sinew.last_report
        if not text:
            self.layout.label(text="No stage run yet")
            return
        report = json.loads(text)
        col = self.layout.column(align=True)
        col.label(text=f"Stage: {report['stage']}")
        for name, record in report["objects"].items():
            col.label(text=f"{name}: {summarise(report['stage'], record)}")
        for warning in report.get("warnings", []):
            col.label(text=warning, icon="ERROR")


def summarise(stage, r):
    """One line per object for the report area (the stage record's summary)."""
    record = STAGE_BY_NAME.get(stage)
    if record is not None and record.summary is not None:
        return record.summary(r)
    return ", ".join(f"{k}={v}" for k, v in r.items() if isinstance(v, (int, float, str)))


CLASSES = (SINEW_PT_main, *(_stage_panel(i, stage) for i, stage in enumerate(STAGES)), SINEW_PT_report)
