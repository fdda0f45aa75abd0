"""docs/example/: the minimal dataset of docs/format.md stays what its script writes, and loads."""

import importlib.util
import json

from conftest import REPO

from core.dataset import load_manifest

EXAMPLE = REPO / "docs" / "example"


def make_example():
    spec = importlib.util.spec_from_file_location("make_example", EXAMPLE / "make_example.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_example_is_what_its_script_writes(tmp_path):
    manifest = make_example().write(tmp_path)
    written = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    committed = sorted(
        p.relative_to(EXAMPLE).as_posix() for p in EXAMPLE.rglob("*") if p.is_file() and p.suffix in (".json", ".obj")
    )
    assert written == committed
    for rel in written:
        assert (tmp_path / rel).read_bytes() == (EXAMPLE / rel).read_bytes(), rel
    assert manifest.name == "example_leg.json"


def test_the_example_loads_without_problems_and_is_small():
    dataset = load_manifest(EXAMPLE / "example_leg.json")
    assert dataset.problems == {} and dataset.warnings == []
    assert dataset.names == ["tibia", "calcaneus", "soleus", "tibialis_anterior"]
    soleus, anterior = dataset.get("soleus"), dataset.get("tibialis_anterior")
    assert soleus.missing_tendon == "calcaneus" and [a.bone for a in soleus.attachments] == ["tibia"]
    assert len(anterior.tendons) == 1 and len(anterior.tendons[0]) > 16
    assert sum(p.stat().st_size for p in EXAMPLE.rglob("*") if p.is_file()) < 200_000


def test_format_md_shows_the_example_manifest_keys():
    """The abridged manifest in docs/format.md has the example's keys and objects."""
    text = (REPO / "docs" / "format.md").read_text()
    doc = json.loads((EXAMPLE / "example_leg.json").read_text())
    for key in ("format", "name", "units", "superior", "objects"):
        assert f'"{key}": ' in text, key
    for entry in doc["objects"]:
        assert f'"name": "{entry["name"]}", "role": "{entry["role"]}", "surface": "{entry["surface"]}"' in text
