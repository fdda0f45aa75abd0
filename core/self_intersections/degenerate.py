"""Degenerate triangles: short edges collapsed, needle triangles flipped (ε_e, ε_α)."""

import numpy as np

from .. import mesh
from ..errors import SinewError
from .records import DEFAULT, DegenerateResult, STAGE

# ----------------------------------------------------------------------------------------------
# degenerate triangles


def _topology(f):
    """(closed, oriented, components) of a triangle surface."""
    topo = mesh.topology(f)
    return topo.closed, topo.oriented, topo.components


def _face_keys(faces, n):
    """One comparable key per face whatever its corners' order (``n``: above every vertex index):
    int64, or for a big mesh the rows of its sorted corners."""
    key = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
    if n < 2**20:
        return (key[:, 0] * n + key[:, 1]) * n + key[:, 2]
    return np.ascontiguousarray(key).view(np.dtype((np.void, 24))).ravel()


def _remove_duplicate_faces(f):
    """Drop repeated faces (keep one) and pairs of opposite faces (both: they bound no volume)."""
    key = np.sort(f, axis=1)
    _, first, inverse, counts = np.unique(
        _face_keys(key, int(f.max()) + 1), return_index=True, return_inverse=True, return_counts=True
    )
    inverse = inverse.reshape(-1)
    if counts.max(initial=1) == 1:
        return f, 0, 0
    # orientation parity of each face relative to its sorted key: even permutation or odd
    rolled = [np.roll(f, -r, axis=1) for r in range(3)]
    even = np.zeros(len(f), dtype=bool)
    for r in rolled:
        even |= (r == key).all(axis=1)
    n_even = np.bincount(inverse, weights=even, minlength=len(counts)).astype(np.int64)
    n_odd = counts - n_even
    # per vertex set: opposite faces cancel pairwise, what remains is one face of the surplus side
    survivors = np.abs(n_even - n_odd) > 0
    keep_even = n_even > n_odd
    keep = np.zeros(len(f), dtype=bool)
    singles = counts == 1
    keep[first[singles]] = True
    multi = np.flatnonzero((counts > 1) & survivors)
    if len(multi):
        # first face of the surviving orientation in each group
        candidates = np.flatnonzero(np.isin(inverse, multi) & (even == keep_even[inverse]))
        _, pos = np.unique(inverse[candidates], return_index=True)
        keep[candidates[pos]] = True
    group_multi = counts[inverse] > 1
    opposite = int((2 * np.minimum(n_even, n_odd)).sum())
    duplicates = int(group_multi.sum() - opposite - survivors[counts > 1].sum())
    return f[keep], duplicates, opposite


def _edge_lengths(v, f):
    return np.linalg.norm(v[np.roll(f, -1, axis=1)] - v[f], axis=2)


def _common_neighbours(edges, which, n):
    """For the edges ``edges[which]`` (``edges``: unique pairs lo < hi in lexicographic order, of
    vertices < ``n``): how many vertices are neighbours of both ends."""
    a, b = edges[which, 0], edges[which, 1]
    ends = np.concatenate([edges[:, 0], edges[:, 1]])
    others = np.concatenate([edges[:, 1], edges[:, 0]])[np.argsort(ends, kind="stable")]
    count = np.bincount(ends, minlength=n)
    first = np.cumsum(count) - count
    # each neighbour c of a, paired with b: (b, c) an edge means c is a shared neighbour
    owner = np.repeat(np.arange(len(a)), count[a])
    c = others[first[a][owner] + np.arange(len(owner)) - np.repeat(np.cumsum(count[a]) - count[a], count[a])]
    key = np.minimum(b[owner], c) * n + np.maximum(b[owner], c)
    edge_keys = edges[:, 0] * n + edges[:, 1]
    at = np.minimum(np.searchsorted(edge_keys, key), len(edge_keys) - 1)
    return np.bincount(owner, weights=edge_keys[at] == key, minlength=len(a))


def _collapse_round(v, f, min_edge, region, hot):
    """One round of simultaneous, independent short-edge collapses on the faces with a vertex in
    ``hot`` (bool per vertex): the round's short edges have both ends there. Returns ``(v, faces
    untouched, faces of the round, done, left, hot for the next round)``."""
    around = hot[f].any(axis=1)
    rest, f = f[~around], f[around]
    n = len(v)
    edges, _ = mesh.unique_edges(f)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    short = (length < min_edge) & hot[edges[:, 0]] & hot[edges[:, 1]]
    if region is not None:
        short &= region[edges[:, 0]] & region[edges[:, 1]]
    cand = np.flatnonzero(short)
    if len(cand) == 0:
        return v, rest, f, 0, 0, np.zeros(n, dtype=bool)
    # next round's short edges are this round's left over or at a vertex it moved: their ends,
    # and the moved vertices' neighbours
    next_hot = np.zeros(n, dtype=bool)
    next_hot[edges[cand].ravel()] = True
    # link condition: an edge of a closed manifold may collapse iff its ends share exactly two
    # neighbours (otherwise the surface pinches); every face at both ends is in this round's
    cand = cand[_common_neighbours(edges, cand, n) == 2]
    left = int(short.sum()) - len(cand)
    rejected = np.zeros(len(edges), dtype=bool)
    ei, ej = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    for _ in range(20):
        live = cand[~rejected[cand]]
        if len(live) == 0:
            return v, rest, f, 0, left + len(cand), next_hot
        # independent set: an edge collapses if it is the shortest within the 1-ring of both ends
        rank = np.full(len(edges), np.iinfo(np.int64).max)
        rank[live[np.argsort(length[live], kind="stable")]] = np.arange(len(live))
        r0 = np.full(n, np.iinfo(np.int64).max)
        np.minimum.at(r0, edges[live, 0], rank[live])
        np.minimum.at(r0, edges[live, 1], rank[live])
        r1 = r0.copy()
        np.minimum.at(r1, ei, r0[ej])
        chosen = live[(rank[live] == r1[edges[live, 0]]) & (rank[live] == r1[edges[live, 1]])]
        keep_v, drop_v = edges[chosen, 0], edges[chosen, 1]
        new_v = v.copy()
        new_v[keep_v] = 0.5 * (v[keep_v] + v[drop_v])
        new_v[drop_v] = new_v[keep_v]
        # reject collapses that would turn a surviving neighbour face over
        edge_of_vertex = np.full(n, -1)
        edge_of_vertex[keep_v] = chosen
        edge_of_vertex[drop_v] = chosen
        touched = np.flatnonzero((edge_of_vertex[f] >= 0).any(axis=1))
        tf = f[touched]
        remap = np.arange(n)
        remap[drop_v] = keep_v
        rf = remap[tf]
        dies = (rf[:, 0] == rf[:, 1]) | (rf[:, 1] == rf[:, 2]) | (rf[:, 2] == rf[:, 0])
        old_n = mesh.face_normals(v, tf, unit=False)
        new_n = mesh.face_normals(new_v, tf, unit=False)
        bad = ~dies & (np.einsum("ij,ij->i", old_n, new_n) <= 0.0)
        if bad.any():
            culprits = edge_of_vertex[tf[bad]]
            rejected[np.unique(culprits[culprits >= 0])] = True
            continue
        f = remap[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        moved = np.zeros(n, dtype=bool)
        moved[keep_v] = True
        next_hot[f[moved[f].any(axis=1)].ravel()] = True
        next_hot[drop_v] = False
        return new_v, rest, f, len(chosen), left, next_hot
    return v, rest, f, 0, left + len(cand), next_hot


def _flip_round(v, f, min_angle_deg, region):
    """Flip the longest edge of triangles with an angle below min_angle_deg. Returns (f, flips, left)."""
    ang = mesh.triangle_angles(v, f)
    needle = ang.min(axis=1) < min_angle_deg
    if region is not None:
        needle &= region[f].all(axis=1)
    k = np.flatnonzero(needle)
    if len(k) == 0:
        return f, 0, 0
    m = len(f)
    # longest edge is opposite the largest angle: local edge (i, i+1) is opposite vertex i+2
    big = ang[k].argmax(axis=1)
    li = (big + 1) % 3
    vi, vj, vh = f[k, li], f[k, (li + 1) % 3], f[k, big]
    he = mesh.edges_of(f)
    he_key = he[:, 0] * len(v) + he[:, 1]
    order = np.argsort(he_key)
    pos = np.searchsorted(he_key[order], vj * len(v) + vi)
    pos = np.minimum(pos, len(order) - 1)
    found = he_key[order[pos]] == vj * len(v) + vi
    k, li, vi, vj, vh, pos = k[found], li[found], vi[found], vj[found], vh[found], pos[found]
    mate_he = order[pos]
    mate, mate_local = mate_he // 3, mate_he % 3
    vg = f[mate, (mate_local + 2) % 3]
    # the new edge (h, g) must not exist already, and the quad must be convex (no fold-over)
    adj = mesh.vertex_adjacency_matrix(f, len(v)).tocsr()
    exists = np.asarray(adj[vh, vg]).ravel() > 0
    new_k = np.stack([vh, vi, vg], axis=1)
    new_m = np.stack([vg, vj, vh], axis=1)
    ref = mesh.face_normals(v, f[k], unit=False) + mesh.face_normals(v, f[mate], unit=False)
    convex = (np.einsum("ij,ij->i", mesh.face_normals(v, new_k, unit=False), ref) > 0) & (
        np.einsum("ij,ij->i", mesh.face_normals(v, new_m, unit=False), ref) > 0
    )
    old_min = np.minimum(ang[k].min(axis=1), mesh.triangle_angles(v, f[mate]).min(axis=1))
    new_min = np.minimum(mesh.triangle_angles(v, new_k).min(axis=1), mesh.triangle_angles(v, new_m).min(axis=1))
    ok = ~exists & convex & (new_min > old_min) & (vh != vg)
    k, mate, new_k, new_m = k[ok], mate[ok], new_k[ok], new_m[ok]
    if len(k) == 0:
        return f, 0, int(needle.sum())
    # independent flips: each face takes part in at most one
    rank = np.arange(len(k))
    owner = np.full(m, len(k))
    np.minimum.at(owner, k, rank)
    np.minimum.at(owner, mate, rank)
    sel = (owner[k] == rank) & (owner[mate] == rank)
    f = f.copy()
    f[k[sel]] = new_k[sel]
    f[mate[sel]] = new_m[sel]
    return f, int(sel.sum()), int(needle.sum()) - int(sel.sum())


def clean_degenerate(
    vertices: np.ndarray,
    faces: np.ndarray,
    min_edge: float = DEFAULT["degenerate_min_edge"],
    min_angle_deg: float = DEFAULT["degenerate_min_angle"],
    *,
    region: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, DegenerateResult]:
    """Collapse edges shorter than ``min_edge`` (mm) to their midpoints, flip the longest edge of
    triangles with an angle below ``min_angle_deg``, and drop duplicated and opposite faces.

    ``region`` (bool per vertex) limits collapses and flips to edges / faces inside it.  Collapses
    that would pinch the surface (link condition) or turn a neighbour face over are skipped, so a
    closed oriented surface stays closed and oriented.  Returns ``(vertices, faces, result)``;
    unused vertices are dropped (the order of the others is kept).
    """
    v, f = mesh.as_surface(vertices, faces, stage=STAGE)
    region = None if region is None else np.asarray(region, dtype=bool)
    v, f, res, _ = _clean_degenerate(v, f, min_edge, min_angle_deg, region)
    return v, f, res


def _clean_degenerate(v, f, min_edge, min_angle_deg, region):
    """clean_degenerate plus, for each output vertex, its index in the input."""
    res = DegenerateResult(faces_before=len(f))
    f, dup, opp = _remove_duplicate_faces(f)
    res.duplicate_faces_removed += dup
    res.opposite_faces_removed += opp
    # only faces with a vertex in the region can change (collapses and flips need both ends in
    # it), and every face a link or fold-over test looks at has such a vertex: the rounds run on
    # those faces alone (a few hundred along a boolean cut instead of the whole muscle), the
    # others are put back unchanged after them
    whole, untouched, full_v, sub = f, np.zeros((0, 3), dtype=f.dtype), None, None
    if region is not None:
        active = region[f].any(axis=1)
        untouched, f = f[~active], f[active]
        # and on those faces' vertices alone, numbered compactly: a round's cost follows the cut,
        # not the muscle (collapses move vertices, never add any; they are put back after)
        sub, f = np.unique(f, return_inverse=True)
        f = f.reshape(-1, 3)
        full_v, v, region = v, v[sub], region[sub]
    found = res.duplicate_faces_removed + res.opposite_faces_removed
    # a round changes only the faces at the vertices it moves: the next looks at those and at the
    # short edges left over, not at the whole surface again (the rounds after the first touch a
    # few dozen edges)
    hot = np.ones(len(v), dtype=bool) if region is None else region.copy()
    for _ in range(64):
        v, rest, f, done, left, hot = _collapse_round(v, f, min_edge, region, hot)
        res.edges_collapsed += done
        res.short_edges_left = left
        if done:  # duplicated and opposite faces come only from the collapses, among these faces
            f, dup, opp = _remove_duplicate_faces(f)
            res.duplicate_faces_removed += dup
            res.opposite_faces_removed += opp
        f = np.concatenate([rest, f])
        if done == 0:
            break
    for _ in range(16):
        f, flips, left = _flip_round(v, f, min_angle_deg, region)
        res.edges_flipped += flips
        res.needles_left = left
        if flips == 0:
            break
    if sub is not None:
        full_v = full_v.copy()
        full_v[sub] = v
        v, f = full_v, sub[f]
    changed = res.edges_collapsed + res.edges_flipped + res.duplicate_faces_removed + res.opposite_faces_removed
    # unchanged: the faces in their input order (callers keep face indices found before)
    f = whole if changed == found else np.concatenate([untouched, f])
    if len(f) == 0:
        raise SinewError("the surface vanished while removing degenerate triangles", stage=STAGE)
    v, f, used = mesh.remove_unused_vertices(v, f)
    res.faces_after = len(f)
    return v, f, res, used
