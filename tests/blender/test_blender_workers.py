"""Smoothing and tendons run in worker processes: the same results as ``core`` in-process, several
objects at a time, and a cancelled stage changes nothing."""

import json
import os
import time
from importlib import import_module
from pathlib import Path

import bpy
import numpy as np
import pytest
from conftest import MODULE, SCENES, call, group_members, mesh_coordinates, select

from core.smooth import taubin_smooth
from core.tendons import foot_top, generate_tendon

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"
TENDON_MUSCLES = ["soleus_l", "gastrocnemius_medial_head_l", "gastrocnemius_lateral_head_l"]


def addon(name):
    return import_module(f"{MODULE}.{name}")


def lower_leg(scene):
    assert call(bpy.ops.sinew.import_dataset, filepath=str(LOWER_LEG)) == {"FINISHED"}
    bpy.context.preferences.addons[MODULE].preferences.workers = 2
    return scene


def read(obj, scene):
    return addon("addon.adapters.meshdata").read_mesh(obj, scene)[:2]


def worker_processes():
    """Pids of this process's Sinew worker interpreters."""
    pids = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            parent = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            if parent == os.getpid() and b"sinew_worker_" in Path(f"/proc/{entry}/cmdline").read_bytes():
                pids.add(int(entry))
        except (OSError, IndexError, ValueError):
            continue  # ended while being read
    return pids


def test_smoothing_and_tendons_in_workers_equal_core(scene):
    lower_leg(scene)
    objs = [scene.objects[n] for n in TENDON_MUSCLES]
    scene.sinew.parameters.smooth_iterations = 300
    before = {o.name: read(o, scene) for o in objs}
    select(scene, TENDON_MUSCLES)
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    report = json.loads(scene.sinew.last_report)["objects"]
    assert set(report) == set(TENDON_MUSCLES)
    smoothed = {}
    for o in objs:
        v, f = before[o.name]
        expected, result = taubin_smooth(v, f, iterations=300)
        got, got_f = read(o, scene)
        assert np.array_equal(got_f, f)  # vertex order and faces kept
        assert np.abs(got - expected).max() < 1e-3  # Blender stores float32
        assert report[o.name]["moved_vertices"] == result.moved_vertices
        assert report[o.name]["volume_change_percent"] == pytest.approx(result.volume_change_percent, abs=1e-4)
        smoothed[o.name] = got, got_f

    scene.sinew.tendon_target = ""
    assert {o.sinew.tendon_towards for o in objs} == {"calcaneus_l"}
    assert call(bpy.ops.sinew.generate_tendons) == {"FINISHED"}
    report = json.loads(scene.sinew.last_report)["objects"]
    superior = addon("addon.adapters.scene_import").superior_of(scene)
    top = foot_top(read(scene.objects["calcaneus_l"], scene)[0], superior)
    p = scene.sinew.parameters
    for o in objs:
        ev, ef, result = generate_tendon(
            *smoothed[o.name],
            foot_top_height=top,
            superior=superior,
            theta_deg=p.tendon_theta,
            row_spacing=p.tendon_row_spacing,
            end_scale=p.tendon_end_scale,
            min_end_width=p.tendon_min_end_width,
            smooth_iterations=p.tendon_smooth_iterations,
        )
        assert result.status == "generated"
        got, got_f = read(o, scene)
        assert np.array_equal(got_f, ef) and np.abs(got - ev).max() < 1e-3
        record = report[o.name]
        assert record["status"] == "generated" and record["target"] == "calcaneus_l"
        assert record["tendon_vertices"] == len(result.tendon_vertices)
        assert record["length_mm"] == pytest.approx(result.length_mm)
        # tagged: the tendon group holds the generated vertices, its faces carry the generated tendon's material
        assert set(result.tendon_vertices) <= set(group_members(o, "tendon"))
        assert set(result.foot_attachment_vertices) <= set(group_members(o, "attachment:calcaneus_l"))
        slot = list(o.data.materials).index(bpy.data.materials["Sinew generated tendon"])
        index = np.zeros(len(o.data.polygons), dtype=np.int32)
        o.data.polygons.foreach_get("material_index", index)
        assert np.array_equal(np.flatnonzero(index == slot), np.sort(result.tendon_faces))
        assert o["sinew_tendon_length_mm"] == pytest.approx(result.length_mm)
        assert o["sinew_tendon_target"] == "calcaneus_l"
        hulls = {(h.sinew.kind, h.sinew.bone) for h in scene.objects if h.sinew.muscle == o.name}
        assert {("tendon_hull", ""), ("attachment_hull", "calcaneus_l")} <= hulls


def test_tendon_target_above_or_already_reached_changes_nothing(scene):
    lower_leg(scene)
    soleus, medial = scene.objects["soleus_l"], scene.objects["gastrocnemius_medial_head_l"]
    scene.sinew.tendon_target = ""
    soleus.sinew.tendon_towards = "popliteus_l"  # lowest point ~404 mm, the soleus's ~190 mm
    medial.sinew.tendon_towards = "tibia_l"  # its top (~492 mm) is above the muscle's bottom (~337 mm)
    before = {o.name: mesh_coordinates(o) for o in (soleus, medial)}
    n_objects = len(scene.objects)
    select(scene, before)
    assert call(bpy.ops.sinew.generate_tendons) == {"FINISHED"}
    last = json.loads(scene.sinew.last_report)
    above, reached = last["objects"]["soleus_l"], last["objects"]["gastrocnemius_medial_head_l"]
    assert above["status"] == "target_above" and above["target"] == "popliteus_l"
    low = read(soleus, scene)[0][:, 2].min() - read(scene.objects["popliteus_l"], scene)[0][:, 2].min()
    assert above["gap_to_bone_mm"] == pytest.approx(low, abs=1e-3)
    assert reached["status"] == "already_reaches" and reached["target"] == "tibia_l"
    assert reached["gap_to_bone_mm"] < 0
    assert any(
        w.startswith("soleus_l: tendon target bone 'popliteus_l' lies above the muscle") for w in last["warnings"]
    )
    assert any(w.startswith("gastrocnemius_medial_head_l: already reaches tibia_l") for w in last["warnings"])
    for o in (soleus, medial):
        assert np.array_equal(mesh_coordinates(o), before[o.name])
    assert len(scene.objects) == n_objects


def test_two_objects_smooth_in_parallel_workers(scene):
    lower_leg(scene)
    stages, properties = addon("addon.pipeline.stages"), addon("addon.properties")
    scene.sinew.parameters.smooth_iterations = 4000  # about 1-2 s each
    objs = [scene.objects["soleus_l"], scene.objects["peroneus_longus_l"], scene.objects["popliteus_l"]]
    task = stages.WorkerTask("smooth", objs, scene, properties.parameters_of(scene), workers=2).start()
    assert not task.done  # the main thread is free while the workers smooth
    seen, most = set(), 0
    while not task.done:
        running = worker_processes()
        seen |= running
        most = max(most, len(running))
        time.sleep(0.02)
    run = task.finish()
    assert not run.failures and {o.obj.name for o in run.outcomes} == {o.name for o in objs}
    assert most == 2  # two at a time...
    assert len(seen) == 2  # ...and each worker process takes the next object: start-up is paid once
    assert not worker_processes()  # gone when the stage is done


def test_a_cancelled_smooth_changes_nothing(scene):
    lower_leg(scene)
    stages, properties = addon("addon.pipeline.stages"), addon("addon.properties")
    for operator in ("stages.SINEW_OT_smooth_surfaces", "stages.SINEW_OT_generate_tendons"):
        module, name = operator.split(".")
        assert issubclass(getattr(addon(f"operators.{module}"), name), addon("operators.stages").BackgroundStage)
    scene.sinew.parameters.smooth_iterations = 200000  # far longer than the test waits
    objs = [scene.objects["soleus_l"], scene.objects["tibia_l"]]
    before = {o.name: mesh_coordinates(o) for o in objs}
    n_objects = len(scene.objects)
    task = stages.WorkerTask("smooth", objs, scene, properties.parameters_of(scene), workers=2).start()
    deadline = time.perf_counter() + 20
    while len(worker_processes()) < 2 and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert len(worker_processes()) == 2 and not task.done
    started = time.perf_counter()
    task.cancel()
    assert task.done and time.perf_counter() - started < 5
    run = task.finish()
    assert not run.outcomes and set(run.failures) == {o.name for o in objs}
    assert all("cancelled" in message for message in run.failures.values())
    assert not worker_processes()
    for o in objs:
        assert np.array_equal(mesh_coordinates(o), before[o.name])
    assert len(scene.objects) == n_objects


def test_objects_deleted_or_edited_during_a_background_stage_are_not_written(scene):
    lower_leg(scene)
    stages, properties = addon("addon.pipeline.stages"), addon("addon.properties")
    scene.sinew.parameters.smooth_iterations = 3000
    names = ["popliteus_l", "peroneus_longus_l", "tibialis_posterior_l"]
    objs = [scene.objects[n] for n in names]
    before = mesh_coordinates(scene.objects["tibialis_posterior_l"])
    task = stages.WorkerTask("smooth", objs, scene, properties.parameters_of(scene), workers=2).start()
    # meanwhile the user deletes one object and edits another one's mesh
    bpy.data.objects.remove(scene.objects["popliteus_l"])
    edited = scene.objects["peroneus_longus_l"]
    edited.data.vertices.add(1)
    task.wait()
    run = task.finish()
    assert {o.obj.name for o in run.outcomes} == {"tibialis_posterior_l"}
    assert "deleted while the stage ran" in run.failures["popliteus_l"]
    assert "edited while the stage ran" in run.failures["peroneus_longus_l"]
    assert "tibialis_posterior_l" not in run.failures
    # and the operator's rule holds: with failures nothing is applied
    assert np.array_equal(mesh_coordinates(scene.objects["tibialis_posterior_l"]), before)


def test_run_all_on_a_muscle_and_its_bone(scene):
    lower_leg(scene)
    scene.sinew.parameters.smooth_iterations = 100
    names = {"popliteus_l", "tibia_l"}
    before = {n: mesh_coordinates(scene.objects[n]) for n in names}
    select(scene, names)
    assert call(bpy.ops.sinew.run_all) == {"FINISHED"}
    tets = {t.sinew.muscle for t in scene.objects if t.sinew.kind == "tet_mesh"}
    assert tets == names
    for n in names:
        assert not np.array_equal(mesh_coordinates(scene.objects[n]), before[n])
    assert json.loads(scene.sinew.last_report)["stage"] == "tetmesh"
    assert not worker_processes()  # Run All's shared worker processes end with it


def test_run_all_stops_at_the_failing_stage_and_keeps_the_earlier_ones(scene):
    # an open surface: smoothing and hulls work on it, self-intersection removal refuses it when
    # holes are not to be closed (close_holes is on by default)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.02)
    obj = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    obj.data.polygons[0].select = True
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.delete(type="FACE")
    bpy.ops.object.mode_set(mode="OBJECT")
    obj.sinew.role = "muscle"
    scene.sinew.parameters.smooth_iterations = 10
    scene.sinew.parameters.close_holes = False
    before = mesh_coordinates(obj)
    select(scene, {obj.name})
    with pytest.raises(RuntimeError, match="Run All stopped at self_intersections; smooth, hulls stayed applied"):
        call(bpy.ops.sinew.run_all)
    assert not np.array_equal(mesh_coordinates(obj), before)  # smoothing stayed applied
    assert not any(t.sinew.kind == "tet_mesh" for t in scene.objects)
    assert json.loads(scene.sinew.last_report)["stage"] == "hulls"  # the last stage that finished
    assert not worker_processes()


def test_a_background_smooth_reports_each_objects_progress(scene):
    """While a worker smooths, the task knows how far each object is (what Blender's progress bar
    and status line show): rising fractions of the object running, the stage's work done, and
    the status line naming it; the object waiting for a worker has none yet."""
    import re

    import trimesh

    lower_leg(scene)
    stages, properties = addon("addon.pipeline.stages"), addon("addon.properties")
    common, meshdata = addon("operators.common"), addon("addon.adapters.meshdata")
    # soleus cut to 600k triangles by trimesh: seconds of smoothing (the filter's series makes
    # even 100000 iterations a few hundred products, so the size is what takes the time)
    soleus = scene.objects["soleus_l"]
    v, f, _ = meshdata.read_mesh(soleus, scene)
    for _ in range(2):
        v, f = trimesh.remesh.subdivide(v, f)
    meshdata.write_mesh(soleus, scene, v, f)
    scene.sinew.parameters.smooth_iterations = 100000
    objs = [soleus, scene.objects["popliteus_l"]]
    task = stages.WorkerTask("smooth", objs, scene, properties.parameters_of(scene), workers=1).start()
    fractions, work, status = [], [], None
    deadline = time.perf_counter() + 60
    while time.perf_counter() < deadline and len(set(fractions)) < 4:
        running = task.running
        assert set(running) <= {"soleus_l"}  # the biggest first; popliteus waits for the worker
        if running.get("soleus_l"):
            fractions.append(running["soleus_l"])
            work.append(task.work_done)
            status = common.progress_status("Smooth Surfaces", task)
        time.sleep(0.1)
    task.cancel()
    assert task.finish().failures.keys() == {"soleus_l", "popliteus_l"}
    assert len(set(fractions)) >= 3 and fractions == sorted(fractions) and 0 < fractions[-1] < 1
    assert work == sorted(work) and 0 < work[-1] < fractions[-1]  # popliteus not begun
    assert re.fullmatch(r"Smooth Surfaces: 0/2 done, soleus_l \d+ %", status), status
