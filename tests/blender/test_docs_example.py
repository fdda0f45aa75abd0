"""docs/example/ through ``sinew run`` as docs/format.md says, and the report and files it documents.

The documented key tables of docs/format.md are read from the file itself, so a field added to
report.json without documentation (or documented but gone) fails here.
"""

import json
import re
from importlib import import_module

import meshio
import numpy as np
import pytest
from conftest import MODULE, REPO

from tests import ccx

FORMAT_MD = REPO / "docs" / "format.md"
EXAMPLE = REPO / "docs" / "example" / "example_leg.json"
#: documented keys that only some runs have
OPTIONAL_TOP = {"export_failed", "labelmap"}


def documented_keys(after, before):
    """The backticked first-column keys of the table between the lines ``after`` and ``before``."""
    text = FORMAT_MD.read_text()
    section = text[text.index(after) : text.index(before)]
    return set(re.findall(r"^\| `([a-z_0-9]+)` \|", section, re.MULTILINE))


@pytest.fixture(scope="module")
def example_run(sinew, tmp_path_factory):
    out = tmp_path_factory.mktemp("example") / "out"
    cli = import_module(MODULE + ".addon.pipeline.cli")
    code = cli.main(["run", str(EXAMPLE), "--out", str(out), "--workers", "2"])
    return code, out, json.loads((out / "report.json").read_text())


def test_the_example_runs_with_every_object_ok(example_run):
    code, out, report = example_run
    assert code == 0, {k: v["error"] for k, v in report["objects"].items()}
    assert set(report["objects"]) == {"tibia", "calcaneus", "soleus", "tibialis_anterior"}
    assert report["objects"]["soleus"]["stages"]["tendon"]["status"] == "generated"
    anterior = [p for p in report["overlaps"] if p["a"] == "tibialis_anterior" and p["b"] == "tibia"]
    assert anterior[0]["volume_before_mm3"] > 1000 and anterior[0]["volume_after_mm3"] < 1.0


def test_the_output_table_lists_what_is_written(example_run):
    _, out, report = example_run
    text = FORMAT_MD.read_text()
    table = text[text.index("## Output folder") : text.index("## report.json")]
    listed = re.findall(r"^\| `DIR/([^`]+)` \|", table, re.MULTILINE)
    conditional = {"labelmap/", "sinew-error.log"}
    for rel in listed:
        rel = rel.replace("<name>", report["dataset"])
        if rel in conditional:
            assert not (out / rel).exists(), rel
        elif "<object>" in rel:
            assert {p.name for p in (out / "surfaces").iterdir()} == {f"{n}.ply" for n in report["objects"]}
        else:
            assert (out / rel).is_file(), rel
    written = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert written == sorted(report["outputs"])


def test_report_json_has_exactly_the_documented_fields(example_run):
    _, _, report = example_run
    top = documented_keys("Top level:", "Per object (")
    assert set(report) <= top, set(report) - top
    assert top - OPTIONAL_TOP <= set(report), top - OPTIONAL_TOP - set(report)
    per_object = documented_keys("Per object (", "An object that failed")
    stages = documented_keys("The stage records", "## .feb")
    for name, entry in report["objects"].items():
        assert set(entry) == per_object, (name, set(entry) ^ per_object)
        assert set(entry["stages"]) <= stages
    assert set(report["objects"]["soleus"]["stages"]) == stages


def test_the_documented_sets_and_arrays_are_in_the_files(example_run):
    _, out, _ = example_run
    feb = (out / "example_leg.feb").read_text()
    for name in ("soleus_attach_tibia", "soleus_tendon_nodes", "tibialis_anterior_attach_tibia"):
        assert f'<NodeSet name="{name}">' in feb, name
    assert '<Elements type="tet4" name="soleus_tendon">' in feb and 'name="tibia_rigid"' in feb
    inp = meshio.read(out / "example_leg.inp")
    assert {"NALL", "SOLEUS_N", "SOLEUS_ATTACH_TIBIA", "SOLEUS_TENDON_N", "FIXED"} <= set(inp.point_sets)
    assert {"SOLEUS", "SOLEUS_BODY", "SOLEUS_TENDON", "SOFT_TISSUE"} <= set(inp.cell_sets)
    vtu = meshio.read(out / "example_leg.vtu")
    assert set(vtu.cell_data) == {"object_id", "role_id", "tendon", "in_solve", "fibre"}
    fibre, role = vtu.cell_data["fibre"][0], vtu.cell_data["role_id"][0]
    muscle = role == int(vtu.field_data["role_id:muscle"][0])
    assert np.allclose(np.linalg.norm(fibre[muscle], axis=1), 1.0) and not fibre[~muscle].any()
    assert {"nodeset_attachment:tibia", "nodeset_tendon"} <= set(vtu.point_data)
    assert int(vtu.field_data["object_id:soleus"][0]) == 1 and int(vtu.field_data["role_id:muscle"][0]) == 1
    assert len(vtu.points) == len(inp.points)


def test_ccx_solves_the_example_as_format_md_says(example_run, tmp_path):
    _, out, _ = example_run
    _, displacement = ccx.solve(out / "example_leg.inp", tmp_path)
    assert len(displacement) > 0 and np.isfinite(displacement).all() and np.abs(displacement).max() > 0


def test_the_batch_writes_the_abaqus_inp_when_asked(example_run, tmp_path):
    """``inp_flavour = "abaqus"`` (export parameter): the batch's .inp has only keywords Abaqus
    takes (no ``SOLVER=``), meshio reads it with every set filled; the default one names the
    CalculiX solver (and ccx solves it, above)."""
    _, out, _ = example_run
    params = tmp_path / "abaqus.toml"
    params.write_text('[export]\ninp_flavour = "abaqus"\n')
    cli = import_module(MODULE + ".addon.pipeline.cli")
    again = tmp_path / "out"
    code = cli.main(
        ["run", str(out / "example_leg.blend"), "--out", str(again), "--stages", "export", "--params", str(params)]
    )
    assert code == 0
    abaqus = (again / "example_leg.inp").read_text()
    assert "*STATIC\n" in abaqus and "SOLVER=" not in abaqus
    assert "*STATIC, SOLVER=" in (out / "example_leg.inp").read_text()
    mesh = meshio.read(again / "example_leg.inp", file_format="abaqus")
    assert len(mesh.points) == len(meshio.read(out / "example_leg.inp", file_format="abaqus").points)
    assert mesh.point_sets and all(len(ids) for ids in mesh.point_sets.values())
    report = json.loads((again / "report.json").read_text())
    assert report["parameters"]["inp_flavour"] == "abaqus"
