"""Exact constrained Delaunay triangulation of a triangle with points on its edges and inside.

Made for the faces that self-intersection removal splits along intersection curves: each face is
triangulated in its own (u, v) parameter space, a few to a few tens of points, so this is plain
Python tuned for small inputs (no per-call set-up beyond a few dicts), not a general mesher.

- Predicates are exact: a floating-point filter with Shewchuk's error bounds, and where the filter
  cannot decide, the same determinant in integer arithmetic (floats are dyadic rationals: scaled
  to one common power of two they are Python integers, so the determinant is exact).
- Ties (four cocircular points) are broken by the symbolic perturbation CGAL's triangulations use
  (Devillers & Teillaud's, points ranked lexicographically by (x, y)): the perturbed in-circle
  test is consistent, so the constrained Delaunay triangulation is unique and equals CGAL's
  ``Constrained_Delaunay_triangulation_2`` (exact predicates) on the same input.
- Points are inserted one by one (visibility walk, split, Lawson flips); each constraint then
  walks across the triangles it crosses, is split at every vertex lying exactly on it (as CGAL
  does), and the two pseudo-polygons left and right of it are re-triangulated (Anglada's
  recursion), after which flips restore the constrained Delaunay property.
- A constraint crossing another one away from a given point raises :class:`ConstraintsCross`
  (CGAL would insert the crossing as a new vertex).
"""

from collections.abc import Sequence

_EPS = 2.0**-53
_CCW_BOUND = (3.0 + 16.0 * _EPS) * _EPS  # Shewchuk's ccwerrboundA
_ICC_BOUND = (10.0 + 96.0 * _EPS) * _EPS  # Shewchuk's iccerrboundA
_TINY = 1e-280  # below this, products may have underflowed: exact


class ConstraintsCross(ValueError):
    """Two constraint segments cross at a point that is not one of the given points."""


class OutsideTriangle(ValueError):
    """A point lies outside the triangle of the first three points."""


# ----------------------------------------------------------------------------------------------
# predicates


def _integers(*coords):
    """The floats as integers on one common dyadic scale: exact, and cheaper than Fractions."""
    ratios = [c.as_integer_ratio() for c in coords]
    top = max(d for _, d in ratios).bit_length()
    return [n << (top - d.bit_length()) for n, d in ratios]


def _orient_exact(ax, ay, bx, by, cx, cy):
    ax, ay, bx, by, cx, cy = _integers(ax, ay, bx, by, cx, cy)
    det = (ax - cx) * (by - cy) - (ay - cy) * (bx - cx)
    return (det > 0) - (det < 0)


def orient(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> int:
    """+1 if c lies left of the line a->b, -1 if right, 0 if the three points are collinear."""
    left = (ax - cx) * (by - cy)
    right = (ay - cy) * (bx - cx)
    det = left - right
    bound = _CCW_BOUND * (abs(left) + abs(right))
    if det > bound and det > _TINY:
        return 1
    if -det > bound and -det > _TINY:
        return -1
    if (ax == cx or by == cy) and (ay == cy or bx == cx):  # both products exactly zero
        return 0
    return _orient_exact(ax, ay, bx, by, cx, cy)


def _incircle_exact(ax, ay, bx, by, cx, cy, dx, dy):
    ax, ay, bx, by, cx, cy, dx, dy = _integers(ax, ay, bx, by, cx, cy, dx, dy)
    adx, ady, bdx, bdy, cdx, cdy = ax - dx, ay - dy, bx - dx, by - dy, cx - dx, cy - dy
    det = (
        (adx * adx + ady * ady) * (bdx * cdy - cdx * bdy)
        + (bdx * bdx + bdy * bdy) * (cdx * ady - adx * cdy)
        + (cdx * cdx + cdy * cdy) * (adx * bdy - bdx * ady)
    )
    return (det > 0) - (det < 0)


def incircle(ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float) -> int:
    """+1 if d lies inside the circle through the counter-clockwise a, b, c; -1 outside; 0 on it."""
    adx, ady, bdx, bdy, cdx, cdy = ax - dx, ay - dy, bx - dx, by - dy, cx - dx, cy - dy
    bc, cb = bdx * cdy, cdx * bdy
    ca, ac = cdx * ady, adx * cdy
    ab, ba = adx * bdy, bdx * ady
    alift, blift, clift = adx * adx + ady * ady, bdx * bdx + bdy * bdy, cdx * cdx + cdy * cdy
    det = alift * (bc - cb) + blift * (ca - ac) + clift * (ab - ba)
    permanent = (abs(bc) + abs(cb)) * alift + (abs(ca) + abs(ac)) * blift + (abs(ab) + abs(ba)) * clift
    bound = _ICC_BOUND * permanent
    if det > bound and det > _TINY:
        return 1
    if -det > bound and -det > _TINY:
        return -1
    return _incircle_exact(ax, ay, bx, by, cx, cy, dx, dy)


class _Triangulation:
    """Triangles as a map from each directed edge (key ``a * n + b``) to the vertex left of it."""

    def __init__(self, points):
        n = len(points)
        if n < 3:
            raise ValueError("at least the three corners of the triangle are needed")
        self.n = n
        self.xs = [float(p[0]) for p in points]
        self.ys = [float(p[1]) for p in points]
        if orient(self.xs[0], self.ys[0], self.xs[1], self.ys[1], self.xs[2], self.ys[2]) <= 0:
            raise ValueError("the first three points must make a counter-clockwise triangle")
        self.apex = {1: 2, n + 2: 0, 2 * n: 1}  # edges 0->1, 1->2, 2->0 of triangle (0, 1, 2)
        self.constrained = set()
        self.out = {0: 1, 1: 2, 2: 0}  # an edge leaving each vertex
        self.last = 1  # an edge of a recent triangle: walks start there

    # --- predicates on vertex ids -------------------------------------------------------------

    def _orient(self, a, b, c):
        xs, ys = self.xs, self.ys
        return orient(xs[a], ys[a], xs[b], ys[b], xs[c], ys[c])

    def _inside(self, a, b, c, d):
        """Is d inside the circle of the counter-clockwise triangle (a, b, c), with cocircular ties
        broken by CGAL's symbolic perturbation (so the answer is never 'on the circle')?"""
        xs, ys = self.xs, self.ys
        s = incircle(xs[a], ys[a], xs[b], ys[b], xs[c], ys[c], xs[d], ys[d])
        if s:
            return s > 0
        # Perturbation: the lexicographically largest of the four points is lifted the most,
        # then the next: the sign is the first non-zero cofactor in that order.
        for p in sorted((a, b, c, d), key=lambda q: (xs[q], ys[q]), reverse=True)[:3]:
            if p == d:
                return False
            o = self._orient(a, b, d) if p == c else self._orient(a, d, c) if p == b else self._orient(d, b, c)
            if o:
                return o > 0
        return False

    # --- topology ---------------------------------------------------------------------------

    def _add(self, a, b, c):
        n, apex = self.n, self.apex
        apex[a * n + b] = c
        apex[b * n + c] = a
        apex[c * n + a] = b
        self.out[a], self.out[b], self.out[c] = b, c, a

    def _remove(self, a, b, c):
        n, apex = self.n, self.apex
        del apex[a * n + b], apex[b * n + c], apex[c * n + a]

    def _legalize(self, stack):
        """Lawson flips until every listed edge (and every edge a flip creates) is constrained
        Delaunay.  ``stack`` holds directed edges ``(a, b)``."""
        n, apex, constrained, inside = self.n, self.apex, self.constrained, self._inside
        while stack:
            a, b = stack.pop()
            c = apex.get(a * n + b)
            d = apex.get(b * n + a)
            if c is None or d is None or a * n + b in constrained or not inside(a, b, c, d):
                continue
            self._remove(a, b, c)
            self._remove(b, a, d)
            self._add(a, d, c)
            self._add(d, b, c)
            stack.extend(((a, d), (d, b), (b, c), (c, a)))

    # --- points -----------------------------------------------------------------------------

    def insert(self, p: int) -> None:
        """Insert point ``p`` (a vertex id) into the current (Delaunay) triangulation."""
        n, apex, orient_ = self.n, self.apex, self._orient
        a, b = divmod(self.last, n)
        c = apex[self.last]
        known = False  # o3 known positive: (c, a) is the edge just crossed
        while True:  # visibility walk: ends in a Delaunay triangulation
            o1 = orient_(a, b, p)
            if o1 < 0:
                a, b, c = b, a, apex.get(b * n + a)
            else:
                o2 = orient_(b, c, p)
                if o2 < 0:
                    a, b, c = c, b, apex.get(c * n + b)
                else:
                    o3 = 1 if known else orient_(c, a, p)
                    if o3 >= 0:
                        break
                    a, b, c = a, c, apex.get(a * n + c)
            if c is None:
                raise OutsideTriangle(f"point {p} lies outside the triangle of the first three points")
            a, b, c = b, c, a  # the crossed edge last
            known = True
        if (o1 == 0) + (o2 == 0) + (o3 == 0) > 1:
            raise ValueError(f"point {p} coincides with another point")
        if o2 == 0:
            a, b, c = b, c, a
        elif o3 == 0:
            a, b, c = c, a, b
        self._remove(a, b, c)
        if o1 and o2 and o3:  # strictly inside: three triangles
            self._add(a, b, p)
            self._add(b, c, p)
            self._add(c, a, p)
            stack = [(a, b), (b, c), (c, a)]
        else:  # on edge (a, b): split its one or two triangles
            self._add(a, p, c)
            self._add(p, b, c)
            stack = [(b, c), (c, a)]
            d = apex.get(b * n + a)
            if d is not None:
                self._remove(b, a, d)
                self._add(b, p, d)
                self._add(p, a, d)
                stack += [(a, d), (d, b)]
        self._legalize(stack)
        self.last = p * n + self.out[p]

    # --- constraints ------------------------------------------------------------------------

    def _mark(self, a, b):
        n = self.n
        self.constrained.add(a * n + b)
        self.constrained.add(b * n + a)

    def _around(self, p):
        """The triangles (p, x, y) around vertex p."""
        n, apex = self.n, self.apex
        x0 = x = self.out[p]  # valid: every change re-adds its triangles' corners
        while True:  # counter-clockwise until back or at the hull
            y = apex[p * n + x]
            yield x, y
            if y == x0 or p * n + y not in apex:
                break
            x = y
        if y == x0:
            return
        x = x0
        while True:  # then clockwise from where we began
            w = apex.get(x * n + p)
            if w is None:
                return
            yield w, x
            x = w

    def _ahead(self, p, q, x):
        """Is x (collinear with p and q) on the ray from p through q?"""
        xs, ys = self.xs, self.ys
        return (xs[x] - xs[p]) * (xs[q] - xs[p]) + (ys[x] - ys[p]) * (ys[q] - ys[p]) > 0

    def constrain(self, p: int, q: int) -> None:
        """Make segment p-q a chain of constrained edges, split at the vertices lying on it."""
        if p == q:
            raise ValueError(f"constraint ({p}, {q}) has no length")
        n, apex, orient_ = self.n, self.apex, self._orient
        while p != q:
            if p * n + q in apex or q * n + p in apex:
                self._mark(p, q)
                return
            for x, y in self._around(p):
                ox = orient_(p, x, q)
                if ox == 0 and self._ahead(p, q, x):
                    end, dead = x, None
                    break
                oy = orient_(p, y, q)
                if oy == 0 and self._ahead(p, q, y):
                    end, dead = y, None
                    break
                if ox > 0 and oy < 0:
                    dead = [(p, x, y)]
                    break
            else:
                raise AssertionError(f"constraint ({p}, {q}): no triangle at {p} faces {q}")
            if dead is None:  # a vertex on the segment: constrain up to it
                self._mark(p, end)
                p = end
                continue
            right, left = [x], [y]  # walk across the edges the segment crosses
            constrained = self.constrained
            while True:
                if x * n + y in constrained:
                    raise ConstraintsCross(f"constraint ({p}, {q}) crosses constraint ({x}, {y})")
                z = apex[y * n + x]
                dead.append((y, x, z))
                if z == q:
                    break
                o = orient_(p, q, z)
                if o == 0:  # through vertex z: stop there
                    break
                if o > 0:
                    left.append(z)
                    y = z
                else:
                    right.append(z)
                    x = z
            for tri in dead:
                self._remove(*tri)
            new = []
            self._fill(p, z, left, new)
            self._fill(z, p, right[::-1], new)
            self._mark(p, z)
            self._legalize([e for a, b, c in new for e in ((a, b), (b, c), (c, a))])
            p = z

    def _fill(self, a, b, chain, new):
        """Triangulate the pseudo-polygon a, chain..., b (the chain left of a->b): the chain vertex
        whose circle with a and b holds no other chain vertex makes a triangle, then recurse."""
        if not chain:
            return
        k = 0
        for i in range(1, len(chain)):
            if self._inside(a, b, chain[k], chain[i]):
                k = i
        c = chain[k]
        self._add(a, b, c)
        new.append((a, b, c))
        self._fill(a, c, chain[:k], new)
        self._fill(c, b, chain[k + 1 :], new)

    def triangles(self) -> list[tuple[int, int, int]]:
        n = self.n
        out = []
        for key, c in self.apex.items():
            a, b = divmod(key, n)
            if a < b and a < c:
                out.append((a, b, c))
        return out


def triangulate(
    points: Sequence[tuple[float, float]], segments: Sequence[tuple[int, int]] = ()
) -> list[tuple[int, int, int]]:
    """Constrained Delaunay triangulation of ``points`` with every segment ``(i, j)`` (point ids)
    a chain of edges.  The first three points must make a counter-clockwise triangle holding all
    the others (on its edges or inside); points must be distinct.  Returns counter-clockwise
    triangles as id triples, each triangle once, in no particular order.  Raises
    :class:`ConstraintsCross` if two segments cross away from the points, :class:`OutsideTriangle`
    for a point outside the triangle, ValueError for a repeated point or a segment of length 0."""
    tri = _Triangulation(points)
    for p in range(3, len(points)):
        tri.insert(p)
    for a, b in segments:
        tri.constrain(a, b)
    return tri.triangles()
