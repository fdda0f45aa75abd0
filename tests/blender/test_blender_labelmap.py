"""Issue 14's acceptance: the lower leg as a label map (1 x 1 x 4 mm, rotated and mirrored grid,
.nii.gz with a label table beside it) run by ``sinew run`` into an FE model that CalculiX solves."""

import json
from importlib import import_module

import numpy as np
import pytest
from conftest import MODULE, SCENES

from core.surface_io import read_surface
from core.volume_io import write_nifti
from tests import ccx
from tests.labelmap_data import distances, scene_labelmap

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"
# no interfaces: the lower leg's gastrocnemius heads stand on their tendon ends (no femur in the scene) and
# sliding contact keeps ccx from converging for minutes (issue 15); tests/core/test_fe_real.py solves contact
COARSE = """[tetmesh]
muscle_facet_size = 8.0
muscle_cell_size = 8.0
muscle_facet_distance = 1.0
bone_facet_size = 20.0
bone_facet_distance = 1.5
[export]
interface_distance = 0.0
"""


@pytest.fixture(scope="module")
def labelmap_run(sinew, tmp_path_factory):
    work = tmp_path_factory.mktemp("labelmap")
    scene = scene_labelmap(LOWER_LEG)
    write_nifti(work / "leg.nii.gz", scene.data, scene.affine)
    (work / "leg.tsv").write_text("value\tname\n" + "".join(f"{i + 1}\t{n}\n" for i, n in enumerate(scene.names)))
    (work / "coarse.toml").write_text(COARSE)
    out = work / "out"
    cli = import_module(MODULE + ".addon.pipeline.cli")
    code = cli.main(
        ["run", str(work / "leg.nii.gz"), "--out", str(out), "--params", str(work / "coarse.toml"), "--workers", "2"]
    )
    return scene, out, json.loads((out / "report.json").read_text()), code


def test_every_structure_ok_and_near_its_original(labelmap_run):
    scene, out, report, code = labelmap_run
    assert code == 0, [o["error"] for o in report["objects"].values() if o["error"]]
    assert set(report["objects"]) == set(scene.names)
    rows = {}
    for name, entry in report["objects"].items():
        assert entry["status"] == "ok" and entry["surface"]["closed"], name
        assert entry["tets"]["elements"] > 100 and entry["tets"]["inverted"] == 0, name
        v, f = read_surface(out / "surfaces" / f"{name}.ply")
        original = scene.surfaces[name]
        keep = v[:, 2] >= original[0][:, 2].min()  # a generated tendon lies below the original muscle
        rows[name] = distances(v[keep], f, original)
        assert rows[name][0] < 0.5, (name, rows[name])
    print("output surface to original, mean / p95 (mm):", {k: (round(m, 2), round(p, 2)) for k, (m, p) in rows.items()})


def test_tendons_reach_the_calcaneus(labelmap_run):
    _, out, report, _ = labelmap_run
    calcaneus, _ = read_surface(out / "surfaces" / "calcaneus_l.ply")
    for muscle in ("soleus_l", "gastrocnemius_medial_head_l", "gastrocnemius_lateral_head_l"):
        tendon = report["objects"][muscle]["stages"]["tendon"]
        assert tendon["status"] == "generated" and abs(tendon["gap_to_bone_mm"]) < 2.0, muscle
        v, _ = read_surface(out / "surfaces" / f"{muscle}.ply")
        assert v[:, 2].min() < calcaneus[:, 2].max() + 2.0
        assert report["objects"][muscle]["node_sets"].get("attachment:calcaneus_l", 0) > 0


def test_the_manifest_used_is_written_and_loads(labelmap_run):
    scene, out, report, _ = labelmap_run
    manifest = out / report["labelmap"]["manifest"]
    doc = json.loads(manifest.read_text())
    assert doc["format"] == "sinew-dataset/1" and [o["name"] for o in doc["objects"]] == scene.names
    towards = {o["name"]: o.get("missing_tendon", {}).get("towards") for o in doc["objects"]}
    assert towards == {o["name"]: o.get("missing_tendon", {}).get("towards") for o in scene.manifest["objects"]}
    for entry in doc["objects"]:
        assert (manifest.parent / entry["surface"]).is_file()


def test_calculix_solves_it(labelmap_run):
    _, out, _, _ = labelmap_run
    run, displacements = ccx.solve(out / "leg.inp", out / "ccx")
    assert "*ERROR" not in run.stdout, run.stdout[-2000:]
    assert len(displacements) > 1000 and np.isfinite(displacements).all() and np.abs(displacements).max() > 0


def test_file_import_segmentation(scene, tmp_path):
    """File > Import > Segmentation: one object per label, with role, attachment group and tendon."""
    import bpy
    from conftest import viewport

    data = np.zeros((30, 30, 40), dtype=np.uint8)
    data[10:20, 10:20, 0:5] = 1  # calcaneus, low
    data[10:20, 5:25, 28:40] = 2  # tibia, beside the muscle's upper part
    data[10:20, 25:29, 15:38] = 3  # soleus: touches the tibia, its lower end far from every bone
    affine = np.diag([-1.0, 1.0, 2.0, 1.0])
    affine[:3, 3] = (40, -10, 100)
    write_nifti(tmp_path / "seg.nii.gz", data, affine)
    (tmp_path / "seg.json").write_text(json.dumps({"1": "calcaneus_r", "2": "tibia_r", "3": "soleus_r"}))
    with viewport():
        assert bpy.ops.sinew.import_segmentation(filepath=str(tmp_path / "seg.nii.gz")) == {"FINISHED"}
    objects = {o.name: o for o in bpy.data.objects if o.sinew.kind == "surface"}
    assert {n: o.sinew.role for n, o in objects.items()} == {
        "calcaneus_r": "bone",
        "tibia_r": "bone",
        "soleus_r": "muscle",
    }
    soleus = objects["soleus_r"]
    assert "attachment:tibia_r" in soleus.vertex_groups and soleus.sinew.tendon_towards == "calcaneus_r"
    mm = 1000.0 * bpy.context.scene.unit_settings.scale_length  # one Blender unit in mm
    z = np.array([v.co.z for v in objects["tibia_r"].data.vertices]) * mm
    assert abs(z.min() - 155.0) < 1.0 and abs(z.max() - 179.0) < 1.0  # slices 28..39 at 2 mm from z=100


@pytest.mark.parametrize("case", ["float", "missing", "header", "empty_folder"])
def test_bad_label_map_is_one_line_and_exit_2(sinew, tmp_path, capsys, case):
    source = tmp_path / ("v.nii.gz" if case != "empty_folder" else "structures")
    if case == "float":
        write_nifti(source, np.full((4, 4, 4), 0.5, dtype=np.float32), np.eye(4))
    elif case == "header":
        source.write_bytes(b"\x1f\x8b" + bytes(40))
    elif case == "empty_folder":
        source.mkdir()
    cli = import_module(MODULE + ".addon.pipeline.cli")
    out = tmp_path / "out"
    assert cli.main(["run", str(source), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("[sinew] error:") and "Traceback" not in err[0], err
    assert not out.exists() or not any(out.iterdir())
