import json

import numpy as np
import pytest
from conftest import DATA, SCENES

from core.dataset import load_manifest, parse_axis
from core.errors import SinewError
from core.surface_io import read_surface, write_ply


def test_real_manifest_loads_with_attachments():
    ds = load_manifest(SCENES / "vhf_lower_leg_l.json")
    assert ds.problems == {}
    assert np.array_equal(ds.superior, [0, 0, 1])
    soleus = ds.get("soleus_l")
    doc = json.loads((SCENES / "vhf_lower_leg_l.json").read_text())
    entry = next(o for o in doc["objects"] if o["name"] == "soleus_l")
    assert [a.bone for a in soleus.attachments] == ["tibia_l", "fibula_l"]
    assert np.array_equal(soleus.attachments[0].vertices, sorted(entry["attachments"][0]["vertices"]))
    assert soleus.missing_tendon == "calcaneus_l"
    assert {o.role for o in ds.objects} == {"bone", "muscle"}
    tibia = ds.get("tibia_l")
    extent = tibia.vertices.max(0) - tibia.vertices.min(0)
    assert 330 < extent[2] < 345  # tibia length 337 mm: the data are millimetres


def _write_manifest(tmp_path, objects, **extra):
    doc = {"format": "sinew-dataset/1", "name": "bad", "units": "mm", "superior": "+z", "objects": objects}
    doc.update(extra)
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    return path


def test_bad_objects_are_reported_one_line_each(tmp_path):
    (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    popliteus = str(DATA / "popliteus_l.ply")
    path = _write_manifest(
        tmp_path,
        [
            {"name": "good", "role": "muscle", "surface": popliteus},
            {"name": "tibia_l", "role": "bone", "surface": popliteus},
            {"name": "missing", "role": "muscle", "surface": "nowhere.ply"},
            {"name": "strange", "role": "skin", "surface": popliteus},
            {
                "name": "outofrange",
                "role": "muscle",
                "surface": popliteus,
                "attachments": [{"bone": "tibia_l", "vertices": [1, 2, 99999]}],
            },
            {"name": "quads", "role": "muscle", "surface": "quad.obj"},
        ],
    )
    ds = load_manifest(path)
    assert ds.names == ["good", "tibia_l"]
    assert set(ds.problems) == {"missing", "strange", "outofrange", "quads"}
    assert "not found" in ds.problems["missing"]
    assert "unknown role 'skin'" in ds.problems["strange"]
    assert "out of range" in ds.problems["outofrange"] and "99999" in ds.problems["outofrange"]
    assert "not a triangle mesh" in ds.problems["quads"]
    for name, message in ds.problems.items():
        assert name in message and "\n" not in message


def test_units_and_superior(tmp_path):
    v, f = read_surface(DATA / "popliteus_l.ply")
    write_ply(tmp_path / "p.ply", v / 10.0, f)  # the same surface in cm
    ds = load_manifest(
        _write_manifest(tmp_path, [{"name": "p", "role": "muscle", "surface": "p.ply"}], units="cm", superior="-y")
    )
    assert np.allclose(ds.get("p").vertices, v, atol=1e-3)
    assert np.array_equal(ds.superior, [0, -1, 0])
    with pytest.raises(SinewError):
        parse_axis("up")


def test_manifest_level_errors(tmp_path):
    with pytest.raises(SinewError, match="not found"):
        load_manifest(tmp_path / "none.json")
    (tmp_path / "x.json").write_text("{")
    with pytest.raises(SinewError, match="not valid JSON"):
        load_manifest(tmp_path / "x.json")
    with pytest.raises(SinewError, match="format"):
        load_manifest(_write_manifest(tmp_path, [], format="other/1"))
