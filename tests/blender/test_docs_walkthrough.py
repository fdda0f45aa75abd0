"""The README's walk-through (*First model in Blender*) works as written: docs/walkthrough.py
clicks through it with the installed extension, and every menu item, panel and button the
section names exists under that name."""

import importlib.util
import re

import bpy
import pytest
from conftest import MODULE, REPO

README = REPO / "README.md"


def walkthrough():
    spec = importlib.util.spec_from_file_location("walkthrough", REPO / "docs" / "walkthrough.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def section():
    text = README.read_text()
    return " ".join(text[text.index("## First model in Blender") : text.index("### The Sinew panel and menus")].split())


def interface_names(sinew):
    """What the interface shows: operator labels, panel labels, the File menus' entries."""
    from importlib import import_module

    operators = {getattr(bpy.ops.sinew, name).get_rna_type().name for name in dir(bpy.ops.sinew)}
    panels = {cls.bl_label for cls in import_module(MODULE + ".panels").CLASSES}
    menus = set()
    for module, function in (("dataset_import", "menu_import"), ("export", "menu_export")):
        code = getattr(import_module(f"{MODULE}.operators.{module}"), function).__code__
        menus |= {c for c in code.co_consts if isinstance(c, str)}
    return operators, panels, menus


def test_every_name_in_the_walkthrough_is_in_the_interface(sinew):
    operators, panels, menus = interface_names(sinew)
    text = section()
    for label in re.findall(r"\*\*(\d\. [^*]+)\*\*", text):  # the stage panels, e.g. **1. Smoothing**
        assert label in panels, label
    named = re.findall(r"(?<!\*)\*([A-Z][^*]+)\*(?!\*)", text)  # *Smooth Surfaces*, *Sinew Dataset (.json)*
    interface = operators | panels | menus
    places = {"Sinew", "Superior", "Missing Tendon To", "Tet Meshes", "Tet Cut Views", "Run All"}
    for name in named:
        assert name in interface or name in places, name
    assert (
        "Run All" in operators
        and "Superior" == bpy.types.Scene.bl_rna.properties["sinew"].fixed_type.properties["superior"].name
    )
    assert (
        "Missing Tendon To" == bpy.types.Object.bl_rna.properties["sinew"].fixed_type.properties["tendon_towards"].name
    )
    steps = walkthrough().STEPS
    for words, operator, _, image in steps:  # the script clicks what the README says, in its order
        label = getattr(bpy.ops.sinew, operator).get_rna_type().name
        assert words in menus | {label} or words.split(" > ")[-1] in menus, (words, label)
        assert words.split(" > ")[-1] in text, words
        if image:
            assert f"docs/images/{image}" in text and (REPO / "docs" / "images" / image).stat().st_size < 150_000
    positions = [text.index(words.split(" > ")[-1]) for words, *_ in steps]
    assert positions == sorted(positions)


@pytest.fixture(scope="module")
def walked(sinew, tmp_path_factory):
    images, work = tmp_path_factory.mktemp("images"), tmp_path_factory.mktemp("work")
    results = walkthrough().run(package=MODULE, images=images, work=work, log=lambda line: None)
    return results, images, work, bpy.context.scene


def test_the_walkthrough_runs_as_written(walked):
    results, images, work, scene = walked
    assert all(r == {"FINISHED"} for r in results.values()), results
    surfaces = {o.name: o for o in scene.objects if o.sinew.kind == "surface"}
    assert set(surfaces) == {"tibia", "calcaneus", "soleus", "tibialis_anterior"}
    assert scene.sinew.superior == "+z" and surfaces["soleus"].sinew.tendon_towards == "calcaneus"
    assert "sinew_tendon_length_mm" in surfaces["soleus"] and "sinew_tendon_length_mm" not in surfaces["tibia"]
    from importlib import import_module

    states = import_module(MODULE + ".operators.common").stage_states(scene)
    assert {k: v["state"] for k, v in states.items()} == {
        s: "done" for s in ("smooth", "hulls", "tendon", "self_intersections", "overlaps", "tetmesh")
    }
    assert len([o for o in scene.objects if o.sinew.kind == "tet_mesh"]) == 4
    assert len([o for o in scene.objects if o.sinew.kind == "tet_cut"]) == 4
    assert (work / "example_leg.inp").stat().st_size > 0
    assert "Sinew generated tendon" in surfaces["soleus"].data.materials
    for image in (
        "walkthrough-1-import.png",
        "walkthrough-2-hulls.png",
        "walkthrough-3-tendon.png",
        "walkthrough-4-tets.png",
    ):
        assert 1000 < (images / image).stat().st_size < 150_000, image
