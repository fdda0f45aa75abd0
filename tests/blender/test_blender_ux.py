"""The interface as a user meets it: poll reasons, tooltips, the panel's properties, stage states,
the preferences, dropping files on the viewport, and stages reading the evaluated mesh."""
import json
from importlib import import_module

import bpy
import numpy as np
import pytest
from conftest import MODULE, SCENES, call, mesh_coordinates, select, viewport

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"


def addon(name):
    return import_module(f"{MODULE}.{name}")


def sinew_operators():
    return [getattr(bpy.ops.sinew, name) for name in dir(bpy.ops.sinew)]


def cube(scene, name="cube", size=20.0, role="muscle"):
    """A closed triangulated cube of ``size`` mm, a Sinew surface with ``role``."""
    import bmesh
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=size / (scene.unit_settings.scale_length * 1000))
    bmesh.ops.triangulate(bm, faces=bm.faces)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(obj)
    obj.sinew.role = role
    return obj


def test_every_operator_has_a_one_line_tooltip(sinew):
    operators = sinew_operators()
    assert len(operators) >= 14
    for op in operators:
        text = op.get_rna_type().description
        assert text and "\n" not in text and "    " not in text, (op.idname(), text)
    smooth = bpy.ops.sinew.smooth_surfaces.get_rna_type().description
    assert "modifiers" in smooth and "Esc" in smooth


def test_poll_says_why_an_operator_is_greyed_out(scene):
    stage_ops = [bpy.ops.sinew.smooth_surfaces, bpy.ops.sinew.build_hulls, bpy.ops.sinew.generate_tendons,
                 bpy.ops.sinew.remove_self_intersections, bpy.ops.sinew.remove_overlaps,
                 bpy.ops.sinew.tetrahedralize, bpy.ops.sinew.run_all]
    with viewport():
        for op in stage_ops + [bpy.ops.sinew.set_role]:
            assert not op.poll()
    for op in stage_ops:
        with pytest.raises(RuntimeError, match="Select one or more Sinew surface objects"):
            call(op)
    empty = bpy.data.objects.new("an empty", None)
    scene.collection.objects.link(empty)
    select(scene, ["an empty"])
    for op in (bpy.ops.sinew.smooth_surfaces, bpy.ops.sinew.set_role):
        with pytest.raises(RuntimeError, match="holds no mesh object"):
            call(op)
    with pytest.raises(RuntimeError, match="Make the tibia .* the active object"):
        call(bpy.ops.sinew.detect_superior)
    with pytest.raises(RuntimeError, match="Select one or more tet meshes"):
        call(bpy.ops.sinew.tet_cut_view)
    with pytest.raises(RuntimeError, match="no tet mesh to export"):
        call(bpy.ops.sinew.export_fe_model, filepath="/nonexistent/x.feb")
    box = cube(scene, role="none")
    hull = cube(scene, "a hull")
    hull.sinew.kind = "attachment_hull"
    select(scene, ["a hull"])
    with pytest.raises(RuntimeError, match="Sinew results"):
        call(bpy.ops.sinew.smooth_surfaces)
    select(scene, [box.name])
    for op in (bpy.ops.sinew.tetrahedralize, bpy.ops.sinew.remove_overlaps):
        with pytest.raises(RuntimeError, match="has a role"):
            call(op)
    with viewport():  # smoothing needs no role, and now polls
        assert bpy.ops.sinew.smooth_surfaces.poll()
        bpy.context.view_layer.objects.active = box
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            assert not bpy.ops.sinew.smooth_surfaces.poll()
            with pytest.raises(RuntimeError, match="Object Mode"):
                bpy.ops.sinew.smooth_surfaces()
        finally:
            bpy.ops.object.mode_set(mode="OBJECT")


def test_parameters_show_their_units_and_panels_start_closed(sinew):
    props = bpy.types.Scene.bl_rna.properties["sinew"].fixed_type.properties["parameters"].fixed_type.properties
    assert props["tendon_row_spacing"].name == "Row spacing (mm)"
    assert props["min_piece_volume"].name == "Min piece volume (mm³)"
    assert props["tendon_theta"].name == "Bottom angle θ (°)"
    assert props["smooth_volume_warning"].subtype == "PERCENTAGE"
    assert props["smooth_lambda"].name == "λ"
    stage_panels = [getattr(bpy.types, f"SINEW_PT_stage_{spec[3]}") for spec in sinew.panels.STAGE_PANELS]
    assert "DEFAULT_CLOSED" not in stage_panels[0].bl_options
    assert all("DEFAULT_CLOSED" in p.bl_options for p in stage_panels[1:])


def test_stage_state_done_and_failed_with_its_report(scene):
    common = addon("operators.common")
    box = cube(scene)
    scene.sinew.parameters.smooth_iterations = 5
    select(scene, [box.name])
    assert common.stage_states(scene) == {}
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    state = common.stage_states(scene)["smooth"]
    assert state["state"] == "done" and state["message"].startswith("1 object(s) done in ")
    box.sinew.tendon_towards = "no_such_bone"
    with pytest.raises(RuntimeError, match="no_such_bone"):
        call(bpy.ops.sinew.generate_tendons)
    state = common.stage_states(scene)["tendon"]
    assert state["state"] == "failed" and "no_such_bone" in state["message"]
    assert "hulls" not in common.stage_states(scene)
