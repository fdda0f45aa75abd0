"""The ``Sinew`` tab in the 3D viewport sidebar: stages in pipeline order and the last report."""
import json

import bpy

from ..core import parameters as core_parameters


def _draw_parameters(layout, scene, stage):
    props = scene.sinew.parameters
    col = layout.column(align=True)
    for p in core_parameters.PARAMETERS:
        if p.stage == stage:
            col.prop(props, p.name)


class SINEW_PT_main(bpy.types.Panel):
    bl_label = "Sinew"
    bl_idname = "SINEW_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Sinew"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        layout.operator("sinew.import_dataset", icon="IMPORT")
        obj = context.active_object
        if obj is not None and obj.type == "MESH":
            box = layout.box()
            box.label(text=obj.name, icon="OBJECT_DATA")
            box.prop(obj.sinew, "role")
            box.prop(obj.sinew, "tendon_towards")
        layout.prop(scene.sinew, "keep_originals")


class SINEW_PT_smooth(bpy.types.Panel):
    bl_label = "1. Smoothing"
    bl_parent_id = "SINEW_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Sinew"

    def draw(self, context):
        self.layout.operator("sinew.smooth_surfaces", icon="MOD_SMOOTH")
        _draw_parameters(self.layout, context.scene, "smooth")


class SINEW_PT_report(bpy.types.Panel):
    bl_label = "Report"
    bl_parent_id = "SINEW_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Sinew"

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


def summarise(stage, record):
    """One line per object for the report area."""
    if stage == "smooth":
        return (f"moved {record['moved_vertices']} vertices, max {record['max_displacement_mm']:.2f} mm, "
                f"volume {record['volume_change_percent']:+.2f} %")
    return ", ".join(f"{k}={v}" for k, v in record.items() if isinstance(v, (int, float, str)))


CLASSES = (SINEW_PT_main, SINEW_PT_smooth, SINEW_PT_report)
