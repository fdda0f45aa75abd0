"""The finite-element model handed to the exporters: one tet-mesh part per object.

Units are consistent for millimetre geometry: length mm, force N, stress MPa (N/mm^2),
density tonne/mm^3, time s, so gravity is 9810 mm/s^2. A part's node sets use the keys of
FORMAT.md: ``attachment:<bone>`` (nodes bound to that bone) and ``tendon`` (nodes inside
the tendon hulls); the elements whose four nodes are all tendon nodes get the tendon
material. Exporters never write a part that a solver could not hold still: see
:meth:`FEModel.constraint_problems`.

Every exporter writes the same :class:`Assembly` (global node and element numbering:
parts in model order, within a part the non-tendon elements first, then the tendon
elements; unused nodes dropped), and its report is computed from those written arrays.
"""

import copy
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .dataset import ATTACHMENT_PREFIX as ATTACHMENT
from .dataset import ROLES
from .dataset import SOFT_TISSUE_ROLES as SOFT_ROLES
from .dataset import TENDON_GROUP as TENDON
from .errors import SinewError
from .tetmesh import surface_area, tet_boundary_faces, tet_element_quality, tet_volumes

STAGE = "export"
#: a cartilage tied to bones over less of its surface than this lies on none of them: its own
#: bone is missing and the ties are joint neighbours across the gap (the real knee, no femur: the
#: femoral cartilage tied to the patella over 1.1-1.4 %; the tibial and patellar cartilages to
#: their bones over 40-47 %). Hanging from such a patch it swung under gravity and FEBio failed.
CARTILAGE_MIN_TIED_SHARE = 0.1
GRAVITY_MM_S2 = 9810.0

#: inside :func:`writing_files`: what the exporters computed, by what it was computed from
_shared = None


@contextmanager
def writing_files() -> Iterator[None]:
    """Inside: the exporters writing one model share its checks, assemblies and per-part summaries
    (each file's are the same; on the whole leg they were most of the .vtu's time). The model must
    not change inside."""
    global _shared
    outer = _shared
    _shared = {} if outer is None else outer
    try:
        yield
    finally:
        _shared = outer


def _once(key, of, compute):
    """``compute()``, or inside :func:`writing_files` what it gave for ``key`` before; ``of``: the
    objects the key's ids name, kept so that the ids stay theirs."""
    if _shared is None:
        return compute()
    if key not in _shared:
        _shared[key] = (of, compute())
    return copy.deepcopy(_shared[key][1])


@dataclass(frozen=True)
class Material:
    """Small-strain constants of one tissue: neo-Hookean in FEBio, linear elastic in CalculiX.
    Bones are always a rigid body in FEBio (density used) and fixed in CalculiX."""

    E: float  # Young's modulus, MPa
    v: float  # Poisson's ratio
    density: float  # tonne/mm^3


# Defaults, overridable per model (FEModel.materials). Passive soft tissue in a static
# gravity step: muscle ~100 kPa with v 0.45 (nearly incompressible, still fine for linear
# tets); tendon and ligament are collagen-stiff (GPa / hundreds of MPa); cartilage at its
# drained (equilibrium) modulus; bone is rigid in FEBio and cortical-stiff in CalculiX.
MATERIALS = {
    "muscle": Material(E=0.1, v=0.45, density=1.06e-9),
    "tendon": Material(E=1200.0, v=0.4, density=1.12e-9),
    "ligament": Material(E=300.0, v=0.4, density=1.10e-9),
    "cartilage": Material(E=1.0, v=0.3, density=1.10e-9),
    "bone": Material(E=17000.0, v=0.3, density=1.90e-9),  # FEBio: rigid body with this density
}


def elements_within(tets: np.ndarray, node_indices: np.ndarray, n_nodes: int) -> np.ndarray:
    """Indices of the tets whose four nodes are all in ``node_indices``."""
    inside = np.zeros(n_nodes, dtype=bool)
    inside[np.asarray(node_indices, dtype=np.int64)] = True
    return np.flatnonzero(inside[tets].all(axis=1))


def safe_name(text: object) -> str:
    """A solver-safe identifier: letters, digits, underscore; never starting with a digit."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", str(text))
    return s if s and not s[0].isdigit() else "P_" + s


@dataclass
class Part:
    """One object's tet mesh: local nodes (n,3) mm, tets (k,4) positively oriented, node sets."""

    name: str
    role: str
    nodes: np.ndarray
    tets: np.ndarray
    node_sets: dict = field(default_factory=dict)  # key -> local node indices
    tendon_elements: np.ndarray = None  # local tet indices; None: from node_sets["tendon"]
    fibres: np.ndarray = None  # (k, 3) unit fibre direction per tet (muscles), or None

    def __post_init__(self):
        self.nodes = np.ascontiguousarray(self.nodes, dtype=np.float64)
        tets = np.asarray(self.tets)
        if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
            raise SinewError(
                f"tets must be a non-empty (k, 4) array, got shape {tets.shape}", obj=self.name, stage=STAGE
            )
        if not np.issubdtype(tets.dtype, np.integer):
            raise SinewError("tet node indices are not integers", obj=self.name, stage=STAGE)
        self.tets = np.ascontiguousarray(tets, dtype=np.int64)
        self.node_sets = {
            str(k): np.unique(np.asarray(v, dtype=np.int64).reshape(-1)) for k, v in self.node_sets.items()
        }
        self.check_structure()
        if self.tendon_elements is None:
            tendon = self.node_sets.get(TENDON)
            self.tendon_elements = (
                np.zeros(0, np.int64)
                if tendon is None or self.role == "bone"
                else elements_within(self.tets, tendon, len(self.nodes))
            )
        self.tendon_elements = np.unique(np.asarray(self.tendon_elements, dtype=np.int64).reshape(-1))
        self._check_range(self.tendon_elements, len(self.tets), "tendon_elements")
        if self.fibres is not None:
            self.fibres = np.ascontiguousarray(self.fibres, dtype=np.float64)
            if self.fibres.shape != (len(self.tets), 3) or not np.isfinite(self.fibres).all():
                raise SinewError(
                    f"fibres must be a finite ({len(self.tets)}, 3) array, got shape {self.fibres.shape}",
                    obj=self.name,
                    stage=STAGE,
                )

    def _check_range(self, idx, n, what):
        if len(idx) and (idx[0] < 0 or idx[-1] >= n):  # idx is sorted
            bad = int(idx[0] if idx[0] < 0 else idx[-1])
            raise SinewError(f"{what}: index {bad} out of range 0..{n - 1}", obj=self.name, stage=STAGE)

    def check_structure(self) -> None:
        """Shapes, finiteness and index ranges; raises SinewError."""
        if self.role not in ROLES:
            raise SinewError(f"unknown role {self.role!r} (one of {', '.join(ROLES)})", obj=self.name, stage=STAGE)
        if self.nodes.ndim != 2 or self.nodes.shape[1] != 3:
            raise SinewError(f"nodes must be an (n, 3) array, got shape {self.nodes.shape}", obj=self.name, stage=STAGE)
        if not np.isfinite(self.nodes).all():
            raise SinewError("nodes have NaN or infinite coordinates", obj=self.name, stage=STAGE)
        if self.tets.min() < 0 or self.tets.max() >= len(self.nodes):
            raise SinewError(f"tet node indices out of range 0..{len(self.nodes) - 1}", obj=self.name, stage=STAGE)
        for key, idx in self.node_sets.items():
            if key.startswith(ATTACHMENT) and not key[len(ATTACHMENT) :]:
                raise SinewError(f"node set {key!r} names no bone", obj=self.name, stage=STAGE)
            self._check_range(idx, len(self.nodes), f"node set {key!r}")

    @property
    def soft(self) -> bool:
        return self.role in SOFT_ROLES

    @property
    def attachments(self) -> dict[str, np.ndarray]:
        """bone name -> local node indices, for the non-empty ``attachment:<bone>`` sets."""
        return {k[len(ATTACHMENT) :]: v for k, v in self.node_sets.items() if k.startswith(ATTACHMENT) and len(v)}

    def inverted(self) -> int:
        """Number of tets with volume <= 0 (inverted or flat)."""
        return int((tet_volumes(self.nodes, self.tets) <= 0).sum())


@dataclass
class FEModel:
    name: str
    parts: list
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_MM_S2]))  # mm/s^2
    materials: dict = field(default_factory=lambda: dict(MATERIALS))  # role -> Material
    interfaces: list = field(default_factory=list)  # core.interfaces.Interface, between parts of the model
    muscle_material: str = "neo-Hookean"  # see MUSCLE_MATERIALS; anisotropic ones need Part.fibres
    fibre_modulus: float = 0.0  # MPa, extra small-strain stiffness along the fibres
    bone_step: tuple = None  # (bone part name, displacement (3,) mm): a second step
    fibre_results: dict = field(default_factory=dict)  # muscle -> core.fibres.FibreResult
    setup: dict = None  # configure()'s record, for report.json
    setup_warnings: list = field(default_factory=list)

    @classmethod
    def with_superior(cls, name: str, parts: list, superior: np.ndarray, **kw: object) -> "FEModel":
        """Gravity pointing from head to feet, i.e. along ``-superior`` (Dataset.superior)."""
        s = np.asarray(superior, dtype=np.float64)
        return cls(name, parts, gravity=-GRAVITY_MM_S2 * s / np.linalg.norm(s), **kw)

    def get(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def bones(self) -> set[str]:
        return {p.name for p in self.parts if p.role == "bone"}

    def validate(self) -> None:
        """Raise SinewError on anything a solver would reject or misread."""
        _once(("validate", id(self)), self, self._validate)

    def _validate(self):
        if not self.parts:
            raise SinewError("the model has no parts", obj=self.name, stage=STAGE)
        names = [p.name for p in self.parts]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise SinewError(f"duplicate part names: {', '.join(dupes)}", obj=self.name, stage=STAGE)
        safe = [safe_name(n).upper() for n in names]
        clash = sorted({n for n, s in zip(names, safe) if safe.count(s) > 1})
        if clash:
            raise SinewError(
                f"part names collide once made solver-safe: {', '.join(clash)}", obj=self.name, stage=STAGE
            )
        g = np.asarray(self.gravity, dtype=np.float64)
        if g.shape != (3,) or not np.isfinite(g).all():
            raise SinewError("gravity must be a finite 3-vector", obj=self.name, stage=STAGE)
        bones = self.bones
        for p in self.parts:
            p.check_structure()
            if p.role not in self.materials:
                raise SinewError(f"no material for role {p.role!r}", obj=p.name, stage=STAGE)
            bad = p.inverted()
            if bad:
                raise SinewError(
                    f"{bad} of {len(p.tets)} tets are inverted or flat (volume <= 0)", obj=p.name, stage=STAGE
                )
            for bone in (k[len(ATTACHMENT) :] for k in p.node_sets if k.startswith(ATTACHMENT)):
                if bone not in bones:
                    raise SinewError(
                        f"attached to {bone!r}, which is not a bone part of the model", obj=p.name, stage=STAGE
                    )
        if TENDON not in self.materials and any(len(p.tendon_elements) for p in self.parts):
            raise SinewError("tendon elements but no tendon material", obj=self.name, stage=STAGE)

    def without_missing_bones(self) -> tuple["FEModel", list[tuple[str, str]]]:
        """A copy whose attachment sets to bones absent from the model are dropped, plus the
        dropped ``(part, bone)`` pairs -- for a run where a bone failed an earlier stage."""
        bones = self.bones
        dropped, parts = [], []
        for p in self.parts:
            keep = {}
            for k, v in p.node_sets.items():
                if k.startswith(ATTACHMENT) and k[len(ATTACHMENT) :] not in bones:
                    dropped.append((p.name, k[len(ATTACHMENT) :]))
                else:
                    keep[k] = v
            parts.append(Part(p.name, p.role, p.nodes, p.tets, keep, p.tendon_elements, p.fibres))
        return FEModel(self.name, parts, self.gravity, self.materials), dropped

    def constraint_problems(self) -> dict[str, str]:
        """Soft-tissue part name -> why a static solve could not hold it (no attachment to a
        bone of the model, a cartilage tied to bones over less than CARTILAGE_MIN_TIED_SHARE of
        its surface, or a connected piece with fewer than three non-collinear attached nodes).
        Such parts are left out of the solver files and reported."""
        bones = self.bones
        problems = {}
        for p in self.parts:
            if not p.soft:
                continue
            held = np.zeros(len(p.nodes), dtype=bool)
            for bone, idx in p.attachments.items():
                if bone in bones:
                    held[idx] = True
            ties = [
                face
                for face in self.interfaces  # tied to a bone beyond the attachments
                if face.kind == "tied" and face.primary.part == p.name and face.secondary.part in bones
            ]
            if p.role == "cartilage" and ties and not p.attachments:
                tied = sum(face.primary.area_mm2 for face in ties) / surface_area(p.nodes, tet_boundary_faces(p.tets))
                if tied < CARTILAGE_MIN_TIED_SHARE:
                    names = ", ".join(sorted({face.secondary.part for face in ties}))
                    problems[p.name] = (
                        f"tied to {names} over only {tied:.1%} of its surface: a cartilage is held by the bone "
                        "it lies on, which is not in the model"
                    )
                    continue
            for face in ties:
                held[face.primary.nodes] = True
            held_used = held & _used_nodes(p)
            if not held_used.any():
                problems[p.name] = "no attachment to a bone of the model (nor tied to one)"
                continue
            free = _unheld_pieces(p, held_used)
            if free:
                problems[p.name] = (
                    f"{free[0]} of {free[1]} connected pieces are not held by three non-collinear attachment nodes"
                )
        return problems

    def unconstrained_parts(self) -> list[str]:
        return list(self.constraint_problems())

    def summary(self) -> dict[str, dict]:
        """Report of the whole model (all parts), computed like the exporters' reports."""
        return summarize(assemble(self.parts))


def _used_nodes(part):
    used = np.zeros(len(part.nodes), dtype=bool)
    used[part.tets.ravel()] = True
    return used


def _unheld_pieces(part, held):
    """(pieces not held, pieces) over the node-connected pieces of the part's tets."""
    n = len(part.nodes)
    t = part.tets
    rows = np.repeat(t[:, 0], 3)
    cols = t[:, 1:].ravel()
    graph = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    label_of_piece = np.unique(label[t[:, 0]])
    # per piece: count and second moment of the held nodes -> rank of their spread
    hl = label[held]
    x = part.nodes[held]
    m = label.max() + 1
    cnt = np.bincount(hl, minlength=m).astype(np.float64)
    mean = np.stack([np.bincount(hl, x[:, k], m) for k in range(3)], axis=1) / np.maximum(cnt, 1)[:, None]
    d = x - mean[hl]
    cov = np.zeros((m, 3, 3))
    for a in range(3):
        for b in range(3):
            cov[:, a, b] = np.bincount(hl, d[:, a] * d[:, b], m)
    cov /= np.maximum(cnt, 1)[:, None, None]
    ev = np.linalg.eigvalsh(cov[label_of_piece])  # ascending
    scale = np.ptp(part.nodes, axis=0).max()
    # collinear held nodes leave a rotation about their line free: need a second direction
    held_ok = (cnt[label_of_piece] >= 3) & (ev[:, 1] > (1e-6 * scale) ** 2)
    bad = int((~held_ok).sum())
    return (bad, len(label_of_piece)) if bad else None


@dataclass
class Assembly:
    """Global numbering shared by every exporter (0-based here; files add 1)."""

    parts: list
    nodes: np.ndarray  # (N, 3) float64
    elements: np.ndarray  # (E, 4) int64 global node indices
    node_start: np.ndarray  # (P+1,) part i owns nodes node_start[i]:node_start[i+1]
    elem_start: np.ndarray  # (P+1,)
    n_body: np.ndarray  # (P,) non-tendon elements of part i; its tendon elements follow
    node_sets: list  # per part: key -> sorted global node indices
    unused_dropped: np.ndarray  # (P,) nodes used by no tet, left out
    node_maps: list = None  # per part: local node -> global node (-1: unused, dropped)
    elem_maps: list = None  # per part: local tet -> global element

    def body(self, i: int) -> np.ndarray:
        return np.arange(self.elem_start[i], self.elem_start[i] + self.n_body[i])

    def tendon(self, i: int) -> np.ndarray:
        return np.arange(self.elem_start[i] + self.n_body[i], self.elem_start[i + 1])


def assemble(parts: Sequence[Part]) -> Assembly:
    """The shared numbering of ``parts`` (inside :func:`writing_files`, once per list of parts)."""
    parts = list(parts)
    if _shared is None:
        return _assemble(parts)
    key = ("assemble", tuple(id(p) for p in parts))
    if key not in _shared:
        _shared[key] = (parts, _assemble(parts))
    return _shared[key][1]  # nothing changes an Assembly


def _assemble(parts):
    nodes, elements, sets = [], [], []
    n_body, dropped, node_maps, elem_maps = [], [], [], []
    node_start, elem_start = [0], [0]
    for p in parts:
        used = _used_nodes(p)
        remap = np.cumsum(used) - 1 + node_start[-1]
        tendon = np.zeros(len(p.tets), dtype=bool)
        tendon[p.tendon_elements] = True
        order = np.concatenate([np.flatnonzero(~tendon), np.flatnonzero(tendon)])
        node_maps.append(np.where(used, remap, -1))
        elem_map = np.empty(len(p.tets), dtype=np.int64)
        elem_map[order] = elem_start[-1] + np.arange(len(p.tets))
        elem_maps.append(elem_map)
        nodes.append(p.nodes[used])
        elements.append(remap[p.tets[order]])
        sets.append({k: remap[v[used[v]]] for k, v in p.node_sets.items()})
        n_body.append(int((~tendon).sum()))
        dropped.append(int((~used).sum()))
        node_start.append(node_start[-1] + int(used.sum()))
        elem_start.append(elem_start[-1] + len(p.tets))
    return Assembly(
        list(parts),
        np.concatenate(nodes) if nodes else np.zeros((0, 3)),
        np.concatenate(elements) if elements else np.zeros((0, 4), np.int64),
        np.array(node_start),
        np.array(elem_start),
        np.array(n_body, dtype=np.int64),
        sets,
        np.array(dropped, dtype=np.int64),
        node_maps,
        elem_maps,
    )


def summarize(asm: Assembly) -> dict[str, dict]:
    """Per part: what the files hold -- counts, orientation and quality of the written arrays."""
    out = {}
    for i, p in enumerate(asm.parts):
        el = asm.elements[asm.elem_start[i] : asm.elem_start[i + 1]]
        # a part's entry depends on its own nodes and elements only, not on the other parts
        out[p.name] = _once(("summary", id(p)), p, lambda: _part_summary(asm, i, el))
    return out


def _part_summary(asm, i, el):
    p = asm.parts[i]
    vol = tet_volumes(asm.nodes, el)
    dihedral, ratio = tet_element_quality(asm.nodes, el)
    return {
        "role": p.role,
        "materials": sorted({r for r, n in ((p.role, asm.n_body[i]), (TENDON, len(el) - asm.n_body[i])) if n}),
        "nodes": int(asm.node_start[i + 1] - asm.node_start[i]),
        "elements": int(len(el)),
        "tendon_elements": int(len(el) - asm.n_body[i]),
        "inverted": int((vol <= 0).sum()),
        "volume_mm3": float(vol.sum()),
        "min_dihedral_deg": _finite(dihedral.min()),
        "max_radius_edge": _finite(ratio.max()),
        "unused_nodes_dropped": int(asm.unused_dropped[i]),
        "node_sets": {k: int(len(v)) for k, v in asm.node_sets[i].items()},
    }


def _finite(x):
    x = float(x)
    return x if np.isfinite(x) else None


@dataclass
class ExportResult:
    """What one exporter wrote; ``as_dict()`` goes into report.json."""

    format: str
    path: str
    nodes: int
    elements: int
    parts: dict  # name -> summarize() entry, for the parts in the file
    left_out: dict  # name -> reason it is not in the file
    notes: list = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {
            "format": self.format,
            "path": self.path,
            "nodes": self.nodes,
            "elements": self.elements,
            "parts": self.parts,
            "left_out": self.left_out,
            "notes": list(self.notes),
        }


def prepare_solver_model(model: FEModel) -> tuple[Assembly, dict[str, str]]:
    """Validate; return (assembly of the parts a static solve can hold, left-out reasons)."""
    model.validate()
    left_out = model.constraint_problems()
    parts = [p for p in model.parts if p.name not in left_out]
    if not parts:
        raise SinewError(
            "no part can be held still by a solver: every part is unconstrained", obj=model.name, stage=STAGE
        )
    return assemble(parts), left_out


def solver_notes(asm: Assembly) -> list[str]:
    """Notes every solver file's report carries."""
    if any(p.soft for p in asm.parts):
        return []
    return ["no soft-tissue part is held by a bone: the file has nothing to deform"]


def id_lines(ids: np.ndarray, per_line: int, sep: str, indent: str = "") -> list[str]:
    """Ids as text lines of ``per_line`` entries joined by ``sep``, no separator after the last id
    of a line; callers that need a continued list join the lines themselves."""
    ids = np.asarray(ids, dtype=np.int64)
    full = len(ids) // per_line * per_line
    lines = "".join(format_rows(indent + sep.join(["%d"] * per_line) + "\n", ids[:full].reshape(-1, per_line)))
    lines = lines.splitlines()
    if full < len(ids):
        lines.append(indent + sep.join(map(str, ids[full:].tolist())))
    return lines


#: the fields :func:`format_rows` writes with numpy: ``%d`` and ``%.Nf`` (N, a digit, captured)
_NUMPY_FIELD = re.compile(r"%(?:d|\.(\d)f)")


def _four_digit_table():
    """Groups of four digits as the four bytes of a uint32: rows 0-9999 with their leading zeros
    (a group below the first), 10000-19999 without (the first group: zero bytes instead, but 0 is
    "0"), 20000-29999 without and 0 as nothing (above the first group)."""
    padded = [f"{i:04d}".encode() for i in range(10000)]
    first = [str(i).encode().rjust(4, b"\0") for i in range(10000)]
    above = [b"\0\0\0\0"] + first[1:]
    return np.frombuffer(b"".join(padded + first + above), np.uint32)


_FOUR_DIGITS = _four_digit_table()


def format_rows(fmt: str, rows: np.ndarray, chunk: int = 65536) -> Iterator[str]:
    """Yield text for each chunk of ``rows`` (2-D array) formatted with ``fmt`` per row, as
    ``fmt % tuple(row)`` would. A format whose fields are all ``%d`` and ``%.Nf`` is written by
    numpy (the same text as Python's, bar the last digit's rounding in a tie: the value is scaled
    to an integer first); the three files of a 631k-tet model spent 3.6 of their 9.3 CPU s
    formatting ids, coordinates and fibre vectors in Python."""
    parts = _NUMPY_FIELD.split(fmt)  # literal, the field's decimals (None for %d), literal, ...
    literals, decimals = parts[::2], parts[1::2]
    numeric = "%" not in "".join(literals)
    for s in range(0, len(rows), chunk):
        block = rows[s : s + chunk]
        # NaN, inf and numbers beyond int64 once scaled: Python's text (or error)
        if numeric and len(block) and np.abs(block).max() < 1e9 and np.isfinite(block).all():
            yield _numpy_rows(literals, decimals, np.asarray(block))
        else:
            yield (fmt * len(block)) % tuple(block.ravel().tolist())


def _numpy_rows(literals, decimals, rows):
    """The rows' text: ``literals[k]`` before field k; field k an integer (``decimals[k]`` None)
    or a fixed-point number with that many decimals. One byte table of the rows: the literals in
    their columns, each number right-aligned in its own with zero bytes before it; read row by
    row with the zeros dropped."""
    fields = []  # (literal before, digits (n, w) uint8, sign or None)
    for k, places in enumerate(decimals):
        column = rows[:, k]
        if places is None:
            values = column.astype(np.int64)
            fields.append((literals[k], _digits(np.abs(values)), values < 0))
            continue
        scale = 10 ** int(places)
        scaled = np.rint(np.abs(column.astype(np.float64)) * scale).astype(np.int64)
        fields.append((literals[k], _digits(scaled // scale), np.signbit(column)))
        if scale > 1:
            fields.append((".", _digits(scaled % scale, fixed=int(places)), None))
    template = b""
    for literal, digits, sign in fields:
        template += literal.encode() + b"\0" * ((sign is not None) + digits.shape[1])
    template += literals[-1].encode()
    table = np.empty((len(rows), len(template)), np.uint8)
    table[:] = np.frombuffer(template, np.uint8)
    at = 0
    for literal, digits, sign in fields:
        at += len(literal.encode())
        if sign is not None:
            table[:, at] = sign * ord("-")
            at += 1
        table[:, at : at + digits.shape[1]] = digits
        at += digits.shape[1]
    return table[table != 0].tobytes().decode("ascii")


def _digits(magnitude, fixed=None):
    """``(n, w)`` ASCII digits of the non-negative integers, right-aligned, zero bytes before the
    first (``fixed``: exactly that many digits, leading zeros written: a fixed-point number's
    decimals). Four at a time, from :data:`_FOUR_DIGITS`."""
    width = fixed or len(str(int(magnitude.max(initial=0))))
    groups = -(-width // 4)
    rest = magnitude.astype(np.uint32) if width < 10 else magnitude  # uint32 divides ~2x faster
    quads = np.empty((len(magnitude), groups), np.uint32)
    for g in range(groups):
        rest, quad = np.divmod(rest, 10000)
        if not fixed:  # the first group (nothing above it) without leading zeros; above it nothing
            quad = quad + (rest == 0) * (10000 if g == 0 else 20000)
        quads[:, groups - 1 - g] = _FOUR_DIGITS[quad]
    return quads.view(np.uint8).reshape(len(magnitude), 4 * groups)[:, 4 * groups - width :]


# FEBio's "muscle material" (Blemker) ended in negative jacobians under gravity alone on a test
# column, with Blemker's and with Sinew's moduli: not offered
MUSCLE_MATERIALS = ("trans iso Mooney-Rivlin", "neo-Hookean")


def superior_of(model: FEModel) -> np.ndarray:
    """The model's superior direction (unit), opposite to its gravity."""
    g = np.asarray(model.gravity, dtype=np.float64)
    return -g / max(np.linalg.norm(g), 1e-300)


#: a part bound only within this lowest share of its height stands on its binding (see held_only_below)
LOWER_END_SHARE = 0.25


def held_only_below(model: FEModel, up: np.ndarray) -> list[str]:
    """One warning per soft part whose bound nodes (its attachments and its ties to bones) all lie
    in the lowest ``LOWER_END_SHARE`` of its height, on a base narrower than its height, and that no
    tie to a soft neighbour holds: it stands on its lower end like an inverted pendulum and tips
    over under gravity. The lower leg's lateral gastrocnemius (its femur not in the scene) fell
    54 mm in FEBio and kept CalculiX from converging; the knee's lateral collateral ligament, tied
    to the fibula only, made FEBio invert tets when its tie came out at 16 nodes."""
    bones = model.bones
    tied_soft = {
        side
        for f in model.interfaces
        if f.kind == "tied" and f.secondary.part not in bones
        for side in (f.primary.part, f.secondary.part)
    }
    tied_to_bone = {}
    for f in model.interfaces:
        if f.kind == "tied" and f.secondary.part in bones:
            tied_to_bone.setdefault(f.primary.part, []).append(f.primary.nodes)
    warnings = []
    for p in model.parts:
        bound = [idx for idx in [*p.attachments.values(), *tied_to_bone.get(p.name, [])] if len(idx)]
        if not p.soft or not bound or p.name in tied_soft:
            continue
        height = p.nodes[np.unique(p.tets)] @ up
        low, span = float(height.min()), float(np.ptp(height))
        bound_nodes = p.nodes[np.unique(np.concatenate(bound))]
        top_bound = float((bound_nodes @ up).max())
        # a base as wide as the part is tall does not tip (a cartilage tied over its underside)
        base = float(np.linalg.norm(np.ptp(bound_nodes - np.outer(bound_nodes @ up, up), axis=0)))
        if span > 0 and top_bound - low < LOWER_END_SHARE * span and base < span:
            warnings.append(
                f"{p.name}: held only at its lower end (every bound node in the lowest "
                f"{(top_bound - low) / span:.0%} of its height): under gravity it tips over; add the bone "
                'it comes from, or tie it to its neighbours (interface_soft_soft = "tied")'
            )
    return warnings


def _grown(model: FEModel, params: dict) -> dict:
    """Generated tendons' attachments grown over their ends (``Part.node_sets``, in place): what
    the fibres and the interfaces both read. Returns grow_tendon_attachments' record."""
    from .interfaces import grow_tendon_attachments

    return grow_tendon_attachments(
        model.parts, superior_of(model), max(params["interface_distance"], 1.0), params["tendon_bind_length"]
    )


def model_fibres(model: FEModel, params: dict) -> dict:
    """Every muscle's fibres: ``{part: (fibres (k, 3), FibreResult)}``, or the reason it has none
    (a str). One of :func:`configure`'s two costly halves, for a process of its own (its copy of
    the model not yet configured)."""
    _grown(model, params)
    return _fibres(model, params)


def model_interfaces(model: FEModel, params: dict) -> list:
    """The interfaces between the model's parts (core.interfaces.find_interfaces): the other of
    :func:`configure`'s two costly halves, as :func:`model_fibres`."""
    from .interfaces import find_interfaces

    _grown(model, params)
    return find_interfaces(model.parts, params)


def _fibres(model, params):
    """:func:`model_fibres` on a model whose attachments are grown."""
    from .fibres import muscle_fibres

    up = superior_of(model)
    out = {}
    for p in model.parts:
        if p.role != "muscle":
            continue
        try:
            fibres, _, result = muscle_fibres(
                p.nodes, p.tets, p.node_sets, up, smoothing=params["fibre_smoothing"], name=p.name
            )
        except SinewError as err:
            out[p.name] = err.message
            continue
        out[p.name] = (fibres, result)
    return out


def configure(
    model: FEModel, params: dict, *, fibres: dict | None = None, interfaces: list | None = None
) -> tuple[dict, list[str]]:
    """Set up ``model`` (in place) from the parameter table (core.parameters, stage ``export``):
    generated tendons' attachments grown over their ends, fibres of every muscle, interfaces between
    neighbours, the muscle material and the bone step. Returns ``(record, warnings)``: the
    report's ``attachments`` (nodes per attachment), ``fibres`` and ``interfaces`` entries.
    ``fibres``, ``interfaces``: what :func:`model_fibres` and :func:`model_interfaces` returned for
    this model (run elsewhere, side by side), instead of computing them here."""
    if params["muscle_material"] not in MUSCLE_MATERIALS:
        raise SinewError(f"unknown muscle material {params['muscle_material']!r}", obj=model.name, stage=STAGE)
    warnings = []
    up = superior_of(model)
    grown = _grown(model, params)
    attachments = {}
    for p in model.parts:
        for bone, idx in p.attachments.items():
            before = grown.get((p.name, bone), (len(idx), len(idx)))[0]
            attachments.setdefault(p.name, {})[bone] = {"nodes": int(len(idx)), "nodes_in_hull": int(before)}
            if len(idx) < params["attachment_min_nodes"]:
                warnings.append(
                    f"{p.name}: its attachment to {bone} binds only {len(idx)} tet nodes (fewer than "
                    f"attachment_min_nodes = {params['attachment_min_nodes']}): a weak hold"
                )
    if fibres is None:
        fibres = _fibres(model, params)
    for p in model.parts:
        if p.name not in fibres:
            continue
        if isinstance(fibres[p.name], str):
            warnings.append(f"{p.name}: no fibres: {fibres[p.name]}")
            continue
        p.fibres, model.fibre_results[p.name] = fibres[p.name]
    if interfaces is None:
        from .interfaces import find_interfaces

        interfaces = find_interfaces(model.parts, params)
    model.interfaces = interfaces
    warnings.extend(held_only_below(model, up))
    model.muscle_material = params["muscle_material"]
    model.fibre_modulus = float(params["muscle_fibre_modulus"])
    bones = [p for p in model.parts if p.role == "bone"]
    if params["bone_step_displacement"] > 0 and bones:
        lowest = min(bones, key=lambda b: float(b.nodes[np.unique(b.tets)].mean(axis=0) @ up))
        model.bone_step = (lowest.name, -float(params["bone_step_displacement"]) * up)
    record = {
        "attachments": attachments,
        "fibres": {k: v.as_dict() for k, v in model.fibre_results.items()},
        "interfaces": [f.as_dict() for f in model.interfaces],
        "bone_step": (
            {"bone": model.bone_step[0], "displacement_mm": [round(x, 6) for x in model.bone_step[1]]}
            if model.bone_step
            else None
        ),
    }
    model.setup, model.setup_warnings = record, warnings
    return record, warnings


def attachment_binding(asm: Assembly) -> tuple[np.ndarray, int]:
    """Per global node: the index (into ``asm.parts``) of the bone its soft part binds it to, or -1;
    a node in two attachment sets goes to the first (one rigid body per node in FEBio). Also the
    number of such doubly attached nodes."""
    index = {p.name: i for i, p in enumerate(asm.parts)}
    bone_of = np.full(len(asm.nodes), -1, dtype=np.int64)
    twice = 0
    for i, p in enumerate(asm.parts):
        if not p.soft:
            continue
        for key, ids in asm.node_sets[i].items():
            if not key.startswith(ATTACHMENT) or not len(ids) or key[len(ATTACHMENT) :] not in index:
                continue
            fresh = ids[bone_of[ids] < 0]
            twice += len(ids) - len(fresh)
            bone_of[fresh] = index[key[len(ATTACHMENT) :]]
    return bone_of, twice


def solver_interfaces(model: FEModel, asm: Assembly) -> list[tuple]:
    """The model's interfaces between parts of ``asm``, each with its patches in the shared
    numbering: ``[(interface, primary (faces, elements, sides), secondary (...))]``; faces (k, 3)
    global nodes, elements global element indices, sides rows of core.tetmesh.TET_FACES."""
    index = {p.name: i for i, p in enumerate(asm.parts)}
    out = []
    for face in model.interfaces:
        if face.primary.part not in index or face.secondary.part not in index:
            continue
        sides = []
        for patch in (face.primary, face.secondary):
            i = index[patch.part]
            sides.append((asm.node_maps[i][patch.faces], asm.elem_maps[i][patch.elements], patch.sides))
        out.append((face, sides[0], sides[1]))
    return out
