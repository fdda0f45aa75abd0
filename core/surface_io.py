"""Read and write triangle surfaces (PLY, OBJ, OFF, STL) keeping the file's vertex order.

Attachment indices in a manifest point into the file's vertex list, so the readers never
merge, reorder or drop vertices (unlike most importers). Writers go through a temporary
name and a rename, so a file is never half-written.
"""

import errno
import stat
import struct
from pathlib import Path

import numpy as np

from .atomic import atomic_write
from .errors import SinewError

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


#: refuse before reading: more vertices or faces than this (the whole left leg has 1 M triangles),
#: or a file bigger than this; a lying header or a sparse giant file never allocates memory
MAX_ELEMENTS = 20_000_000
MAX_FILE_BYTES = 2 << 30
_HEADER_BYTES = 1 << 16


def _checked_file(path):
    """``path`` if it is a regular file Sinew may read, else a SinewError naming the problem."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SinewError(f"surface file not found: {path}")
    except OSError as err:  # symlink loop, permission, name too long
        if err.errno == errno.ELOOP:
            raise SinewError(f"surface file {path} is a symlink loop")
        raise SinewError(f"cannot open surface file {path}: {err.strerror}")
    if stat.S_ISDIR(info.st_mode):
        raise SinewError(f"surface {path} is a folder, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise SinewError(f"surface {path} is not a regular file")
    if info.st_size > MAX_FILE_BYTES:
        raise SinewError(
            f"surface file {path.name} is {info.st_size / 2**30:.1f} GiB, more than the "
            f"{MAX_FILE_BYTES / 2**30:.0f} GiB a surface may have"
        )
    return info.st_size


def read_surface(path: Path | str, *, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(vertices float64 (n,3), faces int64 (m,3))`` from a PLY, OBJ, OFF or STL file."""
    path = Path(path)
    suffix = path.suffix.lower()
    readers = {".ply": _read_ply, ".obj": _read_obj, ".off": _read_off, ".stl": _read_stl}
    try:
        if suffix not in readers:
            raise SinewError(f"unsupported surface format {suffix!r} of {path.name} (PLY, OBJ, OFF or STL)")
        _checked_file(path)
        v, f = readers[suffix](path)
    except SinewError as err:
        raise err.with_context(obj=name, stage="import")
    except MemoryError:
        raise SinewError(f"cannot read {path.name}: not enough memory", obj=name, stage="import")
    except OSError as err:
        raise SinewError(f"cannot read {path.name}: {err.strerror or err}", obj=name, stage="import")
    except (ValueError, struct.error, UnicodeDecodeError, IndexError, KeyError, OverflowError) as err:
        raise SinewError(f"cannot read {path.name}: {type(err).__name__}: {err}", obj=name, stage="import")
    return np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64)


def _not_triangles(sizes):
    bad = sorted(set(np.unique(sizes).tolist()) - {3})
    return SinewError(f"surface is not a triangle mesh (faces with {bad} vertices)")


def _count(text, what):
    """An element count of a header: a non-negative integer no bigger than MAX_ELEMENTS."""
    if not text.isdigit():
        raise SinewError(f"{what} count {text!r} is not a non-negative integer")
    if int(text) > MAX_ELEMENTS:
        raise SinewError(f"{what} count {text} is more than the {MAX_ELEMENTS} Sinew reads")
    return int(text)


def _ply_type(word):
    if word not in _PLY_TYPES:
        raise SinewError(f"unknown PLY property type {word!r} (one of {', '.join(sorted(_PLY_TYPES))})")
    return _PLY_TYPES[word]


def _read_ply(path):
    with open(path, "rb") as fh:
        head = fh.read(_HEADER_BYTES)
        end = head.find(b"end_header")
        if not head.startswith(b"ply") or end < 0:
            raise SinewError(
                f"{path.name} is not a PLY file (no 'ply' ... 'end_header' in its first {_HEADER_BYTES // 1024} KiB)"
            )
        body_start = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
        try:
            header = head[:end].decode("ascii").splitlines()
        except UnicodeDecodeError:
            raise SinewError(f"{path.name}: the PLY header is not ASCII text")
        fmt_words = header[1].split() if len(header) > 1 else []
        fmt = fmt_words[1] if len(fmt_words) > 1 and fmt_words[0] == "format" else None
        if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
            raise SinewError(
                f"{path.name}: the second header line must be 'format ascii|binary_little_endian|binary_big_endian 1.0'"
            )
        elements = []  # [name, count, [(prop_name, dtype) or (prop_name, count_t, item_t)]]
        for line in header[2:]:
            words = line.split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "element" and len(words) == 3:
                elements.append([words[1], _count(words[2], f"PLY element {words[1]!r}"), []])
            elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
                elements[-1][2].append((words[4], _ply_type(words[2]), _ply_type(words[3])))
            elif words[0] == "property" and elements and len(words) == 3:
                elements[-1][2].append((words[2], _ply_type(words[1])))
            else:
                raise SinewError(f"{path.name}: bad PLY header line {line.strip()[:80]!r}")
        fh.seek(body_start)
        if fmt == "ascii":
            return _read_ply_ascii(fh.read(), elements, path.name)
        return _read_ply_binary(fh, elements, "<" if fmt == "binary_little_endian" else ">", path.name)


def _read_exactly(fh, size, what, filename):
    data = fh.read(size)
    if len(data) < size:
        raise SinewError(f"{filename}: the header promises {size} bytes of {what} but the file ends after {len(data)}")
    return data


def _vertex_columns(props, filename):
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise SinewError(f"{filename}: the vertex element has no x, y, z properties")
    return [names.index(c) for c in "xyz"]


def _read_ply_binary(fh, elements, order, filename):
    vertices, faces = None, None
    for name, count, props in elements:
        if all(len(p) == 2 for p in props):
            dt = np.dtype([(p[0], order + p[1]) for p in props])
            arr = np.frombuffer(
                _read_exactly(fh, dt.itemsize * count, f"element {name!r}", filename), dtype=dt, count=count
            )
            if name == "vertex":
                _vertex_columns(props, filename)
                vertices = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        elif name == "face" and len(props) == 1:
            _, count_t, item_t = props[0]
            # fast path: every face a triangle -> fixed-size records
            dt = np.dtype([("n", order + count_t), ("idx", order + item_t, (3,))])
            data = fh.read(dt.itemsize * count)
            if len(data) < dt.itemsize * count:
                first = np.frombuffer(data[: dt["n"].itemsize], dtype=order + count_t)
                if len(first) and first[0] != 3:
                    raise _not_triangles(first)
                raise SinewError(f"{filename}: the header promises {count} faces but the file ends before them")
            arr = np.frombuffer(data, dtype=dt, count=count)
            if count and not (arr["n"] == 3).all():
                raise _not_triangles(np.concatenate([arr["n"][arr["n"] != 3][:5], arr["n"][:1]]))
            faces = arr["idx"].astype(np.int64)
        else:
            raise SinewError(f"unsupported PLY element layout {name!r}")
    if vertices is None or faces is None:
        raise SinewError("PLY file has no vertex or face element")
    return vertices, faces


def _read_ply_ascii(body, elements, filename):
    try:
        lines = body.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise SinewError(f"{filename}: an ASCII PLY body must be ASCII text")
    needed = sum(count for _, count, _ in elements)
    if len(lines) < needed:
        raise SinewError(f"{filename}: the header promises {needed} data lines but the file has {len(lines)}")
    vertices, faces, at = None, None, 0
    for name, count, props in elements:
        rows = [line.split() for line in lines[at : at + count]]
        at += count
        if name == "vertex":
            ix = _vertex_columns(props, filename)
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
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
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


def _read_off(path):
    words = [w for line in path.read_text(encoding="ascii").splitlines() for w in line.split("#")[0].split()]
    if not words or words[0] != "OFF":
        raise SinewError(f"{path.name} is not an OFF file (no 'OFF' first)")
    if len(words) < 4:
        raise SinewError(f"{path.name}: the OFF header needs vertex, face and edge counts")
    n_v, n_f = _count(words[1], "OFF vertex"), _count(words[2], "OFF face")
    at = 4
    if len(words) < at + 3 * n_v:
        raise SinewError(f"{path.name}: the header promises {n_v} vertices but the file ends before them")
    v = np.array(words[at : at + 3 * n_v], dtype=np.float64).reshape(-1, 3)
    at += 3 * n_v
    faces, sizes = [], []
    for _ in range(n_f):
        if at >= len(words):
            raise SinewError(f"{path.name}: the header promises {n_f} faces but the file ends before them")
        k = int(words[at])
        sizes.append(k)
        faces.append([int(x) for x in words[at + 1 : at + 1 + min(k, 3)]])
        at += 1 + k
    if sizes and set(sizes) != {3}:
        raise _not_triangles(np.array(sizes))
    return v, np.array(faces, dtype=np.int64).reshape(-1, 3)


def _read_stl(path):
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 80)[0] if len(data) >= 84 else -1
    if len(data) == 84 + 50 * n:
        rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        tri = np.frombuffer(data, dtype=rec, count=n, offset=84)["v"].astype(np.float64)
    else:
        try:
            text = data.decode("ascii")
        except UnicodeDecodeError:
            raise SinewError(
                f"{path.name} is neither a binary STL (its header says {n} triangles, "
                f"{84 + 50 * n} bytes; the file has {len(data)}) nor an ASCII STL"
            )
        nums = [line.split()[1:4] for line in text.splitlines() if line.strip().startswith("vertex")]
        if len(nums) % 3:
            raise SinewError(f"{path.name}: {len(nums)} vertex lines, not a multiple of 3")
        tri = np.array(nums, dtype=np.float64).reshape(-1, 3, 3)
    # STL stores triangle soups: merge bit-identical corners, in first-seen order
    flat = tri.reshape(-1, 3)
    _, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return flat[first[order]], rank[inverse.reshape(-1)].reshape(-1, 3)


def write_ply(path: Path | str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY with float32 coordinates (like the input data)."""
    v = np.asarray(vertices, dtype="<f4")
    f = np.asarray(faces, dtype="<i4")
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment written by Sinew\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    rec["n"] = 3
    rec["idx"] = f
    with atomic_write(path) as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(rec.tobytes())
