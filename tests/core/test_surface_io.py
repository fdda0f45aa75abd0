import struct

import numpy as np
import pytest
from conftest import DATA

from core.errors import SinewError
from core.surface_io import read_surface, write_ply


def test_ply_roundtrip_keeps_order(tmp_path):
    v, f = read_surface(DATA / "fibula_l.ply")
    write_ply(tmp_path / "x.ply", v, f)
    v2, f2 = read_surface(tmp_path / "x.ply")
    assert np.array_equal(f, f2) and np.allclose(v, v2, atol=1e-4)
    assert not list(tmp_path.glob("*.tmp"))


def test_ascii_ply_and_obj_and_stl(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    v, f = read_surface(tmp_path / "a.ply")
    assert v.shape == (3, 3) and f.tolist() == [[0, 1, 2]]
    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2/5 4\n")
    v, f = read_surface(tmp_path / "a.obj")
    assert f.tolist() == [[0, 2, 1], [0, 1, 3]]
    # binary STL: two triangles sharing an edge -> 4 merged vertices in first-seen order
    tris = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0], [0, 1, 0]]], dtype="<f4")
    data = (
        b"\0" * 80 + struct.pack("<I", 2) + b"".join(np.zeros(3, "<f4").tobytes() + t.tobytes() + b"\0\0" for t in tris)
    )
    (tmp_path / "a.stl").write_bytes(data)
    v, f = read_surface(tmp_path / "a.stl")
    assert len(v) == 4 and f.tolist() == [[0, 1, 2], [1, 3, 2]]


def test_bad_files(tmp_path):
    with pytest.raises(SinewError, match="not found"):
        read_surface(tmp_path / "none.ply")
    (tmp_path / "x.xyz").write_text("0 0 0")
    with pytest.raises(SinewError, match="unsupported"):
        read_surface(tmp_path / "x.xyz")
    (tmp_path / "x.ply").write_text("garbage")
    with pytest.raises(SinewError):
        read_surface(tmp_path / "x.ply")
