"""The whole batch run on the real lower leg (vhf_lower_leg_l), and CalculiX solving what it wrote."""

import json
import re
from importlib import import_module

import numpy as np
import pytest
from conftest import MODULE, SCENES

from core.mesh import topology
from core.surface_io import read_surface
from tests import ccx

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"


@pytest.fixture(scope="module")
def lower_leg_run(sinew, tmp_path_factory):
    out = tmp_path_factory.mktemp("lower_leg")
    # interfaces off: the default-sizing lower leg with sliding contact does not converge in ccx
    # within minutes (tests/core/test_fe_real.py solves the knee with its interfaces)
    params = tmp_path_factory.mktemp("params") / "no_interfaces.toml"
    params.write_text('interface_soft_soft = "none"\ninterface_muscle_bone = "none"\n')
    cli = import_module(MODULE + ".addon.pipeline.cli")
    code = cli.main(["run", str(LOWER_LEG), "--out", str(out), "--force", "--workers", "2", "--params", str(params)])
    return out, json.loads((out / "report.json").read_text()), code


def test_every_object_finishes_with_a_valid_tet_mesh(lower_leg_run):
    out, report, code = lower_leg_run
    doc = json.loads(LOWER_LEG.read_text())
    assert code == 0, [o["error"] for o in report["objects"].values() if o["error"]]
    assert set(report["objects"]) == {o["name"] for o in doc["objects"]}
    for name, entry in report["objects"].items():
        assert entry["status"] == "ok"
        surface = entry["surface"]
        assert surface["closed"] and surface["oriented"] and surface["self_intersections"] == 0, name
        v, f = read_surface(out / "surfaces" / f"{name}.ply")  # the report describes the written file
        assert len(v) == surface["vertices"] and topology(f).closed
        tets = entry["tets"]
        assert tets["elements"] > 100 and tets["inverted"] == 0 and tets["min_dihedral_deg"] > 0, name
        assert entry["stages"]["tetmesh"]["backend"] == "gmsh", (name, entry["stages"]["tetmesh"]["reason"])
    for pair in report["overlaps"]:
        assert pair["volume_after_mm3"] == pytest.approx(0.0, abs=1e-3), pair
    for fmt in ("feb", "inp", "vtu", "blend"):
        assert (out / f"vhf_lower_leg_l.{fmt}").stat().st_size > 10_000
    assert (out / "preview.png").stat().st_size > 10_000
    assert not list(out.rglob("*.tmp*"))


def test_each_surface_is_checked_free_of_crossings_once_where_it_is_made(lower_leg_run):
    """The self-intersection and overlap stages check their result as the scene stores it (float32),
    in their workers; the later stages then look that up instead of checking again. What they
    found is what an independent check of the written surfaces finds (PyMeshLab)."""
    pymeshlab = pytest.importorskip("pymeshlab", reason="PyMeshLab not installed")
    import bpy

    out, report, _ = lower_leg_run
    pipeline_stages = import_module(MODULE + ".addon.pipeline.stages")
    read_mesh = import_module(MODULE + ".addon.adapters.meshdata").read_mesh
    surfaces = [o for o in bpy.context.scene.objects if o.sinew.kind == "surface" and o.name in report["objects"]]
    assert len(surfaces) == len(report["objects"])
    for obj in surfaces:  # the tet stage and the outputs' recheck find each as it is in the scene
        assert pipeline_stages.known_clean(*read_mesh(obj, bpy.context.scene)[:2]), obj.name
    for name, entry in report["objects"].items():
        stages = entry["stages"]
        assert stages["self_intersections"]["clean_as_stored"], name
        if stages["overlaps"]["status"] in ("cut", "pieces"):
            assert stages["overlaps"]["clean_as_stored"], name
        v, f = read_surface(out / "surfaces" / f"{name}.ply")
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(v, f.astype(np.int32)))
        ms.compute_selection_by_self_intersections_per_face()
        assert ms.current_mesh().selected_face_number() == 0, name


def test_generated_tendons_reach_the_foot_and_are_in_the_export(lower_leg_run):
    out, report, _ = lower_leg_run
    calcaneus, _ = read_surface(out / "surfaces" / "calcaneus_l.ply")
    for muscle in ("soleus_l", "gastrocnemius_medial_head_l", "gastrocnemius_lateral_head_l"):
        tendon = report["objects"][muscle]["stages"]["tendon"]
        assert tendon["status"] == "generated" and abs(tendon["gap_to_bone_mm"]) < 2.0
        assert abs(tendon["row_spacing_mm"] - 2.0) < 0.2
        v, _ = read_surface(out / "surfaces" / f"{muscle}.ply")
        assert v[:, 2].min() < calcaneus[:, 2].max() + 2.0  # the written surface reaches the foot
        sets = report["objects"][muscle]["node_sets"]
        assert sets.get("tendon", 0) > 0 and sets.get("attachment:calcaneus_l", 0) > 0, (muscle, sets)
    feb = (out / "vhf_lower_leg_l.feb").read_text()
    assert 'febio_spec version="4.0"' in feb
    assert re.search(r'<NodeSet name="soleus_l_attach_calcaneus_l"', feb)


def test_calculix_solves_the_exported_model(lower_leg_run):
    out, report, _ = lower_leg_run
    run, displacements = ccx.solve(out / "vhf_lower_leg_l.inp", out / "ccx")
    assert "*ERROR" not in run.stdout
    assert len(displacements) > 1000 and np.isfinite(displacements).all()
    assert np.abs(displacements).max() > 0  # gravity moved the soft tissue
    # muscles with attachments are in the solve; the rest is reported, not exported broken
    inp = (out / "vhf_lower_leg_l.inp").read_text()
    for name, entry in report["objects"].items():
        if entry["role"] == "muscle" and entry["node_sets"]:
            assert name.upper() in inp.upper()


def test_batch_on_the_written_blend(lower_leg_run, tmp_path):
    """The cleaned .blend is itself an input: its objects carry their roles."""
    out, _, _ = lower_leg_run
    cli = import_module(MODULE + ".addon.pipeline.cli")
    again = tmp_path / "again"
    assert cli.main(["run", str(out / "vhf_lower_leg_l.blend"), "--out", str(again), "--stages", "smooth"]) == 0
    report = json.loads((again / "report.json").read_text())
    assert report["objects"]["soleus_l"]["role"] == "muscle" and report["objects"]["tibia_l"]["role"] == "bone"
    assert "tet_mesh" not in {e["role"] for e in report["objects"].values()}
