"""The stage operators on real anatomy (../shared/data), with undo."""

import json

import bpy
import manifold3d as m3
import numpy as np
from conftest import DATA, MODULE, SCENES, call, group_members, mesh_coordinates, select, viewport

from core.mesh import topology


def read(obj, scene):
    from importlib import import_module

    return import_module(MODULE + ".addon.adapters.meshdata").read_mesh(obj, scene)[:2]


def last_report(scene):
    return json.loads(scene.sinew.last_report)


def test_import_surfaces_and_remove_self_intersections_of_the_acetabulum(scene):
    assert call(
        bpy.ops.sinew.import_surfaces,
        directory=str(DATA),
        files=[{"name": "cartilage_acetabulum_l.ply"}],
        role="cartilage",
    ) == {"FINISHED"}
    obj = scene.objects["cartilage_acetabulum_l"]
    assert obj.sinew.role == "cartilage"
    before = mesh_coordinates(obj)
    select(scene, {obj.name})
    assert call(bpy.ops.sinew.remove_self_intersections) == {"FINISHED"}
    record = last_report(scene)["objects"][obj.name]
    assert record["pairs_before"] >= 4 and record["pairs_after"] == 0 and record["faces_reoriented"] >= 1
    v, f = read(obj, scene)
    topo = topology(f)
    assert topo.closed and topo.oriented
    solid = m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(v), tri_verts=f.astype(np.uint32)))
    assert solid.status() == m3.Error.NoError
    name = obj.name
    with viewport():
        bpy.ops.ed.undo()
    assert np.array_equal(mesh_coordinates(bpy.data.objects[name]), before)


def test_remove_overlaps_of_the_vasti(scene):
    assert call(bpy.ops.sinew.import_dataset, filepath=str(SCENES / "vhf_knee_l.json")) == {"FINISHED"}
    a, b = "vastus_intermedius_l", "vastus_lateralis_l"
    select(scene, {a, b})
    assert call(bpy.ops.sinew.remove_overlaps) == {"FINISHED"}
    report = last_report(scene)["objects"]
    pairs = [p for r in report.values() for p in r["pairs"]]
    assert any(p["volume_before_mm3"] > 5.0 for p in pairs)  # the real 6.6 mm³ overlap
    assert all(p["volume_after_mm3"] == 0.0 for p in pairs)

    def solid(name):
        v, f = read(scene.objects[name], scene)
        return m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(v), tri_verts=f.astype(np.uint32)))

    assert (solid(a) ^ solid(b)).volume() < 1e-3


def test_generate_the_real_soleus_tendon_and_undo(scene):
    assert call(bpy.ops.sinew.import_dataset, filepath=str(SCENES / "vhf_lower_leg_l.json")) == {"FINISHED"}
    soleus = scene.objects["soleus_l"]
    n_before = len(soleus.data.vertices)
    select(scene, {"soleus_l"})
    assert call(bpy.ops.sinew.generate_tendons) == {"FINISHED"}
    v, f = read(soleus, scene)
    top = read(scene.objects["calcaneus_l"], scene)[0][:, 2].max()
    assert abs(v[:, 2].min() - top) < 2.0
    assert topology(f).closed
    record = last_report(scene)["objects"]["soleus_l"]
    assert record["status"] == "generated" and record["target"] == "calcaneus_l"
    assert abs(record["row_spacing_mm"] - 2.0) < 0.2
    # the soleus ends narrow (~6 mm): the taper stops at the minimum end width instead of 0.4
    assert record["end_scale"] > 0.4 and record["end_width_mm"] > 5.0
    assert soleus["sinew_tendon_length_mm"] > 20 and abs(soleus["sinew_tendon_gap_mm"]) < 2.0
    hulls = {(h.sinew.kind, h.sinew.bone) for h in scene.objects if h.sinew.muscle == "soleus_l"}
    assert {("tendon_hull", ""), ("attachment_hull", "calcaneus_l"), ("attachment_hull", "tibia_l")} <= hulls
    with viewport():
        bpy.ops.ed.undo()
    assert len(bpy.data.objects["soleus_l"].data.vertices) == n_before


def test_tetrahedralize_a_real_muscle_with_its_attachment_nodes(scene, tmp_path):
    assert call(bpy.ops.sinew.import_dataset, filepath=str(SCENES / "vhf_lower_leg_l.json")) == {"FINISHED"}
    select(scene, {"popliteus_l", "tibia_l"})
    assert call(bpy.ops.sinew.build_hulls) == {"FINISHED"}
    assert call(bpy.ops.sinew.tetrahedralize) == {"FINISHED"}
    report = last_report(scene)["objects"]
    assert report["popliteus_l"]["backend"] == "gmsh" and report["popliteus_l"]["inverted"] == 0
    assert report["popliteus_l"]["node_sets"]["attachment:tibia_l"] > 0
    path = tmp_path / "knee.inp"
    assert call(bpy.ops.sinew.export_fe_model, filepath=str(path), file_format="inp") == {"FINISHED"}
    text = path.read_text()
    assert "C3D4" in text and "POPLITEUS" in text.upper()


def test_a_cut_of_the_field_of_view_becomes_a_region_through_to_the_fe_model(scene, tmp_path):
    """popliteus_l cut by a plane, as a scan's field of view cuts it: self-intersection removal caps
    it and keeps the cap as region cut:1 (a cut hull and a vertex group); tet meshing gives it a
    node set, and the exported .inp and .feb carry it."""
    import bmesh

    assert call(bpy.ops.sinew.import_dataset, filepath=str(SCENES / "vhf_lower_leg_l.json")) == {"FINISHED"}
    obj = scene.objects["popliteus_l"]
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    z_cut = float(np.mean([v.co.z for v in bm.verts]))
    bmesh.ops.bisect_plane(
        bm,
        geom=bm.verts[:] + bm.edges[:] + bm.faces[:],
        plane_co=(0.0, 0.0, z_cut),
        plane_no=(0.0, 0.0, 1.0),
        clear_outer=True,
    )
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    bm.to_mesh(obj.data)
    bm.free()
    select(scene, {"popliteus_l"})
    assert call(bpy.ops.sinew.remove_self_intersections) == {"FINISHED"}
    record = last_report(scene)["objects"]["popliteus_l"]
    assert record["repair"]["holes_closed"] == 1 and [c["name"] for c in record["repair"]["cuts"]] == ["cut:1"]
    hulls = [o for o in scene.objects if o.sinew.kind == "cut_hull" and o.sinew.muscle == "popliteus_l"]
    assert len(hulls) == 1 and hulls[0]["sinew_region"] == "cut:1"
    assert len(group_members(obj, "cut:1")) >= 10
    select(scene, {"popliteus_l", "tibia_l"})
    assert call(bpy.ops.sinew.build_hulls) == {"FINISHED"}
    assert call(bpy.ops.sinew.tetrahedralize) == {"FINISHED"}
    assert last_report(scene)["objects"]["popliteus_l"]["node_sets"]["cut:1"] >= 10
    inp, feb = tmp_path / "cut.inp", tmp_path / "cut.feb"
    assert call(bpy.ops.sinew.export_fe_model, filepath=str(inp), file_format="inp") == {"FINISHED"}
    assert call(bpy.ops.sinew.export_fe_model, filepath=str(feb), file_format="feb") == {"FINISHED"}
    assert "NSET=POPLITEUS_L_CUT_1" in inp.read_text()
    assert '<Surface name="popliteus_l_cut_1_surface">' in feb.read_text()
