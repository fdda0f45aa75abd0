"""The batch command on the built-in phantom, every stage, as ``./sinew demo`` runs it."""

import json
from importlib import import_module

from conftest import MODULE

from core.phantom import KNOWN


def inp_tetrahedra(path):
    """Element lines under the CalculiX file's ``*ELEMENT, TYPE=C3D4`` blocks."""
    count, in_tets = 0, False
    for line in path.read_text().splitlines():
        if line.startswith("*"):
            in_tets = line.upper().startswith("*ELEMENT") and "TYPE=C3D4" in line.upper()
        elif in_tets and line.strip():
            count += 1
    return count


def test_batch_on_the_phantom(sinew, tmp_path):
    cli = import_module(MODULE + ".addon.pipeline.cli")
    out = tmp_path / "phantom"
    assert cli.main(["run", "phantom", "--out", str(out), "--workers", "2"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["objects"]) == set(KNOWN["bones"]) | set(KNOWN["muscles"])
    for name, entry in report["objects"].items():
        assert entry["status"] == "ok" and entry["error"] is None, (name, entry["error"])
        assert entry["tets"]["elements"] > 100 and entry["tets"]["inverted"] == 0, name
    for ext in ("inp", "feb", "vtu", "blend"):
        assert (out / f"phantom.{ext}").stat().st_size > 0, ext
    # each FE file's entry names it relative to the output folder (not the run's staging folder)
    paths = {fmt: entry["path"] for fmt, entry in report["files"].items()}
    assert paths == {fmt: f"phantom.{fmt}" for fmt in ("feb", "inp", "vtu")}
    assert inp_tetrahedra(out / "phantom.inp") == sum(e["tets"]["elements"] for e in report["objects"].values())
