"""Every stage operator on the phantom, as a user runs them one after the other."""

import json

import bpy
import manifold3d as m3
import numpy as np
import pytest
from conftest import MODULE, call, group_members, mesh_coordinates, viewport

from core.mesh import topology
from core.phantom import KNOWN


def surfaces(scene):
    return [o for o in scene.objects if o.type == "MESH" and o.sinew.kind == "surface"]


def select(scene, objects):
    for o in scene.objects:
        o.select_set(o in objects)


def world(obj, scene):
    from importlib import import_module

    return import_module(MODULE + ".addon.adapters.meshdata").read_mesh(obj, scene)[:2]


def solid(v, f):
    return m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(v), tri_verts=f.astype(np.uint32)))


@pytest.fixture
def phantom_scene(scene):
    assert call(bpy.ops.sinew.add_phantom) == {"FINISHED"}
    params = scene.sinew.parameters
    params.smooth_iterations = 200  # enough to take the noise off; keeps the test quick
    params.muscle_cell_size = 6.0  # coarser tets than Table 1, for test time only
    params.muscle_facet_size = 8.0
    return scene


def test_stages_in_order_on_the_phantom(phantom_scene, tmp_path):
    scene = phantom_scene
    names = [o.name for o in surfaces(scene)]
    assert set(names) == set(KNOWN["bones"]) | set(KNOWN["muscles"])

    select(scene, surfaces(scene))
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}

    assert call(bpy.ops.sinew.build_hulls) == {"FINISHED"}
    hulls = [o for o in scene.objects if o.sinew.kind in ("attachment_hull", "tendon_hull")]
    assert {(h.sinew.muscle, h.sinew.bone) for h in hulls if h.sinew.kind == "attachment_hull"} >= {
        ("soleus", "tibia"),
        ("soleus", "fibula"),
        ("tibialis_anterior", "tibia"),
    }
    for h in hulls:
        assert h.parent == scene.objects[h.sinew.muscle]
        assert h["sinew_kind"] == h.sinew.kind and h["sinew_muscle"] == h.sinew.muscle
        colour = h.active_material.diffuse_color
        assert (
            (colour[0] > 0.9 and colour[1] > 0.7 and colour[2] < 0.2)
            if h.sinew.kind == "attachment_hull"
            else (colour[2] > colour[1])
        )  # yellow attachments, violet tendons

    muscle, bone = KNOWN["missing_tendon"]
    before_vertices = len(scene.objects[muscle].data.vertices)
    select(scene, [scene.objects[muscle]])
    assert call(bpy.ops.sinew.generate_tendons) == {"FINISHED"}
    soleus = scene.objects[muscle]
    v, f = world(soleus, scene)
    foot_top = world(scene.objects[bone], scene)[0][:, 2].max()
    assert abs(v[:, 2].min() - foot_top) < 2.0
    assert topology(f).closed and topology(f).oriented
    assert len(group_members(soleus, "tendon")) > 0 and len(group_members(soleus, f"attachment:{bone}")) > 0
    assert "Sinew generated tendon" in soleus.data.materials
    report = json.loads(scene.sinew.last_report)["objects"][muscle]
    assert report["status"] == "generated" and abs(report["row_spacing_mm"] - 2.0) < 0.2
    assert soleus["sinew_tendon_length_mm"] > 90

    select(scene, surfaces(scene))
    assert call(bpy.ops.sinew.remove_self_intersections) == {"FINISHED"}
    report = json.loads(scene.sinew.last_report)["objects"]
    assert all(r["pairs_after"] == 0 for r in report.values())

    assert call(bpy.ops.sinew.remove_overlaps) == {"FINISHED"}
    a, b = KNOWN["overlap"]
    assert (solid(*world(scene.objects[a], scene)) ^ solid(*world(scene.objects[b], scene))).volume() < 1e-3

    assert call(bpy.ops.sinew.tetrahedralize) == {"FINISHED"}
    tets = {t.sinew.muscle: t for t in scene.objects if t.sinew.kind == "tet_mesh"}
    assert set(tets) == set(names)
    assert len(tets[muscle].vertex_groups) >= 3  # tibia, fibula, calcaneus attachments + tendon

    for fmt in ("feb", "inp", "vtu"):
        path = tmp_path / f"model.{fmt}"
        assert call(bpy.ops.sinew.export_fe_model, filepath=str(path), file_format=fmt) == {"FINISHED"}
        assert path.stat().st_size > 1000
    inp = (tmp_path / "model.inp").read_text()
    assert "*STATIC, SOLVER=" in inp
    scene.sinew.parameters.inp_flavour = "abaqus"  # the export parameter: an Abaqus-valid .inp
    path = tmp_path / "abaqus.inp"
    assert call(bpy.ops.sinew.export_fe_model, filepath=str(path), file_format="inp") == {"FINISHED"}
    abaqus = path.read_text()
    assert "*STATIC\n" in abaqus and "SOLVER=" not in abaqus
    scene.sinew.parameters.inp_flavour = "calculix"
    feb = (tmp_path / "model.feb").read_text()
    assert 'version="4.0"' in feb and 'NodeSet name="soleus_attach_calcaneus"' in feb and "soleus_tendon" in feb

    # undo goes back through tet meshing, overlaps and self-intersections to the tendon's result...
    with viewport():
        for _ in range(3):
            bpy.ops.ed.undo()
    assert not [o for o in bpy.data.objects if o.sinew.kind == "tet_mesh" and o.users_scene]
    assert bpy.data.objects[muscle]["sinew_tendon_length_mm"] > 90
    with viewport():  # ... and once more to before the tendon
        bpy.ops.ed.undo()
    assert len(bpy.data.objects[muscle].data.vertices) == before_vertices


def test_failing_stage_changes_nothing(phantom_scene):
    scene = phantom_scene
    soleus = scene.objects["soleus"]
    soleus.sinew.tendon_towards = "no_such_bone"
    before = mesh_coordinates(soleus)
    n_objects = len(scene.objects)
    select(scene, [soleus, scene.objects["tibialis_anterior"]])
    with pytest.raises(RuntimeError, match="no_such_bone"):
        call(bpy.ops.sinew.generate_tendons)
    assert np.array_equal(mesh_coordinates(soleus), before)
    assert len(scene.objects) == n_objects


def test_tet_meshing_runs_in_the_background_and_cancels_cleanly(phantom_scene):
    """What the Tetrahedralize operator does between its timer events, and on Esc."""
    import time
    from importlib import import_module

    stages = import_module(MODULE + ".addon.pipeline.stages")
    properties = import_module(MODULE + ".addon.properties")
    scene = phantom_scene
    scene.sinew.parameters.tet_backend = "tetwild"  # slow enough to cancel mid-way
    n_objects = len(scene.objects)
    task = stages.WorkerTask(
        "tetmesh",
        [scene.objects["gastrocnemius"], scene.objects["soleus"]],
        scene,
        properties.parameters_of(scene),
        workers=2,
    ).start()
    time.sleep(1.0)
    assert not task.done  # the main thread is free while the workers mesh
    started = time.perf_counter()
    task.cancel()
    assert task.done and time.perf_counter() - started < 10
    run = task.finish()
    assert not run.outcomes and set(run.failures) == {"gastrocnemius", "soleus"}
    assert all("cancelled" in message for message in run.failures.values())
    assert len(scene.objects) == n_objects


def test_cut_view_shows_the_inside_of_a_tet_mesh(phantom_scene):
    scene = phantom_scene
    fibula = scene.objects["fibula"]
    select(scene, [fibula])
    assert call(bpy.ops.sinew.tetrahedralize) == {"FINISHED"}
    tets = next(o for o in scene.objects if o.sinew.kind == "tet_mesh")
    select(scene, [tets])
    assert call(bpy.ops.sinew.tet_cut_view, axis="Y", position=0.5) == {"FINISHED"}
    cut = scene.objects[f"{tets.name} cut"]
    assert cut.sinew.kind == "tet_cut" and tets.hide_get()
    v = mesh_coordinates(cut)
    used = np.unique(np.array([list(p.vertices) for p in cut.data.polygons]))
    centre_y = mesh_coordinates(tets)[:, 1].mean()
    assert 0 < len(cut.data.polygons) and v[used, 1].min() < centre_y  # faces on the cut side only...
    assert len(cut.data["sinew_tets"]) < len(tets.data["sinew_tets"])  # ...from about half of the tets
