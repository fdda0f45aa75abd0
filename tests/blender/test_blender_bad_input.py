"""The bad-input corpus (tests/bad_inputs.py) through the batch run and through the operators (issue 8).

Each case ends as a valid result whose report says what was repaired, or as one line naming the
object, the stage and the cause; the other objects still finish; no half-written files; inputs and
existing output folders are never overwritten; a failing operator leaves the scene as it was.
"""

import hashlib
import json
import os
import re
import signal
import sys
import threading
import time
from importlib import import_module
from pathlib import Path

import bpy
import numpy as np
import pytest
from conftest import DATA, MODULE, REPO, call, select, viewport

import bad_inputs

from core.smooth import taubin_smooth  # noqa: E402
from core.surface_io import read_surface  # noqa: E402

#: coarse tets and short smoothing: the corpus is about outcomes, not quality
FAST_PARAMS = """
smooth_iterations = 20
muscle_facet_size = 6.0
muscle_facet_distance = 1.0
muscle_cell_size = 6.0
muscle_cell_radius_edge = 2.0
bone_facet_size = 10.0
bone_facet_distance = 1.0
bone_cell_size = 10.0
bone_cell_radius_edge = 2.0
"""
EXPECTED = bad_inputs.expectations()


def cli(*args):
    return import_module(MODULE + ".addon.pipeline.cli").main([str(a) for a in args])


def meshdata():
    return import_module(MODULE + ".addon.adapters.meshdata")


def digest(folder):
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(folder).rglob("*"))
        if p.is_file()
    }


def closed_and_oriented(faces):
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys, counts = np.unique(he, axis=0, return_counts=True)
    reverse = {tuple(k) for k in keys.tolist()}
    return (counts == 1).all() and all((b, a) in reverse for a, b in keys.tolist())


def volume(v, f):
    p = v[f]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


@pytest.fixture(scope="module")
def params_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("params") / "fast.toml"
    path.write_text(FAST_PARAMS)
    return path


@pytest.fixture(scope="module")
def corpus_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("corpus")
    bad_inputs.write_corpus(folder)
    return folder


@pytest.fixture(scope="module")
def corpus_run(sinew, corpus_dir, params_file, tmp_path_factory):
    before = digest(corpus_dir)
    out = tmp_path_factory.mktemp("corpus_out") / "run"
    code = cli("run", corpus_dir / "bad_inputs.json", "--out", out, "--params", params_file, "--workers", "2")
    return out, json.loads((out / "report.json").read_text()), code, before, corpus_dir


# --- the batch run -----------------------------------------------------------------------------


def test_batch_run_finishes_and_exits_non_zero(corpus_run):
    out, report, code, before, corpus_dir = corpus_run
    assert code == 1
    assert set(report["objects"]) == set(EXPECTED)
    assert digest(corpus_dir) == before, "the run changed its inputs"
    assert not list(out.rglob("*.tmp*")), "half-written files left behind"
    ok = {n for n, c in EXPECTED.items() if c.outcome != "fails"}
    assert {n for n, o in report["objects"].items() if o["status"] == "ok"} == ok
    feb = next(out.glob("*.feb")).read_text()
    inp = next(out.glob("*.inp")).read_text().lower()
    for name in ("control_muscle", "control_bone"):
        assert name in feb and name in inp, name
    for name in set(EXPECTED) - ok:
        assert not (out / "surfaces" / f"{name}.ply").exists()


@pytest.mark.parametrize("name", [n for n, c in EXPECTED.items() if c.outcome == "fails"])
def test_batch_failure_is_one_clear_line(corpus_run, name):
    case = EXPECTED[name]
    entry = corpus_run[1]["objects"][name]
    assert entry["status"] == "failed"
    error = entry["error"]
    assert "\n" not in error
    assert error.startswith(f"object {name!r}, stage {case.stage}: "), error
    assert re.search(case.cause, error), error


@pytest.mark.parametrize("name", [n for n, c in EXPECTED.items() if c.outcome != "fails"])
def test_batch_result_is_valid(corpus_run, name):
    out, report, *_ = corpus_run
    case, entry = EXPECTED[name], report["objects"][name]
    assert entry["status"] == "ok", entry["error"]
    v, f = read_surface(out / "surfaces" / f"{name}.ply")
    assert closed_and_oriented(f) and volume(v, f) > 0
    assert entry["surface"]["closed"] and entry["surface"]["oriented"] and entry["surface"]["self_intersections"] == 0
    assert entry["tets"]["elements"] > 10 and entry["tets"]["inverted"] == 0
    # every shell got tets: the tet volume is most of the surface's (coarse tets lose the curvature)
    tet_volume = entry["stages"]["tetmesh"]["volume_mm3"]
    assert 0.7 * volume(v, f) < tet_volume <= volume(v, f) * 1.001
    if case.outcome == "repaired":
        assert bad_inputs.repairs(case, entry["stages"][case.stage]) > 0, entry["stages"][case.stage]


def test_batch_outputs_are_named_after_the_dataset(corpus_run):
    out = corpus_run[0]
    assert {p.name for p in out.glob("*.*") if p.suffix != ".png" and p.suffix != ".json"} == {
        f"bad_inputs.{x}" for x in ("feb", "inp", "vtu", "blend")
    } | {"blender.log"}


def test_batch_attachments_of_the_control_muscle_reach_the_model(corpus_run):
    entry = corpus_run[1]["objects"]["control_muscle"]
    assert entry["node_sets"].get("attachment:control_bone", 0) > 0


def test_batch_tendon_target_above_the_muscle_is_named(corpus_run):
    report = corpus_run[1]
    case = EXPECTED["tendon_target_above"]
    warnings = [w for w in report["warnings"] if w.startswith(f"tendon: {case.name}:")]
    assert warnings and re.search(case.cause, warnings[0]), report["warnings"]


def test_real_slivers_and_duplicated_faces_are_repaired(sinew, tmp_path, params_file):
    manifest = tmp_path / "real.json"
    manifest.write_text(
        json.dumps(
            {
                "format": "sinew-dataset/1",
                "name": "real",
                "units": "mm",
                "objects": [
                    {"name": n, "role": r, "surface": str(DATA / f"{n}.ply")} for n, r in bad_inputs.REAL_CASES.items()
                ],
            }
        )
    )
    out = tmp_path / "out"
    assert cli("run", manifest, "--out", out, "--stages", "smooth,self_intersections", "--params", params_file) == 0
    report = json.loads((out / "report.json").read_text())
    for name in bad_inputs.REAL_CASES:
        entry = report["objects"][name]
        degenerate = entry["stages"]["self_intersections"]["degenerate"]
        # Blender's mesh validation already dropped one face of each pair: the rest are open slivers
        assert degenerate["opposite_faces_removed"] + degenerate["sliver_faces_removed"] > 0
        v, f = read_surface(out / "surfaces" / f"{name}.ply")
        assert closed_and_oriented(f)
        _, original = read_surface(DATA / f"{name}.ply")
        assert len(f) < len(original)
    phalanges = report["objects"]["phalanges_metatarsals_l"]["surface"]
    assert phalanges["components"] == 1  # the sliver shells are gone


# --- output folders and inputs ---------------------------------------------------------------


@pytest.fixture
def small_corpus(tmp_path):
    """control_muscle + control_bone, their surfaces in ``surfaces/`` next to the manifest."""
    folder = tmp_path / "small"
    (folder / "surfaces").mkdir(parents=True)
    manifest = bad_inputs.write_corpus(folder / "surfaces", [bad_inputs.control_muscle()], name="small")
    doc = json.loads(manifest.read_text())
    for entry in doc["objects"]:
        entry["surface"] = "surfaces/" + entry["surface"]
    manifest.unlink()
    (folder / "small.json").write_text(json.dumps(doc))
    return folder / "small.json"


def test_existing_output_folder_is_not_clobbered(sinew, small_corpus, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    before = digest(out)
    assert cli("run", small_corpus, "--out", out, "--stages", "smooth") == 2
    assert "exists and is not empty (use --force" in capsys.readouterr().err
    assert digest(out) == before
    assert cli("run", small_corpus, "--out", out, "--stages", "smooth", "--force") == 0
    assert (out / "keep.txt").read_text() == "mine" and (out / "report.json").is_file()


def test_batch_never_overwrites_input_surfaces(sinew, small_corpus):
    folder = small_corpus.parent
    before = digest(folder / "surfaces")
    code = cli("run", small_corpus, "--out", folder, "--stages", "smooth", "--force")
    assert digest(folder / "surfaces") == before
    assert code == 2


def test_batch_never_overwrites_the_input_blend(scene, tmp_path):
    bpy.ops.mesh.primitive_ico_sphere_add(radius=0.01)
    obj = bpy.context.active_object
    obj.sinew.role, obj.sinew.kind = "muscle", "surface"
    source = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(source), copy=True)
    before = digest(tmp_path)
    code = cli("run", source, "--out", tmp_path, "--stages", "smooth", "--force")
    assert {k: v for k, v in digest(tmp_path).items() if k == "scene.blend"} == {"scene.blend": before["scene.blend"]}
    assert code == 2


# --- through the operators ---------------------------------------------------------------------


def snapshot(scene):
    """Everything a failed operator must leave as it was: geometry, groups, properties, transforms."""
    state = {}
    for obj in scene.objects:
        entry = {
            "matrix": [list(r) for r in obj.matrix_world],
            "parent": obj.parent and obj.parent.name,
            "props": {k: (v.to_list() if hasattr(v, "to_list") else v) for k, v in obj.items()},
            "sinew": (obj.sinew.role, obj.sinew.kind, obj.sinew.tendon_towards),
        }
        if obj.type == "MESH":
            co = np.empty(len(obj.data.vertices) * 3)
            obj.data.vertices.foreach_get("co", co)
            loops = np.empty(len(obj.data.loops), dtype=np.int64)
            obj.data.loops.foreach_get("vertex_index", loops)
            entry["mesh"] = (co.tobytes(), loops.tobytes())
            entry["groups"] = {
                g.name: sorted(v.index for v in obj.data.vertices if any(x.group == g.index for x in v.groups))
                for g in obj.vertex_groups
            }
        state[obj.name] = entry
    return state


OPERATORS = {
    "smooth": "smooth_surfaces",
    "hulls": "build_hulls",
    "tendon": "generate_tendons",
    "self_intersections": "remove_self_intersections",
    "overlaps": "remove_overlaps",
    "tetmesh": "tetrahedralize",
}


@pytest.fixture
def corpus_scene(scene, corpus_dir):
    assert call(bpy.ops.sinew.import_dataset, filepath=str(corpus_dir / "bad_inputs.json")) == {"FINISHED"}
    p = scene.sinew.parameters
    p.smooth_iterations, p.muscle_cell_size, p.muscle_facet_size, p.muscle_facet_distance = 20, 6.0, 6.0, 1.0
    p.bone_facet_size, p.bone_facet_distance, p.bone_cell_size, p.bone_cell_radius_edge = 10.0, 1.0, 10.0, 2.0
    return scene


def test_import_operator_skips_bad_objects_and_keeps_the_rest(corpus_scene):
    imported = {o.name for o in corpus_scene.objects if o.sinew.kind == "surface"}
    import_failures = {n for n, c in EXPECTED.items() if c.stage == "import"}
    assert imported == set(EXPECTED) - import_failures


@pytest.mark.parametrize(
    "name", [n for n, c in EXPECTED.items() if c.stage not in (None, "import") and c.outcome != "warns"]
)
def test_operator_on_the_case(corpus_scene, name):
    scene, case = corpus_scene, EXPECTED[name]
    involved = [o.name for o in case.objects()] if case.stage == "overlaps" else [name]
    select(scene, involved)
    operator = getattr(bpy.ops.sinew, OPERATORS[case.stage])
    if case.outcome == "fails":
        before = snapshot(scene)
        with pytest.raises(RuntimeError) as err:
            call(operator)
        message = str(err.value)
        assert f"object {name!r}, stage {case.stage}: " in message and re.search(case.cause, message), message
        assert "nothing was changed" in message
        assert snapshot(scene) == before
        return
    assert call(operator) == {"FINISHED"}
    report = json.loads(scene.sinew.last_report)
    record = report["objects"][name]
    v, f, _ = meshdata().read_mesh(scene.objects[name], scene)
    assert closed_and_oriented(f) and volume(v, f) > 0
    if case.outcome == "repaired":
        assert bad_inputs.repairs(case, record) > 0, record


def test_operator_tendon_target_above_the_muscle_is_named(corpus_scene):
    case = EXPECTED["tendon_target_above"]
    select(corpus_scene, [case.name])
    call(bpy.ops.sinew.generate_tendons)
    warnings = json.loads(corpus_scene.sinew.last_report)["warnings"]
    assert any(w.startswith(f"{case.name}: ") and re.search(case.cause, w) for w in warnings), warnings


def test_operator_triangulates_quads_and_ngons(scene):
    bpy.ops.mesh.primitive_cube_add(size=0.02)
    cube = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.subdivide(number_cuts=2)
    bpy.ops.object.mode_set(mode="OBJECT")
    face = cube.data.polygons[0]
    with viewport():  # an n-gon: dissolve one edge between two quads
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="DESELECT")
        bpy.ops.object.mode_set(mode="OBJECT")
        edge = next(e for e in cube.data.edges if set(e.vertices) <= set(face.vertices))
        edge.select = True
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.dissolve_edges()
        bpy.ops.object.mode_set(mode="OBJECT")
    sizes = {len(p.vertices) for p in cube.data.polygons}
    assert 4 in sizes and max(sizes) > 4
    cube.sinew.role, cube.sinew.kind = "muscle", "surface"
    scene.sinew.parameters.smooth_iterations = 5
    select(scene, [cube.name])
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    record = json.loads(scene.sinew.last_report)["objects"][cube.name]
    assert record["triangulated_polygons"] == sum(len(p.vertices) > 3 for p in cube.data.polygons)


def test_unapplied_transforms_and_parents(scene):
    """Core works in world millimetres; the object keeps its transform, its data stay local."""
    case = bad_inputs.control_muscle()
    import_module(MODULE + ".addon.adapters.scene_import").import_dataset(
        import_module(MODULE + ".core.dataset").Dataset(
            "t",
            np.array([0, 0, 1.0]),
            [import_module(MODULE + ".core.dataset").SurfaceObject(case.name, "muscle", case.vertices, case.faces)],
        ),
        scene,
    )
    obj = scene.objects[case.name]
    parent = bpy.data.objects.new("rig", None)
    scene.collection.objects.link(parent)
    parent.location, parent.rotation_euler, parent.scale = (0.1, -0.2, 0.05), (0.3, 0.0, 1.1), (2.0, 2.0, 2.0)
    obj.parent = parent
    obj.rotation_euler, obj.scale = (0.0, 0.7, 0.0), (1.0, 0.5, 1.5)
    bpy.context.view_layer.update()
    world_before, faces, _ = meshdata().read_mesh(obj, scene)
    matrix = np.array(obj.matrix_world)
    scene.sinew.parameters.smooth_iterations = 20
    select(scene, [obj.name])
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    expected, _ = taubin_smooth(world_before, faces, iterations=20)
    world_after, _, _ = meshdata().read_mesh(obj, scene)
    assert np.abs(world_after - expected).max() < 1e-3  # float32 storage, mm
    assert np.allclose(np.array(obj.matrix_world), matrix) and obj.parent == parent
    p = scene.sinew.parameters
    p.muscle_cell_size, p.muscle_facet_size, p.muscle_facet_distance = 6.0, 6.0, 1.0
    assert call(bpy.ops.sinew.tetrahedralize) == {"FINISHED"}
    tets = next(o for o in scene.objects if o.sinew.kind == "tet_mesh")
    nodes, _, _ = meshdata().read_mesh(tets, scene)
    assert np.abs(nodes.min(axis=0) - world_after.min(axis=0)).max() < 1.5
    assert np.abs(nodes.max(axis=0) - world_after.max(axis=0)).max() < 1.5


@pytest.mark.parametrize("scale_length", [1.0, 0.001])
def test_scene_in_metres_or_millimetres(scene, corpus_dir, scale_length):
    """The data are mm; the scene's unit scale only changes Blender units, never the results."""
    scene.unit_settings.scale_length = scale_length
    assert call(bpy.ops.sinew.import_dataset, filepath=str(corpus_dir / "bad_inputs.json")) == {"FINISHED"}
    obj = scene.objects["control_muscle"]
    file_v, f = read_surface(corpus_dir / "control_muscle.ply")
    assert obj.dimensions.z == pytest.approx(np.ptp(file_v[:, 2]) / (1000 * scale_length), rel=1e-4)
    v, _, _ = meshdata().read_mesh(obj, scene)
    assert np.abs(v - file_v).max() < 1e-3 * max(1.0, 1000 * scale_length)
    scene.sinew.parameters.smooth_iterations = 20
    select(scene, [obj.name, "control_bone"])
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    assert call(bpy.ops.sinew.build_hulls) == {"FINISHED"}
    record = json.loads(scene.sinew.last_report)["objects"]["control_muscle"]
    assert record["hulls"] == {"attachment:control_bone": 1}
    hull = next(o for o in scene.objects if o.sinew.kind == "attachment_hull")
    hv, _, _ = meshdata().read_mesh(hull, scene)
    smoothed, _ = taubin_smooth(file_v, f, iterations=20)
    # the hull is grown by hull_grow = 0.5 mm (along the downward normal at the bottom), whatever the scale
    members = smoothed[np.asarray(EXPECTED["control_muscle"].attachments[0]["vertices"])]
    assert members[:, 2].min() - hv[:, 2].min() == pytest.approx(0.5, abs=0.25)


def test_two_million_triangles_through_the_operator(scene):
    sys.path.insert(0, str(REPO / "tests" / "core"))
    from test_fuzz import torus

    v, f = torus(1000, 1000)
    start = time.perf_counter()
    obj = meshdata().new_mesh_object("huge", scene, v, f, scene.collection)
    obj.sinew.role, obj.sinew.kind = "muscle", "surface"
    scene.sinew.keep_originals = False
    scene.sinew.parameters.smooth_iterations = 5
    select(scene, ["huge"])
    assert call(bpy.ops.sinew.smooth_surfaces) == {"FINISHED"}
    record = json.loads(scene.sinew.last_report)["objects"]["huge"]
    assert record["vertices"] == 1_000_000 and record["faces"] == 2_000_000 and record["seconds"] > 0
    assert time.perf_counter() - start < 60


# --- faults in the meshing worker --------------------------------------------------------------


def _worker_children():
    me = os.getpid()
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == me and b"sinew_worker_" in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.append(int(pid))
        except (OSError, IndexError, ValueError):
            continue
    return out


def test_worker_killed_by_a_signal_fails_the_operator_cleanly(scene):
    """A native crash of the mesher (here: the worker we started, killed with SIGKILL) ends the
    operator with one line and leaves the scene as it was; Blender goes on."""
    v, f = bad_inputs.icosphere(20.0, 3)
    obj = meshdata().new_mesh_object("victim", scene, v, f, scene.collection)
    obj.sinew.role, obj.sinew.kind = "muscle", "surface"
    scene.sinew.parameters.tet_backend = "tetwild"  # slow enough to be killed while it runs
    select(scene, ["victim"])
    before = snapshot(scene)
    killed = []

    def kill_worker():
        deadline = time.monotonic() + 60
        while not killed and time.monotonic() < deadline:
            for pid in _worker_children():
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_worker)
    killer.start()
    try:
        with pytest.raises(
            RuntimeError,
            match=r"object 'victim', stage tetmesh: worker process crashed "
            r"\(SIGKILL: .*nothing was changed",
        ):
            call(bpy.ops.sinew.tetrahedralize)
    finally:
        killed.append(None)
        killer.join()
    assert killed[0] is not None
    assert snapshot(scene) == before
    assert not _worker_children()


def test_cancelled_meshing_changes_nothing(scene):
    stages = import_module(MODULE + ".addon.pipeline.stages")
    v, f = bad_inputs.icosphere(20.0, 3)
    obj = meshdata().new_mesh_object("slow", scene, v, f, scene.collection)
    obj.sinew.role, obj.sinew.kind = "muscle", "surface"
    params = import_module(MODULE + ".addon.properties").parameters_of(scene)
    params["tet_backend"] = "tetwild"
    before = snapshot(scene)
    task = stages.WorkerTask("tetmesh", [obj], scene, params).start()
    time.sleep(0.5)
    task.cancel()
    run = task.finish()
    assert run.failures == {"slow": "object 'slow', stage tetmesh: cancelled"} and not run.outcomes
    assert snapshot(scene) == before and not _worker_children()
