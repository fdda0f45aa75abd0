"""Every benchmark script runs in its --quick mode (so the benchmarks cannot rot unnoticed)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = sorted((ROOT / "bench").glob("bench_*.py"))


def test_every_script_is_covered():
    assert {p.stem for p in SCRIPTS} >= {
        "bench_smooth",
        "bench_self_intersections",
        "bench_overlaps",
        "bench_tetmesh",
        "bench_pipeline",
        "bench_scaling",
        "bench_repair",
    }


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_quick_run(script):
    proc = subprocess.run(
        [sys.executable, str(script), "--quick"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    lines = proc.stdout.splitlines()
    # every script prints at least one table: a header line followed by a rule of dashes
    rules = [i for i, line in enumerate(lines) if line and set(line) == {"-"}]
    assert rules and all(i > 0 and lines[i - 1].strip() for i in rules), proc.stdout
    assert len(lines) > rules[0] + 1, "table has no rows:\n" + proc.stdout
