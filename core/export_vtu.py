"""VTK XML UnstructuredGrid (``.vtu``) of all parts, for ParaView.

Every part is written, including those left out of the solver files, so the picture shows
what the solvers do not get; cell data ``in_solve`` tells which. Arrays are inline binary:
base64 of a UInt64 byte count followed by the little-endian values (VTK's uncompressed
``format="binary"``), written straight from numpy.

- Points: Float64 (mm), in the exporters' shared Assembly order.
- Cells: tetra (VTK type 10), connectivity/offsets Int64.
- CellData: ``object_id`` and ``role_id`` (ids named in FieldData), ``tendon`` (1 for
  tendon-material elements), ``in_solve``, and ``fibre`` (Float64 vectors: each muscle tet's
  unit fibre direction, zero elsewhere) when any part has fibres.
- PointData: ``nodeset_<key>`` (UInt8 0/1) for every node-set key of any part, e.g.
  ``nodeset_attachment:tibia_l``, ``nodeset_tendon``.
- FieldData: one Int32 array per name, holding its id: ``object_id:soleus_l`` = [3],
  ``role_id:muscle`` = [1]. Names live in the array names because meshio rejects VTK's
  ``String`` arrays ("Illegal data type"); VTK, ParaView and meshio all read integer
  field data, and ParaView lists these arrays with their values.
"""

import base64
from pathlib import Path

import numpy as np

from .dataset import ROLES
from .fe_model import ExportResult, FEModel, assemble, summarize
from .atomic import atomic_write

VTK_TETRA = 10
_VTK_TYPE = {
    np.dtype("float64"): "Float64",
    np.dtype("int64"): "Int64",
    np.dtype("int32"): "Int32",
    np.dtype("uint8"): "UInt8",
}


def _attr(text):
    return str(text).replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;")


def _array(name, values, components=1):
    values = np.ascontiguousarray(values)
    data = values.astype(values.dtype.newbyteorder("<"), copy=False).tobytes()
    payload = base64.b64encode(np.uint64(len(data)).tobytes() + data).decode("ascii")
    # NumberOfComponents only for vectors: VTK's default is 1, and meshio makes an explicit 1
    # an (n, 1) array
    ncomp = f'NumberOfComponents="{components}" ' if components > 1 else ""
    return (
        f'<DataArray type="{_VTK_TYPE[values.dtype]}" Name="{_attr(name)}" {ncomp}'
        f'NumberOfTuples="{values.size // components}" '
        f'format="binary">{payload}</DataArray>\n'
    ).encode()


def _name_table(prefix, names):
    """FieldData arrays ``<prefix>:<name>`` = [id], one per name, id = position in ``names``."""
    return b"".join(_array(f"{prefix}:{name}", np.array([i], dtype=np.int32)) for i, name in enumerate(names))


def write_vtu(path: Path | str, model: FEModel) -> ExportResult:
    """Write every part of ``model`` to ``path`` (.vtu); return an ExportResult."""
    model.validate()
    left_out = model.constraint_problems()
    asm = assemble(model.parts)
    n_parts = len(asm.parts)
    counts = np.diff(asm.elem_start)
    object_id = np.repeat(np.arange(n_parts, dtype=np.int32), counts)
    role_id = np.repeat(np.array([ROLES.index(p.role) for p in asm.parts], dtype=np.int32), counts)
    in_solve = np.repeat(np.array([p.name not in left_out for p in asm.parts], dtype=np.uint8), counts)
    tendon = np.zeros(len(asm.elements), dtype=np.uint8)
    fibre = np.zeros((len(asm.elements), 3)) if any(p.fibres is not None for p in asm.parts) else None
    for i, p in enumerate(asm.parts):
        tendon[asm.tendon(i)] = 1
        if fibre is not None and p.fibres is not None:
            fibre[asm.elem_maps[i]] = p.fibres

    keys = sorted({k for sets in asm.node_sets for k in sets})
    marks = {k: np.zeros(len(asm.nodes), dtype=np.uint8) for k in keys}
    for sets in asm.node_sets:
        for k, ids in sets.items():
            marks[k][ids] = 1

    with atomic_write(path, "wb") as fh:
        fh.write(
            b'<?xml version="1.0" encoding="UTF-8"?>\n'
            b'<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" '
            b'header_type="UInt64">\n<UnstructuredGrid>\n<FieldData>\n'
        )
        fh.write(_name_table("object_id", [p.name for p in asm.parts]))
        fh.write(_name_table("role_id", ROLES))
        fh.write(b"</FieldData>\n")
        fh.write(f'<Piece NumberOfPoints="{len(asm.nodes)}" NumberOfCells="{len(asm.elements)}">\n'.encode("ascii"))
        fh.write(b"<PointData>\n")
        for k in keys:
            fh.write(_array(f"nodeset_{k}", marks[k]))
        fh.write(b"</PointData>\n<CellData>\n")
        fh.write(_array("object_id", object_id))
        fh.write(_array("role_id", role_id))
        fh.write(_array("tendon", tendon))
        fh.write(_array("in_solve", in_solve))
        if fibre is not None:
            fh.write(_array("fibre", fibre, 3))
        fh.write(b"</CellData>\n<Points>\n")
        fh.write(_array("Points", asm.nodes, 3))
        fh.write(b"</Points>\n<Cells>\n")
        fh.write(_array("connectivity", asm.elements.astype(np.int64).ravel()))
        fh.write(_array("offsets", np.arange(4, 4 * len(asm.elements) + 1, 4, dtype=np.int64)))
        fh.write(_array("types", np.full(len(asm.elements), VTK_TETRA, dtype=np.uint8)))
        fh.write(b"</Cells>\n</Piece>\n</UnstructuredGrid>\n</VTKFile>\n")

    return ExportResult(
        "vtu",
        str(Path(path)),
        int(len(asm.nodes)),
        int(len(asm.elements)),
        summarize(asm),
        {},
        notes=[f"{len(left_out)} unconstrained parts written with in_solve=0"] if left_out else [],
    )
