"""Object names Blender cannot hold (more than 63 bytes) through File > Import (issue 17): unique,
traceable to the source name, one line of warning, attachments still pointing at their bone."""

import json
import sys

import bpy
import numpy as np
from conftest import REPO, call, group_members

sys.path.insert(0, str(REPO / "tests"))
import hostile_inputs as hostile  # noqa: E402

BONE = "tibia_" + "ü" * 40 + "_left_side_of_the_subject"  # 111 bytes in UTF-8: the cut falls in a character
MUSCLES = ["soleus_" + "x" * 60 + "_medial", "soleus_" + "x" * 60 + "_lateral"]  # the same first 67 bytes


def test_long_names_are_shortened_unique_and_traceable(scene, tmp_path, capfd):
    bone = hostile.sphere_ply(tmp_path, "bone", 12.0)
    entries = [{"name": BONE, "role": "bone", "surface": bone}]
    for i, name in enumerate(MUSCLES):
        centre = (0.0, 16.0 * i - 8.0, 17.0)
        surface = hostile.sphere_ply(tmp_path, f"m{i}", 6.0, centre=centre)
        v, _ = hostile.icosphere(6.0, 1, centre=centre)
        facing = np.flatnonzero(v[:, 2] < 14.0).tolist()  # the vertices facing the bone
        entries.append(
            {
                "name": name,
                "role": "muscle",
                "surface": surface,
                "missing_tendon": {"towards": BONE},
                "attachments": [{"bone": BONE, "vertices": facing}],
            }
        )
    manifest = tmp_path / "long.json"
    manifest.write_text(json.dumps({"format": "sinew-dataset/1", "name": "n" * 80, "objects": entries}))
    assert call(bpy.ops.sinew.import_dataset, filepath=str(manifest)) == {"FINISHED"}
    surfaces = [o for o in scene.objects if o.sinew.kind == "surface"]
    assert len(surfaces) == 3 and len({o.name for o in surfaces}) == 3
    by_source = {o["sinew_source_name"]: o for o in surfaces}
    assert set(by_source) == {BONE, *MUSCLES}
    for source, obj in by_source.items():
        assert len(obj.name.encode()) <= 52 and obj.name.startswith(source[:20]) and "." not in obj.name
    bone_name = by_source[BONE].name
    for name in MUSCLES:
        muscle = by_source[name]
        assert muscle.sinew.tendon_towards == bone_name
        facing = [e for e in entries if e["name"] == name][0]["attachments"][0]["vertices"]
        assert group_members(muscle, f"attachment:{bone_name}") == facing
    warnings = [line for line in capfd.readouterr().out.splitlines() if "changed for Blender" in line]
    assert len(warnings) == 1 and "sinew_source_name" in warnings[0], warnings
    # the stages run on them as on any name
    assert call(bpy.ops.sinew.build_hulls) == {"FINISHED"}
    hulls = [o for o in scene.objects if o.sinew.kind == "attachment_hull"]
    assert {h.sinew.muscle for h in hulls} == {by_source[n].name for n in MUSCLES}
    assert {h.sinew.bone for h in hulls} == {bone_name}


def test_short_names_are_kept_as_they_are(scene, tmp_path):
    bone = hostile.sphere_ply(tmp_path, "bone", 12.0)
    manifest = tmp_path / "short.json"
    manifest.write_text(
        json.dumps({"format": "sinew-dataset/1", "objects": [{"name": "a" * 52, "role": "bone", "surface": bone}]})
    )
    assert call(bpy.ops.sinew.import_dataset, filepath=str(manifest)) == {"FINISHED"}
    (obj,) = [o for o in scene.objects if o.sinew.kind == "surface"]
    assert obj.name == "a" * 52 and "sinew_source_name" not in obj
