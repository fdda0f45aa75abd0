"""The hostile-input corpus (tests/hostile_inputs.py, issue 17) through the command line.

Each case: its one line, its exit code (0 ok, 1 some objects failed, 2 bad invocation or input,
3 internal error, 130 Ctrl-C), the files written, nothing written outside ``--out``, no
temporary folder or worker process left behind.
"""

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from importlib import import_module
from pathlib import Path

import numpy as np
import pytest
from conftest import MODULE, REPO

import hostile_inputs as hostile

from core.dataset import load_manifest, output_names  # noqa: E402
from core.workers import STALE_FOLDER_S  # noqa: E402

FAST = (
    "smooth_iterations = 5\n[tetmesh]\nmuscle_cell_size = 6.0\nmuscle_facet_size = 6.0\n"
    "bone_cell_size = 10.0\nbone_facet_size = 10.0\n"
)


def cli(*args):
    """``sinew run ...`` in this process: (exit code, stdout, stderr) of Sinew's own lines."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = import_module(MODULE + ".addon.pipeline.cli").main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def listing(folder, skip=None):
    """Every path under ``folder`` (files, folders, links), but not under ``skip``."""
    folder = Path(folder)
    return sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if skip is None or not (p == skip or skip in p.parents)
    )


def worker_folders():
    return {p.name for p in Path(tempfile.gettempdir()).glob("sinew_worker_*")}


@pytest.fixture(scope="module")
def fast_params(tmp_path_factory):
    path = tmp_path_factory.mktemp("params") / "fast.toml"
    path.write_text(FAST)
    return path


@pytest.fixture(scope="module")
def object_run(sinew, tmp_path_factory, fast_params):
    root = tmp_path_factory.mktemp("hostile")
    manifest = hostile.write_object_corpus(root / "in")
    before, workers = listing(root.parent), worker_folders()
    out = root / "out"
    code, stdout, stderr = cli(
        "run", manifest, "--out", out, "--stages", "smooth", "--params", fast_params, "--workers", "1000"
    )
    report = json.loads((out / "report.json").read_text())
    return {
        "root": root,
        "out": out,
        "code": code,
        "stdout": stdout,
        "stderr": stderr,
        "report": report,
        "before": before,
        "workers": workers,
        "manifest": manifest,
    }


def test_object_run_exits_1_and_writes_only_into_out(object_run):
    run = object_run
    assert run["code"] == 1
    assert listing(run["root"].parent, skip=run["out"]) == run["before"] and run["out"].is_dir()
    assert not Path("/tmp/sinew_absolute_escape.ply").exists()
    assert worker_folders() <= run["workers"], "worker temp folders left behind"
    written = listing(run["out"])
    assert [p for p in written if "." in p] == sorted(run["report"]["outputs"])
    assert "Traceback" not in run["stdout"] + run["stderr"]


@pytest.mark.parametrize("case", hostile.OBJECT_CASES, ids=lambda c: c.name)
def test_bad_object_fails_with_its_line(object_run, case):
    entry = object_run["report"]["objects"][hostile.object_key(case)]
    assert entry["status"] == "failed" and re.search(case.message, entry["error"]), entry["error"]
    line = f"[sinew] FAILED {entry['error']}"
    assert "\n" not in entry["error"] and line.replace("\n", "\\n") in object_run["stdout"].splitlines()


def test_good_objects_run_under_safe_unique_names(object_run):
    report, out = object_run["report"], object_run["out"]
    loaded = load_manifest(object_run["manifest"]).names
    expected = output_names(loaded)
    assert report["names"]["objects"] == expected
    for name in loaded:
        entry = report["objects"][name]
        assert entry["status"] == "ok", entry["error"]
        assert entry["file_name"] == expected[name]
        assert (out / "surfaces" / f"{expected[name]}.ply").is_file()
    assert len(list((out / "surfaces").iterdir())) == len(loaded)
    assert "[sinew] names: '../../escape' -> escape" in object_run["stdout"]


def test_workers_are_capped_with_one_line(object_run):
    assert re.search(
        r"^\[sinew\] workers: [12], not 1000: at most one per object and per core", object_run["stdout"], re.MULTILINE
    ), object_run["stdout"]


def test_far_object_is_warned_about(object_run):
    warnings = object_run["report"]["warnings"]
    assert any(re.search(hostile.WARNINGS["far_away"], w) for w in warnings), warnings
    assert "[sinew] warning import: far_away: lies" in object_run["stdout"]


def test_names_that_collide_when_solver_safe_all_reach_the_fe_model(sinew, tmp_path, fast_params):
    folder = tmp_path / "in"
    folder.mkdir()
    entries = hostile.healthy(folder)
    for i, name in enumerate(("Soleus", "soleus", "a b", "a_b")):
        side = np.array([[0.0, 1, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0]][i])
        surface = hostile.sphere_ply(folder, f"m{i}", 5.0, tuple(16.0 * side))
        v, _ = hostile.icosphere(5.0, 1, centre=16.0 * side)
        facing = np.flatnonzero((v - 16.0 * side) @ -side > 3.0)  # the vertices facing the bone
        entries.append(
            {
                "name": name,
                "role": "muscle",
                "surface": surface,
                "attachments": [{"bone": hostile.GOOD_BONE, "vertices": facing.tolist()}],
            }
        )
    entries[0]["name"] = "../../Tibia"
    for entry in entries[1:]:
        entry["attachments"][0]["bone"] = "../../Tibia"
    manifest = folder / "m.json"
    manifest.write_text(json.dumps({"format": "sinew-dataset/1", "name": "../../x", "objects": entries}))
    out = tmp_path / "out"
    code, _, _ = cli("run", manifest, "--out", out, "--stages", "smooth,hulls,tetmesh,export", "--params", fast_params)
    report = json.loads((out / "report.json").read_text())
    assert code == 0, [e["error"] for e in report["objects"].values()]
    assert sorted(p.name for p in out.glob("x.*")) == ["x.blend", "x.feb", "x.inp", "x.vtu"]
    assert not (tmp_path.parent / "x.feb").exists() and not list(tmp_path.parent.glob("*Tibia*"))
    inp = (out / "x.inp").read_text()
    names = report["names"]["objects"]
    for name in ("Soleus", "soleus", "a b", "a_b"):
        assert f"*ELSET, ELSET={names[name].upper()}" in inp.upper() or names[name].upper() in inp.upper()
        assert report["objects"][name]["node_sets"].get(f"attachment:{names['../../Tibia']}", 0) > 0
    assert len({names[n].upper() for n in names}) == len(names)


@pytest.mark.parametrize("case", hostile.MANIFEST_CASES, ids=lambda c: c.name)
def test_bad_manifest_exit_2_and_nothing_written(sinew, tmp_path, case):
    (tmp_path / "in").mkdir()
    manifest = case.build(tmp_path / "in")
    before = listing(tmp_path)
    code, _, stderr = cli("run", manifest, "--out", tmp_path / "out")
    assert code == 2
    (line,) = stderr.splitlines()
    assert line.startswith("[sinew] error: ") and re.search(case.message, line), line
    assert listing(tmp_path) == before


BAD_INVOCATIONS = [(case, "params") for case in hostile.PARAMS_CASES] + [
    (case, "options") for case in hostile.CLI_CASES
]


@pytest.mark.parametrize("case, kind", BAD_INVOCATIONS, ids=lambda c: getattr(c, "name", None))
def test_bad_parameter_file_or_command_line_exit_2_and_nothing_written(sinew, tmp_path, case, kind):
    (tmp_path / "in").mkdir()
    manifest = hostile.write_object_corpus(tmp_path / "in", cases=())
    built = case.build(tmp_path)
    options = ["--params", built] if kind == "params" else built
    before = listing(tmp_path)
    code, _, stderr = cli("run", manifest, "--out", tmp_path / "out", *options)
    (line,) = stderr.splitlines()
    assert code == 2 and line.startswith("[sinew] error: ") and re.search(case.message, line), line
    assert listing(tmp_path) == before


def test_read_only_out_exit_2_before_any_stage(sinew, tmp_path):
    manifest = hostile.write_object_corpus(tmp_path / "in", cases=())
    out = tmp_path / "out"
    out.mkdir()
    with hostile.read_only(out):
        before = listing(tmp_path)
        code, stdout, stderr = cli("run", manifest, "--out", out, "--force")
    (line,) = stderr.splitlines()
    assert code == 2 and re.fullmatch(
        rf"\[sinew\] error: stage output: cannot write {out}: "
        r"(Operation not permitted|Permission denied)",
        line,
    ), line
    assert "smooth" not in stdout and listing(tmp_path) == before


def test_corrected_rerun_after_a_typo_runs(sinew, tmp_path, fast_params):
    manifest = hostile.write_object_corpus(tmp_path / "in", cases=())
    out = tmp_path / "out"
    assert cli("run", manifest, "--out", out, "--stages", "smoth")[0] == 2
    assert not out.exists()
    assert cli("run", manifest, "--out", out, "--stages", "smooth", "--params", fast_params)[0] == 0


def test_force_rerun_of_another_manifest_replaces_only_the_old_outputs(sinew, tmp_path, fast_params):
    first = hostile.write_object_corpus(tmp_path / "a", cases=(), name="first")
    second = tmp_path / "b" / "second.json"
    second.parent.mkdir()
    doc = json.loads(first.read_text())
    doc["name"], doc["objects"] = "second", doc["objects"][:1]
    for entry in doc["objects"]:
        entry["surface"] = str(first.parent / entry["surface"])
    second.write_text(json.dumps(doc))
    out = tmp_path / "out"
    assert cli("run", first, "--out", out, "--stages", "smooth", "--params", fast_params)[0] == 0
    (out / "notes.txt").write_text("mine")
    code, _, stderr = cli("run", second, "--out", out, "--stages", "smooth", "--params", fast_params)
    assert code == 2 and "exists and is not empty (use --force" in stderr
    assert cli("run", second, "--out", out, "--stages", "smooth", "--params", fast_params, "--force")[0] == 0
    report = json.loads((out / "report.json").read_text())
    assert sorted(listing(out)) == sorted(["notes.txt", "surfaces", *report["outputs"]])
    assert not (out / "first.blend").exists() and (out / "second.blend").is_file()
    assert not [p for p in tmp_path.iterdir() if ".sinew-partial-" in p.name]


def test_internal_error_exit_3_traceback_in_out(sinew, tmp_path, fast_params, monkeypatch):
    """A bug (here: the surface writer raising what no input can make it raise) is exit code 3,
    one line, the traceback in OUT/sinew-error.log; the rerun is not refused for that log."""
    batch = import_module(MODULE + ".addon.pipeline.batch")
    manifest = hostile.write_object_corpus(tmp_path / "in", cases=())
    out = tmp_path / "out"

    def broken(*args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(batch, "write_surfaces", broken)
    code, _, stderr = cli("run", manifest, "--out", out, "--stages", "smooth", "--params", fast_params)
    assert code == 3
    (line,) = stderr.splitlines()
    assert (
        line == f"[sinew] internal error: ZeroDivisionError: a bug; traceback in {out / 'sinew-error.log'} "
        "(please report it)"
    )
    assert listing(out) == ["sinew-error.log"] and "Traceback" in (out / "sinew-error.log").read_text()
    assert not [p for p in tmp_path.iterdir() if ".sinew-partial-" in p.name]
    monkeypatch.undo()
    assert cli("run", manifest, "--out", out, "--stages", "smooth", "--params", fast_params)[0] == 0
    assert not (out / "sinew-error.log").exists()


# --- interrupted runs, in a process of their own --------------------------------------------------


def _session_processes(sid):
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == sid and fields[0] != "Z":
                found.append(int(pid))
        except (OSError, IndexError, ValueError):
            continue
    return found


def _start_slow_run(tmp_path, out):
    """``tools/run_in_bpy.py run`` of a slow smoothing (in its own session); returns the process
    once the smoothing has begun."""
    manifest = hostile.write_object_corpus(tmp_path / "in", cases=(), subdivisions=hostile.SLOW_SUBDIVISIONS)
    params = tmp_path / "slow.toml"
    params.write_text("smooth_iterations = 100000\n")
    proc = subprocess.Popen(
        [
            sys.executable,
            str(REPO / "tools" / "run_in_bpy.py"),
            "run",
            str(manifest),
            "--out",
            str(out),
            "--stages",
            "smooth",
            "--params",
            str(params),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # a terminal's foreground job has SIGINT at its default; a shell that started these tests
        # in the background (`cmd &`) passes SIGINT down ignored, and the run would never see it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines = []
    deadline = time.monotonic() + 120
    for line in proc.stdout:
        lines.append(line)
        if (line.startswith("[sinew] smooth: ") and "object(s)" in line) or time.monotonic() > deadline:
            break
    # the workers start once the stage has read its 2.6 M triangles from the scene
    while not _worker_folders_of(proc) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)  # the workers are smoothing
    return proc, lines


def test_ctrl_c_is_one_line_exit_130_and_leaves_nothing(sinew, tmp_path):
    out = tmp_path / "out"
    workers = worker_folders()
    proc, _ = _start_slow_run(tmp_path, out)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stdout + stderr
    assert [line for line in stderr.splitlines() if "[sinew]" in line] == [
        f"[sinew] interrupted; {out} was left as it was"
    ]
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".sinew-partial-" in p.name]
    assert not _session_processes(proc.pid), "worker processes left running"
    assert worker_folders() <= workers


def test_a_closed_output_stops_the_run_as_ctrl_c_does_not_as_an_internal_error(sinew, tmp_path):
    """``./sinew run ... | head``: once the reader is gone the next progress line cannot be
    written; before, that was an "internal error ... please report it" with a traceback file."""
    out = tmp_path / "out"
    workers = worker_folders()
    proc, _ = _start_slow_run(tmp_path, out)
    proc.stdout.close()  # head has its lines and exits
    stderr = proc.stderr.read()
    assert proc.wait(timeout=120) == 141, stderr
    assert "Traceback" not in stderr and "internal error" not in stderr
    assert [line for line in stderr.splitlines() if "[sinew]" in line] == [
        f"[sinew] stopped: the output was closed; {out} was left as it was"
    ]
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".sinew-partial-" in p.name]
    assert not _session_processes(proc.pid), "worker processes left running"
    assert worker_folders() <= workers


def _worker_folders_of(proc):
    """The folders of a run's workers: each one's command line's last but one argument."""
    folders = set()
    for pid in _session_processes(proc.pid):
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if len(argv) > 3 and b"sinew_worker_" in argv[-3]:
            folders.add(Path(argv[-3].decode()))
    return folders


def test_killed_run_is_named_and_cleaned_up_on_rerun(sinew, tmp_path, fast_params):
    """``kill -9`` of the process group: the rerun removes the run's partial output and its
    workers' folders."""
    out = tmp_path / "out"
    proc, _ = _start_slow_run(tmp_path, out)
    workers = _worker_folders_of(proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert workers and all(folder.is_dir() for folder in workers)
    stale = time.time() - STALE_FOLDER_S - 1
    for folder in workers:
        os.utime(folder, (stale, stale))
    (left,) = [p for p in tmp_path.iterdir() if ".sinew-partial-" in p.name]
    assert not out.exists()
    code, stdout, _ = cli(
        "run", tmp_path / "in" / "hostile.json", "--out", out, "--stages", "smooth", "--params", fast_params
    )
    assert code == 0
    assert (
        f"[sinew] note: an earlier run into {out} was interrupted (pid {proc.pid}); removed its temporary "
        f"folder {left.name}" in stdout
    )
    assert not left.exists() and (out / "report.json").is_file()
    assert not [folder for folder in workers if folder.exists()]


def test_blend_source_objects_get_safe_unique_names(scene, tmp_path, fast_params):
    """A .blend's objects keep their names in the scene's file only: what is written, and the
    attachment groups pointing at a renamed bone, take the output_names() names."""
    import bpy

    meshdata = import_module(MODULE + ".addon.adapters.meshdata")
    bone_v, bone_f = hostile.icosphere(12.0, 1)
    bone = meshdata.new_mesh_object("Tibia L", scene, bone_v, bone_f, scene.collection)
    bone.sinew.role, bone.sinew.kind = "bone", "surface"
    for i, name in enumerate(("Soleus", "soleus")):
        v, f = hostile.icosphere(5.0, 1, centre=(0.0, 0.0, 16.0 + 12.0 * i))
        muscle = meshdata.new_mesh_object(name, scene, v, f, scene.collection)
        muscle.sinew.role, muscle.sinew.kind = "muscle", "surface"
        meshdata.set_vertex_group(muscle, meshdata.ATTACHMENT_PREFIX + "Tibia L", np.flatnonzero(v[:, 2] < 13.0))
    source = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(source), copy=True)
    out = tmp_path / "out"
    code, _, _ = cli("run", source, "--out", out, "--stages", "smooth", "--params", fast_params)
    report = json.loads((out / "report.json").read_text())
    assert code == 0, report
    names = report["names"]["objects"]
    assert names["Tibia L"] == "Tibia_L" and names["Soleus"] == "Soleus" and names["soleus"].startswith("soleus_")
    assert sorted(p.name for p in (out / "surfaces").iterdir()) == sorted(f"{n}.ply" for n in names.values())
    assert {report["objects"][n]["file_name"] for n in names} == set(names.values())
    bpy.ops.wm.open_mainfile(filepath=str(out / "scene.blend"))
    written = bpy.context.scene.objects
    assert {g.name for g in written[names["soleus"]].vertex_groups} == {meshdata.ATTACHMENT_PREFIX + "Tibia_L"}


# --- limits (issue 17): the object fails with the parameter to raise, the run goes on -------------


def _healthy_manifest(folder, subdivisions=1):
    folder.mkdir(parents=True, exist_ok=True)
    manifest = folder / "pair.json"
    manifest.write_text(
        json.dumps(
            {
                "format": "sinew-dataset/1",
                "name": "pair",
                "units": "mm",
                "superior": "+z",
                "objects": hostile.healthy(folder, subdivisions),
            }
        )
    )
    return manifest


def test_time_limit_fails_each_object_with_one_line(sinew, tmp_path):
    params = tmp_path / "slow.toml"
    params.write_text("smooth_iterations = 100000\n[limits]\nworker_time_limit = 1\n")
    workers = worker_folders()
    code, stdout, _ = cli(
        "run",
        _healthy_manifest(tmp_path / "in", hostile.SLOW_SUBDIVISIONS),
        "--out",
        tmp_path / "out",
        "--stages",
        "smooth",
        "--params",
        params,
    )
    assert code == 1
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    for name in (hostile.GOOD_BONE, hostile.GOOD_MUSCLE):
        line = (
            f"object {name!r}, stage smooth: stopped after 1 s while smoothing: the time limit per object "
            "(parameter worker_time_limit)"
        )
        assert report["objects"][name]["error"] == line
        assert f"[sinew] FAILED {line}" in stdout.splitlines()
    assert worker_folders() <= workers


def test_a_sizing_above_the_tet_limit_is_refused_before_meshing(sinew, tmp_path):
    params = tmp_path / "fine.toml"
    params.write_text(
        "[tetmesh]\nmuscle_cell_size = 0.1\nmuscle_facet_size = 0.1\nmuscle_facet_distance = 0.01\n"
        "tet_max_count = 100000\n"
    )
    started = time.perf_counter()
    code, stdout, _ = cli(
        "run", _healthy_manifest(tmp_path / "in"), "--out", tmp_path / "out", "--stages", "tetmesh", "--params", params
    )
    assert code == 1 and time.perf_counter() - started < 120
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["objects"][hostile.GOOD_BONE]["status"] == "ok"  # bones keep their own sizing
    error = report["objects"][hostile.GOOD_MUSCLE]["error"]
    assert re.fullmatch(
        rf"object {hostile.GOOD_MUSCLE!r}, stage tetmesh: the sizing would make about [\d.e+]+ "
        r"tets \([\d.e+]+ mm\^3 at a 0\.2 mm edge, set by the cell size\), more than tet_max_count = "
        r"100000: raise muscle_cell_size, or raise tet_max_count",
        error,
    ), error


def test_workers_of_a_killed_run_exit_and_remove_their_folders(sinew, tmp_path):
    """``kill -9`` of the run alone (not its process group): its workers notice and go."""
    proc, _ = _start_slow_run(tmp_path, tmp_path / "out")
    folders = _worker_folders_of(proc)
    assert folders and all(folder.is_dir() for folder in folders)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    deadline = time.monotonic() + 15
    while (_session_processes(proc.pid) or any(f.exists() for f in folders)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _session_processes(proc.pid), "worker processes left running"
    assert not [f for f in folders if f.exists()]
