"""Removal: patches, winding numbers per patch, region growing from the seed; the subtraction fallback."""

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .. import mesh
from ..mesh import winding_numbers
from ..errors import SinewError
from .arrangement import _Arrangement
from .degenerate import _clean_degenerate, _edge_lengths, _face_keys, _remove_duplicate_faces, _topology
from .detection import _self_pairs, crosses_near, find_intersections_between
from .prepare import _inside_out, _prepare, seed_face
from .records import DEFAULT, STAGE, _GENERIC, _MAX_ROUNDS, _NotGeneric, _PERTURB, SelfIntersectionResult

# ----------------------------------------------------------------------------------------------
# removal


def _patches(faces):
    """Patches of a split mesh: faces connected across edges used by exactly two faces."""
    edges, inv = mesh.unique_edges(faces)
    count = np.bincount(inv, minlength=len(edges))
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(count)[:-1]])
    manifold = np.flatnonzero(count == 2)
    fa = order[starts[manifold]] // 3
    fb = order[starts[manifold] + 1] // 3
    m = len(faces)
    graph = sp.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(m, m))
    return connected_components(graph, directed=False)


def _representatives(v, f, labels, n_labels):
    """Per patch, its roundest face (area over squared perimeter), so the centroid is well inside."""
    area = 0.5 * np.linalg.norm(mesh.face_normals(v, f, unit=False), axis=1)
    perimeter = _edge_lengths(v, f).sum(axis=1)
    quality = area / np.maximum(perimeter**2, 1e-300)
    order = np.lexsort((-quality, labels))
    first = np.searchsorted(labels[order], np.arange(n_labels))
    return order[first]


def _perturb(v, faces_to_move, f, scale, rng):
    idx = np.unique(f[faces_to_move].ravel())
    step = rng.normal(size=(len(idx), 3))
    step *= scale / np.linalg.norm(step, axis=1, keepdims=True)
    v = v.copy()
    v[idx] += step
    return v, idx


def _signed_volumes(v, f, label, n_label):
    c = v[f].reshape(-1, 3).mean(axis=0)
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    return np.bincount(label, weights=np.einsum("ij,ij->i", a, mesh.cross(b, d)) / 6.0, minlength=n_label)


def _resolve(v, f, pairs, res, seed_mark, min_edge, min_angle_deg, name, keep_cavities):
    """Split along the curves, classify patches by winding number, grow from the seed.

    ``seed_mark`` (bool per vertex or None) restricts the seed to faces of these vertices.
    """
    # degenerate triangles are repaired only near the intersections: elsewhere the input is kept
    near = np.zeros(len(v), dtype=bool)
    near[f[np.unique(pairs.ravel())].ravel()] = True
    adj = mesh.vertex_adjacency_matrix(f, len(v))
    for _ in range(2):
        near |= (adj @ near.astype(np.float64)) > 0
    cleaned_v, cleaned_f, res.degenerate, used = _clean_degenerate(v, f, min_edge, min_angle_deg, near)
    if not _topology(cleaned_f)[0]:
        # collapsing short edges between sheets a repair has just split apart (0.01 edge lengths
        # away) can pinch the surface; the intersections are then resolved without the cleanup
        cleaned_v, cleaned_f, res.degenerate, used = _clean_degenerate(v, f, 0.0, 0.0, near)
        if not _topology(cleaned_f)[0]:
            raise SinewError("removing degenerate triangles opened the surface", obj=name, stage=STAGE)
    v, f = cleaned_v, cleaned_f
    seed_faces = None if seed_mark is None else seed_mark[used][f].all(axis=1)
    step = _PERTURB * float(np.median(_edge_lengths(v, f)))
    gtol = _GENERIC * step
    rng = np.random.default_rng(20140501)
    moved = set()
    cleaned = res.degenerate.faces_after != res.degenerate.faces_before or res.degenerate.edges_flipped
    for round_ in range(_MAX_ROUNDS):
        if round_ or cleaned:
            pairs = _self_pairs(v, f)
        if len(pairs) == 0:  # cleaning or perturbation removed them; still classify shells
            points, split_f, parent, split_faces = v, f, np.arange(len(f)), np.zeros(0, np.int64)
            break
        try:
            points, split_f, parent, split_faces = _Arrangement(v, f, pairs, gtol).split()
            break
        except _NotGeneric as err:
            v, idx = _perturb(v, err.faces, f, step, rng)
            moved.update(idx.tolist())
            res.perturbed_vertices = len(moved)
    else:
        raise SinewError("could not bring the intersections into general position", obj=name, stage=STAGE)
    res.faces_split = len(split_faces)
    n_patch, label = _patches(split_f)
    rep = _representatives(points, split_f, label, n_patch)
    centroid = points[split_f[rep]].mean(axis=1)
    # the centroid lies on its parent face only; without that face the winding number there is
    # the mean of the values in front and behind, i.e. (front + 0.5)
    w = winding_numbers(v, f, centroid, skip_face=parent[rep]) - 0.5
    w_front = np.rint(w)
    if (np.abs(w - w_front) > 0.05).any():
        raise SinewError(
            "winding numbers are not integral: the surface is not closed and oriented", obj=name, stage=STAGE
        )
    valid_patch = w_front == 0
    res.patches, res.patches_kept = int(n_patch), int(valid_patch.sum())
    # region growing from the seed over valid triangles: across a curve only the valid
    # continuation takes part, so the inverted parts are never entered
    # the seed is taken away from the intersections: on a face they cut (a cap crossing the
    # curled rim of a smoothed cut, say) none of its pieces may be valid
    away = np.ones(len(f), dtype=bool) if seed_faces is None else seed_faces.copy()
    away[np.unique(pairs.ravel())] = False
    seed = seed_face(v, f, away if away.any() else seed_faces)
    res.seed_face = seed
    seed_split = np.flatnonzero((parent == seed) & valid_patch[label])
    if len(seed_split) == 0:
        raise SinewError("seed triangle is classified inverted: orientation is inconsistent", obj=name, stage=STAGE)
    valid = np.flatnonzero(valid_patch[label])
    n_shell, shell = mesh.face_components(split_f[valid])
    volume = _signed_volumes(points, split_f[valid], shell, n_shell)
    main = shell[np.searchsorted(valid, seed_split[0])]
    # the seed's shell, other outer shells (separate positive lobes), and inner shells (pockets
    # of winding number 0 inside the volume) only if asked: the paper's growth never reaches them
    cavity = (volume < 0) & (np.arange(n_shell) != main)
    res.cavities_filled = 0 if keep_cavities else int(cavity.sum())
    res.cavity_volume = 0.0 if keep_cavities else float(-volume[cavity].sum())
    keep = valid[keep_cavities | ~cavity[shell]]
    res.faces_removed = int(len(f) - len(np.unique(parent[keep])))
    out_v, out_f, _ = mesh.remove_unused_vertices(points, split_f[keep])
    closed, oriented, shells = _topology(out_f)
    if not (closed and oriented):
        raise SinewError("self-intersection removal produced an open or misoriented surface", obj=name, stage=STAGE)
    res.shells = shells
    return out_v, out_f


def remove_self_intersections(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    min_edge: float = DEFAULT["degenerate_min_edge"],
    min_angle_deg: float = DEFAULT["degenerate_min_angle"],
    close_holes: bool = DEFAULT["close_holes"],
    min_piece_volume: float = DEFAULT["min_piece_volume"],
    cut_flatness: float = DEFAULT["cut_flatness"],
    cut_min_area: float = DEFAULT["cut_min_area"],
    keep_cavities: bool = False,
    name: str | None = None,
    stored_as: tuple[np.ndarray, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, SelfIntersectionResult]:
    """Remove inverted folds and merge overlapping lobes: the output bounds the region of positive
    winding number of the input, is closed, 2-manifold, oriented and free of self-intersections;
    faces away from the intersections keep their vertex positions.  Returns (v, f, result).

    Folds can also enclose small pockets of winding number 0 inside the volume; the paper's
    region growing never reaches their shells, so they are filled unless ``keep_cavities``.
    The input is first repaired (:func:`core.repair.repair_surface`): non-manifold edges and
    vertices are split into sheets, holes capped (an open surface raises SinewError if
    ``close_holes`` is off; planar caps are reported as cuts of the scan), pieces enclosing less
    than ``min_piece_volume`` mm^3 dropped.  A surface without intersections comes back with its
    vertices unchanged; only repeated faces and opposite face pairs (zero-volume slivers) are
    dropped and shells re-oriented (outward, or inward for cavities) where they were not.

    ``stored_as``: ``(matrix, mm per unit)`` of the object the result will be stored in (see
    :func:`clean_as_stored`): the vertices come back as stored, checked there (``clean_as_stored``).
    """
    v, f = mesh.as_surface(vertices, faces, name=name, stage=STAGE)
    # repeated faces make non-manifold edges, and face pairs running opposite ways are the
    # zero-volume sliver shells of real segmentations: neither bounds anything
    f, duplicates, opposite = _remove_duplicate_faces(f)
    # and the rest of such slivers where an importer dropped one of each pair (Blender does)
    f, slivers = _remove_zero_area_components(v, f)
    if len(f) == 0:
        raise SinewError(
            "every face is a duplicate of another one: the surface encloses no volume", obj=name, stage=STAGE
        )
    v, f, res = _prepare(v, f, close_holes, name, min_piece_volume, cut_flatness, cut_min_area)
    pairs = _self_pairs(v, f)
    res.pairs_before = len(pairs)
    res.volume_before = mesh.signed_volume(v, f)
    if len(pairs) == 0:
        f, flipped = _orient_shells_outward(v, f)
        res.faces_reoriented += flipped
        res.volume_after = mesh.signed_volume(v, f)
        res.shells = _topology(f)[2]
        out_v, out_f = v, f
    else:
        if _inside_out(v, f):
            f = f[:, ::-1].copy()
            res.faces_reoriented = len(f) - res.faces_reoriented
        out_v, out_f = _resolve(v, f, pairs, res, None, min_edge, min_angle_deg, name, keep_cavities)
        res.pairs_after = len(_self_pairs(out_v, out_f))
        res.volume_after = mesh.signed_volume(out_v, out_f)
    res.degenerate.duplicate_faces_removed += duplicates
    res.degenerate.opposite_faces_removed += opposite
    res.degenerate.sliver_faces_removed += slivers
    if stored_as is not None and res.pairs_after == 0:
        out_v, out_f, res.crossings_once_stored, res.clean_as_stored = clean_as_stored(
            out_v, out_f, out_v, out_f, *stored_as
        )
        res.volume_after = mesh.signed_volume(out_v, out_f)
    return out_v, out_f, res


def _known_faces(v, f, known_v, known_f):
    """Which faces of ``(v, f)`` are faces of ``(known_v, known_f)``: the same three corner
    positions, bit for bit."""
    if f is known_f:  # the same faces: a face is known while its corners have not moved
        return ~(v != known_v).any(axis=1)[f].any(axis=1)
    corner = mesh.index_in(v, known_v)[f]
    known = (corner >= 0).all(axis=1)
    known[known] = np.isin(_face_keys(corner[known], len(known_v)), _face_keys(known_f, len(known_v)))
    return known


def clean_as_stored(
    vertices: np.ndarray,
    faces: np.ndarray,
    known_vertices: np.ndarray,
    known_faces: np.ndarray,
    matrix: np.ndarray | None = None,
    mm_per_unit: float = 1.0,
    rounds: int = 3,
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """The surface as the scene will store it (:func:`core.mesh.as_stored`), with the crossings
    that appear only once stored removed on the stored coordinates. ``(known_vertices,
    known_faces)``: a surface free of crossings; the faces the two share (bit for bit) are not
    checked against each other, so the check looks only around what changed. Returns ``(vertices
    as stored, faces, crossing pairs removed, clean)``; ``clean``: no crossing involves a face that
    is not a known one (after ``rounds`` removals without that: False)."""
    v, f, removed = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), 0
    for _ in range(rounds):
        stored = mesh.as_stored(v, matrix, mm_per_unit)
        if not crosses_near(stored, f, ~_known_faces(stored, f, known_vertices, known_faces)):
            return stored, f, removed, True
        v, f, res = remove_self_intersections(stored, f, min_piece_volume=0.0, keep_cavities=True)
        removed += res.pairs_before
    return mesh.as_stored(v, matrix, mm_per_unit), f, removed, False


def _remove_zero_area_components(v, f):
    """Drop face components that enclose nothing: |volume| below 1e-6 of the largest component's.
    These are zero-area slivers (also open ones: an importer may have dropped one face of each
    pair) and specks of a few 0.01 mm triangles, as in cartilage_talus_l. Returns ``(f, removed)``."""
    if len(f) == 0:
        return f, 0
    n, label = mesh.face_components(f)
    if n == 1:
        return f, 0
    volume = np.abs(_signed_volumes(v, f, label, n))
    speck = (volume <= 1e-6 * volume.max())[label]
    return f[~speck], int(speck.sum())


def _orient_shells_outward(v, f):
    """Flip whole shells of a closed, consistently oriented surface without intersections so that
    outer shells face outward and cavities (shells nested an odd number of times) inward; a
    surface that is inside out as a whole gets turned. Returns ``(faces, faces flipped)``."""
    n, label = mesh.face_components(f)
    volume = _signed_volumes(v, f, label, n)
    depth = np.zeros(n, dtype=np.int64)
    if n > 1:  # nesting depth: how many other shells enclose a vertex of each shell
        points = v[f[np.unique(label, return_index=True)[1], 0]]
        for j in range(n):
            inside = np.abs(winding_numbers(v, f[label == j], points)) > 0.5
            inside[j] = False
            depth += inside
    wrong = np.where(depth % 2 == 0, volume < 0, volume > 0)[label]
    if not wrong.any():
        return f, 0
    f = f.copy()
    f[wrong] = f[wrong][:, ::-1]
    return f, int(wrong.sum())


def subtract_by_region_growing(
    va: np.ndarray,
    fa: np.ndarray,
    vb: np.ndarray,
    fb: np.ndarray,
    *,
    min_edge: float = DEFAULT["degenerate_min_edge"],
    min_angle_deg: float = DEFAULT["degenerate_min_angle"],
    close_holes: bool = False,
    keep_cavities: bool = True,
    name: str | None = None,
) -> tuple[np.ndarray, np.ndarray, SelfIntersectionResult]:
    """S_a minus S_b (paper 3.6 fallback): merge S_a with S_b's normals inverted, so the merged
    winding number is w_a - w_b, and resolve it as one self-intersecting surface with the seed on
    S_a.  Returns (v, f, result); ``pairs_before`` counts crossing pairs between a and b."""
    va, fa = mesh.as_surface(va, fa, name=name, stage=STAGE)
    vb, fb = mesh.as_surface(vb, fb, name=name, stage=STAGE)
    va, fa, res = _prepare(va, fa, close_holes, name)
    vb, fb, res_b = _prepare(vb, fb, close_holes, name)
    if _inside_out(va, fa):
        fa = fa[:, ::-1].copy()
    if _inside_out(vb, fb):
        fb = fb[:, ::-1].copy()
    res.holes_closed += res_b.holes_closed
    res.faces_reoriented += res_b.faces_reoriented
    res.pairs_before = len(find_intersections_between(va, fa, vb, fb))
    res.volume_before = mesh.signed_volume(va, fa)
    v = np.vstack([va, vb])
    f = np.vstack([fa, fb[:, ::-1] + len(va)])
    mark = np.zeros(len(v), dtype=bool)
    mark[: len(va)] = True
    out_v, out_f = _resolve(v, f, _self_pairs(v, f), res, mark, min_edge, min_angle_deg, name, keep_cavities)
    res.pairs_after = len(_self_pairs(out_v, out_f))
    res.volume_after = mesh.signed_volume(out_v, out_f)
    return out_v, out_f, res
