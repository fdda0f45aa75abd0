"""Read and write triangle surfaces (PLY, OBJ, STL) keeping the file's vertex order.

Attachment indices in a manifest point into the file's vertex list, so the readers never
merge, reorder or drop vertices (unlike most importers). Writers go through a temporary
name and a rename, so a file is never half-written.
"""
import os
import struct
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import SinewError

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


@contextmanager
def atomic_write(path, mode="wb"):
    """Open ``path.tmp`` for writing and rename it to ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, mode) as fh:
            yield fh
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_surface(path, *, name=None):
    """Return ``(vertices float64 (n,3), faces int64 (m,3))`` from a PLY, OBJ or STL file."""
    path = Path(path)
    if not path.is_file():
        raise SinewError(f"surface file not found: {path}", obj=name, stage="import")
    suffix = path.suffix.lower()
    readers = {".ply": _read_ply, ".obj": _read_obj, ".stl": _read_stl}
    if suffix not in readers:
        raise SinewError(f"unsupported surface format {suffix!r} (PLY, OBJ or STL)", obj=name, stage="import")
    try:
        v, f = readers[suffix](path)
    except SinewError as err:
        raise err.with_context(obj=name, stage="import")
    except (ValueError, struct.error, UnicodeDecodeError, IndexError) as err:
        raise SinewError(f"cannot read {path.name}: {err}", obj=name, stage="import")
    return np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64)


def _not_triangles(sizes):
    bad = sorted(set(np.unique(sizes).tolist()) - {3})
    return SinewError(f"surface is not a triangle mesh (faces with {bad} vertices)")


def _read_ply(path):
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise SinewError(f"{path.name} is not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    body = data[data.index(b"\n", end) + 1:]
    fmt = header[1].split()[1]
    elements = []  # [name, count, [(prop_name, dtype) or (prop_name, count_t, item_t)]]
    for line in header:
        words = line.split()
        if not words:
            continue
        if words[0] == "element":
            elements.append([words[1], int(words[2]), []])
        elif words[0] == "property":
            if words[1] == "list":
                elements[-1][2].append((words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            else:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if fmt == "ascii":
        return _read_ply_ascii(body, elements)
    order = "<" if fmt == "binary_little_endian" else ">"
    vertices, faces, offset = None, None, 0
    for name, count, props in elements:
        if all(len(p) == 2 for p in props):
            dt = np.dtype([(p[0], order + p[1]) for p in props])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=offset)
            offset += dt.itemsize * count
            if name == "vertex":
                vertices = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        elif name == "face" and len(props) == 1:
            _, count_t, item_t = props[0]
            # fast path: every face a triangle -> fixed-size records
            dt = np.dtype([("n", order + count_t), ("idx", order + item_t, (3,))])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=offset) if count else np.zeros(0, dt)
            if count and not (arr["n"] == 3).all():
                first = np.frombuffer(body, dtype=order + count_t, count=1, offset=offset)
                raise _not_triangles(np.concatenate([arr["n"][arr["n"] != 3][:5], first]))
            faces = arr["idx"].astype(np.int64)
            offset += dt.itemsize * count
        else:
            raise SinewError(f"unsupported PLY element layout {name!r}")
    if vertices is None or faces is None:
        raise SinewError("PLY file has no vertex or face element")
    return vertices, faces


def _read_ply_ascii(body, elements):
    lines = iter(body.decode("ascii").splitlines())
    vertices, faces = None, None
    for name, count, props in elements:
        rows = [next(lines).split() for _ in range(count)]
        if name == "vertex":
            names = [p[0] for p in props]
            ix = [names.index(c) for c in "xyz"]
            vertices = np.array([[float(r[i]) for i in ix] for r in rows]).reshape(-1, 3)
        elif name == "face":
            sizes = np.array([int(r[0]) for r in rows])
            if (sizes != 3).any():
                raise _not_triangles(sizes)
            faces = np.array([[int(x) for x in r[1:4]] for r in rows], dtype=np.int64).reshape(-1, 3)
    if vertices is None or faces is None:
        raise SinewError("PLY file has no vertex or face element")
    return vertices, faces


def _read_obj(path):
    verts, faces, sizes = [], [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
            sizes.append(len(idx))
            faces.append(idx[:3])
    if sizes and set(sizes) != {3}:
        raise _not_triangles(np.array(sizes))
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    f = np.where(f < 0, f + len(v), f - 1)  # OBJ is 1-based; negative indices count from the end
    return v, f


def _read_stl(path):
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 80)[0] if len(data) >= 84 else -1
    if len(data) == 84 + 50 * n:
        rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        tri = np.frombuffer(data, dtype=rec, count=n, offset=84)["v"].astype(np.float64)
    else:
        nums = [line.split()[1:4] for line in data.decode("ascii").splitlines()
                if line.strip().startswith("vertex")]
        tri = np.array(nums, dtype=np.float64).reshape(-1, 3, 3)
    # STL stores triangle soups: merge bit-identical corners, in first-seen order
    flat = tri.reshape(-1, 3)
    _, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return flat[first[order]], rank[inverse.reshape(-1)].reshape(-1, 3)


def write_ply(path, vertices, faces):
    """Binary little-endian PLY with float32 coordinates (like the input data)."""
    v = np.asarray(vertices, dtype="<f4")
    f = np.asarray(faces, dtype="<i4")
    header = (f"ply\nformat binary_little_endian 1.0\ncomment written by Sinew\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    rec["n"] = 3
    rec["idx"] = f
    with atomic_write(path) as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(rec.tobytes())
