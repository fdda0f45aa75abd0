"""The hostile-input corpus (tests/hostile_inputs.py, issue 17) through core: every bad manifest,
surface and parameter file gives its one line; names become safe, unique file and solver names;
the output folder is written all at once and only what a run owns is replaced."""

import json
import os
import re
import time
from pathlib import Path

import pytest
from conftest import SCENES

import hostile_inputs as hostile

from core import parameters  # noqa: E402
from core.dataset import MAX_NAME_CHARS, load_manifest, output_names  # noqa: E402
from core.errors import SinewError, one_line  # noqa: E402
from core.fe_model import safe_name  # noqa: E402
from core.output_folder import MARKER, OutputFolder  # noqa: E402


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile")
    return load_manifest(hostile.write_object_corpus(folder))


@pytest.mark.parametrize("case", hostile.OBJECT_CASES, ids=lambda c: c.name)
def test_bad_object_is_one_line_and_the_rest_loads(corpus, case):
    key = hostile.object_key(case)
    assert key in corpus.problems, sorted(corpus.problems)
    line = corpus.problems[key]
    assert "\n" not in line and "Traceback" not in line
    assert line.startswith(f"object {case.name!r}, stage import: " if case.key is None else "object "), line
    assert ", stage import: " in line and re.search(case.message, line), line


def test_every_good_object_of_the_corpus_loads(corpus):
    assert set(corpus.names) == {hostile.GOOD_BONE, hostile.GOOD_MUSCLE, *hostile.NAME_CASES, "off_sphere", "far_away"}
    assert len(corpus.problems) == len(hostile.OBJECT_CASES)
    assert corpus.get(hostile.GOOD_MUSCLE).attachments[0].bone == hostile.GOOD_BONE
    assert len(corpus.get("off_sphere").faces) == 80
    (warning,) = corpus.warnings
    assert re.search(hostile.WARNINGS["far_away"], "import: " + warning), warning


@pytest.mark.parametrize("case", hostile.MANIFEST_CASES, ids=lambda c: c.name)
def test_bad_manifest_is_one_line(tmp_path, case):
    with pytest.raises(SinewError) as err:
        load_manifest(case.build(tmp_path))
    line = str(err.value)
    assert "\n" not in line and re.search(case.message, line), line
    assert err.value.stage == "import"


@pytest.mark.parametrize("case", hostile.PARAMS_CASES, ids=lambda c: c.name)
def test_bad_parameter_file_is_one_line(tmp_path, case):
    with pytest.raises(SinewError) as err:
        parameters.load_toml(case.build(tmp_path))
    assert "\n" not in str(err.value) and re.search(case.message, str(err.value)), str(err.value)


def test_parameter_tables_of_their_own_stage_load(tmp_path):
    path = tmp_path / "p.toml"
    parameters.save_toml(path, parameters.defaults() | {"smooth_iterations": 7})
    assert parameters.load_toml(path)["smooth_iterations"] == 7
    path.write_text("smooth_iterations = 8\n[tetmesh]\nmuscle_cell_size = 4.0\n")
    values = parameters.load_toml(path)
    assert values["smooth_iterations"] == 8 and values["muscle_cell_size"] == 4.0


def test_real_scenes_still_load(tmp_path):
    for manifest in sorted(SCENES.glob("*.json")):
        ds = load_manifest(manifest)
        assert ds.problems == {} and ds.warnings == [] and ds.objects, manifest.name
        assert output_names(ds.names) == {n: n for n in ds.names}  # real names are kept


# --- names ------------------------------------------------------------------------------------


def test_output_names_are_safe_unique_and_short():
    names = [*hostile.NAME_CASES, "a\nb", "", "..", "x" * 300 + "y", "SOLEUS", "A_B"]
    mapped = output_names(names)
    assert list(mapped) == list(dict.fromkeys(names))
    values = list(mapped.values())
    assert len({v.lower() for v in values}) == len(values)  # distinct without regard to case
    for v in values:
        assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", v) and len(v) <= MAX_NAME_CHARS, v
        assert safe_name(v) == v  # the exporters keep them as they are
        assert Path(v).name == v and v not in (".", "..")
    # CalculiX's longest set name (part_ATTACH_bone) stays within its 80 characters
    assert 2 * MAX_NAME_CHARS + len("_ATTACH_") <= 80
    assert mapped["Soleus"] == "Soleus" and mapped["soleus"] != "soleus" and mapped["soleus"].startswith("soleus_")
    assert mapped["../../escape"] == "escape" and mapped["a/b"] == "a_b" and mapped["a b"] != mapped["a_b"]
    assert mapped["x" * 300] != mapped["x" * 300 + "y"] and mapped["x" * 300].startswith("x" * 20)
    assert mapped["con"] == "P_con" and mapped["1st_muscle"] == "P_1st_muscle"
    assert output_names(names) == mapped  # the same every time (a hash, not a counter of the run)


def test_renamed_dataset_points_attachments_at_the_new_names(tmp_path):
    entries = hostile.healthy(tmp_path)
    entries[0]["name"] = "Tibia L"
    entries[1]["attachments"][0]["bone"] = "Tibia L"
    entries[1]["missing_tendon"] = {"towards": "Tibia L"}
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"format": "sinew-dataset/1", "objects": entries}))
    ds = load_manifest(path)
    renamed = ds.renamed(output_names(ds.names))
    muscle = renamed.get(hostile.GOOD_MUSCLE)
    assert renamed.names == ["Tibia_L", hostile.GOOD_MUSCLE]
    assert muscle.attachments[0].bone == "Tibia_L" and muscle.missing_tendon == "Tibia_L"
    assert ds.get("Tibia L")  # the original is left as it was


def test_control_characters_never_reach_a_line():
    err = SinewError("cannot read a\nb\x1b[2J.ply", obj="x\ny", stage="import")
    assert str(err) == "object 'x\\ny', stage import: cannot read a\\nb\\x1b[2J.ply"
    assert one_line("é ü \u2028") == "é ü \\u2028"


# --- the output folder ------------------------------------------------------------------------


def _write(folder, files):
    for rel, text in files.items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_text(text)


def _run(out, files, *, force=False):
    folder = OutputFolder(out, force=force)
    folder.check()
    staging = folder.start()
    assert staging.parent == out.parent and staging.name.startswith(f".{out.name}.sinew-partial-")
    _write(staging, files)
    report = {"outputs": sorted(files) + ["report.json"]}
    (staging / "report.json").write_text(json.dumps(report))
    folder.publish()
    return folder


def test_output_folder_appears_at_once_and_nothing_is_left_beside_it(tmp_path):
    out = tmp_path / "out"
    _run(out, {"a.feb": "1", "surfaces/s.ply": "2"})
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == [
        "a.feb",
        "report.json",
        "surfaces/s.ply",
    ]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    assert (out.stat().st_mode & 0o777) == 0o777 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_force_replaces_only_what_the_last_run_wrote(tmp_path):
    out = tmp_path / "out"
    _run(out, {"first.feb": "1", "surfaces/old.ply": "2"})
    (out / "keep.txt").write_text("mine")
    with pytest.raises(SinewError, match="exists and is not empty"):
        OutputFolder(out).check()
    _run(out, {"second.feb": "3"}, force=True)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == ["keep.txt", "report.json", "second.feb"]
    assert (out / "keep.txt").read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_report_outputs_never_remove_files_outside_out(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("not yours")
    (out / "link.txt").symlink_to(victim)
    (out / "report.json").write_text(json.dumps({"outputs": ["../victim.txt", str(victim), "link.txt"]}))
    _run(out, {"new.feb": "1"}, force=True)
    assert victim.read_text() == "not yours" and (out / "link.txt").is_symlink()


def test_interrupted_runs_are_named(tmp_path):
    out = tmp_path / "out"
    # killed while its stages ran: a temporary folder of a dead process is left beside --out
    dead = tmp_path / f".out.sinew-partial-{2**22 + 12345}-abc"
    dead.mkdir()
    (dead / "half.feb").write_text("x")
    folder = _run(out, {"a.feb": "1"})
    assert any("was interrupted" in note and dead.name in note for note in folder.notes)
    assert not dead.exists()
    # killed while moving its files in: the marker stays, and is named
    (out / MARKER).write_text(json.dumps({"pid": 4242, "writing": ["b.feb"], "replacing": []}))
    (out / "b.feb").write_text("half")
    with pytest.raises(SinewError, match=r"holds an interrupted run \(marker INCOMPLETE left by pid 4242\).*--force"):
        OutputFolder(out).check()
    _run(out, {"c.feb": "1"}, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["c.feb", "report.json"]


def test_a_running_run_is_not_disturbed(tmp_path):
    live = tmp_path / f".out.sinew-partial-{os.getppid()}-abc"
    live.mkdir()
    with pytest.raises(SinewError, match=rf"another Sinew run \(pid {os.getppid()}\) is writing"):
        OutputFolder(tmp_path / "out", force=True).check()
    assert live.exists()


def test_output_folder_refusals_create_nothing(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SinewError, match="is an existing file, not a folder"):
        OutputFolder(tmp_path / "file").check()
    with pytest.raises(SinewError, match="is a file, not a folder"):
        OutputFolder(tmp_path / "file" / "out").check()
    inputs = tmp_path / "in"
    inputs.mkdir()
    (inputs / "m.json").write_text("{}")
    with pytest.raises(SinewError, match=r"holds input files of this run \(m\.json\)"):
        OutputFolder(tmp_path, force=True, inputs=[inputs / "m.json"]).check()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "in"]


def test_read_only_output_folder_is_refused_before_the_run(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    refused = r"cannot write .*ro/out: (Operation not permitted|Permission denied)"
    with hostile.read_only(parent), pytest.raises(SinewError, match=refused):
        OutputFolder(parent / "out").start()
    assert not any(parent.iterdir())
    out = tmp_path / "existing"
    out.mkdir()
    with (
        hostile.read_only(out),
        pytest.raises(
            SinewError,
            match=r"cannot write .*existing: (Operation not "
            r"permitted|Permission denied)",
        ),
    ):
        OutputFolder(out, force=True).start()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing", "ro"]  # its temporary folder is gone


def test_surface_readers_never_allocate_what_a_header_claims(tmp_path):
    from core.surface_io import read_surface

    sparse = tmp_path / "sparse.ply"
    with open(sparse, "wb") as fh:
        fh.write(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3000000\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
            b"end_header\n"
        )
        fh.truncate(1 << 30)  # a 1 GiB hole: only the 36 MB the header asks for are read
    start = time.perf_counter()
    with pytest.raises(SinewError, match=r"not a triangle mesh \(faces with \[0\] vertices\)"):
        read_surface(sparse)  # the hole's zeros: a face of 0 vertices
    assert time.perf_counter() - start < 5


def test_utf8_manifest_with_a_byte_order_mark_loads(tmp_path):
    entries = hostile.healthy(tmp_path)
    entries[0]["name"] = "fémur"
    entries[1]["attachments"][0]["bone"] = "fémur"
    path = tmp_path / "m.json"
    path.write_bytes(
        b"\xef\xbb\xbf" + json.dumps({"format": "sinew-dataset/1", "objects": entries}, ensure_ascii=False).encode()
    )
    ds = load_manifest(path)
    assert ds.problems == {} and ds.names == ["fémur", hostile.GOOD_MUSCLE] and ds.name == "m"
