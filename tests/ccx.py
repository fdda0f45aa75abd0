"""Solving exported models with CalculiX and reading its results in tests (an independent reader,
not the exporter's code)."""

import shutil
import subprocess
from pathlib import Path

import numpy as np


def solve(inp, work):
    """Run ``ccx`` on a copy of ``inp`` in folder ``work``: (completed process, displacements (n, 3))."""
    ccx = shutil.which("ccx")
    assert ccx, "CalculiX (ccx) is not installed; ./sinew installs calculix-ccx"
    work = Path(work)
    work.mkdir(exist_ok=True)
    shutil.copy(inp, work / "model.inp")
    run = subprocess.run(
        [ccx, "-i", "model"],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=1800,
        env={"OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin"},
    )
    assert run.returncode == 0, run.stdout[-2000:]
    return run, np.array(list(read_frd_displacements(work / "model.frd").values()))


def read_frd_displacements(path):
    """Node id -> (ux, uy, uz) from the ASCII DISP block of a CalculiX .frd file."""
    out, lines, i = {}, open(path).read().splitlines(), 0
    while i < len(lines):
        if lines[i].startswith(" -4  DISP"):
            i += 1
            while not lines[i].startswith(" -3"):
                line = lines[i]
                if line.startswith(" -1"):
                    out[int(line[3:13])] = tuple(float(line[13 + 12 * k : 25 + 12 * k]) for k in range(3))
                i += 1
        i += 1
    return out
