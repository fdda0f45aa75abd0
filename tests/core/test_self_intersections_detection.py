"""Self-intersection detection against a plain reference (issue 19's faster broad phase).

The reference pairs every two faces whose bounding boxes overlap (a uniform grid: each box goes
into every cell it touches) and runs the exact triangle test on all of them: no spheres, pieces,
k-d trees, star shortcuts or shared-vertex skips. Detection must report exactly its pairs on the
109k-triangle muscle of ``bench/bench_self_intersections.py`` (clean and folded) and on real
surfaces, one with intersections as segmented.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.self_intersections import find_intersections_between, find_self_intersections
from core.self_intersections.detection import _face_frames, _scale, _triangles_intersect
from core.surface_io import read_surface

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from bench_self_intersections import folded  # noqa: E402  (the bench's fold: the same input)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "du_visible_human_female_left_leg"


def box_pairs(v, f):
    """Pairs (i < j) of faces whose bounding boxes, widened by the detection's tolerance, overlap."""
    tri = v[f]
    tol = 1e-10 * _scale(v)
    lo, hi = tri.min(axis=1) - tol, tri.max(axis=1) + tol
    h = 2.0 * float(np.median(hi - lo))
    origin = lo.min(axis=0)
    first = np.floor((lo - origin) / h).astype(np.int64)
    size = np.floor((hi - origin) / h).astype(np.int64) - first + 1
    n = size.prod(axis=1)
    face = np.repeat(np.arange(len(f)), n)
    k = np.arange(len(face)) - np.repeat(np.cumsum(n) - n, n)  # the cell's number within its box
    s = size[face]
    cell = first[face] + np.stack([k % s[:, 0], (k // s[:, 0]) % s[:, 1], k // (s[:, 0] * s[:, 1])], axis=1)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    key, face = key[order], face[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, len(key)])
    later = np.repeat(start + count, count) - np.arange(len(key)) - 1  # later entries of the same cell
    a = np.repeat(np.arange(len(key)), later)
    b = a + 1 + np.arange(len(a)) - np.repeat(np.cumsum(later) - later, later)
    i, j = np.minimum(face[a], face[b]), np.maximum(face[a], face[b])
    pair = np.unique(i[i != j] * len(f) + j[i != j])
    i, j = pair // len(f), pair % len(f)
    overlap = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    return np.stack([i[overlap], j[overlap]], axis=1)


def reference_self(v, f):
    pairs = box_pairs(v, f)
    tri = v[f]
    unit, offset = _face_frames(v, f)
    tol = 1e-10 * _scale(v)
    return pairs[_triangles_intersect(tri, f, unit, offset, tri, f, unit, offset, pairs, tol, same_mesh=True)]


def reference_between(va, fa, vb, fb):
    """The box pairs of the two surfaces as one, those across them, the exact test between."""
    pairs = box_pairs(np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)]))
    pairs = pairs[(pairs[:, 0] < len(fa)) & (pairs[:, 1] >= len(fa))] - [0, len(fa)]
    (na, oa), (nb, ob) = _face_frames(va, fa), _face_frames(vb, fb)
    tol = 1e-10 * max(_scale(va), _scale(vb))
    tri_a, tri_b = va[fa], vb[fb]
    return pairs[_triangles_intersect(tri_a, fa, na, oa, tri_b, fb, nb, ob, pairs, tol, same_mesh=False)]


def real(name):
    v, f = read_surface(DATA / f"{name}.ply")
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def sorted_pairs(p):
    return p[np.lexsort((p[:, 1], p[:, 0]))]


@pytest.fixture(scope="module")
def muscle_109k():
    v, f = trimesh.remesh.subdivide_loop(*real("vastus_medialis_l"))
    return np.ascontiguousarray(v), np.ascontiguousarray(f, dtype=np.int64)


@pytest.mark.parametrize("fold", [False, True], ids=["clean", "folded"])
def test_detection_matches_reference_on_109k_muscle(muscle_109k, fold):
    v, f = muscle_109k
    if fold:
        v = folded(v, f)
    pairs = find_self_intersections(v, f)
    assert np.array_equal(pairs, sorted_pairs(reference_self(v, f)))
    assert (len(pairs) > 600) == fold  # the fold's walls cross the back (679 pairs)


@pytest.mark.parametrize(
    "name, fold",
    [("cartilage_acetabulum_l", False), ("cartilage_acetabulum_l", True), ("soleus_l", True), ("popliteus_l", True)],
)
def test_detection_matches_reference_on_real_surfaces(name, fold):
    v, f = real(name)
    if fold:
        v = folded(v, f)
    pairs = find_self_intersections(v, f)
    assert len(pairs) > 0  # the acetabulum's cartilage intersects itself as segmented
    assert np.array_equal(pairs, sorted_pairs(reference_self(v, f)))


def test_intersections_between_match_reference():
    va, fa = real("soleus_l")
    vb, fb = real("gastrocnemius_medial_head_l")
    vb = vb + (va.mean(axis=0) - vb.mean(axis=0)) * 0.9  # pushed into each other
    pairs = find_intersections_between(va, fa, vb, fb)
    assert len(pairs) > 0
    assert np.array_equal(pairs, sorted_pairs(reference_between(va, fa, vb, fb)))
