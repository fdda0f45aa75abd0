"""Topology repair of segmented surfaces before self-intersection removal (paper 3.5's input).

What segmentations give, whatever their source: edges and vertices where two sheets touch
(non-manifold), surfaces open where the scan's field of view ends, and small spurious pieces.

1. **Non-manifold edges and vertices are split into manifold sheets.** Around an edge shared by
   more than two faces, the faces are sorted by angle about the edge and paired by orientation:
   a face running the edge hi->lo (its solid lies on the side of increasing angle) is paired with
   the next face in angle running it lo->hi, so each pair bounds one solid wedge. Then every
   vertex gets one copy per fan of faces still connected around it through paired edges
   (connected components of a corner graph); a vertex where two sheets meet in one point
   (two cones tip to tip, two boundary loops touching) falls apart the same way. Copies of a split
   vertex are moved into their own solid by :data:`SEPARATION` of the median edge length, so the
   sheets no longer touch: self-intersection removal then sees separate shells (or resolves the
   crossings where sheets pass through each other).
2. **Holes are closed.** Each boundary loop is projected to its best-fit plane and ear-clipped in
   2-D (the ear with the largest smallest angle first), which handles non-convex and non-planar
   loops; a loop whose projection overlaps itself still gets closed, and the crossing parts are
   cleaned by self-intersection removal. A loop that is nearly planar (max distance to its plane
   below ``cut_flatness`` times its radius) and not a pinhole is a **cut** of the scan's field of
   view: its cap is kept as a named region ``cut:<n>`` (numbered from the top down).
3. **Small pieces** (closed components enclosing less than ``min_piece_volume``) are dropped:
   islands of a few voxels are segmentation noise, and they could not be meshed with the role's
   sizing anyway. The largest piece is always kept.

Everything is vectorised except the per-loop ear clipping (vectorised within a loop) and the
pairing of faces around edges whose sheets cross (rare; a short loop each).
"""

from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from . import mesh
from .errors import SinewError
from .parameters import defaults

STAGE = "self_intersections"
SEPARATION = 1e-2  # split vertex copies move this fraction of the median edge into their solid
CUT_PREFIX = "cut:"
DEFAULT = defaults()


@dataclass
class Cut:
    name: str  # "cut:1", "cut:2", ... from the top (largest z) down
    area: float  # mm^2 of the cap
    rim: np.ndarray  # (k, 3) positions of the rim, mm (the cap has no other vertices)
    normal: list  # outward unit normal of the cap's plane

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "area_mm2": float(self.area),
            "rim_vertices": int(len(self.rim)),
            "normal": [float(x) for x in self.normal],
        }


@dataclass
class RepairResult:
    nonmanifold_edges: int = 0  # edges shared by more than two faces, split into sheets
    vertices_split: int = 0  # vertices duplicated (ends of those edges, pinch points)
    pinch_faces_removed: int = 0  # faces removed where a fan touches itself (holes then capped)
    holes_closed: int = 0
    hole_area: float = 0.0  # mm^2 of all caps
    cuts: list = field(default_factory=list)  # Cut per hole that is a cut of the field of view
    pieces_dropped: int = 0
    volume_dropped: float = 0.0  # mm^3 enclosed by the dropped pieces
    pieces_kept: int = 0

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["cuts"] = [c.as_dict() for c in self.cuts]
        d["report"] = self.report_lines()
        return d

    def report_lines(self) -> list[str]:
        lines = []
        if self.nonmanifold_edges or self.vertices_split:
            lines.append(
                f"split {self.nonmanifold_edges} non-manifold edges and {self.vertices_split} "
                "vertices into manifold sheets"
                + (
                    f" ({self.pinch_faces_removed} faces removed where a fan touched itself)"
                    if self.pinch_faces_removed
                    else ""
                )
            )
        if self.holes_closed:
            lines.append(
                f"closed {self.holes_closed} holes ({self.hole_area:.1f} mm^2)"
                + (
                    f", {len(self.cuts)} of them cuts of the scan kept as " + ", ".join(c.name for c in self.cuts)
                    if self.cuts
                    else ""
                )
            )
        if self.pieces_dropped:
            lines.append(
                f"dropped {self.pieces_dropped} small pieces ({self.volume_dropped:.1f} mm^3), kept {self.pieces_kept}"
            )
        return lines


# ----------------------------------------------------------------------------------------------
# 1. non-manifold edges and vertices


def _next_in_face(h):
    return 3 * (h // 3) + (h % 3 + 1) % 3


def _pair_half_edges(v, f, he, inv, count):
    """``mate[h]``: the half-edge across which half-edge h's face continues, or -1 (boundary)."""
    mate = np.full(len(he), -1, dtype=np.int64)
    order = np.argsort(inv, kind="stable")
    start = np.concatenate([[0], np.cumsum(count)])
    two = np.flatnonzero(count == 2)
    a, b = order[start[two]], order[start[two] + 1]
    mate[a], mate[b] = b, a
    many = np.flatnonzero(count > 2)
    if len(many) == 0:
        return mate, 0
    k = count[many]
    group = np.repeat(np.arange(len(many)), k)
    hs = order[start[many][group] + (np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k))]
    lo = np.minimum(he[hs, 0], he[hs, 1])
    hi = np.maximum(he[hs, 0], he[hs, 1])
    third = f[hs // 3, (hs % 3 + 2) % 3]
    axis = v[hi] - v[lo]
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
    d = v[third] - v[lo]
    d -= np.einsum("ij,ij->i", d, axis)[:, None] * axis
    first = np.cumsum(k) - k
    ref = d[first][group]
    ref /= np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-300)
    # angle about the edge from the group's first face, in [0, 2 pi): the cyclic order from it
    sine, cosine = np.einsum("ij,ij->i", d, mesh.cross(axis, ref)), np.einsum("ij,ij->i", d, ref)
    angle = np.mod(np.arctan2(sine, cosine), 2 * np.pi)
    angle[first] = -1.0
    srt = np.lexsort((angle, group))
    hs, group = hs[srt], group[srt]
    # a face running the edge hi->lo has its solid on the side of increasing angle
    opens = he[hs, 0] == hi[srt]
    pos = np.arange(len(hs)) - first[group]
    offset = np.where(opens[first], 0, 1)[group]
    q = (pos - offset) % k[group]
    partner_q = q ^ 1
    partner = (partner_q + offset) % k[group] + first[group]
    has = partner_q < k[group]
    # touching sheets alternate (hi->lo, lo->hi, ...) and pair with their neighbour in angle;
    # where sheets cross they do not, and an odd count has a loose sheet (a fin): those few
    # groups are matched one by one below
    alternating = k % 2 == 0
    bad = has & (opens == opens[partner])
    alternating[np.unique(group[bad])] = False
    sel = has & alternating[group]
    mate[hs[sel]] = hs[partner[sel]]
    irregular = np.flatnonzero(~alternating)
    if len(irregular):
        sheet_size = _sheet_sizes(mate, len(f))
        for g in irregular:
            _match_around_edge(mate, hs[first[g] : first[g] + k[g]], opens[first[g] : first[g] + k[g]], sheet_size)
    return mate, int(len(many))


def _sheet_sizes(mate, n_faces):
    """Faces per sheet: components of the faces linked across the edges paired so far."""
    h = np.flatnonzero(mate >= 0)
    graph = sp.coo_matrix((np.ones(len(h)), (h // 3, mate[h] // 3)), shape=(n_faces, n_faces))
    _, label = connected_components(graph, directed=False)
    return np.bincount(label)[label]


def _match_around_edge(mate, hs, opens, sheet_size):
    """Pair the half-edges ``hs`` (sorted by angle about their edge) like brackets: an opening one
    (hi->lo) with the next closing one (lo->hi) in angle. With an odd count the half-edge of the
    smallest sheet (a fin) is left out and becomes a boundary, capped later."""
    hs, opens = list(hs), list(opens)
    if len(hs) % 2:
        drop = int(np.argmin(sheet_size[np.asarray(hs) // 3]))
        del hs[drop], opens[drop]
    # start where the running count of open brackets is lowest, so none wraps round
    depth = np.cumsum(np.where(opens, 1, -1))
    start = (int(np.argmin(depth)) + 1) % len(hs)
    order = list(range(start, len(hs))) + list(range(start))
    stack, loose = [], []
    for r in order:
        if opens[r]:
            stack.append(r)
        elif stack:
            s = stack.pop()
            mate[hs[s]], mate[hs[r]] = hs[r], hs[s]
        else:
            loose.append(r)
    # misoriented input: what is left is paired in angle order (orientation is fixed later)
    loose = sorted(loose + stack)
    for s, r in zip(loose[0::2], loose[1::2]):
        mate[hs[s]], mate[hs[r]] = hs[r], hs[s]


def split_nonmanifold(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """Split edges shared by more than two faces and vertices whose faces form several fans.

    Returns ``(v, f, edges_split, vertices_split, faces_removed)``; the output is edge- and
    vertex-manifold (an open surface stays open). Vertex ``i`` of the input stays vertex ``i``
    (its first copy), new copies are appended; faces keep their order.

    Where the fan around a vertex touches itself (its link passes through the other end of a
    non-manifold edge twice, as in thin structures a voxel or two across), no vertex copy can
    separate the sheets: there the faces beyond one opposite pair on the edge are removed, which
    leaves a small hole the capping closes.
    """
    return _split_nonmanifold(vertices, faces)[:5]


def _split_nonmanifold(vertices, faces):
    """:func:`split_nonmanifold`, plus the output's ``mesh.unique_edges`` (edges, edge per half-edge)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    edges_split = vertices_split = removed = 0
    for _ in range(4):
        v, f, e, n = _split_once(v, f)
        edges_split, vertices_split = edges_split + e, vertices_split + n
        he = mesh.edges_of(f)
        edges, inv = mesh.unique_edges(f)
        count = np.bincount(inv)
        if (count <= 2).all():
            break
        # on each edge still shared by more than two faces keep its first half-edge of each
        # direction and remove the other faces
        hs = np.flatnonzero(count[inv] > 2)
        hs = hs[np.lexsort((hs, he[hs, 0] < he[hs, 1], inv[hs]))]
        key = inv[hs] * 2 + (he[hs, 0] < he[hs, 1])
        first = np.concatenate([[True], key[1:] != key[:-1]])
        drop = np.unique(hs[~first] // 3)
        f = np.delete(f, drop, axis=0)
        removed += len(drop)
    return v, f, edges_split, vertices_split, removed, edges, inv


def _split_once(v, f):
    """One pass of :func:`split_nonmanifold`: pair, then one vertex per fan."""
    he = mesh.edges_of(f)
    _, inv = mesh.unique_edges(f)
    count = np.bincount(inv)
    mate, edges_split = _pair_half_edges(v, f, he, inv, count)
    # corners are half-edges (corner h sits at vertex he[h, 0] of face h // 3); across each paired
    # edge the corners at its two ends are linked
    h1 = np.flatnonzero(mate >= 0)
    h1 = h1[h1 < mate[h1]]
    h2 = mate[h1]
    a, b = he[h1, 0], he[h1, 1]
    n1a, n1b = h1, _next_in_face(h1)
    n2a = np.where(he[h2, 0] == a, h2, _next_in_face(h2))
    n2b = np.where(he[h2, 0] == b, h2, _next_in_face(h2))
    rows = np.concatenate([n1a, n1b])
    cols = np.concatenate([n2a, n2b])
    n_c = len(he)
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_c, n_c))
    n_lab, label = connected_components(graph, directed=False)
    corner_vertex = he[:, 0]
    # one output vertex per label; the first label met of each input vertex keeps its index
    first_label = np.full(len(v), -1, dtype=np.int64)
    rev = np.arange(n_c)[::-1]
    first_label[corner_vertex[rev]] = label[rev]
    lab_vertex = np.zeros(n_lab, dtype=np.int64)
    lab_vertex[label] = corner_vertex
    keeps = np.zeros(n_lab, dtype=bool)
    keeps[first_label[first_label >= 0]] = True
    new_index = np.empty(n_lab, dtype=np.int64)
    new_index[keeps] = lab_vertex[keeps]
    extra = np.flatnonzero(~keeps)
    new_index[extra] = len(v) + np.arange(len(extra))
    out_f = new_index[label].reshape(-1, 3)
    if len(extra) == 0:
        return v, f, edges_split, 0
    out_v = np.vstack([v, v[lab_vertex[extra]]])
    # move every copy of a split vertex into its own solid (against its fan's normal)
    split = np.zeros(len(v), dtype=bool)
    split[lab_vertex[extra]] = True
    moved = np.flatnonzero(np.concatenate([split, np.ones(len(extra), dtype=bool)]))
    near = np.flatnonzero(np.isin(out_f, moved).any(axis=1))
    fn = mesh.face_normals(out_v, out_f[near], unit=False)
    corner = out_f[near].ravel()
    vn = np.stack(
        [np.bincount(corner, weights=np.repeat(fn[:, k], 3), minlength=len(out_v)) for k in range(3)], axis=1
    )[moved]
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    step = SEPARATION * float(np.median(np.linalg.norm(v[he[:, 1]] - v[he[:, 0]], axis=1)))
    out_v[moved] -= step * vn
    return out_v, out_f, edges_split, int(split.sum())


# ----------------------------------------------------------------------------------------------
# 2. holes


def boundary_vertices(faces: np.ndarray) -> np.ndarray:
    """Indices of the vertices on edges that only one face uses (the rims of holes)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros(0, dtype=np.int64)
    edges, inv = mesh.unique_edges(f)
    return np.unique(edges[np.bincount(inv) == 1])


def boundary_loops(faces: np.ndarray, edge_of_half_edge: np.ndarray | None = None) -> list[np.ndarray]:
    """Boundary loops of a vertex-manifold surface, each as vertex indices in the direction of the
    faces' boundary half-edges (the cap must run the other way). ``edge_of_half_edge``: the
    second output of :func:`core.mesh.unique_edges`, if at hand."""
    f = np.asarray(faces, dtype=np.int64)
    he = mesh.edges_of(f)
    inv = mesh.unique_edges(f)[1] if edge_of_half_edge is None else edge_of_half_edge
    boundary = he[np.bincount(inv)[inv] == 1]
    if len(boundary) == 0:
        return []
    if len(np.unique(boundary[:, 0])) != len(boundary):
        raise SinewError("cannot close holes: boundary loops touch at a vertex", stage=STAGE)
    # loops are the cycles of the successor map; each is walked by repeated lookups in arrays
    local = {int(x): i for i, x in enumerate(boundary[:, 0].tolist())}
    try:
        succ = np.fromiter((local[x] for x in boundary[:, 1].tolist()), dtype=np.int64, count=len(boundary))
    except KeyError:
        raise SinewError("cannot close holes: boundary is not a set of simple loops", stage=STAGE)
    n_loops, which = connected_components(
        sp.coo_matrix((np.ones(len(succ)), (np.arange(len(succ)), succ)), shape=(len(succ),) * 2),
        directed=True,
        connection="weak",
    )
    loops = []
    for k in range(n_loops):
        start = int(np.flatnonzero(which == k)[0])
        size = int((which == k).sum())
        order = np.empty(size, dtype=np.int64)
        x = start
        for i in range(size):
            order[i] = x
            x = succ[x]
        if x != start:
            raise SinewError("cannot close holes: boundary is not a set of simple loops", stage=STAGE)
        loops.append(boundary[order, 0])
    return loops


def _plane_frame(points):
    centre = points.mean(axis=0)
    d = points - centre
    vec = np.linalg.eigh(d.T @ d)[1]
    return centre, vec[:, 2], vec[:, 1], vec[:, 0]  # centre, in-plane u, v, normal


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ear_clip(
    points2d: np.ndarray, ids: np.ndarray | None = None, edge_keys: np.ndarray | None = None, width: int = 0
) -> np.ndarray:
    """Triangles (n-2, 3) of indices into a counter-clockwise polygon, best ear first.

    ``ids`` (vertex id per polygon corner) and ``edge_keys`` (sorted ``lo * width + hi`` keys of
    the surface's edges): an ear whose new diagonal is already an edge of the surface is cut last (it
    would make that edge non-manifold: a hole around a narrow neck).

    An ear is a convex corner whose triangle holds no other polygon vertex; the ear with the
    largest smallest angle is cut each step (no tiny slivers). If no ear is left (a polygon that
    overlaps itself) the best convex corner, or any corner, is cut anyway.
    """
    p = np.asarray(points2d, dtype=np.float64)
    idx = np.arange(len(p))
    tris = []
    while len(idx) > 3:
        q = p[idx]
        prv, nxt = np.roll(q, 1, axis=0), np.roll(q, -1, axis=0)
        turn = _cross2(q - prv, nxt - q)
        convex = turn > 0
        reflex = np.flatnonzero(~convex)
        ear = convex.copy()
        if len(reflex):
            r = q[reflex][None, :, :]
            a, b, c = prv[:, None, :], q[:, None, :], nxt[:, None, :]
            inside = (_cross2(b - a, r - a) >= 0) & (_cross2(c - b, r - b) >= 0) & (_cross2(a - c, r - c) >= 0)
            # the triangle's own corners are not "inside"
            n = len(idx)
            own = (
                (reflex[None, :] == (np.arange(n)[:, None] - 1) % n)
                | (reflex[None, :] == (np.arange(n)[:, None] + 1) % n)
                | (reflex[None, :] == np.arange(n)[:, None])
            )
            ear &= ~(inside & ~own).any(axis=1)
        e1, e2, e3 = nxt - q, prv - nxt, q - prv
        l1, l2, l3 = (np.linalg.norm(e, axis=1) for e in (e1, e2, e3))
        area2 = np.abs(turn)
        # smallest angle's sine ~ 2 area / (product of the two longest sides)
        quality = area2 / np.maximum(np.maximum(l1 * l2, np.maximum(l2 * l3, l1 * l3)), 1e-300)
        if edge_keys is not None and len(idx) > 3:
            a_id, b_id = ids[np.roll(idx, 1)], ids[np.roll(idx, -1)]
            key = np.minimum(a_id, b_id) * width + np.maximum(a_id, b_id)
            pos = np.minimum(np.searchsorted(edge_keys, key), len(edge_keys) - 1)
            existing = edge_keys[pos] == key
            if (ear & ~existing).any():
                ear &= ~existing
        pool = ear if ear.any() else (convex if convex.any() else np.ones(len(idx), dtype=bool))
        j = int(np.flatnonzero(pool)[np.argmax(quality[pool])])
        n = len(idx)
        tris.append((idx[(j - 1) % n], idx[j], idx[(j + 1) % n]))
        idx = np.delete(idx, j)
    tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int64)


def cap_holes(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    cut_flatness: float = DEFAULT["cut_flatness"],
    cut_min_area: float = DEFAULT["cut_min_area"],
    edges: np.ndarray | None = None,
    edge_of_half_edge: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, RepairResult]:
    """Cap every boundary loop of a vertex-manifold surface (see the module notes).

    A loop is a cut of the field of view when its rim is planar (within ``cut_flatness`` of its
    radius), the surface lies on one side of that plane (the scan ends there: a supporting plane,
    within the same tolerance) and the cap is not a pinhole (``cut_min_area`` mm^2 or more).

    Returns ``(v, f, result)`` with ``holes_closed``, ``hole_area`` and ``cuts`` filled in; a
    vertex is added only for a loop every triangulation of which would reuse an edge.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    res = RepairResult()
    caps, cuts, extra = [], [], []
    used = np.unique(f)
    if edges is None or edge_of_half_edge is None:
        edges, edge_of_half_edge = mesh.unique_edges(f)
    width = int(max(f.max(), 0)) + 1
    edge_keys = np.sort(edges[:, 0] * width + edges[:, 1])
    for loop in boundary_loops(f, edge_of_half_edge):
        ring = loop[::-1]  # the cap runs against the surface's boundary
        pts = v[ring]
        centre, u, w, normal = _plane_frame(pts)
        xy = np.stack([(pts - centre) @ u, (pts - centre) @ w], axis=1)
        if _cross2(xy, np.roll(xy, -1, axis=0)).sum() < 0:
            w = -w
            xy[:, 1] *= -1
        normal = mesh.cross(u, w)
        # the ring is now counter-clockwise about `normal`, so the cap's faces point along it
        tri = ring[ear_clip(xy, ring, edge_keys, width)] if len(ring) > 3 else ring[None, :]
        inner = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        inner_keys = inner[:, 0] * width + inner[:, 1]
        pos = np.minimum(np.searchsorted(edge_keys, inner_keys), len(edge_keys) - 1)
        rim_keys = np.sort(np.stack([ring, np.roll(ring, -1)], 1), axis=1) @ np.array([width, 1])
        if (np.isin(inner_keys[edge_keys[pos] == inner_keys], rim_keys, invert=True)).any():
            # every triangulation of this loop reuses an edge of the surface (a hole around a
            # narrow neck): a fan from a new vertex at its centroid does not
            centre_id = len(v) + len(extra)
            extra.append(pts.mean(axis=0))
            tri = np.stack([ring, np.roll(ring, -1), np.full(len(ring), centre_id)], axis=1)
        caps.append(tri)
        area = mesh.surface_area(np.vstack([v] + [np.asarray(extra).reshape(-1, 3)]), tri)
        res.hole_area += area
        tolerance = cut_flatness * float(np.sqrt((xy**2).sum(axis=1).mean()))
        flat = float(np.abs((pts - centre) @ normal).max())
        if area >= cut_min_area and flat <= tolerance and float(((v[used] - centre) @ normal).max()) <= tolerance:
            cuts.append(Cut("", area, pts.copy(), normal.tolist()))
    res.holes_closed = len(caps)
    for n, c in enumerate(sorted(cuts, key=lambda c: -float(c.rim[:, 2].mean())), start=1):
        c.name = f"{CUT_PREFIX}{n}"
        res.cuts.append(c)
    if caps:
        f = np.vstack([f] + caps)
    if extra:
        v = np.vstack([v, np.asarray(extra)])
    return v, f, res


# ----------------------------------------------------------------------------------------------
# orientation, small pieces


def _edge_pairs(f, edge_of_half_edge=None):
    """The two half-edges of every edge of a closed edge-manifold surface, ``(e, 2)``."""
    inv = mesh.unique_edges(f)[1] if edge_of_half_edge is None else edge_of_half_edge
    return np.argsort(inv, kind="stable").reshape(-1, 2)


def orient_consistently(faces: np.ndarray, pairs: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Flip the fewest faces so every interior edge of a closed edge-manifold surface is used
    once each way. Returns ``(faces, flipped)``. ``pairs``: :func:`_edge_pairs` of the faces.

    Two copies of every face (kept, flipped) are linked across each edge so that the linked
    copies agree; on an orientable surface the copies fall into two mirror components per shell.
    """
    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    pair_he = _edge_pairs(f) if pairs is None else pairs
    he = mesh.edges_of(f)
    fa, fb = pair_he[:, 0] // 3, pair_he[:, 1] // 3
    same_way = he[pair_he[:, 0], 0] == he[pair_he[:, 1], 0]  # both faces run the edge a->b
    if not same_way.any():  # already consistent
        return f, 0
    # node x: face x kept, node m + x: face x flipped.  Faces running an edge opposite ways agree
    # as (kept, kept) or (flipped, flipped); the same way, as (kept, flipped) or (flipped, kept)
    dst = np.where(same_way, fb + m, fb)
    rows = np.concatenate([fa, fa + m])
    cols = np.concatenate([dst, (dst + m) % (2 * m)])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * m, 2 * m))
    _, label = connected_components(graph, directed=False)
    if (label[:m] == label[m:]).any():
        raise SinewError("surface is not orientable (Moebius-like twist)", stage=STAGE)
    # per pair of mirror components, keep the orientation most faces already have
    kept_label = label[:m]
    flipped_label = label[m:]
    size = np.bincount(label, minlength=2 * m)
    flip = size[flipped_label] > size[kept_label]
    flip |= (size[flipped_label] == size[kept_label]) & (flipped_label < kept_label)
    if not flip.any():
        return f, 0
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    return f, int(flip.sum())


def piece_volumes(
    vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(label per face, |enclosed volume| per face component)`` of a closed oriented surface;
    ``pairs``: :func:`_edge_pairs` of the faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pair_he = _edge_pairs(f) if pairs is None else pairs
    graph = sp.coo_matrix((np.ones(len(pair_he)), (pair_he[:, 0] // 3, pair_he[:, 1] // 3)), shape=(len(f), len(f)))
    n, label = connected_components(graph, directed=False)
    c = v[f].reshape(-1, 3).mean(axis=0)
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    vol = np.bincount(label, weights=np.einsum("ij,ij->i", a, mesh.cross(b, d)) / 6.0, minlength=n)
    return label, np.abs(vol)


def drop_small_pieces(
    vertices: np.ndarray, faces: np.ndarray, min_volume: float, pairs: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int, float, int, float]:
    """Drop closed components enclosing less than ``min_volume`` mm^3 (never the largest), and
    those enclosing nothing (below 1e-6 of the largest).

    Returns ``(v, f, dropped, volume dropped, kept, largest volume)``; unused vertices are removed
    only when something was dropped.
    """
    label, vol = piece_volumes(vertices, faces, pairs)
    # pieces enclosing nothing (a fin or a sheet capped onto itself) go whatever the threshold
    small = vol < max(min_volume, 1e-6 * vol.max())
    small[np.argmax(vol)] = False
    if not small.any():
        return vertices, faces, 0, 0.0, int(len(vol)), float(vol.max())
    v, f, _ = mesh.remove_unused_vertices(vertices, np.asarray(faces)[~small[label]])
    return v, f, int(small.sum()), float(vol[small].sum()), int((~small).sum()), float(vol.max())


# ----------------------------------------------------------------------------------------------


def repair_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    close_holes: bool = DEFAULT["close_holes"],
    min_piece_volume: float = DEFAULT["min_piece_volume"],
    cut_flatness: float = DEFAULT["cut_flatness"],
    cut_min_area: float = DEFAULT["cut_min_area"],
    name: str | None = None,
) -> tuple[np.ndarray, np.ndarray, RepairResult, int]:
    """Split non-manifold edges/vertices, close holes, orient, drop small pieces.

    Returns ``(v, f, result, faces_reoriented)``: a closed, edge-manifold, consistently oriented
    surface (it may still intersect itself). An open surface with ``close_holes`` off raises
    SinewError.
    """
    v, f = mesh.as_surface(vertices, faces, name=name, stage=STAGE)
    v, f, edges_split, vertices_split, pinch_faces, edges, inv = _split_nonmanifold(v, f)
    res = RepairResult(nonmanifold_edges=edges_split, vertices_split=vertices_split, pinch_faces_removed=pinch_faces)
    count = np.bincount(inv)
    if (count == 1).any() and not close_holes:
        raise SinewError(
            f"surface is open ({int((count == 1).sum())} boundary edges); close "
            "the holes first or pass close_holes=True",
            obj=name,
            stage=STAGE,
        )
    for _ in range(6):
        if not (count == 1).any():
            break
        try:
            v, f, holes = cap_holes(
                v, f, cut_flatness=cut_flatness, cut_min_area=cut_min_area, edges=edges, edge_of_half_edge=inv
            )
        except SinewError as err:
            raise err.with_context(obj=name)
        res.holes_closed += holes.holes_closed
        res.hole_area += holes.hole_area
        res.cuts += holes.cuts
        edges, inv = mesh.unique_edges(f)
        count = np.bincount(inv)
        if (count > 2).any():
            # a cap's diagonal can be an edge the surface already has (a hole around a narrow
            # neck): split those sheets too, and cap what that opens
            v, f, e, n, p, edges, inv = _split_nonmanifold(v, f)
            res.nonmanifold_edges += e
            res.vertices_split += n
            res.pinch_faces_removed += p
            count = np.bincount(inv)
    if (count != 2).any():
        raise SinewError(
            f"could not repair the surface into a closed manifold ({int((count == 1).sum())} open, "
            f"{int((count > 2).sum())} non-manifold edges left)",
            obj=name,
            stage=STAGE,
        )
    pairs = _edge_pairs(f, inv)  # orientation keeps the edges: one pairing for both steps
    try:
        f, flipped = orient_consistently(f, pairs)
    except SinewError as err:
        raise err.with_context(obj=name)
    v, f, res.pieces_dropped, res.volume_dropped, res.pieces_kept, largest = drop_small_pieces(
        v, f, min_piece_volume, pairs
    )
    size = float(np.ptp(v[f].reshape(-1, 3), axis=0).max())
    if largest <= 1e-9 * size**3:
        raise SinewError(
            "the surface encloses no volume (a sheet, not a solid); segment the structure as a closed surface",
            obj=name,
            stage=STAGE,
        )
    return v, f, res, flipped
