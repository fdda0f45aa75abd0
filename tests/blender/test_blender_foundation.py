import json

import bpy
import numpy as np
import pytest
from conftest import DATA, MODULE, REPO, SCENES, call, group_members, mesh_coordinates, viewport

from core.mesh import signed_volume

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"


def import_manifest(path):
    assert call(bpy.ops.sinew.import_dataset, filepath=str(path)) == {"FINISHED"}


def world_mm(obj, scene):
    m = np.array(obj.matrix_world)
    co = mesh_coordinates(obj)
    return (co @ m[:3, :3].T + m[:3, 3]) * scene.unit_settings.scale_length * 1000


def triangles(obj):
    loops = np.empty(len(obj.data.loops), dtype=np.int64)
    obj.data.loops.foreach_get("vertex_index", loops)
    return loops.reshape(-1, 3)


def test_registers_and_unregisters_twice(sinew):
    for _ in range(2):
        bpy.ops.preferences.addon_disable(module=MODULE)
        assert not hasattr(bpy.types.Scene, "sinew")
        assert "SINEW_PT_main" not in dir(bpy.types)
        bpy.ops.preferences.addon_enable(module=MODULE)
        assert hasattr(bpy.types.Scene, "sinew") and hasattr(bpy.types.Object, "sinew")
        assert "SINEW_PT_main" in dir(bpy.types)
        assert bpy.ops.sinew.smooth_surfaces.idname() == "SINEW_OT_smooth_surfaces"

    # one operator per stage record, registered under the record's name
    stages = sinew.addon.pipeline.stages
    assert [getattr(bpy.ops.sinew, s.operator).idname() for s in stages.STAGES] == [
        f"SINEW_OT_{s.operator}" for s in stages.STAGES
    ]


_OPERATORS_FIRST = """
import importlib.util, sys
import bpy
spec = importlib.util.spec_from_file_location("sinew", sys.argv[1] + "/__init__.py",
                                              submodule_search_locations=[sys.argv[1]])
sinew = importlib.util.module_from_spec(spec)
sys.modules["sinew"] = sinew
spec.loader.exec_module(sinew)
import sinew.operators, sinew.panels, sinew.addon
print(len(sinew.classes()))
"""


def test_operators_import_before_addon():
    """No import cycle between registration and what it registers: a fresh interpreter imports the
    operators (which use the addon's runner) first."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _OPERATORS_FIRST, str(REPO)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.split()[-1]) > 20


def test_import_real_manifest(scene):
    import_manifest(LOWER_LEG)
    doc = json.loads(LOWER_LEG.read_text())
    assert {o.name for o in scene.objects} == {o["name"] for o in doc["objects"]}
    for entry in doc["objects"]:
        obj = scene.objects[entry["name"]]
        assert obj.sinew.role == entry["role"]
        for att in entry.get("attachments", []):
            assert group_members(obj, "attachment:" + att["bone"]) == sorted(att["vertices"])
        assert obj.sinew.tendon_towards == entry.get("missing_tendon", {}).get("towards", "")
    # millimetres -> metres in a default scene: the tibia is 0.337 units long
    tibia = scene.objects["tibia_l"]
    assert tibia.dimensions.z == pytest.approx(0.337, abs=0.005)
    assert scene.sinew.superior == "+z"
    assert scene.unit_settings.length_unit == "MILLIMETERS"


def test_smooth_operator_volume_order_groups_and_undo(scene):
    import_manifest(LOWER_LEG)
    import_manifest(SCENES / "vhf_knee_l.json")
    names = ["soleus_l", "vastus_lateralis_l", "popliteus_l"]
    objs = [scene.objects[n] for n in names]
    before = {o.name: mesh_coordinates(o) for o in objs}
    groups = {o.name: {g.name: group_members(o, g.name) for g in o.vertex_groups} for o in objs}
    for o in scene.objects:
        o.select_set(o.name in names)
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    report = json.loads(scene.sinew.last_report)
    for o in objs:
        after = mesh_coordinates(o)
        assert after.shape == before[o.name].shape
        assert not np.allclose(after, before[o.name])
        # vertex order unchanged: each vertex moved by a few mm at most (mm = 1e-3 units here)
        assert np.linalg.norm(after - before[o.name], axis=1).max() < 5e-3
        assert {g.name: group_members(o, g.name) for g in o.vertex_groups} == groups[o.name]
        change = signed_volume(after, triangles(o)) / signed_volume(before[o.name], triangles(o)) - 1
        assert report["objects"][o.name]["volume_change_percent"] == pytest.approx(100 * change, abs=1e-3)
    assert abs(report["objects"]["soleus_l"]["volume_change_percent"]) < 0.5
    assert abs(report["objects"]["vastus_lateralis_l"]["volume_change_percent"]) < 0.5
    # the coarse popliteus: the λ|μ iterations shrink it by ~4 %, which smoothing gives back
    assert report["objects"]["popliteus_l"]["taubin_volume_change_percent"] < -2.0
    assert abs(report["objects"]["popliteus_l"]["volume_change_percent"]) < 1e-3
    assert not any(w.startswith("popliteus_l") for w in report.get("warnings", []))
    # originals kept hidden, once
    assert "soleus_l (original)" in bpy.data.collections["Originals"].objects
    with viewport():
        bpy.ops.ed.undo()
    for name in names:
        assert np.array_equal(mesh_coordinates(bpy.data.objects[name]), before[name])


def test_transforms_and_unit_scale_are_applied(scene, sinew):
    """A rotated, scaled, parented object in a millimetre scene reads the same world millimetres."""
    from importlib import import_module

    meshdata = import_module(MODULE + ".addon.adapters.meshdata")
    import_manifest(LOWER_LEG)
    obj = scene.objects["popliteus_l"]
    reference, faces, _ = meshdata.read_mesh(obj, scene)
    # same world geometry with a different frame: parent rotated, child counter-transformed
    parent = bpy.data.objects.new("frame", None)
    scene.collection.objects.link(parent)
    parent.rotation_euler = (0.3, -0.2, 1.1)
    parent.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    world = obj.matrix_world.copy()
    obj.parent = parent
    obj.matrix_world = world
    bpy.context.view_layer.update()
    assert not np.allclose(np.array(obj.matrix_basis), np.eye(4))
    again, _, _ = meshdata.read_mesh(obj, scene)
    assert np.allclose(again, reference, atol=1e-3)
    # a millimetre scene: 1 unit = 1 mm; reading is still in millimetres once the data are scaled
    scene.unit_settings.scale_length = 0.001
    parent.scale = (2000.0, 2000.0, 2000.0)
    bpy.context.view_layer.update()
    again, _, _ = meshdata.read_mesh(obj, scene)
    assert np.allclose(again, reference, rtol=1e-5, atol=1e-2)
    # smoothing through the operator equals core smoothing of the world coordinates
    from core.smooth import taubin_smooth

    expected, _ = taubin_smooth(reference, faces, iterations=10)
    scene.sinew.parameters.smooth_iterations = 10
    for o in scene.objects:
        o.select_set(o is obj)
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    result, _, _ = meshdata.read_mesh(obj, scene)
    assert np.allclose(result, expected, atol=1e-2)


def test_operator_without_selection_changes_nothing(scene):
    import_manifest(LOWER_LEG)
    for o in scene.objects:
        o.select_set(False)
    with pytest.raises(RuntimeError, match="Select one or more"):
        call(bpy.ops.sinew.smooth_surfaces)


def test_batch_command_on_real_manifest(sinew, tmp_path):
    from importlib import import_module

    cli = import_module(MODULE + ".addon.pipeline.cli")
    out = tmp_path / "run"
    assert cli.main(["run", str(LOWER_LEG), "--out", str(out), "--stages", "smooth"]) == 0
    report = json.loads((out / "report.json").read_text())
    doc = json.loads(LOWER_LEG.read_text())
    assert report["dataset"] == "vhf_lower_leg_l"
    assert set(report["objects"]) == {o["name"] for o in doc["objects"]}
    for name, entry in report["objects"].items():
        assert entry["status"] == "ok" and entry["error"] is None
        assert entry["surface"]["closed"] and entry["surface"]["vertices"] > 0
        assert (out / "surfaces" / f"{name}.ply").is_file()
        assert "volume_change_percent" in entry["stages"]["smooth"]
    assert abs(report["objects"]["soleus_l"]["stages"]["smooth"]["volume_change_percent"]) < 0.5
    # every object keeps its volume, the coarse popliteus too (the λ|μ iterations alone: ~-4 %)
    for entry in report["objects"].values():
        assert abs(entry["stages"]["smooth"]["volume_change_percent"]) < 1e-3
    assert report["objects"]["popliteus_l"]["stages"]["smooth"]["taubin_volume_change_percent"] < -2.0
    assert (out / "vhf_lower_leg_l.blend").is_file()
    assert report["timings_s"]["smooth"] > 0
    # an existing output folder is not clobbered without --force
    assert cli.main(["run", str(LOWER_LEG), "--out", str(out)]) == 2
    assert json.loads((out / "report.json").read_text()) == report


def test_batch_reports_bad_objects_and_goes_on(sinew, tmp_path):
    from importlib import import_module

    cli = import_module(MODULE + ".addon.pipeline.cli")
    (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    manifest = {
        "format": "sinew-dataset/1",
        "name": "bad",
        "units": "mm",
        "superior": "+z",
        "objects": [
            {"name": "popliteus_l", "role": "muscle", "surface": str(DATA / "popliteus_l.ply")},
            {"name": "ghost", "role": "muscle", "surface": "missing.ply"},
            {"name": "skin", "role": "skin", "surface": str(DATA / "popliteus_l.ply")},
            {
                "name": "far",
                "role": "muscle",
                "surface": str(DATA / "popliteus_l.ply"),
                "attachments": [{"bone": "tibia_l", "vertices": [0, 5000]}],
            },
            {"name": "quads", "role": "muscle", "surface": "quad.obj"},
        ],
    }
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(manifest))
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--stages", "smooth"]) == 1
    report = json.loads((out / "report.json").read_text())
    assert report["objects"]["popliteus_l"]["status"] == "ok"
    for name in ("ghost", "skin", "far", "quads"):
        entry = report["objects"][name]
        assert entry["status"] == "failed" and name in entry["error"] and "import" in entry["error"]
    assert (out / "surfaces" / "popliteus_l.ply").is_file()


def test_cohort_of_manifests_runs_each_in_its_own_process(sinew, tmp_path):
    from importlib import import_module

    cli = import_module(MODULE + ".addon.pipeline.cli")
    sources = []
    for name in ("subject_a", "subject_b"):
        manifest = {
            "format": "sinew-dataset/1",
            "name": name,
            "units": "mm",
            "superior": "+z",
            "objects": [{"name": "popliteus_l", "role": "muscle", "surface": str(DATA / "popliteus_l.ply")}],
        }
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(manifest))
        sources.append(str(path))
    out = tmp_path / "cohort"
    assert cli.main(["run", *sources, "--out", str(out), "--stages", "smooth", "--jobs", "2"]) == 0
    for name in ("subject_a", "subject_b"):
        report = json.loads((out / name / "report.json").read_text())
        assert report["dataset"] == name and report["objects"]["popliteus_l"]["status"] == "ok"
    # one task of a job array: the same command with --task-index runs only that source
    array = tmp_path / "array"
    assert cli.main(["run", *sources, "--out", str(array), "--stages", "smooth", "--task-index", "2"]) == 0
    assert [p.name for p in array.iterdir()] == ["subject_b"]
    assert json.loads((array / "subject_b" / "report.json").read_text())["dataset"] == "subject_b"
    assert cli.main(["run", *sources, "--out", str(array), "--task-index", "3"]) == 2


def test_superior_axis_from_the_tibia(scene):
    import_manifest(LOWER_LEG)
    scene.sinew.superior = "-y"
    bpy.context.view_layer.objects.active = scene.objects["tibia_l"]
    assert call(bpy.ops.sinew.detect_superior) == {"FINISHED"}
    assert scene.sinew.superior == "+z"


def test_open_surface_fails_clearly_unless_holes_are_closed(scene):
    import bmesh

    import_manifest(LOWER_LEG)
    obj = scene.objects["popliteus_l"]
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=list(bm.verts[100].link_faces), context="FACES_ONLY")  # one simple hole
    bm.to_mesh(obj.data)
    bm.free()
    for o in scene.objects:
        o.select_set(o is obj)
    before = mesh_coordinates(obj)
    scene.sinew.parameters.close_holes = False
    with pytest.raises(RuntimeError, match="popliteus_l.*(open|boundary|hole)"):
        call(bpy.ops.sinew.remove_self_intersections)
    assert np.array_equal(mesh_coordinates(obj), before)
    scene.sinew.parameters.close_holes = True  # the default
    assert call(bpy.ops.sinew.remove_self_intersections) == {"FINISHED"}
    assert json.loads(scene.sinew.last_report)["objects"]["popliteus_l"]["holes_closed"] >= 1
    loops = np.empty(len(obj.data.loops), dtype=np.int64)
    obj.data.loops.foreach_get("vertex_index", loops)
    from core.mesh import topology

    assert topology(loops.reshape(-1, 3)).closed


def test_every_icon_the_interface_draws_exists(sinew):
    """Panels are not drawn in the background bpy module, so a bad icon name would only show up
    in a user's Blender (as a TypeError in the panel): check the names against Blender's list."""
    import re
    from pathlib import Path

    root = Path(sinew.__file__).parent
    used = {stage.icon for stage in sinew.addon.pipeline.stages.STAGES}
    for path in list((root / "panels").glob("*.py")) + list((root / "operators").glob("*.py")):
        used |= set(re.findall(r'icon="([A-Z0-9_]+)"', path.read_text()))
    icons = set(bpy.types.UILayout.bl_rna.functions["operator"].parameters["icon"].enum_items.keys())
    assert len(used) > 10 and used <= icons, used - icons


def test_roles_and_parameter_presets(scene, tmp_path):
    import_manifest(LOWER_LEG)
    for o in scene.objects:
        o.select_set(o.name in ("popliteus_l", "soleus_l"))
    assert call(bpy.ops.sinew.set_role, role="tendon") == {"FINISHED"}
    assert {scene.objects[n].sinew.role for n in ("popliteus_l", "soleus_l")} == {"tendon"}
    assert scene.objects["tibia_l"].sinew.role == "bone"
    params = scene.sinew.parameters
    params.smooth_iterations, params.tet_backend, params.close_holes = 250, "tetwild", False
    preset = tmp_path / "preset.toml"
    assert call(bpy.ops.sinew.save_preset, filepath=str(preset)) == {"FINISHED"}
    assert "smooth_iterations = 250" in preset.read_text()
    assert call(bpy.ops.sinew.reset_parameters) == {"FINISHED"}
    assert (params.smooth_iterations, params.tet_backend, params.close_holes) == (1000, "auto", True)
    assert call(bpy.ops.sinew.load_preset, filepath=str(preset)) == {"FINISHED"}
    assert (params.smooth_iterations, params.tet_backend, params.close_holes) == (250, "tetwild", False)
    # the same file drives the batch run
    from importlib import import_module

    assert import_module(MODULE + ".core.parameters").load_toml(preset)["smooth_iterations"] == 250
    preset.write_text("[smooth]\nsmooth_iterations = -5\n")
    with pytest.raises(RuntimeError, match="smooth_iterations"):
        call(bpy.ops.sinew.load_preset, filepath=str(preset))
    assert params.smooth_iterations == 250
