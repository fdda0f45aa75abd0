"""The interface as a user meets it: poll reasons, tooltips, the panel's properties, stage states,
the preferences, dropping files on the viewport, and stages reading the evaluated mesh."""

import json
from importlib import import_module

import bpy
import numpy as np
import pytest
from conftest import DATA, MODULE, SCENES, call, select, viewport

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
    stage_ops = [
        bpy.ops.sinew.smooth_surfaces,
        bpy.ops.sinew.build_hulls,
        bpy.ops.sinew.generate_tendons,
        bpy.ops.sinew.remove_self_intersections,
        bpy.ops.sinew.remove_overlaps,
        bpy.ops.sinew.tetrahedralize,
        bpy.ops.sinew.run_all,
    ]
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
    with pytest.raises(RuntimeError, match="No selected muscle has a bone to grow a tendon to"):
        call(bpy.ops.sinew.generate_tendons)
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
    stage_panels = [getattr(bpy.types, f"SINEW_PT_stage_{stage.name}") for stage in sinew.addon.pipeline.stages.STAGES]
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


def test_preferences_hold_the_machine_settings(scene, sinew, tmp_path):
    prefs = bpy.context.preferences.addons[MODULE].preferences
    preferences = addon("addon.preferences")
    assert preferences.PACKAGE == MODULE
    import os

    assert prefs.workers == max(1, os.cpu_count() - 1) and prefs.mesher == "auto"
    assert not hasattr(scene.sinew, "workers")  # a machine setting, not the model's
    prefs.temp_folder = str(tmp_path)
    prefs.mesher = "tetwild"
    try:
        preferences.apply_temp_folder()
        import tempfile

        assert tempfile.gettempdir() == str(tmp_path)
        worker = import_module(MODULE + ".core.workers").Worker()
        try:
            worker._start()  # the worker's exchange folder lands in the chosen folder
            assert os.path.dirname(worker._job) == str(tmp_path)
        finally:
            worker.close()
        assert preferences.mesher_for("auto") == "tetwild" and preferences.mesher_for("gmsh") == "gmsh"
    finally:
        prefs.temp_folder, prefs.mesher = "", "auto"
        preferences.apply_temp_folder()
    assert tempfile.gettempdir() != str(tmp_path)


def test_dropping_a_manifest_and_surfaces_on_the_viewport(scene):
    dataset, surfaces = bpy.types.SINEW_FH_dataset, bpy.types.SINEW_FH_surfaces
    assert dataset.bl_import_operator == "sinew.import_dataset"
    assert surfaces.bl_import_operator == "sinew.import_surfaces"
    assert dataset.bl_file_extensions == ".json"
    assert set(surfaces.bl_file_extensions.split(";")) == {".ply", ".stl", ".obj", ".off"}
    with viewport():
        assert dataset.poll_drop(bpy.context) and surfaces.poll_drop(bpy.context)
    win = bpy.context.window_manager.windows[0]
    outliner = next(a for a in win.screen.areas if a.type == "OUTLINER")
    with bpy.context.temp_override(window=win, screen=win.screen, area=outliner):
        assert not dataset.poll_drop(bpy.context)  # dropped on the outliner: not Sinew's
    # a drop calls the import operator with the folder and the file names
    assert call(bpy.ops.sinew.import_dataset, directory=str(SCENES), files=[{"name": LOWER_LEG.name}]) == {"FINISHED"}
    doc = json.loads(LOWER_LEG.read_text())
    assert {o.name for o in scene.objects} == {o["name"] for o in doc["objects"]}
    assert {o.name for o in bpy.context.selected_objects} == {o["name"] for o in doc["objects"]}
    with viewport():  # invoked as the drop does: no file browser, no question
        assert bpy.ops.sinew.import_dataset(
            "INVOKE_DEFAULT", directory=str(SCENES), files=[{"name": "vhf_knee_l.json"}]
        ) == {"FINISHED"}
    assert "vastus_lateralis_l" in scene.objects
    # a surface set, two files at once, with the role chosen in the drop's dialog
    folder = DATA
    names = sorted(p.name for p in folder.glob("*.ply"))[:2]
    assert call(
        bpy.ops.sinew.import_surfaces, directory=str(folder), files=[{"name": n} for n in names], role="bone"
    ) == {"FINISHED"}
    for n in names:
        obj = scene.objects[n.rsplit(".", 1)[0]]
        assert obj.sinew.role == "bone" and len(obj.data.polygons) > 100


@pytest.mark.skipif(
    "bl_export_operator" not in bpy.types.FileHandler.bl_rna.properties, reason="collection exporters need Blender 4.2+"
)
def test_fe_model_is_a_collection_exporter(scene, tmp_path):
    """Collection properties > Exporters > Sinew FE Model: the exporter keeps its own format and
    exports only the collection's model."""
    coll = bpy.data.collections.new("Leg")
    scene.collection.children.link(coll)
    with viewport(), bpy.context.temp_override(collection=coll):
        assert bpy.ops.collection.exporter_add(name="SINEW_FH_fe_model") == {"FINISHED"}
    exporter = coll.exporters[0]
    assert exporter.export_properties.file_format == "feb"
    exporter.export_properties.file_format = "inp"
    box = cube(scene)
    tets = cube(scene, "cube tets")
    tets.sinew.kind, tets.sinew.muscle = "tet_mesh", box.name  # the scene has a model to export
    with pytest.raises(RuntimeError, match="collection 'Leg' holds no Sinew surface or tet mesh"):
        call(bpy.ops.sinew.export_fe_model, filepath=str(tmp_path / "leg.inp"), collection="Leg")
    assert not (tmp_path / "leg.inp").exists()


def test_stages_read_the_evaluated_mesh_and_apply_its_modifiers(scene):
    """A Subdivision modifier the user added is part of the input: smoothing works on the subdivided
    surface, which becomes the object's mesh, and the modifier goes (one undo step brings it back)."""
    from core.smooth import taubin_smooth

    meshdata = addon("addon.adapters.meshdata")
    box = cube(scene)
    box.location = (0.05, 0.0, 0.0)  # the world transform is applied too (50 mm along x)
    raw_vertices = len(box.data.vertices)
    box.modifiers.new("Subdivision", "SUBSURF").levels = 1
    bpy.context.view_layer.update()
    shown, faces, _ = meshdata.read_mesh(box, scene)
    assert len(shown) > raw_vertices and shown[:, 0].min() > 35.0
    expected, _ = taubin_smooth(shown, faces, iterations=3)
    scene.sinew.parameters.smooth_iterations = 3
    select(scene, [box.name])
    bpy.ops.ed.undo_push(message="cube with a modifier")
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    assert len(box.data.vertices) == len(shown) and not box.modifiers
    result, _, _ = meshdata.read_mesh(box, scene)
    assert np.allclose(result, expected, atol=1e-3)
    report = json.loads(scene.sinew.last_report)
    assert report["objects"]["cube"]["modifiers_applied"] == ["Subdivision"]
    assert any("modifiers applied and removed" in w and "Subdivision" in w for w in report["warnings"])
    with viewport():
        bpy.ops.ed.undo()
    scene = bpy.context.scene  # undo reloads the scene
    box = scene.objects["cube"]
    select(scene, [box.name])
    assert [m.name for m in box.modifiers] == ["Subdivision"] and len(box.data.vertices) == raw_vertices
    # a stage that only adds objects reads the evaluated mesh and leaves the modifier alone
    box.vertex_groups.new(name="attachment:bone").add(list(range(raw_vertices)), 1.0, "REPLACE")
    assert call(bpy.ops.sinew.build_hulls) == {"FINISHED"}
    assert [m.name for m in box.modifiers] == ["Subdivision"]
    hull = next(o for o in scene.objects if o.sinew.kind == "attachment_hull")
    hull_vertices, _, _ = meshdata.read_mesh(hull, scene)
    assert hull_vertices[:, 0].max() == pytest.approx(shown[:, 0].max() + 0.5, abs=0.3)


def test_batch_shows_the_progress_within_one_long_smoothing(tmp_path):
    """One muscle that smooths for seconds (soleus cut to 1.8 M triangles by trimesh, 10000
    iterations: at 455k triangles the stage took 3.1 s on a fast machine, one line of progress
    after the first 2 s): the terminal shows its own progress while it runs, rising tenths with
    the time so far and the time left, not only the line of its end."""
    import re
    import subprocess
    import sys

    import trimesh
    from conftest import REPO

    from core.surface_io import read_surface, write_ply

    v, f = read_surface(DATA / "soleus_l.ply")
    for _ in range(3):
        v, f = trimesh.remesh.subdivide(v, f)
    write_ply(tmp_path / "soleus_l.ply", v, f)
    manifest = tmp_path / "one.json"
    manifest.write_text(
        json.dumps(
            {
                "format": "sinew-dataset/1",
                "name": "one",
                "units": "mm",
                "superior": "+z",
                "objects": [{"name": "soleus_l", "role": "muscle", "surface": "soleus_l.ply"}],
            }
        )
    )
    params = tmp_path / "params.toml"
    params.write_text("[smooth]\nsmooth_iterations = 10000\n")
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, str(REPO / "tools" / "run_in_bpy.py"), "run", str(manifest), "--out", str(out)]
        + ["--stages", "smooth", "--params", str(params), "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    terminal = done.stdout.splitlines()
    announced = rf"\[sinew\] smooth: 1 object\(s\), {len(f)} triangles, expected about \d+ s"
    assert any(re.match(announced, line) for line in terminal), terminal
    within = [
        re.match(r"\[sinew\] smooth: 0/1 objects done, soleus_l (\d+) %, ([\d.]+) s, about (\d+) s left$", line)
        for line in terminal
    ]
    within = [(int(m[1]), float(m[2]), int(m[3])) for m in within if m]
    assert len(within) >= 2, terminal
    tenths, elapsed, left = zip(*within)
    assert list(tenths) == sorted(set(tenths)) and all(0 < t < 100 and t % 10 == 0 for t in tenths), within
    assert list(elapsed) == sorted(elapsed) and elapsed[0] >= 2.0  # from 2 s on
    smoothing = json.loads((out / "report.json").read_text())["timings_s"]["smooth"]
    assert elapsed[-1] <= smoothing
    # the time left, from the object's own progress, brackets the stage's end loosely
    assert all(e + s_left > 0.3 * smoothing for e, s_left in zip(elapsed, left))


def test_batch_terminal_shows_progress_news_and_no_library_noise(tmp_path):
    """What a user's terminal shows of a batch run: every half second in which objects finished, a
    line with the count and the time; Blender's and the GPU driver's own lines go to blender.log in
    the output folder. The knee's 21 objects take 1.5-3 s to smooth in one worker, past a half
    second with news (the phantom's 6 take 1 s, and on a fast machine all may end in one)."""
    import re
    import subprocess
    import sys
    from conftest import REPO, SCENES

    out = tmp_path / "run"
    done = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "run_in_bpy.py"),
            "run",
            str(SCENES / "vhf_knee_l.json"),
            "--out",
            str(out),
            "--stages",
            "smooth",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    terminal = (done.stdout + done.stderr).splitlines()
    assert not [line for line in terminal if "EGL" in line or "Saved" in line or ".tmp." in line], terminal
    progress = [line for line in terminal if re.match(r"\[sinew\] smooth: \d+/21 objects done, [\d.]+ s", line)]
    assert progress and len(progress) == len({line.split(",")[0] for line in progress}) <= 21, terminal
    log = (out / "blender.log").read_text()
    assert re.search(r"Saved: '.*view0\.png'", log) and "Saved copy as" in log  # the preview's render, the .blend
    assert "blender.log" in json.loads((out / "report.json").read_text())["outputs"]


def test_batch_terminal_reports_a_stage_run_in_blender_at_most_every_half_second(tmp_path):
    """The hulls stage runs in Blender itself and hears of every object as it ends: the terminal
    still gets at most one line of news per half second (the knee's 21 objects, about 0.3 s: no
    line before its end), as the stages in workers do."""
    import re
    import subprocess
    import sys
    from conftest import REPO, SCENES

    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, str(REPO / "tools" / "run_in_bpy.py"), "run", str(SCENES / "vhf_knee_l.json")]
        + ["--out", str(out), "--stages", "hulls", "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    terminal = done.stdout.splitlines()
    news = [
        float(m[1])
        for m in (re.match(r"\[sinew\] hulls: \d+/21 objects done, ([\d.]+) s", line) for line in terminal)
        if m
    ]
    seconds = json.loads((out / "report.json").read_text())["timings_s"]["hulls"]
    assert re.search(r"\[sinew\] hulls: 21 done, 0 failed", done.stdout), terminal
    assert len(news) <= seconds / 0.5, (news, seconds)
    assert all(b - a >= 0.5 - 0.1 for a, b in zip(news, news[1:])), news  # printed with one decimal
