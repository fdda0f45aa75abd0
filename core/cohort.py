"""A cohort's summary: every subject's ``report.json`` under one folder in one table and one plot.

A cohort run (``sinew run a.json b.json --out DIR``, or one job-array task per subject) writes
``DIR/<subject>/report.json``. :func:`cohort_report` gathers them into ``DIR/cohort.csv`` (one row
per subject: time, objects, failures, tets, each stage's seconds) and ``DIR/cohort.png`` (per
subject: total time, tets, failed objects). The plot is matplotlib's where it imports (the test
venvs), else a plain bar chart written with numpy and zlib (Blender ships no matplotlib).
A subject folder without a readable report (a task that died) is a row with status ``no report``.
"""

import csv
import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SinewError, one_line
from .output_folder import REPORT

CSV_NAME = "cohort.csv"
PLOT_NAME = "cohort.png"
#: the columns before the stage times
COLUMNS = ("subject", "dataset", "status", "total_s", "objects", "ok", "failed", "tets", "nodes")


@dataclass
class CohortReport:
    rows: list = field(default_factory=list)  # one dict per subject, keys COLUMNS + "<stage>_s"
    csv_path: Path = None
    plot_path: Path = None
    plot_backend: str = None  # "matplotlib" | "numpy"

    @property
    def failed_subjects(self) -> list[str]:
        return [r["subject"] for r in self.rows if r["status"] != "ok"]


def subject_row(folder: Path | str) -> dict:
    """The summary row of one subject's output folder."""
    folder = Path(folder)
    row = {
        "subject": folder.name,
        "dataset": "",
        "status": "no report",
        "total_s": None,
        "objects": 0,
        "ok": 0,
        "failed": 0,
        "tets": 0,
        "nodes": 0,
    }
    try:
        report = json.loads((folder / REPORT).read_text(encoding="utf-8"))
        objects = report["objects"]
        timings = report.get("timings_s", {})
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return row
    failed = [name for name, o in objects.items() if o.get("status") != "ok"]
    tets = [o.get("tets") or {} for o in objects.values()]
    row.update(
        dataset=str(report.get("dataset", "")),
        status="failed" if failed else "ok",
        total_s=timings.get("total"),
        objects=len(objects),
        ok=len(objects) - len(failed),
        failed=len(failed),
        tets=int(sum(t.get("elements", 0) for t in tets)),
        nodes=int(sum(t.get("nodes", 0) for t in tets)),
    )
    row.update({f"{stage}_s": seconds for stage, seconds in timings.items() if stage != "total"})
    return row


def cohort_report(folder: Path | str) -> CohortReport:
    """Write ``cohort.csv`` and ``cohort.png`` into ``folder`` from its subjects' reports."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SinewError(f"cohort folder not found: {one_line(str(folder), 200)}", stage="cohort")
    subjects = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    rows = [subject_row(p) for p in subjects]
    if not rows:
        raise SinewError(
            f"{one_line(str(folder), 200)} has no subject folders (DIR/<subject>/{REPORT})", stage="cohort"
        )
    stages = sorted({k for r in rows for k in r if k not in COLUMNS})
    result = CohortReport(rows=rows, csv_path=folder / CSV_NAME, plot_path=folder / PLOT_NAME)
    with open(result.csv_path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*COLUMNS, *stages], restval="")
        writer.writeheader()
        writer.writerows(rows)
    result.plot_backend = plot(rows, result.plot_path)
    return result


def plot(rows: list[dict], path: Path | str) -> str:
    """Three bar panels (total time, tets, failed objects) per subject; returns the backend used."""
    names = [r["subject"] for r in rows]
    panels = [
        ("time s", [r["total_s"] or 0.0 for r in rows]),
        ("tets", [r["tets"] for r in rows]),
        ("failed objects", [r["failed"] + (r["status"] == "no report") for r in rows]),
    ]
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib import pyplot
    except ImportError:
        write_png(path, bar_chart([values for _, values in panels]))
        return "numpy"
    fig, axes = pyplot.subplots(1, 3, figsize=(4 + 1.2 * len(rows), 3.5))
    for ax, (title, values) in zip(axes, panels):
        ax.bar(range(len(values)), values, color=["#c0392b" if r["status"] != "ok" else "#2e86c1" for r in rows])
        ax.set_xticks(range(len(values)), names, rotation=45, ha="right", fontsize=8)
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    pyplot.close(fig)
    return "matplotlib"


def bar_chart(panels: list[list[float]], height: int = 160, bar: int = 24, gap: int = 8) -> np.ndarray:
    """An RGB image (h, w, 3) of side-by-side bar panels, each scaled to its own maximum."""
    n = max(len(values) for values in panels)
    width = gap + n * (bar + gap)
    image = np.full((height, (width + gap) * len(panels), 3), 255, dtype=np.uint8)
    for p, values in enumerate(panels):
        values = np.asarray(values, dtype=float)
        top = values.max() if len(values) and values.max() > 0 else 1.0
        x0 = p * (width + gap)
        image[:, x0 + width : x0 + width + gap] = 200  # panel separator
        image[height - 2 :, x0 : x0 + width] = 0  # base line
        for i, value in enumerate(values):
            h = int(round((height - 10) * value / top))
            left = x0 + gap + i * (bar + gap)
            image[height - 2 - h : height - 2, left : left + bar] = (46, 134, 193)
    return image


def write_png(path: Path | str, image: np.ndarray) -> None:
    """An 8-bit RGB PNG (filter 0 rows, one zlib stream)."""
    h, w, _ = image.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), image.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )
    Path(path).write_bytes(png)
