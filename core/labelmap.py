"""From a segmentation label map to the objects of a dataset (surfaces, roles, attachments).

Sources (:func:`load_labelmap`):
- a multi-label NIfTI (``.nii``, ``.nii.gz``) with a label table (JSON or TSV, label value ->
  name and optional role); the table beside the file (``labels.json`` / ``labels.tsv`` for
  ``labels.nii.gz``) is found without being named;
- a folder of one-structure NIfTI files (the file name is the structure's name);
- a 3D Slicer ``.seg.nrrd`` (segment names, label values and layers from its header).

Each structure becomes a closed, outward-oriented surface in RAS+ millimetres
(:func:`label_surface`: marching tetrahedra on the padded voxel mask, placed with the
file's affine). Where a muscle's surface touches a bone label within
``labelmap_attachment_distance`` mm, those vertices are its attachment to that bone; a muscle
whose inferior end is farther than ``labelmap_tendon_gap`` mm from every bone is a candidate
for tendon generation towards the bone straight below it (``missing_tendon``). ``superior`` is
the RAS +S axis (the affine puts every source into RAS+).
"""

import csv
import io
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

from . import parameters as core_parameters
from .dataset import FORMAT, ROLES, Attachment, Dataset, SurfaceObject
from .errors import SinewError, one_line
from .mesh import cross, face_components, signed_volume, vertex_adjacency_matrix
from .atomic import atomic_write
from .surface_io import write_ply
from .volume_io import read_volume, volume_kind

STAGE = "import"
SUPERIOR_RAS = np.array([0.0, 0.0, 1.0])
#: the inferior end of a muscle: its vertices this close (mm, along superior) to its lowest point
INFERIOR_END_MM = 10.0
#: an attachment with fewer vertices than this is a touch, not an attachment
MIN_ATTACHMENT_VERTICES = 10
#: an attachment patch of fewer vertices is a speck (a stray touching voxel) and is dropped
MIN_PATCH_VERTICES = 6
MAX_TABLE_BYTES = 16 << 20
#: Gaussian (voxels) whose blurred mask places the vertices between voxel centres (see label_surface)
BLUR_VOXELS = 0.8

_BONES = (
    "tibia",
    "fibula",
    "talus",
    "calcaneus",
    "calcaneum",
    "femur",
    "patella",
    "pelvis",
    "hip",
    "ilium",
    "ischium",
    "pubis",
    "sacrum",
    "coccyx",
    "navicular",
    "cuboid",
    "cuneiform",
    "metatarsal",
    "metatarsals",
    "phalanx",
    "phalanges",
    "phalange",
    "hallux",
    "bone",
    "bones",
    "os",
    "coxae",
    "vertebra",
    "vertebrae",
    "spine",
    "sesamoid",
)
_KEYWORDS = (
    ("cartilage", "cartilage"),
    ("meniscus", "cartilage"),
    ("ligament", "ligament"),
    ("lig", "ligament"),
    ("tendon", "tendon"),
    ("achilles", "tendon"),
    ("aponeurosis", "tendon"),
)


def guess_role(name: str) -> str:
    """The role a structure's name implies: bones of the lower limb and pelvis by name,
    cartilage / ligament / tendon by keyword, else muscle."""
    words = [w for w in re.split(r"[^a-z]+", str(name).lower()) if w]
    for word in words:
        for key, role in _KEYWORDS:
            if word == key or (len(key) > 3 and word.startswith(key)):
                return role
    if any(w in _BONES for w in words):
        return "bone"
    return "muscle"


@dataclass
class Structure:
    name: str
    role: str
    layer: int  # index into LabelMap.layers
    value: int  # label value in that layer (a folder's files: any non-zero voxel)
    towards: str = None  # a table's missing_tendon override


@dataclass
class LabelMap:
    name: str
    layers: list  # 3-D integer arrays of one shape
    affine: np.ndarray  # 4x4 voxel -> RAS mm
    structures: list = field(default_factory=list)
    problems: dict = field(default_factory=dict)  # name -> one line: left out
    source_files: list = field(default_factory=list)

    @property
    def spacing(self) -> np.ndarray:
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def mask(self, structure: Structure) -> np.ndarray:
        layer = self.layers[structure.layer]
        return layer != 0 if structure.value is None else layer == structure.value


def table_path_beside(path: Path | str) -> Path | None:
    """``labels.json`` or ``labels.tsv`` next to ``labels.nii.gz`` (or None)."""
    path = Path(path)
    stem = re.sub(r"(\.seg)?\.(nii(\.gz)?|nrrd)$", "", path.name, flags=re.IGNORECASE)
    for suffix in (".json", ".tsv", ".txt", ".csv"):
        candidate = path.with_name(stem + suffix)
        if candidate.is_file() and candidate != path:
            return candidate
    return None


def read_label_table(path: Path | str) -> dict[int, dict]:
    """``{value: {"name", "role"?, "missing_tendon"?}}`` from a JSON or TSV/CSV label table.

    JSON: ``{"1": "tibia_l", "2": {"name": "soleus_l", "role": "muscle"}}`` or a list of
    ``{"value": 1, "name": ..., "role": ...}``. TSV/CSV: ``value<TAB>name[<TAB>role]`` lines
    (a header line and ``#`` comments are skipped)."""
    path = Path(path)
    label = f"label table {path.name}"
    try:
        data = path.read_bytes()[: MAX_TABLE_BYTES + 1]
    except OSError as err:
        raise SinewError(
            f"{label}: cannot read it ({err.strerror})" if path.exists() else f"label table not found: {path}",
            stage=STAGE,
        )
    if len(data) > MAX_TABLE_BYTES:
        raise SinewError(f"{label} is more than {MAX_TABLE_BYTES >> 20} MiB", stage=STAGE)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise SinewError(f"{label} is not UTF-8", stage=STAGE)
    rows = []
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except (ValueError, RecursionError) as err:
            raise SinewError(f"{label} is not valid JSON: {one_line(err, 120)}", stage=STAGE)
        if isinstance(doc, dict) and isinstance(doc.get("labels"), (list, dict)):
            doc = doc["labels"]
        if isinstance(doc, dict):
            rows = [dict(v, value=k) if isinstance(v, dict) else {"value": k, "name": v} for k, v in doc.items()]
        elif isinstance(doc, list) and all(isinstance(r, dict) for r in doc):
            rows = doc
        else:
            raise SinewError(
                f'{label}: expected an object value -> name, or a list of {{"value", "name", "role"}}', stage=STAGE
            )
    else:
        delimiter = "\t" if "\t" in text else ","
        for line_no, cells in enumerate(csv.reader(io.StringIO(text), delimiter=delimiter), 1):
            cells = [c.strip() for c in cells]
            if not cells or not cells[0] or cells[0].startswith("#"):
                continue
            if not re.fullmatch(r"[+-]?\d+", cells[0]):
                if line_no == 1 or not rows:
                    continue  # a header line
                raise SinewError(
                    f"{label} line {line_no}: {one_line(repr(cells[0]), 30)} is not a label value", stage=STAGE
                )
            if len(cells) < 2 or not cells[1]:
                raise SinewError(f"{label} line {line_no}: no name for label {cells[0]}", stage=STAGE)
            rows.append(
                {"value": cells[0], "name": cells[1], **({"role": cells[2]} if len(cells) > 2 and cells[2] else {})}
            )
    table = {}
    for row in rows:
        value, name, role = row.get("value"), row.get("name"), row.get("role")
        try:
            value = int(value) if not isinstance(value, bool) and float(value).is_integer() else None
        except (TypeError, ValueError):
            value = None
        if value is None or value <= 0:
            raise SinewError(
                f"{label}: label value {one_line(repr(row.get('value')), 30)} is not a positive integer", stage=STAGE
            )
        if not isinstance(name, str) or not name.strip():
            raise SinewError(f"{label}: label {value} has no name", stage=STAGE)
        if role is not None and role not in ROLES:
            raise SinewError(
                f"{label}: label {value} ({one_line(name, 40)}): unknown role "
                f"{one_line(repr(role), 30)} (one of {', '.join(ROLES)})",
                stage=STAGE,
            )
        if value in table:
            raise SinewError(f"{label}: label {value} is given twice", stage=STAGE)
        towards = row.get("missing_tendon")
        towards = towards.get("towards") if isinstance(towards, dict) else towards
        table[value] = {"name": name.strip(), "role": role, "missing_tendon": towards}
    if not table:
        raise SinewError(f"{label} names no labels", stage=STAGE)
    return table


def _strip_volume_suffix(name):
    return re.sub(r"(\.seg)?\.(nii(\.gz)?|nrrd)$", "", name, flags=re.IGNORECASE)


def load_labelmap(path: Path | str, *, table: Path | str | None = None) -> LabelMap:
    """The :class:`LabelMap` of a multi-label NIfTI (with ``table`` or the one beside it), a folder
    of one-structure NIfTI files, or a 3D Slicer ``.seg.nrrd``. What is wrong with the source as a
    whole raises SinewError; a structure that cannot be used is a line in ``problems``."""
    path = Path(path)
    if path.is_dir():
        return _load_folder(path)
    volume = read_volume(path)
    name = _strip_volume_suffix(path.name)
    data = volume.data
    segments = _slicer_segments(volume.header, path.name)
    table_file = Path(table) if table is not None else (None if segments else table_path_beside(path))
    problems, structures = {}, []
    layers = [data] if data.ndim == 3 else list(data)
    if data.ndim == 4 and not segments:
        raise SinewError(
            f"{path.name}: a 4-D volume {data.shape} without 3D Slicer segment names; a label map is 3-D", stage=STAGE
        )
    if segments and table_file is None:
        entries = segments
    else:
        rows = (
            read_label_table(table_file)
            if table_file is not None
            else {
                int(v): {"name": f"label_{int(v)}", "role": None, "missing_tendon": None}
                for v in np.unique(layers[0])
                if v != 0
            }
        )
        entries = [(row["name"], 0, value, row["role"], row["missing_tendon"]) for value, row in rows.items()]
    present = [set(np.unique(layer).tolist()) - {0} for layer in layers]
    named = [set() for _ in layers]
    for entry_name, layer, value, role, towards in entries:
        if not 0 <= layer < len(layers):
            problems[entry_name] = f"object {entry_name!r}, stage {STAGE}: layer {layer} is not in the file"
            continue
        named[layer].add(value)
        if value not in present[layer]:
            problems[entry_name] = (
                f"object {one_line(repr(entry_name), 120)}, stage {STAGE}: label {value} has no voxels in {path.name}"
            )
            continue
        structures.append(Structure(entry_name, role or guess_role(entry_name), layer, value, towards))
    for layer, values in enumerate(present):
        for value in sorted(values - named[layer]):
            key = f"label {value}" + (f" (layer {layer})" if len(layers) > 1 else "")
            problems[key] = (
                f"{key}, stage {STAGE}: label value {value} is not in the label table"
                f"{' ' + table_file.name if table_file else ''}: left out"
            )
    return LabelMap(
        name=name,
        layers=layers,
        affine=volume.affine,
        structures=structures,
        problems=problems,
        source_files=[path] + ([table_file] if table_file else []),
    )


def _slicer_segments(header, filename):
    """``[(name, layer, value, role, towards)]`` from a 3D Slicer ``.seg.nrrd`` header (empty if none)."""
    indices = sorted({int(m[1]) for k in header if (m := re.fullmatch(r"Segment(\d+)_Name", k))})
    out = []
    for i in indices:
        name = header[f"Segment{i}_Name"].strip()
        try:
            layer = int(header.get(f"Segment{i}_Layer", i if f"Segment{i}_LabelValue" not in header else 0))
            value = int(header.get(f"Segment{i}_LabelValue", 1))
        except ValueError:
            raise SinewError(
                f"{filename}: segment {i} ({one_line(name, 40)}) has an unreadable layer or label value", stage=STAGE
            )
        out.append((name, layer, value, None, None))
    return out


def _load_folder(folder):
    files = sorted(p for p in folder.iterdir() if volume_kind(p) == "nifti" and p.is_file())
    if not files:
        raise SinewError(f"{folder}: no NIfTI files (.nii, .nii.gz) in the folder", stage=STAGE)
    layers, structures, problems, affine, shape = [], [], {}, None, None
    table_file = next((folder / n for n in ("labels.json", "labels.tsv") if (folder / n).is_file()), None)
    overrides = {r["name"]: r for r in read_label_table(table_file).values()} if table_file else {}
    for file in files:
        name = _strip_volume_suffix(file.name)
        try:
            volume = read_volume(file)
            if volume.data.ndim != 3:
                raise SinewError(f"{file.name}: a layered volume; one structure per file expected", stage=STAGE)
            if affine is None:
                affine, shape = volume.affine, volume.data.shape
            elif volume.data.shape != shape or not np.allclose(volume.affine, affine, atol=1e-3):
                raise SinewError(
                    f"{file.name}: its grid (size {volume.data.shape}, affine) differs from "
                    f"{files[0].name}'s; all files must share one grid",
                    stage=STAGE,
                )
            if not volume.data.any():
                raise SinewError(f"{file.name}: no voxels", stage=STAGE)
        except SinewError as err:
            problems[name] = str(err.with_context(obj=name, stage=STAGE))
            continue
        layers.append(volume.data)
        row = overrides.get(name, {})
        structures.append(
            Structure(name, row.get("role") or guess_role(name), len(layers) - 1, None, row.get("missing_tendon"))
        )
    if not layers:
        raise SinewError(
            f"{folder}: none of the {len(files)} NIfTI files could be read: {next(iter(problems.values()))}",
            stage=STAGE,
        )
    return LabelMap(
        name=folder.name, layers=layers, affine=affine, structures=structures, problems=problems, source_files=files
    )


# ------------------------------------------------------------------------------ marching tetrahedra

# the six tetrahedra of a cube along its main diagonal (Kuhn / Freudenthal): the same split in every
# cube, so neighbouring cubes share their faces' diagonals and the surface is one closed manifold
_CORNERS = np.array([[(p >> 2) & 1, (p >> 1) & 1, p & 1] for p in range(8)])
_TETS = []
for _a, _b, _c in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
    _path = [np.zeros(3, int)]
    for _axis in (_a, _b, _c):
        _path.append(_path[-1] + np.eye(3, dtype=int)[_axis])
    _TETS.append([int(p[0] * 4 + p[1] * 2 + p[2]) for p in _path])
_TETS = np.array(_TETS)  # (6, 4) corner indices, each tet's corners ordered along the diagonal


def _case_tables():
    """Per tet case (16: which corners are inside): its triangles as pairs of tet corners
    ``(inside, outside)``, as arrays ``(corner_in[16, 2, 3], corner_out[16, 2, 3], count[16])``;
    and per cube case (256: which of the 8 corners are inside) the case of each of its 6 tets."""
    corner_in = np.zeros((16, 2, 3), dtype=np.int64)
    corner_out = np.zeros((16, 2, 3), dtype=np.int64)
    count = np.zeros(16, dtype=np.int64)
    for case in range(16):
        inside = [i for i in range(4) if case >> i & 1]
        outside = [i for i in range(4) if not case >> i & 1]
        if len(inside) == 1:
            tris = [[(inside[0], o) for o in outside]]
        elif len(inside) == 3:
            tris = [[(i, outside[0]) for i in inside]]
        elif len(inside) == 2:
            (a, b), (c, d) = inside, outside
            tris = [[(a, c), (a, d), (b, d)], [(a, c), (b, d), (b, c)]]
        else:
            tris = []
        count[case] = len(tris)
        for t, tri in enumerate(tris):
            corner_in[case, t] = [i for i, _ in tri]
            corner_out[case, t] = [o for _, o in tri]
    cube = np.array(
        [[sum(((code >> int(_TETS[t, i])) & 1) << i for i in range(4)) for t in range(6)] for code in range(256)],
        dtype=np.int64,
    )
    return corner_in, corner_out, count, cube


_CORNER_IN, _CORNER_OUT, _TRIANGLES, _CUBE_TETS = _case_tables()


@dataclass
class LabelSurface:
    vertices: np.ndarray  # (n, 3) RAS mm
    faces: np.ndarray  # (m, 3), outward
    outside_voxel: np.ndarray  # (n, 3) int: the voxel just outside the structure at each vertex
    dropped_faces: int = 0  # faces of smaller separate pieces left out


def label_surface(
    mask: np.ndarray, affine: np.ndarray, *, offset: Sequence[int] = (0, 0, 0), blur: float = BLUR_VOXELS
) -> LabelSurface:
    """The closed, outward-oriented surface of a boolean voxel mask, in the affine's world frame.

    Marching tetrahedra on the mask padded by one voxel (so a structure touching the volume's
    border is closed too); each vertex sits halfway along a lattice edge from an inside to an
    outside voxel centre, moved along that edge to where the mask blurred by a Gaussian of
    ``blur`` voxels crosses 1/2 (sub-voxel placement: the staircase of thick slices is halved; the
    surface's topology is the mask's, whatever the blur). Cavities are filled and only the largest piece is kept.
    ``offset``: the mask's first voxel in the full volume (``outside_voxel`` is in full-volume
    indices)."""
    mask = ndimage.binary_fill_holes(np.asarray(mask, dtype=bool))
    padded = np.pad(mask, 1)
    inside = padded.reshape(-1)
    shape = np.array(padded.shape)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    # each cube's case: bit c set when its corner c is inside
    code = np.zeros(tuple(shape - 1), dtype=np.uint8)
    for c, (i, j, k) in enumerate(_CORNERS):
        code |= padded[i : shape[0] - 1 + i, j : shape[1] - 1 + j, k : shape[2] - 1 + k].astype(np.uint8) << c
    cubes = np.flatnonzero((code != 0) & (code != 255))
    if len(cubes) == 0:
        raise SinewError("the structure has no voxels", stage=STAGE)
    cube_ijk = np.stack(np.unravel_index(cubes, code.shape), axis=1)
    cases = _CUBE_TETS[code.reshape(-1)[cubes]].reshape(-1)  # (cubes * 6) tet cases
    rows = np.flatnonzero(_TRIANGLES[cases] > 0)
    base = (cube_ijk @ strides)[rows // 6]
    tet, case = rows % 6, cases[rows]
    corner_offsets = _CORNERS @ strides
    second = _TRIANGLES[case] == 2
    pieces_in, pieces_out = [], []
    for t, chosen in ((0, slice(None)), (1, second)):
        tet_t, case_t = tet[chosen][:, None], case[chosen]
        pieces_in.append(base[chosen][:, None] + corner_offsets[_TETS[tet_t, _CORNER_IN[case_t, t]]])
        pieces_out.append(base[chosen][:, None] + corner_offsets[_TETS[tet_t, _CORNER_OUT[case_t, t]]])
    a = np.concatenate(pieces_in)  # (faces, 3) inside lattice point of each corner's edge
    b = np.concatenate(pieces_out)  # (faces, 3) outside lattice point
    keys = np.minimum(a, b) * inside.size + np.maximum(a, b)
    unique, inverse = np.unique(keys.reshape(-1), return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.int64)
    first = np.zeros(len(unique), dtype=np.int64)
    first[inverse] = np.arange(inverse.size)
    in_point, out_point = a.reshape(-1)[first], b.reshape(-1)[first]
    in_ijk = np.stack(np.unravel_index(in_point, padded.shape), axis=1)
    out_ijk = np.stack(np.unravel_index(out_point, padded.shape), axis=1)
    t = np.full(len(unique), 0.5)
    if blur > 0:
        level = ndimage.gaussian_filter(padded.astype(np.float32), blur, mode="constant").reshape(-1)
        f_in, f_out = level[in_point].astype(np.float64), level[out_point].astype(np.float64)
        crossing = (f_in > 0.5) & (f_out < 0.5)
        t[crossing] = (f_in[crossing] - 0.5) / (f_in[crossing] - f_out[crossing])
        t = np.clip(t, 0.1, 0.9)  # never onto a lattice point: distinct edges keep distinct vertices
    local = in_ijk + t[:, None] * (out_ijk - in_ijk)  # padded voxel index space
    # outward: each triangle's normal points from its tet's inside corners to its outside ones
    tri = local[faces]
    normal = cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    towards_out = (out_ijk[faces] - in_ijk[faces]).sum(axis=1)
    flip = np.einsum("ij,ij->i", normal, towards_out) < 0
    faces[flip] = faces[flip][:, ::-1]
    shift = np.asarray(offset, dtype=np.float64) - 1.0  # padding
    world = (local + shift) @ affine[:3, :3].T + affine[:3, 3]
    if np.linalg.det(affine[:3, :3]) < 0:  # a mirroring affine turns outward into inward
        faces = faces[:, ::-1]
    faces, kept, dropped = _largest_piece(world, faces)
    return LabelSurface(
        vertices=world[kept], faces=faces, outside_voxel=(out_ijk + shift.astype(int))[kept], dropped_faces=dropped
    )


def _largest_piece(vertices, faces):
    """Faces of the piece of largest volume, renumbered; ``(faces, kept vertex indices, dropped faces)``."""
    count, labels = face_components(faces)
    if count > 1:
        volumes = np.zeros(count)
        tri = vertices[faces]
        np.add.at(volumes, labels, np.einsum("ij,ij->i", tri[:, 0], cross(tri[:, 1], tri[:, 2])) / 6.0)
        faces_kept = faces[labels == int(np.argmax(volumes))]
    else:
        faces_kept = faces
    kept = np.unique(faces_kept)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return remap[faces_kept], kept, len(faces) - len(faces_kept)


# ------------------------------------------------------------------------------ dataset


@dataclass
class LabelMapResult:
    dataset: Dataset
    labelmap: LabelMap
    notes: dict = field(default_factory=dict)  # name -> {"voxels", "dropped_faces", "inferior_gap_mm", ...}


def labelmap_dataset(labelmap: LabelMap, params: dict | None = None) -> LabelMapResult:
    """Surfaces, roles, attachments and tendon candidates of every structure of ``labelmap``."""
    values = core_parameters.validated(params)
    distance = values["labelmap_attachment_distance"]
    gap = values["labelmap_tendon_gap"]
    ds = Dataset(name=labelmap.name, superior=SUPERIOR_RAS.copy(), problems=dict(labelmap.problems))
    notes, extracted = {}, {}
    shape = labelmap.layers[0].shape
    for structure in labelmap.structures:
        try:
            mask = labelmap.mask(structure)
            box = ndimage.find_objects(mask.astype(np.uint8))[0]
            lo = np.array([s.start for s in box])
            surface = label_surface(mask[box], labelmap.affine, offset=lo)
            if len(surface.faces) < 4 or abs(signed_volume(surface.vertices, surface.faces)) <= 0:
                raise SinewError("too few voxels for a closed surface", stage=STAGE)
        except SinewError as err:
            ds.problems[structure.name] = str(err.with_context(obj=structure.name, stage=STAGE))
            continue
        extracted[structure.name] = (structure, surface)
        notes[structure.name] = {
            "voxels": int(mask.sum()),
            "label": structure.value,
            "layer": structure.layer,
            "dropped_faces": surface.dropped_faces,
        }
        if surface.dropped_faces:
            ds.warnings.append(
                f"{structure.name}: {surface.dropped_faces} faces of separate small pieces "
                "(stray voxels) left out; the largest piece is kept"
            )
    bones = {n: s for n, (st, s) in extracted.items() if st.role == "bone"}
    bone_distance = {name: _distance_near(labelmap, extracted[name][0], distance) for name in bones}
    from scipy.spatial import cKDTree

    bone_trees = {name: cKDTree(s.vertices) for name, s in bones.items()}
    for name, (structure, surface) in extracted.items():
        obj = SurfaceObject(name=name, role=structure.role, vertices=surface.vertices, faces=surface.faces)
        if structure.role == "muscle":
            adjacency = vertex_adjacency_matrix(surface.faces, len(surface.vertices))
            voxel = surface.outside_voxel
            within = np.all((voxel >= 0) & (voxel < np.array(shape)), axis=1)
            for bone, (box_lo, dist) in bone_distance.items():
                rel = voxel - box_lo
                inbox = within & np.all((rel >= 0) & (rel < np.array(dist.shape)), axis=1)
                near = np.zeros(len(voxel), dtype=bool)
                near[inbox] = dist[tuple(rel[inbox].T)] <= distance
                near = _without_specks(near, adjacency)
                if near.sum() >= MIN_ATTACHMENT_VERTICES:
                    obj.attachments.append(Attachment(bone, np.flatnonzero(near).astype(np.int64)))
            height = surface.vertices @ ds.superior
            end = surface.vertices[height <= height.min() + INFERIOR_END_MM]
            end_gap = min((float(tree.query(end)[0].min()) for tree in bone_trees.values()), default=np.inf)
            notes[name]["inferior_gap_mm"] = round(end_gap, 2) if np.isfinite(end_gap) else None
            if structure.towards:
                obj.missing_tendon = structure.towards
            elif bones and end_gap > gap:
                obj.missing_tendon = _bone_below(end, float(height.min()), bones, ds.superior)
        ds.objects.append(obj)
    return LabelMapResult(dataset=ds, labelmap=labelmap, notes=notes)


def _without_specks(selected, adjacency):
    """``selected`` without its edge-connected patches of fewer than MIN_PATCH_VERTICES vertices
    (single touching voxels: too small for an attachment hull)."""
    index = np.flatnonzero(selected)
    if len(index) == 0:
        return selected
    count, labels = connected_components(adjacency[index][:, index], directed=False)
    sizes = np.bincount(labels, minlength=count)
    out = np.zeros_like(selected)
    out[index[sizes[labels] >= MIN_PATCH_VERTICES]] = True
    return out


def _distance_near(labelmap, structure, distance):
    """``(box start, mm distance to the structure's voxels)`` over its bounding box grown by
    ``distance``: voxels outside the box are farther than that."""
    mask = labelmap.mask(structure)
    box = ndimage.find_objects(mask.astype(np.uint8))[0]
    grow = np.ceil(distance / labelmap.spacing).astype(int) + 1
    lo = np.maximum([b.start - g for b, g in zip(box, grow)], 0)
    hi = np.minimum([b.stop + g for b, g in zip(box, grow)], mask.shape)
    sub = mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    return lo, ndimage.distance_transform_edt(~sub, sampling=labelmap.spacing)


def _bone_below(end, bottom, bones, superior):
    """The bone a tendon from the muscle's inferior end ``end`` grows to: of the bones lying
    entirely below the muscle's lowest point, the one nearest to the end's centre across the
    leg (perpendicular to superior), nearer in height on a tie; else the nearest bone at all."""
    centre = end.mean(axis=0)
    below = {n: s for n, s in bones.items() if float((s.vertices @ superior).max()) < bottom}
    candidates = below or bones
    best, best_key = None, None
    for name, s in candidates.items():
        offset = s.vertices - centre
        along = offset @ superior
        across = np.linalg.norm(offset - np.outer(along, superior), axis=1)
        key = (round(float(across.min()), 0), float(-along.max()))
        if best_key is None or key < best_key:
            best, best_key = name, key
    return best


def load_labelmap_dataset(
    path: Path | str, *, table: Path | str | None = None, params: dict | None = None
) -> LabelMapResult:
    """:func:`load_labelmap` then :func:`labelmap_dataset`: the Dataset of a label map source, with
    ``dataset.labelmap`` the :class:`LabelMapResult` (for :func:`write_manifest`)."""
    result = labelmap_dataset(load_labelmap(path, table=table), params)
    result.dataset.labelmap = result
    return result


def write_manifest(result: LabelMapResult, folder: Path | str) -> Path:
    """The manifest of ``result.dataset`` with its surfaces as PLY beside it, in ``folder``
    (``<name>.json``, ``surfaces/<object>.ply``): the input of the run, to edit and re-run.
    Returns the manifest's path."""
    folder = Path(folder)
    (folder / "surfaces").mkdir(parents=True, exist_ok=True)
    ds = result.dataset
    from .dataset import output_names

    files = output_names(ds.names)
    objects = []
    for obj in ds.objects:
        write_ply(folder / "surfaces" / f"{files[obj.name]}.ply", obj.vertices, obj.faces)
        entry = {"name": obj.name, "role": obj.role, "surface": f"surfaces/{files[obj.name]}.ply"}
        if obj.attachments:
            entry["attachments"] = [{"bone": a.bone, "vertices": a.vertices.tolist()} for a in obj.attachments]
        if obj.missing_tendon:
            entry["missing_tendon"] = {"towards": obj.missing_tendon}
        objects.append(entry)
    sources = ", ".join(p.name for p in result.labelmap.source_files[:3])
    doc = {
        "format": FORMAT,
        "name": ds.name,
        "units": "mm",
        "superior": "+z",
        "description": f"extracted from the label map {sources} (RAS+ mm): surfaces by marching "
        "tetrahedra, attachments where muscle voxels touch bone voxels",
        "attachments_derived": "muscle surface vertices whose outside voxel lies within "
        "labelmap_attachment_distance of a bone label",
        "objects": objects,
    }
    path = folder / f"{output_names([ds.name])[ds.name]}.json"
    with atomic_write(path, "w") as fh:
        json.dump(doc, fh, indent=1)
    return path
