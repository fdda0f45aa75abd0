"""A run that fails its input check writes nothing (issue 18 item 5), through the process
``./sinew run`` starts (tools/run_in_bpy.py): no output folder, so the corrected rerun runs."""

import subprocess
import sys

import pytest
from conftest import REPO

EXAMPLE = REPO / "docs" / "example" / "example_leg.json"


def run(*args, cwd):
    done = subprocess.run(
        [sys.executable, str(REPO / "tools" / "run_in_bpy.py"), "run", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )
    return done.returncode, [line for line in done.stderr.splitlines() if line.startswith("[sinew]")]


@pytest.mark.parametrize("case", ["bad manifest", "stages typo", "cohort stages typo", "missing params"])
def test_a_refused_run_writes_nothing(tmp_path, case):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "sinew-dataset/1", "objects": [')
    out = tmp_path / "out"
    args = {
        "bad manifest": (bad, "--out", out),
        "stages typo": (EXAMPLE, "--out", out, "--stages", "smoth"),
        "cohort stages typo": (EXAMPLE, bad, "--out", out, "--stages", "smoth"),
        "missing params": (EXAMPLE, "--out", out, "--params", tmp_path / "nope.toml"),
    }[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    code, lines = run(*args, cwd=tmp_path)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("[sinew] error: "), lines
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no out/, no temporary folder


def test_a_cohort_writes_only_the_subjects_that_pass_their_check(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "sinew-dataset/1", "objects": [')
    out = tmp_path / "cohort"
    code, lines = run(EXAMPLE, bad, "--out", out, "--stages", "smooth", cwd=tmp_path)
    assert code == 2 and any("bad.json is not valid JSON" in line for line in lines), lines
    assert sorted(p.name for p in out.iterdir()) == ["example_leg"]
    assert (out / "example_leg" / "report.json").is_file()
