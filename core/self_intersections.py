"""Self-intersection removal and degenerate triangles (paper 3.5), subtraction fallback (3.6).

The paper adapts Jung et al.'s region growing: start from a seed triangle that is surely on the
valid outside (eq. 5-7), grow over valid triangles, and at an intersection curve cross over onto the
valid continuation, so inverted folds are left out.  Here "valid" is made precise with the
winding number of the input: the output bounds the region where the winding number is positive.

1. Intersecting triangle pairs are found with k-d trees over face bounding spheres (long faces cut
   into pieces, so a fold's 20 mm walls do not meet thousands of faces), integer and plane tests
   that drop most candidates cheaply, and a vectorised Moller-style interval test.
2. The triangles of those pairs are split along the intersection curves (every curve point is keyed
   by what made it: an edge crossing a face, or three faces meeting), so neighbouring splits agree
   exactly and the split mesh is conforming; each split face is re-triangulated with an exact
   constrained Delaunay triangulation in its own parameter space (:mod:`core.cdt`, the same
   triangles CGAL's ``Constrained_Delaunay_triangulation_2`` gives, in pure Python).
3. The split mesh falls apart into patches bounded by the curves.  One generalised winding number
   per patch tells on which side of it the input's inside lies; patches with winding 0 in front and
   1 behind bound the positive-winding region and are valid.
4. Region growing from the paper's seed over valid patches gathers the shell(s).

Configurations that are not in general position (coplanar overlaps, a vertex exactly on another
triangle, curves through vertices) are resolved by moving the vertices involved by ~1e-5 of an
edge length and trying again; everything away from the intersections keeps its exact positions.
"""
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from . import mesh
from .cdt import ConstraintsCross, OutsideTriangle, triangulate
from .repair import RepairResult, repair_surface
from .errors import SinewError
from .parameters import defaults

STAGE = "self_intersections"
DEFAULT = defaults()
_MAX_ROUNDS = 12          # perturbation rounds before giving up on a degenerate configuration
_PERTURB = 1e-5           # perturbation, as a fraction of the median edge length
_GENERIC = 1e-3           # "too close to call" band, as a fraction of the perturbation


# ----------------------------------------------------------------------------------------------
# result records


@dataclass
class DegenerateResult:
    edges_collapsed: int = 0
    short_edges_left: int = 0       # shorter than min_edge but collapsing would break the surface
    edges_flipped: int = 0
    needles_left: int = 0
    duplicate_faces_removed: int = 0
    opposite_faces_removed: int = 0
    sliver_faces_removed: int = 0   # faces of components enclosing no volume (slivers, specks)
    faces_before: int = 0
    faces_after: int = 0

    def as_dict(self):
        return asdict(self)


@dataclass
class SelfIntersectionResult:
    pairs_before: int = 0
    pairs_after: int = 0
    faces_removed: int = 0          # input faces with no part in the output
    faces_split: int = 0            # input faces cut along an intersection curve
    faces_reoriented: int = 0       # faces flipped to make the input consistently oriented
    holes_closed: int = 0
    patches: int = 0                # pieces between intersection curves
    patches_kept: int = 0
    shells: int = 0                 # closed components of the output
    cavities_filled: int = 0        # inner shells (winding-0 pockets) left out
    cavity_volume: float = 0.0      # mm^3 they enclosed
    seed_face: int = -1             # seed triangle (index into the input faces)
    perturbed_vertices: int = 0     # vertices moved ~1e-5 edge lengths to reach general position
    volume_before: float = 0.0
    volume_after: float = 0.0
    degenerate: DegenerateResult = field(default_factory=DegenerateResult)
    repair: RepairResult = field(default_factory=RepairResult)  # split, holes, pieces

    def as_dict(self):
        d = asdict(self)
        d["degenerate"] = self.degenerate.as_dict()
        d["repair"] = self.repair.as_dict()
        return d


class _NotGeneric(Exception):
    """Internal: the faces given are in a degenerate configuration; perturb them and retry."""

    def __init__(self, faces):
        super().__init__("degenerate configuration")
        self.faces = np.unique(np.asarray(faces, dtype=np.int64))


# ----------------------------------------------------------------------------------------------
# detection


def _planes(normal, corner):
    """Unit normals (zero for zero-area faces) and plane offsets from area normals and one corner
    per face."""
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    unit = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    return unit, np.einsum("ij,ij->i", unit, corner)


def _face_frames(v, f):
    return _planes(mesh.face_normals(v, f, unit=False), v[f[:, 0]])


def _scale(v):
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) or 1.0


def _spheres(tri):
    """Bounding sphere per triangle (k, 3, 3): the centroid and its largest vertex distance."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    centre = (a + b + c) / 3.0
    r2 = np.maximum(np.maximum(((a - centre) ** 2).sum(axis=1), ((b - centre) ** 2).sum(axis=1)),
                    ((c - centre) ** 2).sum(axis=1))
    return centre, np.sqrt(r2)


def _reach(*radii):
    """The sphere radius most faces stay under: 2 x reach is the one fixed k-d tree query radius
    (candidates grow with its square); larger faces are cut into pieces."""
    both = np.concatenate(radii)
    return min(float(np.quantile(both, 0.99)), 1.5 * float(np.median(both)))


def _pieces(tri, owner, limit):
    """Cut triangles at the midpoint of their longest edge until every piece's bounding sphere is
    under ``limit``: (centres, radii, owner face) of the pieces.

    A long sliver (a fold's wall can be 20 mm by 1 mm) is badly bounded by one sphere, which
    then meets thousands of faces; its pieces meet only what is near the sliver itself."""
    centres, radii, owners = [], [], []
    while len(tri):
        c, r = _spheres(tri)
        done = r <= limit
        centres.append(c[done])
        radii.append(r[done])
        owners.append(owner[done])
        tri, owner = tri[~done], owner[~done]
        if len(tri):
            edge = tri[:, [1, 2, 0]] - tri                     # edge k runs from vertex k to k + 1
            k = np.einsum("kij,kij->ki", edge, edge).argmax(axis=1)
            rows = np.arange(len(tri))
            a, b, o = tri[rows, k], tri[rows, (k + 1) % 3], tri[rows, (k + 2) % 3]
            m = 0.5 * (a + b)
            tri = np.concatenate([np.stack([a, m, o], axis=1), np.stack([m, b, o], axis=1)])
            owner = np.concatenate([owner, owner])
    return np.concatenate(centres), np.concatenate(radii), np.concatenate(owners)


def _by_size(centre, radius, owner, reach, top=None):
    """Spheres binned by radius into levels k (radii up to reach * 2^k, k >= 1, at most ``top``):
    ``[(k-d tree, radii, owner faces, largest radius)]``; two levels are queried at the sum of
    their largest radii, so a few large spheres do not widen the query of the many small ones."""
    level = np.maximum(np.ceil(np.log2(radius / reach)), 1)
    if top is not None:
        level = np.minimum(level, top)
    levels = []
    for k in np.unique(level):
        at = np.flatnonzero(level == k)
        levels.append((cKDTree(centre[at], balanced_tree=False, compact_nodes=False), radius[at], owner[at],
                       float(radius[at].max())))
    return levels


def _overlapping(level_a, level_b=None):
    """Pairs of owner faces (repeated) whose spheres overlap, between two levels or within one."""
    tree_a, radius_a, owner_a, reach_a = level_a
    if level_b is None:
        p = tree_a.query_pairs(2.0 * reach_a, output_type="ndarray")
        d = tree_a.data[p[:, 0]] - tree_a.data[p[:, 1]]
        s = radius_a[p[:, 0]] + radius_a[p[:, 1]]
        return owner_a[p[np.einsum("ij,ij->i", d, d) <= s * s]]
    tree_b, radius_b, owner_b, reach_b = level_b
    q = tree_a.sparse_distance_matrix(tree_b, reach_a + reach_b, output_type="ndarray")
    q = q[q["v"] <= radius_a[q["i"]] + radius_b[q["j"]]]
    return np.stack([owner_a[q["i"]], owner_b[q["j"]]], axis=1)


class _SphereSet:
    """The faces of one surface as spheres in k-d trees. Faces up to ``reach`` are one level.
    Larger ones meet those as pieces (:func:`_pieces`): a long sliver's one sphere would meet
    thousands of faces, its pieces only what is near it. Among themselves the large faces are
    few (about 1 %) and meet whole: pieces of a fold's wall against each other made 20x the pairs."""
    PIECE_LEVELS = 3   # pieces up to 8 x reach: the fastest of 1-4 levels on a folded 109k-face muscle

    def __init__(self, tri, centre, radius, reach):
        self.small = np.flatnonzero(radius <= reach)
        self.tree = cKDTree(centre[self.small], balanced_tree=False, compact_nodes=False)
        self.small_level = (self.tree, radius[self.small], self.small, reach)
        big = np.flatnonzero(radius > reach)
        self.pieces, self.big = [], []
        if len(big):
            c, r, owner = _pieces(tri[big], big, reach * 2.0 ** self.PIECE_LEVELS)
            self.pieces = _by_size(c, r, owner, reach, self.PIECE_LEVELS)
            self.big = _by_size(centre[big], radius[big], big, reach)

    def near(self, other):
        """Pairs (face here, face of other) whose spheres overlap, maybe repeated; with itself,
        the pairs among the small faces are left to the caller (they are most of them, and
        cheaper to test for shared vertices first)."""
        found = [] if other is self else [_overlapping(self.small_level, other.small_level)]
        found += [_overlapping(piece, other.small_level) for piece in self.pieces]
        if other is not self:
            found += [_overlapping(self.small_level, piece) for piece in other.pieces]
        for a, level_a in enumerate(self.big):
            for b, level_b in enumerate(other.big):
                if other is self and b < a:
                    continue
                found.append(_overlapping(level_a, None if other is self and a == b else level_b))
        return found


def _unique_pairs(parts, n, *, ordered):
    """One copy of each pair (pieces of one face find the same partner many times); ``ordered``
    (a surface with itself): (i, j) and (j, i) are one pair, given as i < j, and (i, i) is none."""
    p = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
    if ordered:
        p = np.sort(p, axis=1)
        p = p[p[:, 0] != p[:, 1]]
    key = np.unique(p[:, 0].astype(np.int64) * n + p[:, 1])
    return np.stack([key // n, key % n], axis=1)


def _shares_vertex(columns, pairs):
    """Per pair of faces: do they have a vertex index in common? ``columns``: the three vertex
    columns of the faces as separate contiguous arrays (gathering from them is twice as fast
    as gathering rows, and this runs on a million pairs)."""
    i, j = pairs[:, 0], pairs[:, 1]
    b0, b1, b2 = (c[j] for c in columns)
    share = np.zeros(len(pairs), dtype=bool)
    for c in columns:
        a = c[i]
        share |= (a == b0) | (a == b1) | (a == b2)
    return share


def _reach_planes(ca, ra, na, oa, cb, rb, nb, ob, pairs, tol):
    """Per pair: does each face's sphere reach the other face's plane? Both must, to intersect;
    a cheap cut for pairs with long faces, whose spheres bound them badly (3x fewer on a fold)."""
    i, j = pairs[:, 0], pairs[:, 1]
    return ((np.abs(np.einsum("ij,ij->i", na[i], cb[j]) - oa[i]) <= rb[j] + tol)
            & (np.abs(np.einsum("ij,ij->i", nb[j], ca[i]) - ob[j]) <= ra[i] + tol))


def _interval(d, p):
    """Interval, along the line of two planes, of the part of a triangle on the other plane.

    d: (k, 3) signed distances of the vertices to the other plane, p: (k, 3) their projections on
    the line.  Crossing edges give interpolated points, vertices on the plane give themselves.
    """
    dn, pn = np.roll(d, -1, axis=1), np.roll(p, -1, axis=1)
    crossing = d * dn < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = p + (pn - p) * (d / np.where(crossing, d - dn, 1.0))
    on = d == 0
    lo = np.minimum(np.where(crossing, t, np.inf).min(axis=1), np.where(on, p, np.inf).min(axis=1))
    hi = np.maximum(np.where(crossing, t, -np.inf).max(axis=1), np.where(on, p, -np.inf).max(axis=1))
    return lo, hi


def _coplanar_overlap(tri_a, tri_b, normal, tol):
    """Do coplanar triangles overlap in more than a point or an edge? Separating axes in 2D."""
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(normal, u)
    a2 = np.stack([np.einsum("kij,kj->ki", tri_a, u), np.einsum("kij,kj->ki", tri_a, w)], axis=2)
    b2 = np.stack([np.einsum("kij,kj->ki", tri_b, u), np.einsum("kij,kj->ki", tri_b, w)], axis=2)
    separated = np.zeros(len(tri_a), dtype=bool)
    for tri in (a2, b2):
        edge = np.roll(tri, -1, axis=1) - tri
        axes = np.stack([-edge[:, :, 1], edge[:, :, 0]], axis=2)
        axes /= np.maximum(np.linalg.norm(axes, axis=2, keepdims=True), 1e-300)
        for k in range(3):
            pa = np.einsum("kij,kj->ki", a2, axes[:, k])
            pb = np.einsum("kij,kj->ki", b2, axes[:, k])
            separated |= (pa.max(axis=1) <= pb.min(axis=1) + tol) | (pb.max(axis=1) <= pa.min(axis=1) + tol)
    return ~separated


def _triangles_intersect(tri_a, fa, na, oa, tri_b, fb, nb, ob, pairs, tol, same_mesh):
    """Vectorised triangle-triangle test over candidate pairs (Moller's interval method).

    Pairs meeting only in shared vertices or a shared edge do not count: vertices shared by index
    (same mesh) are put exactly on both planes, so they give a zero-length overlap.
    """
    result = np.zeros(len(pairs), dtype=bool)
    # cheap screen first: b must straddle (or lie in) the plane of a; distances within tol of a
    # plane are zero, which also covers shared vertices up to rounding
    d_b = np.einsum("kij,kj->ki", tri_b[pairs[:, 1]], na[pairs[:, 0]]) - oa[pairs[:, 0]][:, None]
    d_b[np.abs(d_b) <= tol] = 0.0
    keep = (d_b > 0).any(axis=1) & (d_b < 0).any(axis=1) | (d_b == 0).all(axis=1)
    sub = np.flatnonzero(keep)
    i, j = pairs[sub, 0], pairs[sub, 1]
    ta, tb = tri_a[i], tri_b[j]
    d_b = d_b[sub]
    d_a = np.einsum("kij,kj->ki", ta, nb[j]) - ob[j][:, None]
    d_a[np.abs(d_a) <= tol] = 0.0
    if same_mesh:
        shared = fa[i][:, :, None] == fb[j][:, None, :]
        d_a[shared.any(axis=2)] = 0.0
        d_b[shared.any(axis=1)] = 0.0
    coplanar = (d_b == 0).all(axis=1) | (d_a == 0).all(axis=1)
    straddle = (((d_b > 0).any(axis=1) & (d_b < 0).any(axis=1))
                & ((d_a > 0).any(axis=1) & (d_a < 0).any(axis=1)))
    k = np.flatnonzero(straddle & ~coplanar)
    if len(k):
        line = np.cross(na[i[k]], nb[j[k]])
        length = np.linalg.norm(line, axis=1)
        ok = length > 1e-12
        line = line / np.where(ok, length, 1.0)[:, None]
        lo_a, hi_a = _interval(d_a[k], np.einsum("kij,kj->ki", ta[k], line))
        lo_b, hi_b = _interval(d_b[k], np.einsum("kij,kj->ki", tb[k], line))
        result[sub[k]] = ok & (np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b) > tol)
    # a zero-area face has no plane of its own (its normal is zero, so everything seems to lie
    # in it): it bounds nothing and crosses nothing; degenerate cleanup removes it
    k = np.flatnonzero(coplanar & na[i].any(axis=1) & nb[j].any(axis=1))
    if len(k):
        result[sub[k]] = _coplanar_overlap(ta[k], tb[k], na[i[k]], tol)
    return result


def _simple_stars(f, tri, normal, n_vertices):
    """Per vertex: do its faces project one-to-one onto the plane across its normal?

    Such a star is a height field, so no two of its faces can cross; neighbour pairs sharing a
    vertex need a test only around vertices where this fails (folds, sharp cones).
    """
    p = f.ravel()
    area_n = np.repeat(normal, 3, axis=0)
    vn = np.stack([np.bincount(p, weights=area_n[:, k], minlength=n_vertices) for k in range(3)], axis=1)
    length = np.sqrt(np.einsum("ij,ij->i", vn, vn))
    vn /= np.where(length > 0, length, 1.0)[:, None]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    u0, u1, u2 = b - a, c - b, a - c
    na, nb, nc = vn[f[:, 0]], vn[f[:, 1]], vn[f[:, 2]]

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)
    # each corner's angle projected across its vertex normal n, without projecting: the two edges
    # e1, e2 from the corner give (e1 x e2).n, and e1 x e2 is the face normal at every corner,
    # and e1.e2 - (e1.n)(e2.n); at corner a e1 = u0, e2 = -u2, at b u1, -u0, at c u2, -u1
    x = np.stack([dot(u0, na) * dot(u2, na) - dot(u0, u2),
                  dot(u1, nb) * dot(u0, nb) - dot(u1, u0),
                  dot(u2, nc) * dot(u1, nc) - dot(u2, u1)], axis=1)
    y = np.stack([dot(normal, na), dot(normal, nb), dot(normal, nc)], axis=1)
    angle = np.arctan2(y, x).ravel()
    turning = np.bincount(p, weights=angle, minlength=n_vertices)
    positive = np.bincount(p, weights=angle <= 1e-9, minlength=n_vertices) == 0
    return positive & (np.abs(turning - 2 * np.pi) < 1e-6)


def _pairs_around(f, marked):
    """Pairs (i < j, maybe repeated) of faces meeting at a marked vertex."""
    corner_vertex = f.ravel()
    corners = np.flatnonzero(marked[corner_vertex])
    corners = corners[np.argsort(corner_vertex[corners], kind="stable")]
    vertex, face = corner_vertex[corners], corners // 3
    start = np.flatnonzero(np.r_[True, vertex[1:] != vertex[:-1]])
    size = np.diff(np.r_[start, len(vertex)])
    position = np.arange(len(vertex))
    partners = np.repeat(start + size, size) - position - 1     # the later faces of the same vertex
    a = np.repeat(position, partners)
    b = a + 1 + np.arange(len(a)) - np.repeat(np.cumsum(partners) - partners, partners)
    return np.sort(np.stack([face[a], face[b]], axis=1), axis=1)


_SPLIT_FACES = 20000   # below this the ordinary faces are not split between two threads


def _usable_cpus():
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class _Now:
    """A stand-in for a thread pool on one CPU, where threads only add switching: runs each
    task at once."""

    class _Done:
        def __init__(self, value):
            self.value = value

        def result(self):
            return self.value

    def submit(self, function, *args):
        return self._Done(function(*args))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _self_pairs(v, f):
    """Intersecting face pairs of one surface (unsorted), on two threads when two CPUs are free
    (the k-d tree queries and numpy's gathers release the GIL; Blender's BVHTree.overlap uses
    every core too): the ordinary faces' candidates in two spatial halves, planes and stars,
    and the large faces meanwhile. 1.6-1.8x on 2 cores."""
    tri = v[f]
    columns = [np.ascontiguousarray(f[:, k], dtype=np.int32) for k in range(3)]
    tol = 1e-10 * _scale(v)

    def spheres_and_trees():
        centre, radius = _spheres(tri)
        reach = _reach(radius)
        return centre, radius, reach, _SphereSet(tri, centre, radius, reach)

    def planes_and_stars():
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        unit_n, o = _planes(normal, tri[:, 0])
        # neighbours sharing a vertex can cross only around a vertex whose star is not simple
        around = _pairs_around(f, ~_simple_stars(f, tri, normal, len(v)))
        return unit_n, o, _unique_pairs([around], len(f), ordered=True)

    def checked(pairs, centre, radius):
        # most candidates are neighbours sharing a vertex, so that (integer) test goes first and
        # the sphere test after it
        pairs = pairs[~_shares_vertex(columns, pairs)]
        d = centre[pairs[:, 0]] - centre[pairs[:, 1]]
        reach_sum = radius[pairs[:, 0]] + radius[pairs[:, 1]]
        return pairs[np.einsum("ij,ij->i", d, d) <= reach_sum * reach_sum]

    def among(faces, centre, radius, reach):
        tree = cKDTree(centre[faces], balanced_tree=False, compact_nodes=False)
        return checked(faces[tree.query_pairs(2.0 * reach, output_type="ndarray")], centre, radius)

    two = _usable_cpus() >= 2
    with ThreadPoolExecutor(max_workers=2) if two else _Now() as pool:
        planes = pool.submit(planes_and_stars)
        centre, radius, reach, spheres = spheres_and_trees()
        small = spheres.small
        if not two or len(small) < _SPLIT_FACES:
            halves, parts = [pool.submit(among, small, centre, radius, reach)], []
        else:
            # the ordinary faces in two halves across their longest extent, one thread each,
            # and the pairs across the cut here
            axis = int(np.argmax(np.ptp(centre[small], axis=0)))
            x = centre[small, axis]
            cut = float(np.median(x))
            halves = [pool.submit(among, small[x <= cut], centre, radius, reach),
                      pool.submit(among, small[x > cut], centre, radius, reach)]
            left, right = small[(x <= cut) & (x > cut - 2 * reach)], small[(x > cut) & (x <= cut + 2 * reach)]
            across = cKDTree(centre[left]).sparse_distance_matrix(cKDTree(centre[right]), 2.0 * reach,
                                                                output_type="ndarray")
            pairs = np.sort(np.stack([left[across["i"]], right[across["j"]]], axis=1), axis=1)
            parts = [checked(pairs, centre, radius)]
        with_big = spheres.near(spheres)
        unit_n, o, around = planes.result()
        parts.append(around)
        if with_big:
            pairs = _unique_pairs(with_big, len(f), ordered=True)
            pairs = pairs[_reach_planes(centre, radius, unit_n, o, centre, radius, unit_n, o, pairs, tol)]
            parts.append(pairs[~_shares_vertex(columns, pairs)])
        parts += [half.result() for half in halves]
    pairs = np.concatenate(parts)
    return pairs[_triangles_intersect(tri, f, unit_n, o, tri, f, unit_n, o, pairs, tol, same_mesh=True)]


def find_self_intersections(vertices, faces):
    """Intersecting face pairs (k, 2), i < j, sorted; pairs that only share a vertex or an edge
    are excluded, coplanar overlaps and crossing neighbours are included."""
    v, f = mesh.as_surface(vertices, faces, stage=STAGE)
    pairs = _self_pairs(v, f)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def find_intersections_between(va, fa, vb, fb):
    """Intersecting pairs (k, 2) of (face of a, face of b) between two surfaces."""
    va, fa = mesh.as_surface(va, fa, stage=STAGE)
    vb, fb = mesh.as_surface(vb, fb, stage=STAGE)
    tri_a, tri_b = va[fa], vb[fb]
    (ca, ra), (cb, rb) = _spheres(tri_a), _spheres(tri_b)
    reach = _reach(ra, rb)
    near = _SphereSet(tri_a, ca, ra, reach).near(_SphereSet(tri_b, cb, rb, reach))
    pairs = _unique_pairs(near, len(fb), ordered=False)
    tol = 1e-10 * max(_scale(va), _scale(vb))
    na, oa = _face_frames(va, fa)
    nb, ob = _face_frames(vb, fb)
    pairs = pairs[_reach_planes(ca, ra, na, oa, cb, rb, nb, ob, pairs, tol)]
    pairs = pairs[_triangles_intersect(tri_a, fa, na, oa, tri_b, fb, nb, ob, pairs, tol, same_mesh=False)]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


# ----------------------------------------------------------------------------------------------
# degenerate triangles


def _topology(f):
    """(closed, oriented, components) of a triangle surface."""
    topo = mesh.topology(f)
    return topo.closed, topo.oriented, topo.components


def _remove_duplicate_faces(f):
    """Drop repeated faces (keep one) and pairs of opposite faces (both: they bound no volume)."""
    key = np.sort(f, axis=1)
    n = int(f.max()) + 1
    flat = (key[:, 0] * n + key[:, 1]) * n + key[:, 2] if n < 2 ** 20 else key
    _, first, inverse, counts = np.unique(flat, axis=0 if flat.ndim == 2 else None,
                                          return_index=True, return_inverse=True,
                                          return_counts=True)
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


def _angles(v, f):
    """Interior angles (m, 3) in degrees, angle k at vertex k."""
    e_next = v[np.roll(f, -1, axis=1)] - v[f]
    e_prev = v[np.roll(f, 1, axis=1)] - v[f]
    cross = np.linalg.norm(np.cross(e_next, e_prev), axis=2)
    dot = np.einsum("kij,kij->ki", e_next, e_prev)
    return np.degrees(np.arctan2(cross, dot))


def _collapse_round(v, f, min_edge, region):
    """One round of simultaneous, independent short-edge collapses. Returns (v, f, done, left)."""
    edges, _ = mesh.unique_edges(f)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    short = length < min_edge
    if region is not None:
        short &= region[edges[:, 0]] & region[edges[:, 1]]
    cand = np.flatnonzero(short)
    if len(cand) == 0:
        return v, f, 0, 0
    n = len(v)
    adj = mesh.vertex_adjacency_matrix(f, n).tocsr()
    # link condition: an edge of a closed manifold may collapse iff its ends share exactly two
    # neighbours (otherwise the surface pinches)
    a, b = edges[cand, 0], edges[cand, 1]
    common = np.asarray(adj[a].multiply(adj[b]).sum(axis=1)).ravel()
    cand = cand[common == 2]
    left = int(short.sum()) - len(cand)
    rejected = np.zeros(len(edges), dtype=bool)
    ei, ej = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    for _ in range(20):
        live = cand[~rejected[cand]]
        if len(live) == 0:
            return v, f, 0, left + len(cand)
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
        return new_v, f, len(chosen), left
    return v, f, 0, left + len(cand)


def _flip_round(v, f, min_angle_deg, region):
    """Flip the longest edge of triangles with an angle below min_angle_deg. Returns (f, flips, left)."""
    ang = _angles(v, f)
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
    convex = ((np.einsum("ij,ij->i", mesh.face_normals(v, new_k, unit=False), ref) > 0)
              & (np.einsum("ij,ij->i", mesh.face_normals(v, new_m, unit=False), ref) > 0))
    old_min = np.minimum(ang[k].min(axis=1), _angles(v, f[mate]).min(axis=1))
    new_min = np.minimum(_angles(v, new_k).min(axis=1), _angles(v, new_m).min(axis=1))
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


def clean_degenerate(vertices, faces, min_edge=0.5, min_angle_deg=0.01, *, region=None):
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
    for _ in range(64):
        v, f, done, left = _collapse_round(v, f, min_edge, region)
        res.edges_collapsed += done
        res.short_edges_left = left
        if done == 0:
            break
        f, dup, opp = _remove_duplicate_faces(f)
        res.duplicate_faces_removed += dup
        res.opposite_faces_removed += opp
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


# ----------------------------------------------------------------------------------------------
# preparing the input: holes, orientation


def _prepare(v, f, close_holes, name, min_piece_volume=0.0, cut_flatness=DEFAULT["cut_flatness"],
             cut_min_area=DEFAULT["cut_min_area"]):
    """Closed, edge-manifold, consistently and outward oriented (core.repair); else SinewError."""
    res = SelfIntersectionResult()
    v, f, res.repair, res.faces_reoriented = repair_surface(
        v, f, close_holes=close_holes, min_piece_volume=min_piece_volume, cut_flatness=cut_flatness,
        cut_min_area=cut_min_area, name=name)
    res.holes_closed = res.repair.holes_closed
    return v, f, res


# ----------------------------------------------------------------------------------------------
# winding numbers, seed


def winding_numbers(vertices, faces, points, *, skip_face=None):
    """Generalised winding number of a triangle surface at points (van Oosterom-Strackee).

    ``skip_face`` (one face index per point, or -1) leaves that face out of the sum for that point.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    q = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri = v[f]
    out = np.empty(len(q))
    chunk = max(1, 300_000 // max(len(f), 1))   # ~50 MB of temporaries per chunk
    for s in range(0, len(q), chunk):
        d = tri[None, :, :, :] - q[s:s + chunk, None, None, :]
        length = np.linalg.norm(d, axis=3)
        a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
        la, lb, lc = length[:, :, 0], length[:, :, 1], length[:, :, 2]
        num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
               + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
        omega = 2.0 * np.arctan2(num, den)
        if skip_face is not None:
            sk = np.asarray(skip_face)[s:s + chunk]
            rows = np.flatnonzero(sk >= 0)
            omega[rows, sk[rows]] = 0.0
        out[s:s + chunk] = omega.sum(axis=1) / (4.0 * np.pi)
    return out


def _inside_out(v, f):
    """True when even the most outward convex-hull vertex normal (eq. 7) points inward.

    The signed volume cannot tell: an inverted fold larger than the valid part makes it negative.
    """
    face = seed_face(v, f)
    u = v[f[face]].mean(axis=0) - v[f].reshape(-1, 3).mean(axis=0)
    return float(np.dot(mesh.face_normals(v, f[face:face + 1])[0], u)) < 0


def seed_face(vertices, faces, candidates=None):
    """Seed triangle (paper eq. 5-7): among convex-hull vertices, the one whose vertex normal
    points most outward from the centre of mass; returns a face around it.

    ``candidates`` (bool per face) restricts the vertices considered to those of these faces.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    use = np.zeros(len(v), dtype=bool)
    use[f[candidates].ravel() if candidates is not None else f.ravel()] = True
    idx = np.flatnonzero(use)
    try:
        hull = idx[ConvexHull(v[idx]).vertices]
    except (QhullError, ValueError):
        hull = idx
    centre = v[idx].mean(axis=0)                                  # eq. 5
    vn = mesh.vertex_normals(v, f)                                # eq. 6
    u = v[hull] - centre
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    k = np.argmax(np.einsum("ij,ij->i", vn[hull], u))
    best = hull[k]                                                # eq. 7
    around = np.flatnonzero((f == best).any(axis=1) & (True if candidates is None else candidates))
    # of the faces around it, the one facing most outward: next to a sharp or curled rim (a
    # smoothed cut, before its cap) a face around the best vertex can face inward
    return int(around[np.argmax(mesh.face_normals(v, f[around]) @ u[k])])


# ----------------------------------------------------------------------------------------------
# splitting along intersection curves


class _Arrangement:
    """Intersection points and curves of a set of intersecting pairs, then the split mesh."""

    def __init__(self, v, f, pairs, gtol):
        self.v, self.f, self.gtol = v, f, gtol
        m = len(f)
        self.m = m
        self.edges, he_edge = mesh.unique_edges(f)
        self.fe = he_edge.reshape(m, 3)
        order = np.argsort(he_edge, kind="stable")
        self.edge_faces = (order // 3).reshape(-1, 2)
        self.n, self.o = _face_frames(v, f)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.corner = np.stack([a, b, c], axis=1)
        inward = np.cross(self.n[:, None, :], np.roll(self.corner, -1, axis=1) - self.corner)
        self.inward = inward / np.maximum(np.linalg.norm(inward, axis=2, keepdims=True), 1e-300)
        self._close_pairs(pairs)

    def _edge_dist(self, faces, points):
        """Signed distances (k, 3) of points to the edge lines of faces, positive inside."""
        return np.einsum("kij,kij->ki", points[:, None, :] - self.corner[faces], self.inward[faces])

    def _test_keys(self, keys):
        """Which (edge, face) keys are proper crossings; raises _NotGeneric near degeneracy."""
        m, v, f, g = self.m, self.v, self.f, self.gtol
        e, face = keys // m, keys % m
        ia, ib = self.edges[e, 0], self.edges[e, 1]
        a, b = v[ia], v[ib]
        da = np.einsum("ij,ij->i", a, self.n[face]) - self.o[face]
        db = np.einsum("ij,ij->i", b, self.n[face]) - self.o[face]
        a_on = (f[face] == ia[:, None]).any(axis=1)
        b_on = (f[face] == ib[:, None]).any(axis=1)
        da[a_on] = 0.0
        db[b_on] = 0.0
        crossing = da * db < 0
        t = np.where(crossing, da / np.where(crossing, da - db, 1.0), 0.0)
        x = a + (b - a) * t[:, None]
        dist = self._edge_dist(face, x).min(axis=1)
        bad = crossing & (np.abs(dist) <= g) | crossing & ((np.abs(da) <= g) | (np.abs(db) <= g))
        for end, d_end, on in ((a, da, a_on), (b, db, b_on)):
            near = ~on & (np.abs(d_end) <= g)
            if near.any():
                bad |= near & (self._edge_dist(face, end).min(axis=1) > -g)
        if bad.any():
            e_bad = e[bad]
            raise _NotGeneric(np.concatenate([face[bad], self.edge_faces[e_bad].ravel()]))
        hit = crossing & (dist > g)
        return hit, x, t

    def _pair_keys(self, pairs):
        m = self.m
        a, b = pairs[:, 0], pairs[:, 1]
        return np.concatenate([self.fe[a] * m + b[:, None], self.fe[b] * m + a[:, None]], axis=1)

    def _close_pairs(self, pairs):
        """Grow the pair set until every true crossing's faces are paired with the crossed face."""
        m = self.m
        pair_set = np.unique(np.sort(pairs, axis=1)[:, 0] * m + np.sort(pairs, axis=1)[:, 1])
        for _ in range(50):
            pairs = np.stack([pair_set // m, pair_set % m], axis=1)
            keys = np.unique(self._pair_keys(pairs).ravel())
            hit, x, t = self._test_keys(keys)
            true_keys = keys[hit]
            e, face = true_keys // m, true_keys % m
            more = np.concatenate([np.stack([self.edge_faces[e, 0], face], axis=1),
                                   np.stack([self.edge_faces[e, 1], face], axis=1)])
            more = np.sort(more, axis=1)
            grown = np.union1d(pair_set, more[:, 0] * m + more[:, 1])
            if len(grown) == len(pair_set):
                break
            pair_set = grown
        else:
            raise _NotGeneric(pairs.ravel())
        self.keys, self.key_point, self.key_t = true_keys, x[hit], t[hit]
        # endpoints of every pair's segment
        pk = self._pair_keys(pairs)
        pos = np.searchsorted(true_keys, pk)
        pos = np.minimum(pos, max(len(true_keys) - 1, 0))
        found = (true_keys[pos] == pk) if len(true_keys) else np.zeros(pk.shape, dtype=bool)
        count = found.sum(axis=1)
        shared = (self.f[pairs[:, 0]][:, :, None] == self.f[pairs[:, 1]][:, None, :])
        n_shared = shared.any(axis=2).sum(axis=1)
        segment = ((count == 2) & (n_shared == 0)) | ((count == 1) & (n_shared == 1))
        empty = (count == 0)
        if (~segment & ~empty).any():
            raise _NotGeneric(pairs[~segment & ~empty].ravel())
        n_v = len(self.v)
        pid = n_v + pos                                  # point id of key endpoints
        ends = np.full((len(pairs), 2), -1, dtype=np.int64)
        sel = np.flatnonzero(segment)
        for r in sel.tolist():
            ids = pid[r][found[r]].tolist()
            if len(ids) == 1:                            # crossing neighbours: starts at the shared vertex
                fa = self.f[pairs[r, 0]]
                ids.insert(0, int(fa[shared[r].any(axis=1)][0]))
            ends[r] = ids
        self.pairs, self.ends = pairs[sel], ends[sel]

    def _triple_points(self):
        """Points where three mutually intersecting faces meet (on all three segments)."""
        partners = {}
        for a, b in self.pairs.tolist():
            partners.setdefault(a, set()).add(b)
            partners.setdefault(b, set()).add(a)
        triples = []
        for a, b in self.pairs.tolist():
            for c in partners[a] & partners[b]:
                if c > b:
                    triples.append((a, b, c))
        if not triples:
            return np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3))
        tri = np.asarray(triples, dtype=np.int64)
        normals = self.n[tri]
        det = np.linalg.det(normals)
        if (np.abs(det) < 1e-9).any():
            raise _NotGeneric(tri[np.abs(det) < 1e-9].ravel())
        p = np.linalg.solve(normals, self.o[tri][:, :, None])[:, :, 0]
        dist = np.stack([self._edge_dist(tri[:, k], p).min(axis=1) for k in range(3)], axis=1)
        if (np.abs(dist) <= self.gtol).any():
            raise _NotGeneric(tri[(np.abs(dist) <= self.gtol).any(axis=1)].ravel())
        inside = (dist > self.gtol).all(axis=1)
        return tri[inside], p[inside]

    def split(self):
        """Split mesh: (vertices, faces, parent face of each face, input faces that were split)."""
        v, f, m = self.v, self.f, self.m
        triples, triple_p = self._triple_points()
        n_v, n_k = len(v), len(self.keys)
        points = np.vstack([v, self.key_point, triple_p])
        # polylines: segment endpoints plus the triple points on them, in order along the segment
        on_segment = {}
        for t, (a, b, c) in enumerate(triples.tolist()):
            for pair in ((a, b), (a, c), (b, c)):
                on_segment.setdefault(pair, []).append(n_v + n_k + t)
        polylines = {}
        for (a, b), (e0, e1) in zip(self.pairs.tolist(), self.ends.tolist()):
            inner = on_segment.get((a, b), [])
            if inner:
                direction = points[e1] - points[e0]
                inner = sorted(inner, key=lambda q: float(np.dot(points[q] - points[e0], direction)))
            polylines[(a, b)] = [e0] + inner + [e1]
        # which faces to split, and what lies on them
        split_faces = np.unique(self.pairs.ravel())
        boundary = {}                       # face -> list of (local edge, param along local edge, id)
        key_e, key_face = self.keys // m, self.keys % m
        for idx, (e, t) in enumerate(zip(key_e.tolist(), self.key_t.tolist())):
            for face in self.edge_faces[e].tolist():
                local = int(np.flatnonzero(self.fe[face] == e)[0])
                forward = f[face, local] == self.edges[e, 0]
                boundary.setdefault(face, []).append((local, t if forward else 1.0 - t, n_v + idx))
        interior = {}
        for idx, face in enumerate(key_face.tolist()):
            interior.setdefault(face, []).append(n_v + idx)
        for t, tri in enumerate(triples.tolist()):
            for face in tri:
                interior.setdefault(face, []).append(n_v + n_k + t)
        lines_of = {}
        for pair, line in polylines.items():
            for face in pair:
                lines_of.setdefault(face, []).append(line)
        new_faces, parents = [], []
        for face in split_faces.tolist():
            c0, c1, c2 = self.corner[face]
            ids = f[face].tolist()
            uv = {ids[0]: (0.0, 0.0), ids[1]: (1.0, 0.0), ids[2]: (0.0, 1.0)}
            along = {0: [], 1: [], 2: []}
            for local, tau, pid in boundary.get(face, []):
                along[local].append((tau, pid))
                if local == 0:
                    uv[pid] = (tau, 0.0)
                elif local == 2:
                    uv[pid] = (0.0, 1.0 - tau)
                elif tau >= 0.5:               # x + y == 1 exactly (Sterbenz)
                    uv[pid] = (1.0 - tau, tau)
                else:
                    x = 1.0 - tau
                    uv[pid] = (x, 1.0 - x)
            inner = interior.get(face, [])
            if inner:
                basis = np.stack([c1 - c0, c2 - c0], axis=1)
                st = np.linalg.lstsq(basis, (points[inner] - c0).T, rcond=None)[0].T
                for pid, (s, t) in zip(inner, st.tolist()):
                    uv[pid] = (s, t)
            if len(set(uv.values())) != len(uv):
                raise _NotGeneric([face])
            order = list(uv)                   # the corners first, counter-clockwise
            local_id = {pid: k for k, pid in enumerate(order)}
            segments = []
            for local in range(3):
                chain = [ids[local]] + [p for _, p in sorted(along[local])] + [ids[(local + 1) % 3]]
                segments += [(local_id[p], local_id[q]) for p, q in zip(chain[:-1], chain[1:])]
            for line in lines_of.get(face, []):
                segments += [(local_id[p], local_id[q]) for p, q in zip(line[:-1], line[1:])]
            try:
                triangles = triangulate([uv[pid] for pid in order], segments)
            except (ConstraintsCross, OutsideTriangle):    # curves crossing where no curve point
                raise _NotGeneric([face]) from None         # was computed, or a point off the face
            new_faces += [[order[a], order[b], order[c]] for a, b, c in triangles]
            parents += [face] * len(triangles)
        keep = np.ones(m, dtype=bool)
        keep[split_faces] = False
        out_f = np.vstack([f[keep], np.asarray(new_faces, dtype=np.int64).reshape(-1, 3)])
        parent = np.concatenate([np.flatnonzero(keep), np.asarray(parents, dtype=np.int64)])
        return points, out_f, parent, split_faces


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
    quality = area / np.maximum(perimeter ** 2, 1e-300)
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
    return np.bincount(label, weights=np.einsum("ij,ij->i", a, np.cross(b, d)) / 6.0,
                       minlength=n_label)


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
        if len(pairs) == 0:      # cleaning or perturbation removed them; still classify shells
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
        raise SinewError("could not bring the intersections into general position", obj=name,
                         stage=STAGE)
    res.faces_split = len(split_faces)
    n_patch, label = _patches(split_f)
    rep = _representatives(points, split_f, label, n_patch)
    centroid = points[split_f[rep]].mean(axis=1)
    # the centroid lies on its parent face only; without that face the winding number there is
    # the mean of the values in front and behind, i.e. (front + 0.5)
    w = winding_numbers(v, f, centroid, skip_face=parent[rep]) - 0.5
    w_front = np.rint(w)
    if (np.abs(w - w_front) > 0.05).any():
        raise SinewError("winding numbers are not integral: the surface is not closed and oriented",
                         obj=name, stage=STAGE)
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
        raise SinewError("seed triangle is classified inverted: orientation is inconsistent",
                         obj=name, stage=STAGE)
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
        raise SinewError("self-intersection removal produced an open or misoriented surface",
                         obj=name, stage=STAGE)
    res.shells = shells
    return out_v, out_f


def remove_self_intersections(vertices, faces, *, min_edge=0.5, min_angle_deg=0.01,
                              close_holes=DEFAULT["close_holes"],
                              min_piece_volume=DEFAULT["min_piece_volume"],
                              cut_flatness=DEFAULT["cut_flatness"], cut_min_area=DEFAULT["cut_min_area"],
                              keep_cavities=False, name=None):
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
    """
    v, f = mesh.as_surface(vertices, faces, name=name, stage=STAGE)
    # repeated faces make non-manifold edges, and face pairs running opposite ways are the
    # zero-volume sliver shells of real segmentations: neither bounds anything
    f, duplicates, opposite = _remove_duplicate_faces(f)
    # and the rest of such slivers where an importer dropped one of each pair (Blender does)
    f, slivers = _remove_zero_area_components(v, f)
    if len(f) == 0:
        raise SinewError("every face is a duplicate of another one: the surface encloses no volume",
                         obj=name, stage=STAGE)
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
    return out_v, out_f, res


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


def remove_self_intersections_plain(vertices, faces, **options):
    """:func:`remove_self_intersections` with a plain-dict record, for worker processes."""
    v, f, result = remove_self_intersections(vertices, faces, **options)
    record = result.as_dict()
    # the cut caps' rims, for the cut regions' hulls (popped before the record is reported)
    record["cut_rims"] = {c.name: c.rim for c in result.repair.cuts}
    return v, f, record


def subtract_by_region_growing(va, fa, vb, fb, *, min_edge=0.5, min_angle_deg=0.01,
                               close_holes=False, keep_cavities=True, name=None):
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
    mark[:len(va)] = True
    out_v, out_f = _resolve(v, f, _self_pairs(v, f), res, mark, min_edge, min_angle_deg, name,
                            keep_cavities)
    res.pairs_after = len(_self_pairs(out_v, out_f))
    res.volume_after = mesh.signed_volume(out_v, out_f)
    return out_v, out_f, res
