"""Triangle-mesh basics shared by every stage: validation, topology, measures.

A surface is a pair ``(vertices, faces)``: ``vertices`` float64 (n, 3) in millimetres,
``faces`` int64 (m, 3), counter-clockwise seen from outside (outward normals).
Everything here is vectorised; nothing loops over vertices in Python.
"""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .errors import SinewError


def as_surface(
    vertices: np.ndarray, faces: np.ndarray, *, name: str | None = None, stage: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert to ``(float64 (n,3), int64 (m,3))``; raise SinewError on bad input."""
    v = np.asarray(vertices, dtype=np.float64)
    try:
        f = np.asarray(faces)
    except ValueError:  # ragged polygon lists
        raise SinewError("surface is not a triangle mesh (faces of mixed size)", obj=name, stage=stage)
    if v.ndim != 2 or v.shape[1] != 3:
        raise SinewError(f"vertices must be an (n, 3) array, got shape {v.shape}", obj=name, stage=stage)
    if f.size == 0:
        raise SinewError("surface has no faces", obj=name, stage=stage)
    if f.ndim != 2 or f.shape[1] != 3:
        raise SinewError(f"surface is not a triangle mesh (faces of shape {f.shape})", obj=name, stage=stage)
    if not np.issubdtype(f.dtype, np.integer):
        raise SinewError("face indices are not integers", obj=name, stage=stage)
    f = f.astype(np.int64, copy=False)
    if f.min() < 0 or f.max() >= len(v):
        raise SinewError(f"face indices out of range 0..{len(v) - 1}", obj=name, stage=stage)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise SinewError(f"{bad} vertices have NaN or infinite coordinates", obj=name, stage=stage)
    return v, f


def edges_of(faces: np.ndarray) -> np.ndarray:
    """Directed half-edges (3m, 2): face k gives rows 3k, 3k+1, 3k+2 = (a,b), (b,c), (c,a)."""
    f = np.asarray(faces)
    return np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (e, 2) with e[:,0] < e[:,1], plus for every half-edge its edge id.

    Edges are keyed as one int64 each (lo * n + hi): np.unique over rows is ~20x slower."""
    he = edges_of(faces)
    if len(he) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
    n = int(hi.max()) + 1
    keys, inverse = np.unique(lo * n + hi, return_inverse=True)
    return np.stack([keys // n, keys % n], axis=1), inverse.reshape(-1)


@dataclass
class Topology:
    """Edge-manifold diagnostics of a triangle surface."""

    boundary_edges: int  # edges used by one face (holes)
    nonmanifold_edges: int  # edges used by more than two faces
    misoriented_edges: int  # interior edges whose two faces run the same way
    components: int  # face-connected components

    @property
    def closed(self) -> bool:
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0

    @property
    def oriented(self) -> bool:
        return self.misoriented_edges == 0


def topology(faces: np.ndarray, edges: tuple[np.ndarray, np.ndarray] | None = None) -> Topology:
    """``edges``: :func:`unique_edges` of ``faces`` when the caller has it already."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return Topology(0, 0, 0, 0)
    he = edges_of(f)
    edges, inv = unique_edges(f) if edges is None else edges
    count = np.bincount(inv, minlength=len(edges))
    # orientation: on a consistently oriented 2-manifold, each edge is used once a->b, once b->a
    forward = (he[:, 0] < he[:, 1]).astype(np.int64)
    n_forward = np.bincount(inv, weights=forward, minlength=len(edges)).astype(np.int64)
    interior = count == 2
    misoriented = int((interior & (n_forward != 1)).sum())
    return Topology(
        boundary_edges=int((count == 1).sum()),
        nonmanifold_edges=int((count > 2).sum()),
        misoriented_edges=misoriented,
        components=int(face_components(f, inv)[0]),
    )


def face_adjacency_matrix(faces: np.ndarray) -> sp.csr_matrix:
    """Sparse (m, m) matrix with a 1 where two faces share an edge."""
    f = np.asarray(faces, dtype=np.int64)
    _, inv = unique_edges(f)
    face_of_he = np.repeat(np.arange(len(f)), 3)
    inc = sp.csr_matrix((np.ones(len(inv)), (face_of_he, inv)), shape=(len(f), inv.max() + 1))
    adj = (inc @ inc.T).tocsr()
    adj.setdiag(0)
    adj.eliminate_zeros()
    return adj


def face_components(faces: np.ndarray, edge_ids: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """(count, labels) of edge-connected face components. ``edge_ids``: the half-edges' edge ids
    (:func:`unique_edges`' second array) when the caller has them already."""
    f = np.asarray(faces, dtype=np.int64)
    inv = unique_edges(f)[1] if edge_ids is None else edge_ids
    # chain the faces around each edge: consecutive half-edges of one edge join their faces
    order = np.argsort(inv, kind="stable")
    same = inv[order[1:]] == inv[order[:-1]]
    fa, fb = order[:-1][same] // 3, order[1:][same] // 3
    graph = sp.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(len(f), len(f)))
    return connected_components(graph, directed=False)


#: each coordinate's 10 bits spread to every third bit (bit k to bit 3k): a Z-order key in 3 lookups
_SPREAD_BITS = np.array([sum(((i >> k) & 1) << (3 * k) for k in range(10)) for i in range(1024)], dtype=np.int64)


def spatial_order(points: np.ndarray) -> np.ndarray:
    """An order of ``points`` (n, 3) along a Z-order curve over a 1024^3 grid of their box: points
    near in space come near in memory. A surface's arrays in that order keep the gathers of its
    neighbours in the cache, where midpoint subdivision puts each new vertex far from its
    neighbours."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = p.min(axis=0)
    cells = np.clip((p - lo) * (1023.0 / max(float(np.ptp(p, axis=0).max()), 1e-300)), 0, 1023).astype(np.int64)
    key = _SPREAD_BITS[cells[:, 0]] | (_SPREAD_BITS[cells[:, 1]] << 1) | (_SPREAD_BITS[cells[:, 2]] << 2)
    return np.argsort(key, kind="stable")


def vertex_adjacency_matrix(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric sparse (n, n) 0/1 matrix of mesh edges."""
    edges, _ = unique_edges(faces)
    i = np.concatenate([edges[:, 0], edges[:, 1]])
    j = np.concatenate([edges[:, 1], edges[:, 0]])
    return sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices))


def cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cross product over the last axis of (..., 3) arrays: ``np.cross``'s products and
    differences (the same bits) without its axis handling, which makes it 2x slower on 50 rows
    and 7x on 50k."""
    out = np.empty(np.broadcast_shapes(x.shape, y.shape), dtype=np.result_type(x, y))
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        np.multiply(x[..., i], y[..., j], out=out[..., k])
        out[..., k] -= x[..., j] * y[..., i]
    return out


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Interior angles (m, 3) in degrees, angle k at corner k (by ``arctan2``: exact for needles,
    where ``arccos`` of the cosine loses the small angles)."""
    p = np.asarray(vertices, dtype=np.float64)[faces]
    e_next, e_prev = np.roll(p, -1, axis=1) - p, np.roll(p, 1, axis=1) - p
    sine = np.linalg.norm(cross(e_next, e_prev), axis=2)
    return np.degrees(np.arctan2(sine, np.einsum("kij,kij->ki", e_next, e_prev)))


def face_normals(vertices: np.ndarray, faces: np.ndarray, *, unit: bool = True) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    n = cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if unit:
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals: the average of the unit normals of the faces around each vertex (eq. 6)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    fn = face_normals(v, f)
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    length = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, length, out=np.zeros_like(vn), where=length > 0)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed surface (positive for outward normals), mm^3."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if len(f) == 0:
        return 0.0
    c = v[f].mean(axis=(0, 1))  # shift to the centroid for accuracy far from the origin
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, cross(b, d)).sum() / 6.0)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    return float(0.5 * np.linalg.norm(face_normals(vertices, faces, unit=False), axis=1).sum())


def remove_unused_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop vertices no face uses; returns (vertices, faces, old_index_of_new)."""
    used = np.unique(np.asarray(faces).ravel())
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(vertices)[used], remap[faces], used


def to_local(vertices_mm: np.ndarray, matrix: np.ndarray, mm_per_unit: float) -> np.ndarray:
    """World millimetres -> an object's own coordinates (``matrix``: object to world, 4 x 4, in
    scene units of ``mm_per_unit`` mm). The one definition Blender's writer and the stored check use."""
    m_inv = np.linalg.inv(np.asarray(matrix, dtype=np.float64))
    world = np.asarray(vertices_mm, dtype=np.float64) / mm_per_unit
    return world @ m_inv[:3, :3].T + m_inv[:3, 3]


def to_world_mm(local: np.ndarray, matrix: np.ndarray, mm_per_unit: float) -> np.ndarray:
    """An object's own coordinates -> world millimetres (the inverse of :func:`to_local`)."""
    m = np.asarray(matrix, dtype=np.float64)
    return (np.asarray(local, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]) * mm_per_unit


def as_stored(vertices_mm: np.ndarray, matrix: np.ndarray | None = None, mm_per_unit: float = 1.0) -> np.ndarray:
    """The vertices as a scene gives them back once stored: float32 in the object's own frame
    (None: the identity, millimetres). A surface free of crossings in float64 can cross once
    stored (the needle slivers a boolean leaves)."""
    if matrix is None:
        return np.asarray(vertices_mm, dtype=np.float64).astype(np.float32).astype(np.float64)
    local = to_local(vertices_mm, matrix, mm_per_unit).astype(np.float32)
    return to_world_mm(local, matrix, mm_per_unit)


def index_in(points: np.ndarray, known: np.ndarray) -> np.ndarray:
    """For each point the index of a bit-identical row of ``known``, -1 for none. By a hash of the
    coordinates' bits, sorted and searched (a third of ``np.isin`` on rows' time), every hit
    compared in full."""
    k = np.ascontiguousarray(known, dtype=np.float64).view(np.uint64).reshape(-1, 3)
    q = np.ascontiguousarray(points, dtype=np.float64).view(np.uint64).reshape(-1, 3)
    if not len(k) or not len(q):
        return np.full(len(q), -1, dtype=np.int64)
    key, query = _row_hash(k), _row_hash(q)
    order = np.argsort(key, kind="stable")
    at = order[np.minimum(np.searchsorted(key[order], query), len(k) - 1)]
    found = (k[at] == q).all(axis=1)
    # two rows of one key (a collision, ~n^2 / 2^64): those points looked up among all of that key
    for i in np.flatnonzero(~found & (key[at] == query)):
        same = np.flatnonzero((key == query[i]) & (k == q[i]).all(axis=1))
        found[i], at[i] = len(same) > 0, same[0] if len(same) else at[i]
    return np.where(found, at, -1)


def _row_hash(rows):
    """splitmix64's finaliser over the three words of each row (coordinates like 5.0 have 50 zero
    bits: a plain product of them collides)."""

    def mix(z):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))

    with np.errstate(over="ignore"):
        return mix(mix(mix(rows[:, 0]) ^ rows[:, 1]) ^ rows[:, 2])


def summary(vertices: np.ndarray, faces: np.ndarray) -> dict[str, object]:
    """The ``surface`` record of report.json for one closed surface."""
    topo = topology(faces)
    return {
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "volume_mm3": signed_volume(vertices, faces),
        "closed": bool(topo.closed),
        "oriented": bool(topo.oriented),
        "components": topo.components,
    }


def winding_numbers(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *, skip_face: np.ndarray | None = None
) -> np.ndarray:
    """Generalised winding number of a triangle surface at points (van Oosterom-Strackee).

    ``skip_face`` (one face index per point, or -1) leaves that face out of the sum for that point.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    q = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri = v[f]
    out = np.empty(len(q))
    chunk = max(1, 300_000 // max(len(f), 1))  # ~50 MB of temporaries per chunk
    for s in range(0, len(q), chunk):
        d = tri[None, :, :, :] - q[s : s + chunk, None, None, :]
        length = np.linalg.norm(d, axis=3)
        a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
        la, lb, lc = length[:, :, 0], length[:, :, 1], length[:, :, 2]
        num = np.einsum("pfi,pfi->pf", a, cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("pfi,pfi->pf", a, b) * lc
            + np.einsum("pfi,pfi->pf", b, c) * la
            + np.einsum("pfi,pfi->pf", c, a) * lb
        )
        omega = 2.0 * np.arctan2(num, den)
        if skip_face is not None:
            sk = np.asarray(skip_face)[s : s + chunk]
            rows = np.flatnonzero(sk >= 0)
            omega[rows, sk[rows]] = 0.0
        out[s : s + chunk] = omega.sum(axis=1) / (4.0 * np.pi)
    return out
