"""core/cdt.py, the exact constrained Delaunay triangulation of split faces.

Its output is checked with exact rational arithmetic written here (orientation, area, empty
circles, points on segments), and where the ``cgal`` package imports (Python 3.11; none for
3.13) compared triangle by triangle with CGAL's ``Constrained_Delaunay_triangulation_2``, which
self-intersection removal used before: on random inputs, on every face split in the real cases of
test_self_intersections.py and two folded real muscles, and on the whole removal's output.
"""

import random
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import core.self_intersections as si
from core.cdt import ConstraintsCross, OutsideTriangle, incircle, orient, triangulate

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_self_intersections import folded  # noqa: E402
from common import cgal_triangulate, read_real  # noqa: E402

try:
    import CGAL  # noqa: F401

    HAVE_CGAL = True
except ImportError:
    HAVE_CGAL = False
needs_cgal = pytest.mark.skipif(not HAVE_CGAL, reason="the cgal package (the reference) has no wheel for this Python")
DOMAIN = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)]


# ---------------------------------------------------------------------------------------------
# independent exact checks


def _det(p, q, r):
    return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])


def _in_circle(a, b, c, d):
    rows = [(p[0] - d[0], p[1] - d[1]) for p in (a, b, c)]
    lifts = [x * x + y * y for x, y in rows]
    (ax, ay), (bx, by), (cx, cy) = rows
    return lifts[0] * (bx * cy - cx * by) + lifts[1] * (cx * ay - ax * cy) + lifts[2] * (ax * by - bx * ay)


def _strictly_between(p, a, b):
    return _det(a, b, p) == 0 and min(a, b) < p < max(a, b)


def _proper_crossing(P, segments):
    """Do two segments' interiors cross at a single point that is not one of the points?"""
    points = set(P)
    for i, (a, b) in enumerate(segments):
        for c, d in segments[i + 1 :]:
            A, B, C, D = P[a], P[b], P[c], P[d]
            o1, o2, o3, o4 = _det(A, B, C), _det(A, B, D), _det(C, D, A), _det(C, D, B)
            if o1 * o2 < 0 and o3 * o4 < 0:
                t = o3 / (o3 - o4)
                x = (A[0] + t * (B[0] - A[0]), A[1] + t * (B[1] - A[1]))
                if x not in points:
                    return True
    return False


def check_cdt(points, segments, triangles):
    """Counter-clockwise triangles tiling the domain triangle, each segment a chain of edges
    through the points lying exactly on it, every other edge locally Delaunay (so the whole is
    the constrained Delaunay triangulation): all in exact rational arithmetic."""
    P = [(Fraction(x), Fraction(y)) for x, y in points]
    assert all(_det(*(P[i] for i in t)) > 0 for t in triangles), "a triangle is not counter-clockwise"
    assert {i for t in triangles for i in t} == set(range(len(P))), "a point is not a vertex"
    assert sum(_det(*(P[i] for i in t)) for t in triangles) == _det(*P[:3]), "areas do not add up"
    apex = {}
    for t in triangles:
        for k in range(3):
            edge = (t[k], t[(k + 1) % 3])
            assert edge not in apex, "two triangles on the same side of an edge: overlap"
            apex[edge] = t[(k + 2) % 3]
    for a, b in apex:  # an edge with one triangle lies on the domain's boundary
        if (b, a) not in apex:
            assert any(_det(P[p], P[q], P[a]) == 0 == _det(P[p], P[q], P[b]) for p, q in ((0, 1), (1, 2), (2, 0))), (
                f"edge {a}-{b} is a hole's edge"
            )
    constrained = set()
    for a, b in segments:
        on = [i for i in range(len(P)) if i in (a, b) or _strictly_between(P[i], P[a], P[b])]
        on.sort(key=lambda i: (P[i][0] - P[a][0]) * (P[b][0] - P[a][0]) + (P[i][1] - P[a][1]) * (P[b][1] - P[a][1]))
        for p, q in zip(on[:-1], on[1:]):
            assert (p, q) in apex or (q, p) in apex, f"constraint {a}-{b}: {p}-{q} is not an edge"
            constrained |= {(p, q), (q, p)}
    for (a, b), c in apex.items():
        d = apex.get((b, a))
        if d is not None and (a, b) not in constrained:
            assert _in_circle(P[a], P[b], P[c], P[d]) <= 0, f"edge {a}-{b} is not Delaunay"


def canonical(triangles):
    """Triangles as a set of id triples, each rotated to start at its smallest id."""
    out = set()
    for t in triangles:
        k = t.index(min(t))
        out.add(tuple(t[k:]) + tuple(t[:k]))
    return out


def hypotenuse(tau):
    """A point on the edge x + y = 1 placed as self-intersections does (exactly on it)."""
    if tau >= 0.5:
        return (1.0 - tau, tau)
    x = 1.0 - tau
    return (x, 1.0 - x)


# ---------------------------------------------------------------------------------------------
# predicates


def test_predicates_are_exact_where_floats_round_wrong():
    # Shewchuk's example: points a few ulps off the line through (12, 12) and (24, 24)
    wrong = 0
    for i in range(40):
        for j in range(40):
            p = (0.5 + i * 2.0**-53, 0.5 + j * 2.0**-53)
            q, r = (12.0, 12.0), (24.0, 24.0)
            exact = _det(*[(Fraction(x), Fraction(y)) for x, y in (p, q, r)])
            naive = (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
            wrong += (naive > 0) - (naive < 0) != (exact > 0) - (exact < 0)
            assert orient(*p, *q, *r) == (exact > 0) - (exact < 0)
    assert wrong > 0, "the example no longer fools plain floating point"
    # nearly cocircular: the unit circle's points a few ulps off
    rng = random.Random(3)
    for _ in range(300):
        angles = [rng.uniform(0, 2 * np.pi) for _ in range(4)]
        pts = [(float(np.cos(t)), float(np.sin(t))) for t in angles]
        a, b, c, d = pts
        if _det(*[(Fraction(x), Fraction(y)) for x, y in (a, b, c)]) < 0:
            a, b = b, a
        exact = _in_circle(*[(Fraction(x), Fraction(y)) for x, y in (a, b, c, d)])
        assert incircle(*a, *b, *c, *d) == (exact > 0) - (exact < 0)
    assert incircle(0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0) == 0  # a square's corners


# ---------------------------------------------------------------------------------------------
# triangulations


def test_collinear_points_on_the_three_edges():
    rng = random.Random(1)
    points = DOMAIN + [(rng.random(), 0.0) for _ in range(6)] + [(0.0, rng.random()) for _ in range(6)]
    points += [hypotenuse(rng.random()) for _ in range(6)] + [(0.2, 0.2), (0.1, 0.6)]
    n = len(points)
    chains = [
        [0] + sorted(range(3, 9), key=lambda i: points[i][0]) + [1],
        [1] + sorted(range(15, 21), key=lambda i: -points[i][0]) + [2],
        [2] + sorted(range(9, 15), key=lambda i: -points[i][1]) + [0],
    ]
    segments = [(p, q) for chain in chains for p, q in zip(chain[:-1], chain[1:])]
    triangles = triangulate(points, segments)
    check_cdt(points, segments, triangles)
    # n points, 18 + 3 of them on the boundary: 2n - 2 - 21 triangles (Euler)
    assert len(triangles) == 2 * n - 2 - 21
    assert canonical(triangulate(points)) == canonical(triangles)  # boundary edges come anyway


def test_constraint_through_points_is_split_at_them():
    points = DOMAIN + [(0.125, 0.125), (0.25, 0.25), (0.5, 0.5), (0.3, 0.1), (0.1, 0.3), (0.0625, 0.0625)]
    segments = [(0, 5), (3, 4)]  # 0 -> (0.5, 0.5) passes 8, 3, 4; then a piece again
    triangles = triangulate(points, segments)
    check_cdt(points, segments, triangles)
    edges = {frozenset(e) for t in triangles for e in zip(t, t[1:] + t[:1])}
    assert {frozenset(e) for e in ((0, 8), (8, 3), (3, 4), (4, 5))} <= edges
    # a segment along the hypotenuse through the points on it
    points = DOMAIN + [hypotenuse(0.25), hypotenuse(0.5), hypotenuse(0.75), (0.2, 0.3)]
    check_cdt(points, [(1, 2)], triangulate(points, [(1, 2)]))


def test_crossing_constraints_are_detected():
    points = DOMAIN + [(0.1, 0.1), (0.5, 0.4), (0.4, 0.1), (0.1, 0.5)]
    with pytest.raises(ConstraintsCross):
        triangulate(points, [(3, 4), (5, 6)])
    # crossing at a given point is not a crossing: both are split there
    points = DOMAIN + [(0.125, 0.125), (0.5, 0.5), (0.5, 0.125), (0.125, 0.5), (0.3125, 0.3125)]
    segments = [(3, 4), (5, 6)]
    check_cdt(points, segments, triangulate(points, segments))
    # nor is touching at an end or overlapping along a line
    segments = [(3, 7), (7, 5), (3, 4), (0, 7)]
    check_cdt(points, segments, triangulate(points, segments))


def test_cocircular_ties_give_one_triangulation_whatever_the_order():
    """A dyadic grid: every little square's corners are cocircular.  The symbolic perturbation
    decides each tie the same way whatever order the points come in."""
    grid = [(i / 8, j / 8) for i in range(9) for j in range(9 - i) if (i / 8, j / 8) not in DOMAIN]
    segments = [((0.125, 0.125), (0.375, 0.375)), ((0.625, 0.125), (0.625, 0.375))]
    reference = None
    rng = random.Random(5)
    for _ in range(6):
        order = grid[:]
        rng.shuffle(order)
        points = DOMAIN + order
        index = {p: k for k, p in enumerate(points)}
        segs = [(index[a], index[b]) for a, b in segments]
        triangles = triangulate(points, segs)
        check_cdt(points, segs, triangles)
        as_points = {frozenset(points[i] for i in t) for t in triangles}
        assert reference is None or as_points == reference
        reference = as_points


def test_bad_input():
    with pytest.raises(OutsideTriangle):
        triangulate(DOMAIN + [(0.6, 0.6)])
    with pytest.raises(ValueError, match="coincides"):
        triangulate(DOMAIN + [(0.2, 0.2), (0.2, 0.2)])
    with pytest.raises(ValueError, match="counter-clockwise"):
        triangulate(DOMAIN[::-1])
    with pytest.raises(ValueError, match="corners"):
        triangulate(DOMAIN[:2])
    with pytest.raises(ValueError, match="length"):
        triangulate(DOMAIN + [(0.2, 0.2)], [(3, 3)])


# ---------------------------------------------------------------------------------------------
# properties on random inputs


@st.composite
def problems(draw):
    """Points inside and on the edges of the domain (floats, or a dyadic grid full of collinear and
    cocircular ties) and short random segments between near points."""
    rng = random.Random(draw(st.integers(0, 2**32)))
    grid = draw(st.booleans())
    den = draw(st.sampled_from([4, 8, 16]))
    points, seen = list(DOMAIN), set(DOMAIN)
    for _ in range(draw(st.integers(0, 25))):
        if grid:
            i = rng.randint(0, den)
            p = (i / den, rng.randint(0, den - i) / den)
        else:
            kind = rng.random()
            p = (
                (rng.random(), 0.0)
                if kind < 0.15
                else (0.0, rng.random())
                if kind < 0.3
                else hypotenuse(rng.random())
                if kind < 0.45
                else (rng.random() * 0.5, rng.random() * 0.5)
            )
        if p not in seen:
            seen.add(p)
            points.append(p)
    segments = []
    for _ in range(draw(st.integers(0, 10))):
        a = rng.randrange(len(points))
        near = sorted(
            range(len(points)), key=lambda b: (points[a][0] - points[b][0]) ** 2 + (points[a][1] - points[b][1]) ** 2
        )
        segments.append((a, near[rng.randint(1, min(4, len(points) - 1))]))
    return points, segments


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems())
def test_random_problems_are_constrained_delaunay(problem):
    points, segments = problem
    crossing = _proper_crossing([(Fraction(x), Fraction(y)) for x, y in points], segments)
    try:
        triangles = triangulate(points, segments)
    except ConstraintsCross:
        assert crossing, "raised without two segments crossing"
        return
    assert not crossing, "two segments cross and nothing was raised"
    check_cdt(points, segments, triangles)


@needs_cgal
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems())
def test_random_problems_match_cgal(problem):
    points, segments = problem
    try:
        reference = canonical(cgal_triangulate(points, segments))
    except ConstraintsCross:
        with pytest.raises(ConstraintsCross):
            triangulate(points, segments)
        return
    assert canonical(triangulate(points, segments)) == reference


# ---------------------------------------------------------------------------------------------
# the real cases, face by face and whole


def _cases():
    from tests.core.test_self_intersections import bent_tube, cap_pushed, sphere
    import core.phantom as phantom

    thin_v, thin_f = sphere(3)
    thin_v[:, 2] *= 0.2
    thin_v[thin_v[:, 2] > 1.5, 2] -= 3.4
    popliteus = read_real("popliteus_l")
    vastus = read_real("vastus_medialis_l")
    return {
        "cap pushed through": lambda: cap_pushed(18),
        "cap out below the hull": lambda: cap_pushed(26),
        "overlapping lobes": bent_tube,
        "thin fold": lambda: (thin_v, thin_f),
        "phantom fold": lambda: next(
            (o.vertices, o.faces) for o in phantom.make_phantom().objects if o.name == phantom.KNOWN["fold"]
        ),
        "popliteus_l folded": lambda: (folded(*popliteus), popliteus[1]),
        "vastus_medialis_l folded": lambda: (folded(*vastus), vastus[1]),
    }


CASES = [
    "cap pushed through",
    "cap out below the hull",
    "overlapping lobes",
    "thin fold",
    "phantom fold",
    "popliteus_l folded",
    "vastus_medialis_l folded",
]


def _shape(v, f):
    """Vertices as a sorted list of coordinate rows, faces as a set of coordinate triples (each
    rotated to start at its smallest corner): the surface whatever the numbering."""
    corners = [tuple(p) for p in v.tolist()]
    faces = set()
    for t in f.tolist():
        c = [corners[i] for i in t]
        k = c.index(min(c))
        faces.add(tuple(c[k:] + c[:k]))
    return sorted(corners), faces


@needs_cgal
@pytest.mark.parametrize("case", CASES)
def test_real_cases_match_cgal_face_by_face_and_whole(case, monkeypatch):
    v, f = _cases()[case]()
    compared = []

    def both(points, segments):
        """Triangulate with core.cdt, check that CGAL gives the same triangles."""
        try:
            reference = canonical(cgal_triangulate(points, segments))
        except ConstraintsCross:
            reference = "crossing"
        try:
            ours = triangulate(points, segments)
        except ConstraintsCross:
            assert reference == "crossing", f"only core.cdt found crossing constraints: {points} {segments}"
            compared.append(True)
            raise
        assert canonical(ours) == reference, f"triangulations differ: {points} {segments}"
        compared.append(True)
        return ours

    monkeypatch.setattr(si.arrangement, "triangulate", both)
    v_ours, f_ours, res_ours = si.remove_self_intersections(v, f)
    monkeypatch.setattr(si.arrangement, "triangulate", cgal_triangulate)
    v_cgal, f_cgal, res_cgal = si.remove_self_intersections(v, f)
    assert res_ours.faces_split > 0 and len(compared) >= res_ours.faces_split
    assert len(f_ours) == len(f_cgal) and _shape(v_ours, f_ours) == _shape(v_cgal, f_cgal)
    # the record's counts are equal; its volumes are sums over faces that come in another order
    ours, cgal = res_ours.as_dict(), res_cgal.as_dict()
    volumes = [k for k, x in cgal.items() if isinstance(x, float)]
    assert [ours.pop(k) for k in volumes] == pytest.approx([cgal.pop(k) for k in volumes], rel=1e-12)
    assert ours == cgal
