"""Issue 13's acceptance: the real lower leg made scan-like (1 x 1 x 4 mm voxels, surface nets, cut by
a field of view through the tibia and fibula shafts, specks and touching sheets injected) runs
through the batch with every structure ok, and CalculiX solves what it wrote."""

import json
from importlib import import_module

import numpy as np
import pytest
from conftest import MODULE, SCENES

from tests import scanlike
from tests import ccx

Z_CUT = 390.0  # mm: through the shafts of tibia and fibula
COARSE = "muscle_facet_size = 8.0\nmuscle_facet_distance = 1.0\nmuscle_cell_size = 6.0\nmuscle_cell_radius_edge = 2.0\n"
# no interfaces: this lower leg's gastrocnemius heads stand on their tendon ends (no femur in the scene) and
# sliding contact keeps ccx from converging for minutes (issue 15); tests/core/test_fe_real.py solves contact
NO_INTERFACES = "[export]\ninterface_distance = 0.0\n"


@pytest.fixture(scope="module")
def scan_run(sinew, tmp_path_factory):
    folder = tmp_path_factory.mktemp("scanlike")
    manifest = scanlike.write_dataset(SCENES / "vhf_lower_leg_l.json", folder / "in", z_max=Z_CUT)
    params = folder / "coarse.toml"
    params.write_text("[tetmesh]\n" + COARSE + NO_INTERFACES)
    out = folder / "out"
    code = import_module(MODULE + ".addon.pipeline.cli").main(
        ["run", str(manifest), "--out", str(out), "--params", str(params), "--workers", "2"]
    )
    return out, json.loads((out / "report.json").read_text()), code


def test_every_scan_like_structure_is_ok_and_cut_regions_are_kept(scan_run):
    _, report, code = scan_run
    assert code == 0
    objects = report["objects"]
    assert len(objects) == 10 and all(o["status"] == "ok" for o in objects.values()), {
        n: o.get("error") for n, o in objects.items() if o["status"] != "ok"
    }
    for name, entry in objects.items():
        assert entry["stages"]["self_intersections"]["pairs_after"] == 0, name
        assert entry["stages"]["tetmesh"]["inverted"] == 0, name
    # the tibia and fibula leave the scan at the cut: each keeps its cap as a region
    for bone in ("tibia_l", "fibula_l"):
        assert "cut:1" in json.dumps(objects[bone]["stages"]["self_intersections"]["repair"]), bone


def test_calculix_solves_the_scan_like_model(scan_run):
    out, _, _ = scan_run
    run, displacements = ccx.solve(next(out.glob("*.inp")), out / "ccx")
    assert "*ERROR" not in run.stdout
    assert len(displacements) > 100 and np.isfinite(displacements).all()
