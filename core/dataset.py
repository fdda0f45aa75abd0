"""The ``sinew-dataset/1`` manifest (see FORMAT.md) as plain data.

``load_manifest`` never stops at the first bad object: each object either loads or gets a
one-line problem in ``Dataset.problems`` naming it, so a batch run can go on with the rest.
"""
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SinewError
from .mesh import as_surface
from .surface_io import read_surface

FORMAT = "sinew-dataset/1"
ROLES = ("bone", "muscle", "tendon", "ligament", "cartilage")
_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class Attachment:
    bone: str
    vertices: np.ndarray  # int64 indices into the object's vertex list (file order)


@dataclass
class SurfaceObject:
    name: str
    role: str
    vertices: np.ndarray  # float64 (n, 3), millimetres
    faces: np.ndarray     # int64 (m, 3)
    attachments: list = field(default_factory=list)  # [Attachment]
    tendons: list = field(default_factory=list)      # [np.ndarray of vertex indices]
    missing_tendon: str = None                       # bone to grow a tendon towards


@dataclass
class Dataset:
    name: str
    superior: np.ndarray  # unit vector from the feet to the head
    objects: list = field(default_factory=list)
    problems: dict = field(default_factory=dict)  # object name -> one-line reason it did not load

    def get(self, name):
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)

    @property
    def names(self):
        return [o.name for o in self.objects]


def parse_axis(text):
    """``'+z'``, ``'-y'``, ``'x'`` -> unit vector."""
    t = str(text).strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    axis = t.lstrip("+-")
    if axis not in _AXES:
        raise SinewError(f"superior must be one of +x, -x, +y, -y, +z, -z; got {text!r}", stage="import")
    vec = np.zeros(3)
    vec[_AXES[axis]] = sign
    return vec


def check_indices(indices, n_vertices, *, what, name):
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if len(idx) == 0:
        raise SinewError(f"{what} has no vertices", obj=name, stage="import")
    bad = idx[(idx < 0) | (idx >= n_vertices)]
    if len(bad):
        raise SinewError(f"{what}: {len(bad)} vertex indices out of range 0..{n_vertices - 1} "
                         f"(e.g. {int(bad[0])})", obj=name, stage="import")
    return np.unique(idx)


def load_manifest(path):
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise SinewError(f"manifest not found: {path}", stage="import")
    except json.JSONDecodeError as err:
        raise SinewError(f"manifest {path.name} is not valid JSON: {err}", stage="import")
    if doc.get("format") != FORMAT:
        raise SinewError(f"manifest {path.name}: format must be {FORMAT!r}, got {doc.get('format')!r}",
                         stage="import")
    units = doc.get("units", "mm")
    if units not in _UNITS_MM:
        raise SinewError(f"manifest units must be one of {sorted(_UNITS_MM)}, got {units!r}", stage="import")
    scale = _UNITS_MM[units]
    ds = Dataset(name=doc.get("name") or path.stem, superior=parse_axis(doc.get("superior", "+z")))
    for entry in doc.get("objects", []):
        name = entry.get("name", "?")
        try:
            ds.objects.append(_load_object(entry, path.parent, scale))
        except SinewError as err:
            ds.problems[name] = str(err.with_context(obj=name, stage="import"))
    return ds


def _load_object(entry, root, scale):
    name = entry.get("name")
    if not name:
        raise SinewError("object without a name", stage="import")
    role = entry.get("role")
    if role not in ROLES:
        raise SinewError(f"unknown role {role!r} (one of {', '.join(ROLES)})", obj=name, stage="import")
    if "surface" not in entry:
        raise SinewError("no surface file given", obj=name, stage="import")
    v, f = read_surface(root / entry["surface"], name=name)
    v, f = as_surface(v * scale, f, name=name, stage="import")
    atts = [Attachment(a.get("bone", ""), check_indices(a.get("vertices", []), len(v),
                                                         what=f"attachment to {a.get('bone')!r}", name=name))
            for a in entry.get("attachments", [])]
    tendons = [check_indices(t.get("vertices", []), len(v), what="tendon", name=name)
               for t in entry.get("tendons", [])]
    missing = entry.get("missing_tendon")
    return SurfaceObject(name=name, role=role, vertices=v, faces=f, attachments=atts, tendons=tendons,
                         missing_tendon=(missing or {}).get("towards") if isinstance(missing, dict) else missing)
