"""Interfaces between neighbouring parts: the facing patches of their tet meshes' boundaries.

Overlap removal leaves a gap of the 1 mm offset between neighbours, and meshing moves each
surface by up to its facet distance, so two parts are neighbours where their tet boundaries come
within ``interface_distance`` (parameter, 2 mm: the offset plus 0.5 mm on either side). For every
pair of parts:

1. their boundary faces (with the tet and the tet's face each came from, so CalculiX can name it
   as ``element, S<n>``), face centroids, unit outward normals and areas;
2. a k-d tree (scipy cKDTree) of each part's face centroids; for every face of one part the
   nearest few faces of the other, and the exact point-to-triangle distance from its centroid to
   them (bone faces are far larger than the soft tissue's, so centroid distances alone would miss
   a muscle lying on a bone);
3. a face belongs to the patch when such a face lies within the distance and faces it (normals
   more than :data:`FACING_DEGREES` apart from parallel, i.e. the two surfaces look at each other);
   the same from the other side gives the other patch.

Each face of a patch carries a tissue: its part's role, or ``tendon`` for a soft part's faces whose
three nodes are tendon nodes (a muscle's generated tendon). The kind of interface follows the two
tissues (:func:`pair_kind`, from the parameters ``interface_<a>_<b>``): *sliding* (frictionless
contact: FEBio ``sliding-elastic``, CalculiX ``*CONTACT PAIR``) or *tied* (FEBio ``tied-elastic``,
CalculiX ``*TIE``) or none. One pair of parts can so give two interfaces: a muscle slides along the
calcaneus while its tendon is tied to it.

The primary side (FEBio primary, CalculiX slave) is the soft one against a bone, else the part
with the smaller faces. Faces are local to their parts (node indices into ``Part.nodes``); the
exporters map them to the shared numbering.
"""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .tetmesh import TET_FACES, face_neighbour_pairs
from .mesh import cross

KINDS = ("sliding", "tied", "none")
FACING_DEGREES = 60.0  # the normals of two facing faces are at least 180 - 60 degrees apart
NEAREST = 8  # candidate faces of the other part per face (nearest centroids)
#: tissue pairs (sorted) -> the parameter naming their interface kind
PAIR_PARAMETERS = {
    ("bone", "muscle"): "interface_muscle_bone",
    ("bone", "tendon"): "interface_tendon_bone",
    ("bone", "ligament"): "interface_ligament_bone",
    ("bone", "cartilage"): "interface_cartilage_bone",
}
SOFT_SOFT_PARAMETER = "interface_soft_soft"


def pair_kind(tissue_a: str, tissue_b: str, params: dict) -> str:
    """``"sliding"``, ``"tied"`` or ``"none"`` for two tissues (roles, or ``tendon`` for the tendon
    faces of a muscle); two bones: none (both are rigid and held)."""
    pair = tuple(sorted((tissue_a, tissue_b)))
    if pair == ("bone", "bone"):
        return "none"
    if "bone" in pair:
        return params[PAIR_PARAMETERS[pair]]
    return params[SOFT_SOFT_PARAMETER]


@dataclass
class Patch:
    """One side of an interface: boundary faces of one part (local node indices, outward)."""

    part: str
    faces: np.ndarray  # (k, 3) local node indices
    elements: np.ndarray  # (k,) local tet index of each face
    sides: np.ndarray  # (k,) which face of that tet (row of core.tetmesh.TET_FACES)
    area_mm2: float

    @property
    def nodes(self) -> np.ndarray:
        return np.unique(self.faces)


@dataclass
class Interface:
    name: str
    kind: str  # "sliding" or "tied"
    primary: Patch  # FEBio primary, CalculiX slave: the soft side against a bone
    secondary: Patch
    gap_mm: float  # median distance from the primary faces to the secondary patch
    max_gap_mm: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "kind": self.kind,
            "primary": self.primary.part,
            "secondary": self.secondary.part,
            "primary_faces": int(len(self.primary.faces)),
            "secondary_faces": int(len(self.secondary.faces)),
            "primary_area_mm2": round(self.primary.area_mm2, 2),
            "secondary_area_mm2": round(self.secondary.area_mm2, 2),
            "gap_mm": round(self.gap_mm, 3),
            "max_gap_mm": round(self.max_gap_mm, 3),
        }


@dataclass
class _Boundary:
    faces: np.ndarray  # (k, 3) local node indices, outward
    elements: np.ndarray  # (k,) local tet indices
    sides: np.ndarray  # (k,) row of TET_FACES
    corners: np.ndarray  # (k, 3, 3) the faces' corner coordinates
    centroids: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    tissue: np.ndarray  # (k,) object array of tissue names
    bound: np.ndarray  # (k,) all three nodes in attachment sets (bound to a bone already)
    lo: np.ndarray  # bounding box
    hi: np.ndarray
    reach: float  # largest distance from a face's centroid to its corners
    tree: cKDTree


def boundary_of(
    nodes: np.ndarray,
    tets: np.ndarray,
    role: str,
    tendon_nodes: np.ndarray | None = None,
    bound_nodes: np.ndarray | None = None,
) -> _Boundary:
    """Boundary faces of a tet mesh with their tets, tet faces, geometry, tissue and whether they
    are bound already (all nodes in ``bound_nodes``)."""
    tets = np.asarray(tets, dtype=np.int64)
    _, flat = face_neighbour_pairs(tets)
    elements, sides = flat // 4, flat % 4
    faces = tets[elements[:, None], TET_FACES[sides]]
    p = nodes[faces]
    n = cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    length = np.linalg.norm(n, axis=1)
    tissue = np.full(len(faces), role, dtype=object)
    if tendon_nodes is not None and len(tendon_nodes) and role != "bone":
        mark = np.zeros(len(nodes), dtype=bool)
        mark[tendon_nodes] = True
        tissue[mark[faces].all(axis=1)] = "tendon"
    bound = np.zeros(len(faces), dtype=bool)
    if bound_nodes is not None and len(bound_nodes):
        mark = np.zeros(len(nodes), dtype=bool)
        mark[bound_nodes] = True
        bound = mark[faces].all(axis=1)
    centroids = p.mean(axis=1)
    reach = float(np.sqrt(((p - centroids[:, None]) ** 2).sum(axis=2).max())) if len(p) else 0.0
    return _Boundary(
        faces,
        elements,
        sides,
        p,
        centroids,
        n / np.maximum(length, 1e-300)[:, None],
        0.5 * length,
        tissue,
        bound,
        p.reshape(-1, 3).min(axis=0),
        p.reshape(-1, 3).max(axis=0),
        reach,
        cKDTree(centroids),
    )


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance from each point (n, 3) to its triangle (n, 3, 3): the plane distance when the
    projection falls inside, else the distance to the nearest edge."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    n = cross(b - a, c - a)
    nn = np.maximum(np.einsum("ij,ij->i", n, n), 1e-300)
    plane = np.einsum("ij,ij->i", points - a, n) / nn
    q = points - plane[:, None] * n
    inside = np.ones(len(points), dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", cross(v - u, q - u), n) >= 0
    edge = np.full(len(points), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        t = np.clip(np.einsum("ij,ij->i", points - u, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300), 0, 1)
        edge = np.minimum(edge, np.linalg.norm(points - (u + t[:, None] * e), axis=1))
    return np.where(inside, np.abs(plane) * np.sqrt(nn), edge)


def _facing(src, dst, distance, candidates):
    """For each face of ``src``: the nearest face of ``dst`` that faces it within ``distance``
    (-1: none), and the distance to it. Only the faces ``candidates`` (indices) of ``src`` can be
    near ``dst`` (:class:`_Grid`); the others get -1."""
    cos_limit = -np.cos(np.radians(FACING_DEGREES))  # n_a . n_b below -0.5: at least 120 degrees apart
    k = min(NEAREST, len(dst.faces))
    # a face of dst whose centroid lies farther than distance + its corners' reach cannot be within it
    _, idx = dst.tree.query(src.centroids[candidates], k=k, distance_upper_bound=distance + dst.reach)
    idx = idx.reshape(len(candidates), k)
    rows, cols = np.nonzero(idx < len(dst.faces))
    cand = idx[rows, cols]
    rows = candidates[rows]
    facing = np.einsum("ij,ij->i", src.normals[rows], dst.normals[cand]) < cos_limit
    rows, cand = rows[facing], cand[facing]
    d = point_triangle_distance(src.centroids[rows], dst.corners[cand])
    near = d <= distance
    rows, cand, d = rows[near], cand[near], d[near]
    best = np.full(len(src.faces), -1, dtype=np.int64)
    best_d = np.full(len(src.faces), np.inf)
    order = np.argsort(-d, kind="stable")  # the smallest distance is written last and wins
    best[rows[order]] = cand[order]
    best_d[rows[order]] = d[order]
    return best, best_d


class _Grid:
    """Cubic cells as large as the farthest a face centroid can lie from a face it comes within the
    distance of (the distance plus the largest corner reach): such faces' cells are neighbours
    (26-connected) or the same. Each boundary's faces get their cell, and each boundary the sorted
    cells next to or under one of its faces, so a pair looks up only the faces that can meet
    (a muscle meets a long bone along a small part of its length)."""

    def __init__(self, bounds, distance):
        self.size = (distance + max(b.reach for b in bounds)) * (1 + 1e-6) + 1e-9  # a little more, for rounding
        self.origin = np.min([b.lo for b in bounds], axis=0) - 2 * self.size
        top = np.max([b.hi for b in bounds], axis=0) + 2 * self.size
        self.shape = np.ceil((top - self.origin) / self.size).astype(np.int64) + 1
        steps = np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        self.cells, self.near = [], []  # per boundary: each face's cell; the cells at or next to its faces
        for b in bounds:
            ijk = np.floor((b.centroids - self.origin) / self.size).astype(np.int64)
            self.cells.append(self._keys(ijk))
            occupied = np.unique(ijk, axis=0)
            self.near.append(np.unique(self._keys((occupied[:, None, :] + steps).reshape(-1, 3))))

    def _keys(self, ijk):
        return (ijk[:, 0] * self.shape[1] + ijk[:, 1]) * self.shape[2] + ijk[:, 2]

    def candidates(self, src, dst):
        """Indices of the faces of boundary ``src`` lying in cells next to a face of ``dst``."""
        near, keys = self.near[dst], self.cells[src]
        if not len(near):
            return np.zeros(0, dtype=np.int64)
        found = near[np.minimum(np.searchsorted(near, keys), len(near) - 1)] == keys
        return np.flatnonzero(found)


def _attached(part):
    sets = [v for k, v in part.node_sets.items() if k.startswith("attachment:") and len(v)]
    return np.unique(np.concatenate(sets)) if sets and part.role != "bone" else None


def find_interfaces(parts: list, params: dict) -> list:
    """Interfaces between every pair of ``parts`` (core.fe_model.Part) within the parameter
    ``interface_distance``; kinds from the ``interface_*`` parameters (see :func:`pair_kind`)."""
    distance = float(params["interface_distance"])
    if distance <= 0 or len(parts) < 2:
        return []
    bounds = [boundary_of(p.nodes, p.tets, p.role, p.node_sets.get("tendon"), _attached(p)) for p in parts]
    grid = _Grid(bounds, distance)
    out = []
    for i in range(len(parts)):
        for j in range(i + 1, len(parts)):
            a, b = bounds[i], bounds[j]
            if parts[i].role == "bone" and parts[j].role == "bone":
                continue
            if ((a.lo - distance > b.hi) | (b.lo - distance > a.hi)).any():
                continue
            near_b = grid.candidates(i, j)
            if not len(near_b):
                continue
            ab = _facing(a, b, distance, near_b)
            if not (ab[0] >= 0).any():
                continue
            ba = _facing(b, a, distance, grid.candidates(j, i))
            if not (ba[0] >= 0).any():
                continue
            out += _pair_interfaces((parts[i], a, ab), (parts[j], b, ba), params)
    return out


def _pair_interfaces(side_a, side_b, params):
    """The interfaces of one pair of parts: one per kind their facing faces give."""
    pa, a = side_a[0], side_a[1]
    pb, b = side_b[0], side_b[1]
    # soft against bone: the soft part is primary; else the part with the smaller faces
    if pa.role == "bone" or (pb.role != "bone" and np.median(b.areas) < np.median(a.areas)):
        side_a, side_b = side_b, side_a
    kinds = []
    for side, other in ((side_a, side_b), (side_b, side_a)):
        part, boundary, (best, _) = side
        kind = np.full(len(boundary.faces), "none", dtype=object)
        hit = np.flatnonzero(best >= 0)
        kind[hit] = [pair_kind(x, y, params) for x, y in zip(boundary.tissue[hit], other[1].tissue[best[hit]])]
        kind[boundary.bound] = "none"  # beyond the attachments only: bound faces neither slide nor need a tie
        kinds.append(kind)
    out = []
    for kind in ("sliding", "tied"):
        first, second = kinds[0] == kind, kinds[1] == kind
        if not first.any():
            continue
        second = _covering(side_b[1], second, side_a[2][0][first])
        if not second.any():
            continue
        name = f"{side_a[0].name}__{side_b[0].name}" + ("_tied" if kind == "tied" else "")
        out.append(
            Interface(
                name,
                kind,
                _patch(side_a, first),
                _patch(side_b, second),
                float(np.median(side_a[2][1][first])),
                float(side_a[2][1][first].max()),
            )
        )
    return out


def _covering(boundary, mask, nearest):
    """The secondary patch widened so that every primary node finds a face to project onto: plus
    the faces nearest to the primary faces, plus one ring of neighbours (sharing a node) that face
    the same way as the patch (a bone's faces are larger than the soft side's, and a rim node of
    the primary patch projects beyond the faces its centroids found)."""
    mask = mask.copy()
    mask[nearest[nearest >= 0]] = True
    if not mask.any():
        return mask
    touch = np.zeros(int(boundary.faces.max()) + 1, dtype=bool)
    touch[boundary.faces[mask]] = True
    mean = boundary.normals[mask].sum(axis=0)
    mean /= max(np.linalg.norm(mean), 1e-300)
    ring = touch[boundary.faces].any(axis=1) & (boundary.normals @ mean > np.cos(np.radians(FACING_DEGREES)))
    return mask | ring


def _patch(side, mask):
    part, b, _ = side
    return Patch(part.name, b.faces[mask], b.elements[mask], b.sides[mask], float(b.areas[mask].sum()))


def grow_tendon_attachments(parts: list, superior: np.ndarray, band: float, length: float) -> dict:
    """A generated tendon binds its whole end to the foot bone: for every soft part's attachment
    whose nodes are mostly tendon nodes and reach within ``band`` mm of the part's lowest node (a
    generated tendon's attachment to the foot bone, which the tendon stage makes at the tendon's
    bottom), the set grows to every tendon node, surface and interior, at most ``length`` mm
    (along ``superior``) above the part's lowest node and connected to the set through tet edges
    between such nodes. The hull of a generated tendon's end is made before overlap removal and
    tet meshing move and round the end, so on its own it holds only the few nodes at the tip (3 on
    the docs example, 3-4 on the lower leg). Changes ``Part.node_sets`` in place; returns
    ``{(part, bone): (nodes before, nodes after)}``."""
    up = np.asarray(superior, dtype=np.float64)
    up = up / np.linalg.norm(up)
    grown = {}
    for p in parts:
        tendon = p.node_sets.get("tendon")
        if p.role == "bone" or tendon is None or not len(tendon) or length <= 0:
            continue
        height = p.nodes @ up
        lowest = float(height[np.unique(p.tets)].min())
        end = np.zeros(len(p.nodes), dtype=bool)
        end[tendon] = True
        end &= height <= lowest + length
        edges = p.tets[:, [0, 0, 0, 1, 1, 2]].ravel(), p.tets[:, [1, 2, 3, 2, 3, 3]].ravel()
        for key, idx in list(p.node_sets.items()):
            if not key.startswith("attachment:") or not len(idx) or np.isin(idx, tendon).mean() < 0.5:
                continue
            if height[idx].min() > lowest + band:  # a tendon bound at its top: not a generated end
                continue
            mask = end.copy()
            mask[idx] = True
            inside = mask[edges[0]] & mask[edges[1]]
            a, b = edges[0][inside], edges[1][inside]
            graph = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(len(p.nodes),) * 2)
            labels = connected_components(graph, directed=False)[1]
            new = np.flatnonzero(mask & np.isin(labels, labels[idx]))
            if len(new) > len(idx):
                grown[(p.name, key[len("attachment:") :])] = (int(len(idx)), int(len(new)))
                p.node_sets[key] = new
    return grown
