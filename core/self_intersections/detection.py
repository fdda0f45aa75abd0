"""Detection: intersecting triangle pairs (k-d trees over bounding spheres, exact tests)."""

import functools
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from .. import mesh
from .records import STAGE

# ----------------------------------------------------------------------------------------------
# detection


def _planes(normal, corner):
    """Unit normals (zero for zero-area faces) and plane offsets from area normals and one corner
    per face."""
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    unit = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    return unit, np.einsum("ij,ij->i", unit, corner)


def _face_frames(v, f):
    tri = np.take(v, f, axis=0)
    return _planes(mesh.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), tri[:, 0])


def _corner_columns(tri):
    """(3 corners, 3 coordinates, k) contiguous copy of (k, 3, 3) triangles: arithmetic on
    contiguous coordinate rows costs a third of the same on (k, 3) columns."""
    return np.ascontiguousarray(tri.transpose(1, 2, 0))


def _scale(v):
    # per coordinate column: ``max(axis=0)`` on (n, 3) rows costs 50x as much
    lo_hi = [(v[:, c].min(), v[:, c].max()) for c in range(3)]
    return float(np.sqrt(sum((hi - lo) ** 2 for lo, hi in lo_hi))) or 1.0


def _spheres(tri, corners=None):
    """Bounding sphere per triangle (k, 3, 3): the centroid (k, 3) and its largest vertex
    distance; ``corners``: the triangles' :func:`_corner_columns` when already made."""
    t = _corner_columns(tri) if corners is None else corners
    centre = (t[0] + t[1] + t[2]) / 3.0
    r2 = None
    for corner in t:
        d = corner - centre
        d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        r2 = d2 if r2 is None else np.maximum(r2, d2)
    return np.ascontiguousarray(centre.T), np.sqrt(r2)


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
            edge = tri[:, [1, 2, 0]] - tri  # edge k runs from vertex k to k + 1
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
        levels.append(
            (
                cKDTree(centre[at], balanced_tree=False, compact_nodes=False),
                radius[at],
                owner[at],
                float(radius[at].max()),
            )
        )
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
    """The faces of one surface as spheres in k-d trees.

    Faces up to ``reach`` and pieces (:func:`_pieces`) of faces up to twice that, cut to
    ``reach``, are the points of one tree (``points``): a long sliver's one sphere would meet
    thousands of faces, its pieces only what is near it, and a face a little over ``reach`` is
    cut in 2-4 pieces that cost no more than faces. Larger faces (about 1 % on a fold) meet the
    points as pieces up to 4 x reach and each other whole: pieces of a fold's wall against each
    other made 20x the pairs."""

    PIECE_LEVELS = 2  # pieces up to 4 x reach: the fastest of 1-4 levels on a folded 109k-face muscle

    def __init__(self, tri, centre, radius, reach):
        small = radius <= reach
        whole = np.flatnonzero(small)
        medium = np.flatnonzero(~small & (radius <= 2.0 * reach))
        if len(medium):
            c, r, owner = _pieces(tri[medium], medium, reach)
            self.centre = np.concatenate([centre[whole], c])
            self.radius = np.concatenate([radius[whole], r])
            self.owner = np.concatenate([whole, owner])
        else:
            self.centre, self.radius, self.owner = centre[whole], radius[whole], whole
        self.reach = reach
        large = np.flatnonzero(radius > 2.0 * reach)
        self.pieces, self.large = [], []
        if len(large):
            c, r, owner = _pieces(tri[large], large, reach * 2.0**self.PIECE_LEVELS)
            self.pieces = _by_size(c, r, owner, reach, self.PIECE_LEVELS)
            self.large = _by_size(centre[large], radius[large], large, reach)

    @functools.cached_property
    def points(self) -> tuple:
        """The points as a level of :func:`_by_size` (built when needed: on two CPUs a surface's
        own pairs come from one tree per half)."""
        return (cKDTree(self.centre, balanced_tree=False, compact_nodes=False), self.radius, self.owner, self.reach)

    def near(self, other: "_SphereSet") -> list[np.ndarray]:
        """Pairs (face here, face of other surface) whose spheres overlap, maybe repeated."""
        found = [_overlapping(self.points, other.points)]
        found += [_overlapping(piece, other.points) for piece in self.pieces]
        found += [_overlapping(self.points, piece) for piece in other.pieces]
        return found + self.large_pairs(other)

    def large_pairs(self, other: "_SphereSet") -> list[np.ndarray]:
        """Pairs of large faces, here and in ``other`` (maybe itself), whose spheres overlap."""
        found = []
        for a, level_a in enumerate(self.large):
            for b, level_b in enumerate(other.large):
                if other is self and b < a:
                    continue
                found.append(_overlapping(level_a, None if other is self and a == b else level_b))
        return found


def _ordered(i, j):
    """Pairs (k, 2) with the smaller of ``i``, ``j`` first (``np.sort`` along a length-2 axis is
    several times slower)."""
    return np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1)


def _unique_pairs(parts, n, *, ordered):
    """One copy of each pair (pieces of one face find the same partner many times); ``ordered``
    (a surface with itself): (i, j) and (j, i) are one pair, given as i < j, and (i, i) is none."""
    p = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
    first, second = p[:, 0].astype(np.int64), p[:, 1]
    if ordered:
        first, second = np.minimum(first, second)[first != second], np.maximum(first, second)[first != second]
    key = np.unique(first * n + second)
    return np.stack([key // n, key % n], axis=1)


def _shares_vertex(columns, i, j):
    """Per pair of faces ``i[k]``, ``j[k]`` (contiguous index arrays): do they have a vertex index
    in common? ``columns``: the three vertex columns of the faces as separate contiguous arrays
    (gathering from them is twice as fast as gathering rows, and this runs on a million pairs)."""
    b0, b1, b2 = (c.take(j) for c in columns)
    share = np.zeros(len(i), dtype=bool)
    for c in columns:
        a = c.take(i)
        share |= a == b0
        share |= a == b1
        share |= a == b2
    return share


def _where(keep, *arrays):
    """``arrays`` at the rows where ``keep`` holds: a boolean mask on a million rows costs 2-3x
    as much as gathering at its ``flatnonzero``."""
    at = np.flatnonzero(keep)
    return [a.take(at, axis=0) for a in arrays]


def _reach_planes(ca, ra, na, oa, cb, rb, nb, ob, pairs, tol):
    """Per pair: does each face's sphere reach the other face's plane? Both must, to intersect;
    a cheap cut for pairs with long faces, whose spheres bound them badly (3x fewer on a fold)."""
    i, j = pairs[:, 0], pairs[:, 1]
    return (np.abs(np.einsum("ij,ij->i", na[i], cb[j]) - oa[i]) <= rb[j] + tol) & (
        np.abs(np.einsum("ij,ij->i", nb[j], ca[i]) - ob[j]) <= ra[i] + tol
    )


# reductions over the 3 vertices of (k, 3) arrays, column by column: numpy's ``any`` / ``min``
# along a length-3 axis cost several times as much (they were a third of the triangle tests)
def _any3(x):
    return x[:, 0] | x[:, 1] | x[:, 2]


def _all3(x):
    return x[:, 0] & x[:, 1] & x[:, 2]


def _min3(x):
    return np.minimum(np.minimum(x[:, 0], x[:, 1]), x[:, 2])


def _max3(x):
    return np.maximum(np.maximum(x[:, 0], x[:, 1]), x[:, 2])


def _straddles(d):
    """Per row of signed distances (k, 3): vertices on both sides of the plane."""
    return _any3(d > 0) & _any3(d < 0)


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
    lo = np.minimum(_min3(np.where(crossing, t, np.inf)), _min3(np.where(on, p, np.inf)))
    hi = np.maximum(_max3(np.where(crossing, t, -np.inf)), _max3(np.where(on, p, -np.inf)))
    return lo, hi


def _coplanar_overlap(tri_a, tri_b, normal, tol):
    """Do coplanar triangles overlap in more than a point or an edge? Separating axes in 2D."""
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = mesh.cross(normal, np.broadcast_to(helper, normal.shape))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = mesh.cross(normal, u)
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
            separated |= (_max3(pa) <= _min3(pb) + tol) | (_max3(pb) <= _min3(pa) + tol)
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
    keep = _straddles(d_b) | _all3(d_b == 0)
    sub = np.flatnonzero(keep)
    i, j = pairs[sub, 0], pairs[sub, 1]
    ta, tb = tri_a[i], tri_b[j]
    d_b = d_b[sub]
    d_a = np.einsum("kij,kj->ki", ta, nb[j]) - ob[j][:, None]
    d_a[np.abs(d_a) <= tol] = 0.0
    if same_mesh:
        corners_a, corners_b = fa[i], fb[j]
        for k in range(3):
            d_a[:, k][_any3(corners_b == corners_a[:, k : k + 1])] = 0.0
            d_b[:, k][_any3(corners_a == corners_b[:, k : k + 1])] = 0.0
    coplanar = _all3(d_b == 0) | _all3(d_a == 0)
    straddle = _straddles(d_b) & _straddles(d_a)
    k = np.flatnonzero(straddle & ~coplanar)
    if len(k):
        line = mesh.cross(na[i[k]], nb[j[k]])
        length = np.linalg.norm(line, axis=1)
        ok = length > 1e-12
        line = line / np.where(ok, length, 1.0)[:, None]
        lo_a, hi_a = _interval(d_a[k], np.einsum("kij,kj->ki", ta[k], line))
        lo_b, hi_b = _interval(d_b[k], np.einsum("kij,kj->ki", tb[k], line))
        result[sub[k]] = ok & (np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b) > tol)
    # a zero-area face has no plane of its own (its normal is zero, so everything seems to lie
    # in it): it bounds nothing and crosses nothing; degenerate cleanup removes it
    k = np.flatnonzero(coplanar & _any3(na[i] != 0) & _any3(nb[j] != 0))
    if len(k):
        result[sub[k]] = _coplanar_overlap(ta[k], tb[k], na[i[k]], tol)
    return result


def _simple_stars(f, corners, normal, n_vertices, columns):
    """Per vertex: do its faces project one-to-one onto the plane across its normal?

    Such a star is a height field, so no two of its faces can cross; neighbour pairs sharing a
    vertex need a test only around vertices where this fails (folds, sharp cones).
    ``corners``: the faces' :func:`_corner_columns`, ``normal``: their area normals as three
    coordinate arrays, ``columns``: their vertex columns as contiguous arrays (on separate arrays:
    operations on (k, 3) rows cost 2-3x as much).
    """
    corner_vertex = f.ravel()
    vn = [np.bincount(corner_vertex, weights=np.repeat(x, 3), minlength=n_vertices) for x in normal]
    length = np.sqrt(vn[0] * vn[0] + vn[1] * vn[1] + vn[2] * vn[2])
    length[length == 0] = 1.0
    vn = [x / length for x in vn]
    a, b, c = corners
    u0, u1, u2 = (q - p for p, q in ((a, b), (b, c), (c, a)))

    def dot(x, y):
        return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]

    # each corner's angle projected across its vertex normal n, without projecting: the two edges
    # e1, e2 from the corner give (e1 x e2).n, and e1 x e2 is the face normal at every corner,
    # and e1.e2 - (e1.n)(e2.n); at corner a e1 = u0, e2 = -u2, at b u1, -u0, at c u2, -u1
    x, y = np.empty((len(f), 3)), np.empty((len(f), 3))
    for k, (e1, e2) in enumerate(((u0, u2), (u1, u0), (u2, u1))):
        n = [w.take(columns[k]) for w in vn]
        x[:, k] = dot(e1, n) * dot(e2, n) - dot(e1, e2)
        y[:, k] = dot(normal, n)
    angle = np.arctan2(y, x).ravel()
    turning = np.bincount(corner_vertex, weights=angle, minlength=n_vertices)
    positive = np.bincount(corner_vertex[angle <= 1e-9], minlength=n_vertices) == 0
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
    partners = np.repeat(start + size, size) - position - 1  # the later faces of the same vertex
    a = np.repeat(position, partners)
    b = a + 1 + np.arange(len(a)) - np.repeat(np.cumsum(partners) - partners, partners)
    return _ordered(face[a], face[b])


_SPLIT_FACES = 20000  # below this the ordinary faces are not split between two threads


def _usable_cpus():
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class _Now:
    """A stand-in for a thread pool on one CPU, where threads only add switching: runs each
    task at once."""

    class _Done:
        def __init__(self, value):
            self.value = value

        def result(self) -> object:
            return self.value

    def submit(self, function: Callable, *args: object) -> "_Now._Done":
        return self._Done(function(*args))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _self_pairs(v, f):
    """Intersecting face pairs of one surface (unsorted), on two threads when two CPUs are free
    (the k-d tree queries and numpy's gathers release the GIL; Blender's BVHTree.overlap uses
    every core too): the tree's points' candidates and the large faces' pieces' in two spatial
    halves, planes and stars meanwhile. 1.6-1.8x on 2 cores."""
    tri = np.take(v, f, axis=0)  # 4x faster than v[f]
    corners = _corner_columns(tri)
    columns = [np.ascontiguousarray(f[:, k], dtype=np.int32) for k in range(3)]
    tol = 1e-10 * _scale(v)

    def spheres_and_trees():
        centre, radius = _spheres(tri, corners)
        reach = _reach(radius)
        return centre, radius, reach, _SphereSet(tri, centre, radius, reach)

    def planes_and_stars():
        # the area normals and unit normals as mesh.cross and _planes make them (the same bits), on
        # the corner columns; the offsets by _planes' row-wise product
        e1, e2 = corners[1] - corners[0], corners[2] - corners[0]
        normal = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
        length = np.sqrt(normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2])
        unit_n = np.zeros((len(f), 3))
        for c in range(3):
            np.divide(normal[c], length, out=unit_n[:, c], where=length > 0)
        o = np.einsum("ij,ij->i", unit_n, tri[:, 0])
        # neighbours sharing a vertex can cross only around a vertex whose star is not simple
        around = _pairs_around(f, ~_simple_stars(f, corners, normal, len(v), columns))
        return unit_n, o, _unique_pairs([around], len(f), ordered=True)

    def among(points, spheres, tree=None):
        """Candidate pairs of faces among ``points`` of the tree (indices into its arrays), and
        the large faces' pieces' pairs with them (raw): the million pairs index the points' own
        copies of the columns, centres and radii, and only the few that remain are mapped to
        faces."""
        owner = spheres.owner[points]
        centre = [np.ascontiguousarray(spheres.centre[points, c]) for c in range(3)]
        radius = spheres.radius[points]
        if tree is None:
            tree = cKDTree(spheres.centre[points], balanced_tree=False, compact_nodes=False)
        pairs = tree.query_pairs(2.0 * spheres.reach, output_type="ndarray")
        found = owner[_checked(pairs, [c.take(owner) for c in columns], centre, radius)]
        return found, [_overlapping(piece, (tree, radius, owner, spheres.reach)) for piece in spheres.pieces]

    def across(left, right, spheres):
        """Candidate pairs of faces between two sets of points (indices into the tree's arrays)."""
        trees = [cKDTree(spheres.centre[p], balanced_tree=False, compact_nodes=False) for p in (left, right)]
        q = trees[0].sparse_distance_matrix(trees[1], 2.0 * spheres.reach, output_type="ndarray")
        points = np.concatenate([left, right])
        owner = spheres.owner[points]
        centre = [np.ascontiguousarray(spheres.centre[points, c]) for c in range(3)]
        pairs = np.stack([q["i"], q["j"] + len(left)], axis=1)
        return owner[_checked(pairs, [c.take(owner) for c in columns], centre, spheres.radius[points])]

    two = _usable_cpus() >= 2
    with ThreadPoolExecutor(max_workers=2) if two else _Now() as pool:
        planes = pool.submit(planes_and_stars)
        centre, radius, reach, spheres = spheres_and_trees()
        everything = np.arange(len(spheres.owner))
        if not two or len(everything) < _SPLIT_FACES:
            halves, parts = [pool.submit(among, everything, spheres, spheres.points[0])], []
        else:
            # the points in two halves across their longest extent, one thread each, and the
            # pairs across the cut here
            axis = int(np.argmax(np.ptp(spheres.centre, axis=0)))
            x = spheres.centre[:, axis]
            cut = float(np.median(x))
            halves = [
                pool.submit(among, np.flatnonzero(x <= cut), spheres),
                pool.submit(among, np.flatnonzero(x > cut), spheres),
            ]
            parts = [
                across(
                    np.flatnonzero((x <= cut) & (x > cut - 2 * reach)),
                    np.flatnonzero((x > cut) & (x <= cut + 2 * reach)),
                    spheres,
                )
            ]
        with_large = spheres.large_pairs(spheres)
        unit_n, o, around = planes.result()
        for half in halves:
            found, with_pieces = half.result()
            parts.append(found)
            with_large += with_pieces
        if with_large:
            pairs = _unique_pairs(with_large, len(f), ordered=True)
            pairs = pairs[_reach_planes(centre, radius, unit_n, o, centre, radius, unit_n, o, pairs, tol)]
            parts.append(pairs[~_shares_vertex(columns, pairs[:, 0].copy(), pairs[:, 1].copy())])
    # the points' pairs: pieces of one face meet the same partner several times
    pairs = np.concatenate([around, _unique_pairs(parts, len(f), ordered=True)])
    return pairs[_triangles_intersect(tri, f, unit_n, o, tri, f, unit_n, o, pairs, tol, same_mesh=True)]


_CHUNK = 1 << 17


def _checked(pairs, columns, centre, radius):
    """The candidate pairs (k, 2) of points that share no vertex and whose spheres overlap;
    ``columns``, ``centre``: the points' vertex columns and coordinates as separate arrays.
    Most candidates are neighbours sharing a vertex, so that (integer) test goes first. In
    chunks that stay in the cache: 15-20 % faster than on the million pairs at once."""
    if len(pairs) > _CHUNK:
        parts = [_checked(pairs[s : s + _CHUNK], columns, centre, radius) for s in range(0, len(pairs), _CHUNK)]
        return np.concatenate(parts)
    i, j = np.ascontiguousarray(pairs.T)
    i, j = _where(~_shares_vertex(columns, i, j), i, j)
    d = [c.take(i) - c.take(j) for c in centre]
    reach_sum = radius.take(i) + radius.take(j)
    i, j = _where(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= reach_sum * reach_sum, i, j)
    return np.stack([i, j], axis=1)


def find_self_intersections(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Intersecting face pairs (k, 2), i < j, sorted; pairs that only share a vertex or an edge
    are excluded, coplanar overlaps and crossing neighbours are included."""
    v, f = mesh.as_surface(vertices, faces, stage=STAGE)
    pairs = _self_pairs(v, f)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def crosses_near(vertices: np.ndarray, faces: np.ndarray, suspect: np.ndarray) -> bool:
    """Whether the surface crosses itself, looked for among the faces that could: ``suspect``
    (bool per face) marks the faces that may cross; the others are known not to cross each other.
    A crossing pair then has a suspect face, and its other face lies within reach of one: only the
    faces in a box around the suspects go to the k-d tree (a boolean's cut is local)."""
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    if not suspect.any():
        return False
    # each face's bounding sphere about its centroid, on the corners as (k, 3) rows: half the time
    # of the same on (k, 3, 3) triangles
    corners = [np.take(v, f[:, k], axis=0) for k in range(3)]
    centre = (corners[0] + corners[1] + corners[2]) / 3.0
    radius = np.sqrt(np.maximum.reduce([np.einsum("ij,ij->i", c - centre, c - centre) for c in corners]))
    reach = radius + radius[suspect].max()
    lo, hi = centre[suspect].min(axis=0), centre[suspect].max(axis=0)
    boxed = np.flatnonzero(np.all((centre >= lo - reach[:, None]) & (centre <= hi + reach[:, None]), axis=1))
    distance, _ = cKDTree(centre[suspect]).query(
        centre[boxed], distance_upper_bound=float(reach[boxed].max()) * (1 + 1e-9)
    )
    near = boxed[distance <= reach[boxed] * (1 + 1e-9)]
    return bool(len(find_self_intersections(v, f[near])))


def find_intersections_between(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray) -> np.ndarray:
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
