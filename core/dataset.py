"""The ``sinew-dataset/1`` manifest (see FORMAT.md) as plain data.

``load_manifest`` checks the manifest strictly (encoding, duplicate keys, known keys, types,
integer indices, what attachments point at) and never stops at the first bad object: each
object either loads or gets a one-line problem in ``Dataset.problems`` naming it, so a batch
run can go on with the rest. What is wrong with the manifest as a whole raises SinewError.
"""

import hashlib
import json
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import SinewError, one_line
from .mesh import as_surface
from .surface_io import read_surface

FORMAT = "sinew-dataset/1"
#: the roles that deform in the simulation (meshed with the muscle sizing, soft-tissue materials)
SOFT_TISSUE_ROLES = ("muscle", "tendon", "ligament", "cartilage")
ROLES = ("bone",) + SOFT_TISSUE_ROLES
#: vertex groups / node sets: ``attachment:<bone>`` where a muscle attaches to a bone, ``tendon``
#: the region of a muscle that is tendon (FORMAT.md's attachments and tendons)
ATTACHMENT_PREFIX = "attachment:"
TENDON_GROUP = "tendon"
_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_AXES = {"x": 0, "y": 1, "z": 2}
#: the keys a manifest and its entries may have (a misspelt key would silently drop data)
MANIFEST_KEYS = {
    "format",
    "name",
    "units",
    "superior",
    "objects",
    "attachments_derived",
    "description",
    "labelmap",
    "label_table",
}
OBJECT_KEYS = {"name", "role", "surface", "attachments", "tendons", "missing_tendon"}
#: coordinates beyond this (mm from the origin) are wrong units or a corrupt file, not anatomy
MAX_COORDINATE_MM = 1e6
#: a surface whose vertices all lie closer than this (mm) is a point, not an object
MIN_EXTENT_MM = 1e-3
#: an object whose bounding box is this far (mm) from every other object's gets a warning
FAR_FROM_OTHERS_MM = 1000.0
MAX_MANIFEST_BYTES = 256 << 20
#: file and solver names: at most this long (CalculiX allows 80 characters for
#: part_ATTACH_bone), letters, digits and underscores, distinct without regard to case
MAX_NAME_CHARS = 36
_RESERVED = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(10)), *(f"LPT{i}" for i in range(10))}


@dataclass
class Attachment:
    bone: str
    vertices: np.ndarray  # int64 indices into the object's vertex list (file order)


@dataclass
class SurfaceObject:
    name: str
    role: str
    vertices: np.ndarray  # float64 (n, 3), millimetres
    faces: np.ndarray  # int64 (m, 3)
    attachments: list = field(default_factory=list)  # [Attachment]
    tendons: list = field(default_factory=list)  # [np.ndarray of vertex indices]
    missing_tendon: str = None  # bone to grow a tendon towards


@dataclass
class Dataset:
    name: str
    superior: np.ndarray  # unit vector from the feet to the head
    objects: list = field(default_factory=list)
    problems: dict = field(default_factory=dict)  # object name -> one-line reason it did not load
    warnings: list = field(default_factory=list)  # one-line warnings about objects that loaded
    labelmap: object = None  # core.labelmap.LabelMapResult when the objects come from a label map

    def get(self, name: str) -> SurfaceObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objects]

    def renamed(self, mapping: dict[str, str]) -> "Dataset":
        """The same dataset with object names (and the names attachments and tendons point at)
        replaced by ``mapping[name]`` (names not in it by their :func:`output_names`)."""

        def new(name):
            return mapping[name] if name in mapping else output_names([name])[name]

        objects = [
            replace(
                o,
                name=new(o.name),
                attachments=[Attachment(new(a.bone), a.vertices) for a in o.attachments],
                missing_tendon=o.missing_tendon and new(o.missing_tendon),
            )
            for o in self.objects
        ]
        return replace(self, objects=objects)


def output_names(names: Sequence[str]) -> dict[str, str]:
    """``{name: file and solver name}``: the one mapping of object and dataset names to what
    is written (file names, Blender object names, FEBio/CalculiX part and set names).

    Letters, digits and underscores only (no path separators, dots or control characters), not
    starting with a digit, at most MAX_NAME_CHARS (a longer name keeps its start and a hash of the
    whole), and distinct without regard to case (a clash gets a hash of its original name).
    Names that are already like that are kept as they are."""
    out, used = {}, set()
    for name in dict.fromkeys(names):
        text = str(name)
        digest = hashlib.sha1(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        base = re.sub(r"[^A-Za-z0-9_]+", "_", text).strip("_") or "unnamed"
        if base[0].isdigit() or base.upper() in _RESERVED:
            base = "P_" + base
        if len(base) > MAX_NAME_CHARS:
            base = base[: MAX_NAME_CHARS - 9] + "_" + digest
        candidate, k = base, 1
        while candidate.lower() in used:
            candidate = f"{base[: MAX_NAME_CHARS - 9 - len(str(k)) * (k > 1)]}_{digest}{k if k > 1 else ''}"
            k += 1
        used.add(candidate.lower())
        out[name] = candidate
    return out


def parse_axis(text: str) -> np.ndarray:
    """``'+z'``, ``'-y'``, ``'x'`` -> unit vector."""
    match = re.fullmatch(r"\s*([+-]?)([xyz])\s*", str(text).lower())
    if not isinstance(text, str) or not match:
        raise SinewError(
            f"superior must be one of +x, -x, +y, -y, +z, -z; got {one_line(repr(text), 80)}", stage="import"
        )
    vec = np.zeros(3)
    vec[_AXES[match[2]]] = -1.0 if match[1] == "-" else 1.0
    return vec


def _kind(value):
    return {
        dict: "an object",
        list: "a list",
        str: "a string",
        bool: "a boolean",
        type(None): "null",
        int: "an integer",
        float: "a number",
    }.get(type(value), type(value).__name__)


def check_indices(indices: list, n_vertices: int, *, what: str, name: str | None) -> np.ndarray:
    """Sorted unique int64 indices from a JSON list of integers (2.9, "12" and true are refused)."""
    if not isinstance(indices, list):
        raise SinewError(
            f"{what}: 'vertices' must be a list of vertex indices, not {_kind(indices)}", obj=name, stage="import"
        )
    if len(indices) == 0:
        raise SinewError(f"{what} has no vertices", obj=name, stage="import")
    wrong = [x for x in indices if type(x) is not int]
    if wrong:
        raise SinewError(
            f"{what}: vertex indices must be integers; got {one_line(repr(wrong[0]), 40)} ({_kind(wrong[0])})",
            obj=name,
            stage="import",
        )
    bad = [x for x in indices if not 0 <= x < n_vertices]
    if bad:
        raise SinewError(
            f"{what}: {len(bad)} vertex indices out of range 0..{n_vertices - 1} (e.g. {one_line(bad[0], 40)})",
            obj=name,
            stage="import",
        )
    return np.unique(np.asarray(indices, dtype=np.int64))


def _no_duplicate_keys(pairs):
    keys = [k for k, _ in pairs]
    dupes = sorted({k for k in keys if keys.count(k) > 1})
    if dupes:
        raise SinewError(f"duplicate key {one_line(repr(dupes[0]), 80)} (JSON keeps only the last one)")
    return dict(pairs)


def _refuse_constant(token):
    raise SinewError(f"{token} is not a JSON number")


def _read_document(path):
    """The manifest's JSON document, or one SinewError line saying why it cannot be read."""
    label = f"manifest {path}"
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SinewError(f"manifest not found: {path}", stage="import")
    except OSError as err:
        raise SinewError(f"{label}: cannot open it ({err.strerror})", stage="import")
    if stat.S_ISDIR(info.st_mode):
        raise SinewError(f"{label} is a folder, not a file", stage="import")
    if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_MANIFEST_BYTES:
        raise SinewError(f"{label} is not a regular file of at most {MAX_MANIFEST_BYTES >> 20} MiB", stage="import")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise SinewError(f"{label}: cannot read it ({err.strerror})", stage="import")
    if data.startswith((b"\xff\xfe", b"\xfe\xff")) or (len(data) > 1 and b"\0" in data[:4]):
        raise SinewError(f"{label} is UTF-16 (or UTF-32) encoded; save it as UTF-8", stage="import")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise SinewError(
            f"{label} is not UTF-8 (byte 0x{data[err.start]:02x} at offset {err.start}; "
            "Latin-1 or Windows-1252?); save it as UTF-8",
            stage="import",
        )
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys, parse_constant=_refuse_constant)
    except json.JSONDecodeError as err:
        raise SinewError(f"manifest {path.name} is not valid JSON: {err}", stage="import")
    except SinewError as err:
        raise SinewError(f"manifest {path.name}: {err.message}", stage="import")
    except RecursionError:
        raise SinewError(f"manifest {path.name}: nested too deeply", stage="import")


def load_manifest(path: Path | str, params: dict | None = None) -> Dataset:
    """The :class:`Dataset` of a manifest; ``params`` (core.parameters) matter only for a manifest
    whose ``labelmap`` names a label map instead of surfaces (core.labelmap)."""
    path = Path(path)
    doc = _read_document(path)

    def fail(message):
        raise SinewError(f"manifest {path.name}: {message}", stage="import")

    if not isinstance(doc, dict):
        fail(f"the top level must be a JSON object, not {_kind(doc)}")
    if doc.get("format") != FORMAT:
        fail(f"format must be {FORMAT!r}, got {one_line(repr(doc.get('format')), 80)}")
    unknown = sorted(set(doc) - MANIFEST_KEYS)
    if unknown:
        fail(f"unknown key {one_line(repr(unknown[0]), 80)} (known: {', '.join(sorted(MANIFEST_KEYS))})")
    units = doc.get("units", "mm")
    if not isinstance(units, str) or units not in _UNITS_MM:
        fail(f"units must be one of {', '.join(_UNITS_MM)}; got {one_line(repr(units), 80)}")
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not name.strip():
        fail(f"name must be a non-empty string; got {one_line(repr(name), 80)}")
    try:
        superior = parse_axis(doc.get("superior", "+z"))
    except SinewError as err:
        fail(err.message)
    if "labelmap" in doc or "label_table" in doc:
        return _labelmap_manifest(doc, path, name, fail, params)
    entries = doc.get("objects")
    if not isinstance(entries, list):
        fail(f"'objects' must be a list of objects, not {_kind(entries)}" if "objects" in doc else "no 'objects' list")
    if not entries:
        fail("'objects' is empty: nothing to run")

    ds = Dataset(name=name, superior=superior)
    scale = _UNITS_MM[units]
    keys = [_entry_key(entry, i) for i, entry in enumerate(entries)]
    roles = {k: e.get("role") for k, e in zip(keys, entries) if isinstance(e, dict)}
    first_use = {}
    for i, (key, entry) in enumerate(zip(keys, entries)):
        try:
            if key in first_use:
                raise SinewError(
                    f"the name is already used by entry {first_use[key] + 1}; names must be unique",
                    obj=key,
                    stage="import",
                )
            first_use[key] = i
            ds.objects.append(_load_object(entry, key, path.parent, scale, roles))
        except SinewError as err:
            problem_key = key if key not in ds.problems and i == first_use.get(key) else f"{key} (entry {i + 1})"
            ds.problems[problem_key] = str(err.with_context(obj=problem_key, stage="import"))
    ds.warnings = _far_objects(ds.objects)
    return ds


def _labelmap_manifest(doc, path, name, fail, params):
    """A manifest naming a label map (and optionally its label table) instead of surfaces."""
    from .labelmap import load_labelmap_dataset

    files = {}
    for key in ("labelmap", "label_table"):
        value = doc.get(key)
        if key in doc and (not isinstance(value, str) or not value.strip() or one_line(value) != value):
            fail(f"{key!r} must be a file name relative to the manifest; got {one_line(repr(value), 80)}")
        files[key] = path.parent / value if value else None
    if files["labelmap"] is None:
        fail("'label_table' without 'labelmap'")
    if "objects" in doc:
        fail("a manifest gives either 'labelmap' or 'objects', not both (the objects come from the label map)")
    if doc.get("units", "mm") != "mm" or doc.get("superior", "+z") != "+z":
        fail("with 'labelmap', units and superior come from the label map's affine (RAS+ mm); leave them out")
    try:
        result = load_labelmap_dataset(files["labelmap"], table=files["label_table"], params=params)
    except SinewError as err:
        fail(err.message)
    result.dataset.name = name if "name" in doc else result.dataset.name
    return result.dataset


def _entry_key(entry, i):
    """What names entry ``i`` in the report: its name when that is a usable string."""
    name = entry.get("name") if isinstance(entry, dict) else None
    return name if isinstance(name, str) and name.strip() else f"entry {i + 1}"


def _load_object(entry, name, root, scale, roles):
    if not isinstance(entry, dict):
        raise SinewError(f"each entry of 'objects' must be an object, not {_kind(entry)}")
    unknown = sorted(set(entry) - OBJECT_KEYS)
    if unknown:
        raise SinewError(f"unknown key {one_line(repr(unknown[0]), 80)} (known: {', '.join(sorted(OBJECT_KEYS))})")
    if not isinstance(entry.get("name"), str) or not entry["name"].strip():
        raise SinewError(f"the name must be a non-empty string; got {one_line(repr(entry.get('name')), 80)}")
    if one_line(name) != name:
        raise SinewError("the name contains control characters (newline, tab, escape, ...)")
    role = entry.get("role")
    if role not in ROLES:
        raise SinewError(f"unknown role {one_line(repr(role), 80)} (one of {', '.join(ROLES)})")
    surface = entry.get("surface")
    if not isinstance(surface, str) or not surface.strip():
        raise SinewError(
            "no surface file given"
            if surface is None or surface == ""
            else f"'surface' must be a file name, not {_kind(surface)}"
        )
    if one_line(surface) != surface:
        raise SinewError("the surface file name contains control characters")
    attachments = _list_of_objects(entry, "attachments", {"bone", "vertices"})
    tendons = _list_of_objects(entry, "tendons", {"vertices"})
    for att in attachments:
        bone = att.get("bone")
        if not isinstance(bone, str) or not bone:
            raise SinewError(f"an attachment's 'bone' must be an object name, not {_kind(bone)}")
        if bone == name:
            raise SinewError(f"attachment to {bone!r}: an object cannot be attached to itself")
        if bone not in roles:
            raise SinewError(f"attachment to {bone!r}: no object of that name in the manifest")
        if roles[bone] != "bone":
            raise SinewError(f"attachment to {bone!r}: that object is a {one_line(roles[bone], 40)}, not a bone")
    missing = entry.get("missing_tendon")
    towards = missing.get("towards") if isinstance(missing, dict) else missing
    if isinstance(missing, dict) and set(missing) - {"towards"}:
        raise SinewError("unknown key in 'missing_tendon' (known: towards)")
    if towards is not None and (not isinstance(towards, str) or not towards):
        raise SinewError(f"'missing_tendon' must be {{\"towards\": bone name}}; got {one_line(repr(missing), 80)}")
    if towards == name:
        raise SinewError("missing_tendon: a tendon cannot grow towards the object itself")
    if towards in roles and roles[towards] != "bone":
        raise SinewError(
            f"missing_tendon towards {towards!r}: that object is a {one_line(roles[towards], 40)}, not a bone"
        )

    v, f = read_surface(root / surface, name=name)
    v, f = as_surface(v * scale, f, name=name, stage="import")
    reach = float(np.abs(v).max())
    if reach >= MAX_COORDINATE_MM:
        raise SinewError(
            f"coordinates reach {reach:.3g} mm, beyond the {MAX_COORDINATE_MM:.0e} mm a body can "
            "span: wrong units or a corrupt file"
        )
    if float(np.ptp(v, axis=0).max()) < MIN_EXTENT_MM:
        raise SinewError(
            f"all {len(v)} vertices lie within {MIN_EXTENT_MM:g} mm of each other: the surface has no extent"
        )
    atts = [
        Attachment(a["bone"], check_indices(a.get("vertices"), len(v), what=f"attachment to {a['bone']!r}", name=name))
        for a in attachments
    ]
    tendon_sets = [check_indices(t.get("vertices"), len(v), what="tendon", name=name) for t in tendons]
    return SurfaceObject(
        name=name, role=role, vertices=v, faces=f, attachments=atts, tendons=tendon_sets, missing_tendon=towards
    )


def _list_of_objects(entry, key, known):
    items = entry.get(key, [])
    if not isinstance(items, list) or not all(isinstance(x, dict) for x in items):
        raise SinewError(f"{key!r} must be a list of objects with the keys {', '.join(sorted(known))}")
    for item in items:
        if set(item) - known:
            raise SinewError(
                f"unknown key {one_line(repr(min(set(item) - known)), 80)} in {key!r} "
                f"(known: {', '.join(sorted(known))})"
            )
    return items


def _far_objects(objects):
    """A warning for each object whose bounding box is far from every other object's."""
    if len(objects) < 2:
        return []
    lo = np.array([o.vertices.min(axis=0) for o in objects])
    hi = np.array([o.vertices.max(axis=0) for o in objects])
    gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo[:, None] - hi[None], lo[None] - hi[:, None])), axis=2)
    np.fill_diagonal(gap, np.inf)
    nearest = gap.min(axis=1)
    return [
        f"{o.name}: lies {d:.0f} mm from the nearest other object (more than {FAR_FROM_OTHERS_MM:.0f} mm): "
        "wrong units or a misplaced file?"
        for o, d in zip(objects, nearest)
        if d > FAR_FROM_OTHERS_MM
    ]
