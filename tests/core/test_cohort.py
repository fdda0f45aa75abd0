"""The cohort summary (core/cohort.py): subjects' reports in one CSV and one PNG.

The CSV is read back with the csv module, the PNG with Pillow (matplotlib's image library), both
for matplotlib's plot and for the numpy-only one Blender gets.
"""

import csv
import json

import numpy as np
import pytest
from PIL import Image

from core import cohort
from core.errors import SinewError


def write_subject(folder, name, seconds, objects):
    (folder / name).mkdir(parents=True)
    report = {
        "dataset": name,
        "timings_s": {"smooth": seconds / 4, "tetmesh": seconds / 2, "total": seconds},
        "objects": objects,
    }
    (folder / name / "report.json").write_text(json.dumps(report))


def ok(elements):
    return {"status": "ok", "tets": {"nodes": elements // 4, "elements": elements}}


@pytest.fixture
def folder(tmp_path):
    write_subject(tmp_path, "s01", 40.0, {"tibia": ok(1000), "soleus": ok(5000)})
    write_subject(tmp_path, "s02", 65.5, {"tibia": ok(900), "soleus": {"status": "failed", "error": "x"}})
    (tmp_path / "s03").mkdir()  # a task that died before writing its report
    return tmp_path


def test_report_rows_csv_and_plot(folder):
    result = cohort.cohort_report(folder)
    assert result.failed_subjects == ["s02", "s03"]
    with open(folder / "cohort.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["subject"] for r in rows] == ["s01", "s02", "s03"]
    assert rows[0]["tets"] == "6000" and rows[0]["nodes"] == "1500" and rows[0]["failed"] == "0"
    assert rows[0]["total_s"] == "40.0" and rows[0]["tetmesh_s"] == "20.0"
    assert rows[1]["status"] == "failed" and rows[1]["failed"] == "1" and rows[1]["ok"] == "1"
    assert rows[2]["status"] == "no report" and rows[2]["total_s"] == ""
    with Image.open(folder / "cohort.png") as image:
        assert image.format == "PNG" and image.size[0] > 300
    assert result.plot_backend == "matplotlib"


def test_numpy_plot_is_a_png_others_read(tmp_path):
    image = cohort.bar_chart([[1.0, 3.0, 2.0], [10, 0, 5], [0, 1, 0]])
    cohort.write_png(tmp_path / "bars.png", image)
    with Image.open(tmp_path / "bars.png") as read:
        assert read.format == "PNG" and read.mode == "RGB"
        back = np.asarray(read)
    assert np.array_equal(back, image)
    # the tallest bar of the first panel reaches (nearly) the top, the zero bar of the second none
    blue = np.all(back == (46, 134, 193), axis=2)
    assert blue[:, :].any(axis=0).sum() == 24 * 6  # six non-zero bars of 24 pixels
    assert blue[12].any()


def test_bad_folders_are_one_line(tmp_path):
    with pytest.raises(SinewError, match="cohort folder not found"):
        cohort.cohort_report(tmp_path / "nope")
    with pytest.raises(SinewError, match="has no subject folders"):
        cohort.cohort_report(tmp_path)
