"""Reading (and, for tests and round trips, writing) segmentation volumes: NIfTI-1 and NRRD.

Own readers rather than nibabel/pynrrd: both formats are a fixed header plus a raw or gzip
array, which numpy reads directly; the extension then bundles no extra wheel, and every
problem becomes one SinewError line. What is read: the integer label array (3-D, or 4-D for
a layered 3D Slicer segmentation), the 4x4 affine from voxel indices to RAS+ millimetres,
and (NRRD) the header's key/value pairs.

Affines: NIfTI sform when sform_code > 0, else qform (quaternion) when qform_code > 0, else
the pixdim scaling (the "Analyze" method). NRRD: ``space directions`` and ``space origin`` in
the file's ``space``; LPS (3D Slicer's) is turned into RAS by negating x and y.
"""

import gzip
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SinewError, one_line

STAGE = "import"
#: a volume larger than this (voxels) is refused: a label map of a body at 0.5 mm is ~1e9
MAX_VOXELS = 2_000_000_000
_NIFTI_TYPES = {2: "u1", 4: "i2", 8: "i4", 16: "f4", 64: "f8", 256: "i1", 512: "u2", 768: "u4", 1024: "i8", 1280: "u8"}
_NIFTI_CODES = {np.dtype(v).str[1:]: k for k, v in _NIFTI_TYPES.items()}
_NRRD_TYPES = {
    "signed char": "i1",
    "int8": "i1",
    "int8_t": "i1",
    "uchar": "u1",
    "unsigned char": "u1",
    "uint8": "u1",
    "uint8_t": "u1",
    "short": "i2",
    "short int": "i2",
    "signed short": "i2",
    "signed short int": "i2",
    "int16": "i2",
    "int16_t": "i2",
    "ushort": "u2",
    "unsigned short": "u2",
    "unsigned short int": "u2",
    "uint16": "u2",
    "uint16_t": "u2",
    "int": "i4",
    "signed int": "i4",
    "int32": "i4",
    "int32_t": "i4",
    "uint": "u4",
    "unsigned int": "u4",
    "uint32": "u4",
    "uint32_t": "u4",
    "longlong": "i8",
    "long long": "i8",
    "long long int": "i8",
    "signed long long": "i8",
    "signed long long int": "i8",
    "int64": "i8",
    "int64_t": "i8",
    "ulonglong": "u8",
    "unsigned long long": "u8",
    "unsigned long long int": "u8",
    "uint64": "u8",
    "uint64_t": "u8",
    "float": "f4",
    "double": "f8",
}
_LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_SPACES = {
    "left-posterior-superior": _LPS_TO_RAS,
    "lps": _LPS_TO_RAS,
    "right-anterior-superior": np.eye(4),
    "ras": np.eye(4),
    "scanner-xyz": np.eye(4),
    "3d-right-handed": np.eye(4),
}


@dataclass
class Volume:
    data: np.ndarray  # integer labels, (i, j, k) or (layer, i, j, k)
    affine: np.ndarray  # 4x4: voxel index (i, j, k, 1) -> RAS+ mm
    header: dict = field(default_factory=dict)  # NRRD key/value pairs (3D Slicer segment names)
    path: Path = None


def volume_kind(path: Path | str) -> str | None:
    """``'nifti'``, ``'nrrd'`` or None from a file name (``.nii``, ``.nii.gz``, ``.nrrd``, ``.seg.nrrd``)."""
    name = Path(path).name.lower()
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith(".nrrd"):
        return "nrrd"
    return None


def read_volume(path: Path | str) -> Volume:
    """The :class:`Volume` of a NIfTI or NRRD file (one SinewError line when it cannot be read)."""
    path = Path(path)
    kind = volume_kind(path)
    if kind is None:
        raise SinewError(f"{path.name}: not a NIfTI (.nii, .nii.gz) or NRRD (.nrrd, .seg.nrrd) file", stage=STAGE)
    if not path.is_file():
        raise SinewError(
            f"label map not found: {path}" if not path.exists() else f"{path}: not a regular file", stage=STAGE
        )
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise SinewError(f"{path.name}: cannot read it ({err.strerror})", stage=STAGE)
    volume = _read_nifti(raw, path.name) if kind == "nifti" else _read_nrrd(raw, path.name)
    volume.path = path
    return volume


def _gunzip(raw, name):
    if raw[:2] != b"\x1f\x8b":
        return raw
    try:
        return gzip.decompress(raw)
    except (OSError, EOFError, gzip.BadGzipFile) as err:
        raise SinewError(f"{name}: the gzip data is corrupt or cut short ({one_line(err, 120)})", stage=STAGE)


def _integer_labels(data, name):
    """``data`` as an integer array: a float volume is accepted when every value is a whole number."""
    if data.dtype.kind == "f":
        if not np.isfinite(data).all() or not np.array_equal(data, np.round(data)):
            raise SinewError(
                f"{name}: the volume holds non-integer values (an image or probability map, not a label map)",
                stage=STAGE,
            )
        data = data.astype(np.int64)
    return data


def _checked_affine(affine, name):
    if not np.isfinite(affine).all():
        raise SinewError(f"{name}: the affine holds NaN or infinite values", stage=STAGE)
    linear = affine[:3, :3]
    scale = max(float(np.abs(linear).max()), 1e-300)
    if abs(np.linalg.det(linear / scale)) < 1e-9:
        raise SinewError(f"{name}: the voxel-to-world affine is singular (zero or collinear voxel axes)", stage=STAGE)
    return affine


# ---------------------------------------------------------------------------------------- NIfTI-1


def _read_nifti(raw, name):
    raw = _gunzip(raw, name)
    if len(raw) < 348:
        raise SinewError(
            f"{name}: {len(raw)} bytes, shorter than a NIfTI-1 header (348): not a NIfTI file or cut short", stage=STAGE
        )
    for endian in "<>":
        if struct.unpack(endian + "i", raw[:4])[0] == 348:
            break
    else:
        if struct.unpack("<i", raw[:4])[0] == 540 or struct.unpack(">i", raw[:4])[0] == 540:
            raise SinewError(f"{name}: NIfTI-2 is not supported; save it as NIfTI-1", stage=STAGE)
        raise SinewError(f"{name}: missing NIfTI-1 header (sizeof_hdr is not 348)", stage=STAGE)
    if raw[344:347] not in (b"n+1", b"ni1"):
        raise SinewError(f"{name}: missing NIfTI-1 magic (n+1): not a NIfTI-1 file", stage=STAGE)
    if raw[344:347] == b"ni1":
        raise SinewError(f"{name}: a NIfTI header/image pair (.hdr/.img) is not supported; save one .nii", stage=STAGE)

    def values(fmt, offset):
        return struct.unpack_from(endian + fmt, raw, offset)

    dim = values("8h", 40)
    (datatype,) = values("h", 70)
    pixdim = np.array(values("8f", 76), dtype=np.float64)
    vox_offset, slope, inter = values("3f", 108)
    xyzt_units = raw[123]
    qform_code, sform_code = values("2h", 252)
    ndim = dim[0]
    if not 1 <= ndim <= 7:
        raise SinewError(f"{name}: unreadable header (dim[0] = {ndim})", stage=STAGE)
    shape = tuple(int(d) for d in dim[1 : ndim + 1])
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) > 3:
        raise SinewError(f"{name}: a {len(shape)}-D volume {shape}; a label map is 3-D", stage=STAGE)
    shape = shape + (1,) * (3 - len(shape))
    if min(shape) < 1:
        raise SinewError(f"{name}: unreadable header (size {shape})", stage=STAGE)
    if datatype not in _NIFTI_TYPES:
        raise SinewError(f"{name}: NIfTI data type {datatype} is not a label type (integers or floats)", stage=STAGE)
    count = int(np.prod(shape, dtype=np.int64))
    if count > MAX_VOXELS:
        raise SinewError(f"{name}: {count} voxels is more than {MAX_VOXELS}", stage=STAGE)
    dtype = np.dtype(endian + _NIFTI_TYPES[datatype])
    start = int(vox_offset) if vox_offset >= 348 else 352
    if len(raw) < start + count * dtype.itemsize:
        raise SinewError(
            f"{name}: the data is cut short ({len(raw) - start} bytes for {count} voxels of {dtype.itemsize} bytes)",
            stage=STAGE,
        )
    data = np.frombuffer(raw, dtype=dtype, count=count, offset=start).reshape(shape, order="F")
    if slope not in (0.0, 1.0) or (slope != 0.0 and inter != 0.0):
        data = data * np.float64(slope) + np.float64(inter)
    data = _integer_labels(data, name)

    unit = {1: 1000.0, 2: 1.0, 3: 0.001}.get(xyzt_units & 7, 1.0)  # unknown: mm, as most writers mean
    if sform_code > 0:
        affine = np.eye(4)
        affine[:3] = np.array(values("12f", 280), dtype=np.float64).reshape(3, 4)
    elif qform_code > 0:
        b, c, d = values("3f", 256)
        a = np.sqrt(max(0.0, 1.0 - (b * b + c * c + d * d)))
        rotation = np.array(
            [
                [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                [2 * (b * c + a * d), a * a + c * c - b * b - d * d, 2 * (c * d - a * b)],
                [2 * (b * d - a * c), 2 * (c * d + a * b), a * a + d * d - c * c - b * b],
            ]
        )
        qfac = -1.0 if pixdim[0] < 0 else 1.0
        affine = np.eye(4)
        affine[:3, :3] = rotation * np.array([pixdim[1], pixdim[2], qfac * pixdim[3]])
        affine[:3, 3] = values("3f", 268)
    else:
        affine = np.diag([pixdim[1], pixdim[2], pixdim[3], 1.0])
    affine[:3] *= unit
    return Volume(data=data, affine=_checked_affine(affine, name))


def write_nifti(path: Path | str, data: np.ndarray, affine: np.ndarray, *, gz: bool | None = None) -> None:
    """A NIfTI-1 file with ``data`` (3-D) and ``affine`` as both sform and qform (code 1 each, when
    the affine's linear part is a rotation times a diagonal scaling; else sform only)."""
    data = np.asarray(data)
    affine = np.asarray(affine, dtype=np.float64)
    header = bytearray(352)
    struct.pack_into("<i", header, 0, 348)
    struct.pack_into("<8h", header, 40, data.ndim, *data.shape, *([1] * (7 - data.ndim)))
    code = _NIFTI_CODES[data.dtype.str[1:]]
    struct.pack_into("<2h", header, 70, code, data.dtype.itemsize * 8)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    rotation = affine[:3, :3] / spacing
    qfac = 1.0
    if np.linalg.det(rotation) < 0:
        qfac, rotation = -1.0, rotation * np.array([1.0, 1.0, -1.0])
    struct.pack_into("<8f", header, 76, qfac, *spacing, 0, 0, 0, 0)
    struct.pack_into("<3f", header, 108, 352.0, 1.0, 0.0)
    header[123] = 2  # millimetres
    orthogonal = np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
    struct.pack_into("<2h", header, 252, 1 if orthogonal else 0, 1)
    if orthogonal:
        quaternion = _quaternion(rotation)
        struct.pack_into("<3f", header, 256, *quaternion[1:])
    struct.pack_into("<3f", header, 268, *affine[:3, 3])
    struct.pack_into("<12f", header, 280, *affine[:3].reshape(-1))
    header[344:348] = b"n+1\0"
    body = bytes(header) + np.asarray(data, dtype=data.dtype.newbyteorder("<")).tobytes(order="F")
    path = Path(path)
    if gz if gz is not None else path.name.endswith(".gz"):
        body = gzip.compress(body, compresslevel=6)
    path.write_bytes(body)


def _quaternion(rotation):
    """(a, b, c, d) with a >= 0 of a proper rotation matrix."""
    m = rotation
    a = 0.5 * np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2]))
    if a > 1e-3:
        b, c, d = (m[2, 1] - m[1, 2]) / (4 * a), (m[0, 2] - m[2, 0]) / (4 * a), (m[1, 0] - m[0, 1]) / (4 * a)
    else:  # rotation by ~180 degrees: from the largest diagonal element
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        q = np.zeros(4)
        q[i + 1] = 0.5 * np.sqrt(max(0.0, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        q[j + 1] = (m[j, i] + m[i, j]) / (4 * q[i + 1])
        q[k + 1] = (m[k, i] + m[i, k]) / (4 * q[i + 1])
        q[0] = (m[k, j] - m[j, k]) / (4 * q[i + 1])
        if q[0] < 0:
            q = -q
        return q
    return np.array([a, b, c, d])


# ---------------------------------------------------------------------------------------- NRRD


def _read_nrrd(raw, name):
    if not raw.startswith(b"NRRD000"):
        raise SinewError(f"{name}: missing NRRD header (the file does not start with NRRD000x)", stage=STAGE)
    end = raw.find(b"\n\n")
    crlf = raw.find(b"\r\n\r\n")
    if end < 0 and crlf < 0:
        raise SinewError(f"{name}: the NRRD header has no end (blank line)", stage=STAGE)
    end, skip = (crlf, 4) if end < 0 or 0 <= crlf < end else (end, 2)
    try:
        text = raw[:end].decode("utf-8")
    except UnicodeDecodeError:
        raise SinewError(f"{name}: unreadable NRRD header (not text)", stage=STAGE)
    fields, header = {}, {}
    for line in text.splitlines()[1:]:
        if not line.strip() or line.startswith("#"):
            continue
        if ":=" in line:
            key, value = line.split(":=", 1)
            header[key] = value
        elif ": " in line:
            key, value = line.split(": ", 1)
            fields[key.strip().lower()] = value.strip()
        else:
            raise SinewError(f"{name}: unreadable NRRD header line {one_line(repr(line), 60)}", stage=STAGE)
    if "data file" in fields or "datafile" in fields:
        raise SinewError(
            f"{name}: a detached NRRD (.nhdr with a data file) is not supported; save one .nrrd", stage=STAGE
        )
    for key in ("type", "dimension", "sizes", "encoding"):
        if key not in fields:
            raise SinewError(f"{name}: the NRRD header has no {key!r} field", stage=STAGE)
    kind = _NRRD_TYPES.get(fields["type"].lower())
    if kind is None:
        raise SinewError(f"{name}: NRRD type {one_line(repr(fields['type']), 40)} is not a label type", stage=STAGE)
    try:
        ndim = int(fields["dimension"])
        sizes = [int(s) for s in fields["sizes"].split()]
    except ValueError:
        raise SinewError(f"{name}: unreadable NRRD dimension or sizes", stage=STAGE)
    if len(sizes) != ndim or min(sizes, default=0) < 1:
        raise SinewError(f"{name}: NRRD sizes {sizes} do not match dimension {ndim}", stage=STAGE)
    kinds = fields.get("kinds", "").split()
    spatial = (
        [i for i, k in enumerate(kinds) if k.lower() in ("domain", "space")] if kinds else list(range(ndim - 3, ndim))
    )
    if len(spatial) != 3 or ndim - len(spatial) > 1 or (ndim == 4 and spatial != [1, 2, 3]):
        raise SinewError(
            f"{name}: a {ndim}-D NRRD (sizes {sizes}); a label map is 3-D, or 4-D with the "
            "layers first (a 3D Slicer segmentation)",
            stage=STAGE,
        )
    count = int(np.prod(sizes, dtype=np.int64))
    if count > MAX_VOXELS:
        raise SinewError(f"{name}: {count} voxels is more than {MAX_VOXELS}", stage=STAGE)
    endian = "<" if fields.get("endian", "little").lower() == "little" else ">"
    dtype = np.dtype(endian + kind)
    body = raw[end + skip :]
    encoding = fields["encoding"].lower()
    if encoding in ("gzip", "gz"):
        try:
            body = gzip.decompress(body)
        except (OSError, EOFError, gzip.BadGzipFile) as err:
            raise SinewError(f"{name}: the gzip data is corrupt or cut short ({one_line(err, 120)})", stage=STAGE)
    elif encoding in ("ascii", "text", "txt"):
        try:
            data = np.array(body.split(), dtype=np.float64)
        except ValueError:
            raise SinewError(f"{name}: unreadable ascii NRRD data", stage=STAGE)
        body = None
    elif encoding != "raw":
        raise SinewError(
            f"{name}: NRRD encoding {one_line(repr(encoding), 30)} is not supported (raw, gzip, ascii)", stage=STAGE
        )
    if body is not None:
        if len(body) < count * dtype.itemsize:
            raise SinewError(
                f"{name}: the data is cut short ({len(body)} bytes for {count} voxels of {dtype.itemsize} bytes)",
                stage=STAGE,
            )
        data = np.frombuffer(body, dtype=dtype, count=count)
    elif len(data) < count:
        raise SinewError(f"{name}: the data is cut short ({len(data)} values for {count} voxels)", stage=STAGE)
    data = data[:count].reshape(sizes, order="F")
    data = _integer_labels(data, name)

    space = fields.get("space", "").lower()
    if space and space not in _SPACES:
        raise SinewError(f"{name}: NRRD space {one_line(repr(space), 40)} is not supported (RAS, LPS)", stage=STAGE)
    to_ras = _SPACES.get(space, np.eye(4))
    affine = np.eye(4)
    if "space directions" in fields:
        vectors = [v for v in re.findall(r"\([^)]*\)|none", fields["space directions"])]
        vectors = [v for v in vectors if v != "none"]
        try:
            columns = [[float(x) for x in v.strip("()").split(",")] for v in vectors]
        except ValueError:
            raise SinewError(f"{name}: unreadable NRRD space directions", stage=STAGE)
        if len(columns) != 3 or any(len(c) != 3 for c in columns):
            raise SinewError(f"{name}: NRRD space directions must be three 3-vectors", stage=STAGE)
        affine[:3, :3] = np.array(columns).T
    elif "spacings" in fields:
        try:
            spacing = [float(s) for s in fields["spacings"].split() if s.lower() != "nan"]
        except ValueError:
            raise SinewError(f"{name}: unreadable NRRD spacings", stage=STAGE)
        affine[:3, :3] = np.diag(spacing[-3:])
    if "space origin" in fields:
        try:
            origin = [float(x) for x in fields["space origin"].strip().strip("()").split(",")]
        except ValueError:
            raise SinewError(f"{name}: unreadable NRRD space origin", stage=STAGE)
        if len(origin) != 3:
            raise SinewError(f"{name}: NRRD space origin must be a 3-vector", stage=STAGE)
        affine[:3, 3] = origin
    unit = fields.get("space units", "").replace('"', "").split()
    if unit and unit[0] in ("m", "cm", "um"):
        affine[:3] *= {"m": 1000.0, "cm": 10.0, "um": 0.001}[unit[0]]
    affine = to_ras @ affine
    return Volume(data=data, affine=_checked_affine(affine, name), header=header)


def write_nrrd(
    path: Path | str,
    data: np.ndarray,
    affine: np.ndarray,
    *,
    header: dict | None = None,
    space: str = "left-posterior-superior",
) -> None:
    """A gzip NRRD with ``data`` (3-D, or 4-D with layers first), ``affine`` (RAS) written in
    ``space`` (LPS, as 3D Slicer writes), and ``header`` as ``key:=value`` lines."""
    data = np.asarray(data)
    matrix = _SPACES[space] @ np.asarray(affine, dtype=np.float64)
    types = {
        "u1": "uint8",
        "i1": "int8",
        "u2": "uint16",
        "i2": "int16",
        "u4": "uint32",
        "i4": "int32",
        "u8": "uint64",
        "i8": "int64",
        "f4": "float",
        "f8": "double",
    }
    directions = " ".join("(" + ",".join(f"{x:.17g}" for x in matrix[:3, i]) + ")" for i in range(3))
    lines = [
        "NRRD0004",
        f"type: {types[data.dtype.str[1:]]}",
        f"dimension: {data.ndim}",
        f"space: {space}",
        "sizes: " + " ".join(str(s) for s in data.shape),
        "space directions: " + ("none " if data.ndim == 4 else "") + directions,
        "kinds: " + ("list " if data.ndim == 4 else "") + "domain domain domain",
        "endian: little",
        "encoding: gzip",
        "space origin: (" + ",".join(f"{x:.17g}" for x in matrix[:3, 3]) + ")",
    ]
    lines += [f"{k}:={v}" for k, v in (header or {}).items()]
    body = gzip.compress(np.asarray(data, dtype=data.dtype.newbyteorder("<")).tobytes(order="F"), 6)
    Path(path).write_bytes(("\n".join(lines) + "\n\n").encode("utf-8") + body)
