"""fe_model.format_rows: the FE files' ids and fibre vectors written by numpy give Python's text."""

from decimal import Decimal

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from core.fe_model import format_rows

ELEMENT = '      <elem id="%d">%d,%d,%d,%d</elem>\n'
FIBRE = "%d, %.9f, %.9f, %.9f, %.3f, %.1f, %.0f\n"


def python_text(fmt, rows):
    return (fmt * len(rows)) % tuple(np.asarray(rows).ravel().tolist())


def test_ids_as_python_writes_them_across_chunks():
    rng = np.random.default_rng(7)
    ids = rng.integers(-(10**8), 10**9 - 1, size=(1000, 5)).astype(np.float64)
    ids[:4] = [[0, 1, 9, 10, 9999], [-1, 99, 100, -100, 10000], [123, 0, 0, 0, 99999999], [-0.0, 2.7, -2.7, 7, 1e4]]
    assert "".join(format_rows(ELEMENT, ids, chunk=64)) == python_text(ELEMENT, ids)


def test_fixed_point_numbers_as_python_writes_them():
    rng = np.random.default_rng(8)
    rows = np.column_stack([np.arange(5000), rng.normal(size=(5000, 3)), rng.normal(scale=1e4, size=(5000, 3))])
    rows[:6, 1] = [-0.0, 1e-12, -1e-12, 0.9999999999, -0.5, 1.0]
    assert "".join(format_rows(FIBRE, rows)) == python_text(FIBRE, rows)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=7, max_size=7))
def test_any_row_as_python_writes_it_bar_a_tie_in_the_last_digit(row):
    rows = np.array([row])
    ours, python = "".join(format_rows(FIBRE, rows)), python_text(FIBRE, rows)
    assert ours.count(",") == python.count(",") == 6
    # the digits are the same unless the scaled value fell on the other side of a rounding tie
    for a, b, places in zip(ours.split(","), python.split(","), (0, 9, 9, 9, 3, 1, 0)):
        assert abs(Decimal(a) - Decimal(b)) <= Decimal(10) ** -places, (a, b)


def test_nan_and_huge_numbers_are_left_to_python():
    with pytest.raises(ValueError, match="NaN"):
        "".join(format_rows("%d\n", np.array([[np.nan]])))
    huge = np.array([[1.0, 3e15, 0.5, 0.25, 0.5, 0.5, 2.5]])
    assert "".join(format_rows(FIBRE, huge)) == python_text(FIBRE, huge)
    text = "".join(format_rows("%.2f %.2f\n", np.array([[np.inf, -np.inf]])))
    assert text == "inf -inf\n"


def test_other_formats_are_left_to_python():
    rows = np.array([[1, 0.1 + 0.2, 1e-7]])
    fmt = '<node id="%d">%.12g,%.12g</node>\n'
    assert "".join(format_rows(fmt, rows)) == '<node id="1">0.3,1e-07</node>\n'
