"""Self-intersection removal (paper 3.5) and subtraction by region growing (3.6).

Outputs are checked independently of the code that made them: a brute-force edge/face crossing
test (or PyMeshLab), edge counts, manifold3d's status, and the positive-winding volume of the
input measured by vertical rays.
"""

from pathlib import Path

import manifold3d
import numpy as np
import pymeshlab
import pytest
import trimesh
from hypothesis import given, settings, strategies as st

from core import mesh
from core.errors import SinewError
from core.self_intersections import (
    clean_degenerate,
    find_intersections_between,
    find_self_intersections,
    remove_self_intersections,
    subtract_by_region_growing,
)
from core.surface_io import read_surface

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "du_visible_human_female_left_leg"


# ---------------------------------------------------------------------------------------------
# independent checks


def crossing_count(v, f):
    """Brute force: edges crossing the interior of a face they share no vertex with."""
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    t0, t1, t2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(t1 - t0, t2 - t0)
    hits = 0
    for s in range(0, len(edges), 256):
        e = edges[s : s + 256]
        a, b = v[e[:, 0]][:, None], v[e[:, 1]][:, None]
        da, db = ((a - t0) * n).sum(-1), ((b - t0) * n).sum(-1)
        cross = da * db < 0
        x = a + (b - a) * (da / np.where(cross, da - db, 1.0))[..., None]
        inside = np.ones(cross.shape, dtype=bool)
        for p, q in ((t0, t1), (t1, t2), (t2, t0)):
            inside &= (np.cross(q - p, x - p) * n).sum(-1) > 0
        sharing = (e[:, None, :, None] == f[None, :, None, :]).any(axis=(2, 3))
        hits += int((cross & inside & ~sharing).sum())
    return hits


def pymeshlab_faces(v, f):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v, float), np.asarray(f, np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return ms.current_mesh().selected_face_number()


def assert_closed_manifold(v, f):
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected, count = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    assert (count == 2).all(), "every edge must be shared by exactly two faces"
    directed = np.unique(he, axis=0)
    assert len(directed) == len(he), "a directed edge is used twice: misoriented"
    m = manifold3d.Manifold(
        manifold3d.Mesh(vert_properties=np.asarray(v, np.float32), tri_verts=np.asarray(f, np.uint32))
    )
    assert m.status() == manifold3d.Error.NoError


def positive_volume(v, f, h):
    """Volume where the input's winding number is positive, on vertical rays of an h-grid:
    along a ray the winding number steps by -sign(n_z) at every face it crosses."""
    lo, hi = v.min(0), v.max(0)
    xs = np.arange(lo[0] + 0.37 * h, hi[0], h)
    ys = np.arange(lo[1] + 0.61 * h, hi[1], h)
    rays, zs, steps = [], [], []
    for tri in v[f]:
        n_z = np.cross(tri[1] - tri[0], tri[2] - tri[0])[2]
        i0, i1 = np.searchsorted(xs, [tri[:, 0].min(), tri[:, 0].max()])
        j0, j1 = np.searchsorted(ys, [tri[:, 1].min(), tri[:, 1].max()])
        if n_z == 0 or i0 >= i1 or j0 >= j1:
            continue
        X, Y = (g.ravel() for g in np.meshgrid(xs[i0:i1], ys[j0:j1], indexing="ij"))
        (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = tri
        det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        l1 = ((X - x0) * (y2 - y0) - (x2 - x0) * (Y - y0)) / det
        l2 = ((x1 - x0) * (Y - y0) - (X - x0) * (y1 - y0)) / det
        ok = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        ii, jj = (g.ravel() for g in np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij"))
        rays.append((ii * len(ys) + jj)[ok])
        zs.append((z0 + l1 * (z1 - z0) + l2 * (z2 - z0))[ok])
        steps.append(np.full(ok.sum(), -np.sign(n_z)))
    ray, z, step = np.concatenate(rays), np.concatenate(zs), np.concatenate(steps)
    order = np.lexsort((z, ray))
    ray, z, step = ray[order], z[order], step[order]
    total = 0.0
    bounds = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1], True])
    for s, e in zip(bounds[:-1], bounds[1:]):
        w = np.cumsum(step[s:e])[:-1]
        total += float(np.diff(z[s:e])[w > 0].sum())
    return total * h * h


def check_removal(v, f, h, **kw):
    out_v, out_f, res = remove_self_intersections(v, f, **kw)
    assert res.pairs_before > 0 and res.pairs_after == 0
    assert len(find_self_intersections(out_v, out_f)) == 0
    assert crossing_count(out_v, out_f) == 0
    assert_closed_manifold(out_v, out_f)
    expected = positive_volume(v, f, h)
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(expected, rel=0.01)
    # triangles away from the intersections are untouched: every output vertex not found among
    # the input vertices lies near an intersecting face; far faces survive whole or not at all
    pairs = find_self_intersections(v, f)
    hot = v[f[np.unique(pairs)]].reshape(-1, 3)
    edge = np.median(np.linalg.norm(v[f] - v[np.roll(f, -1, axis=1)], axis=2))
    known = {tuple(p) for p in v.tolist()}
    new = np.array([p for p in out_v.tolist() if tuple(p) not in known]).reshape(-1, 3)
    if len(new):
        tri = v[f[np.unique(pairs)]]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        plane = np.abs(((new[:, None] - tri[None, :, 0]) * normal[None]).sum(-1))
        in_box = ((new[:, None] >= tri.min(1)[None] - 1e-3) & (new[:, None] <= tri.max(1)[None] + 1e-3)).all(-1)
        on_hot_face = ((plane < 1e-3) & in_box).any(axis=1)
        near_hot = np.linalg.norm(new[:, None] - hot[None], axis=2).min(axis=1) < 3 * edge
        assert (on_hot_face | near_hot).all()
    far = f[np.linalg.norm(v[f].mean(1)[:, None] - hot[None], axis=2).min(axis=1) > 3 * edge]
    out_keys = {tuple(sorted(map(tuple, t))) for t in out_v[out_f].tolist()}
    kept_far = np.array([tuple(sorted(map(tuple, t))) in out_keys for t in v[far].tolist()])
    return out_v, out_f, res, kept_far


# ---------------------------------------------------------------------------------------------
# constructed cases


def sphere(sub=3, r=10.0):
    s = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return s.vertices.copy(), s.faces.astype(np.int64)


def cap_pushed(depth, sub=3, level=6.0):
    """A sphere whose top cap is pushed down through the bottom."""
    v, f = sphere(sub)
    v[v[:, 2] > level, 2] -= depth
    return v, f


def bent_tube(turns=1.2, sub=3):
    """An ellipsoid bent around a circle by more than a full turn: its ends overlap."""
    v, f = sphere(sub, 1.0)
    half = np.pi * 12 * turns
    angle = (v[:, 0] * half + half) / 12.0
    radius = 12.0 + 3.0 * v[:, 1]
    bent = np.stack([radius * np.cos(angle), radius * np.sin(angle), 3.0 * v[:, 2]], 1)
    return bent, f[:, ::-1].copy()  # the bend mirrors, so flip back to outward


def test_detection_matches_brute_force_and_excludes_neighbours():
    v, f = cap_pushed(18)
    pairs = find_self_intersections(v, f)
    assert len(pairs) > 0 and (pairs[:, 0] < pairs[:, 1]).all()
    # every pair reported really intersects: an edge of one crosses the other (3 at most shared)
    flagged = np.unique(pairs)
    assert pymeshlab_faces(v, f) == len(flagged)
    assert crossing_count(v, f) > 0
    # a clean sphere: neighbours share vertices and edges but nothing is reported
    assert len(find_self_intersections(*sphere(3))) == 0


def test_detection_counts_coplanar_overlap_and_folded_neighbours():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, 0], [3, 0.5, 0], [0.5, 3, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    assert find_self_intersections(v, f).tolist() == [[0, 1]]
    # two faces sharing an edge, the second folded flat onto the first
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.6, 0.6, 0]], float)
    assert find_self_intersections(v, np.array([[0, 1, 2], [1, 0, 3]])).tolist() == [[0, 1]]
    v[3] = [0.6, -0.6, 0]  # unfolded: only the edge is shared
    assert len(find_self_intersections(v, np.array([[0, 1, 2], [1, 0, 3]]))) == 0
    # sharing a vertex and crossing beyond it
    v = np.array([[0, 0, 0], [2, 0, -1], [2, 0, 1], [2, -1, 0], [2, 1, 0]], float)
    assert find_self_intersections(v, np.array([[0, 1, 2], [0, 3, 4]])).tolist() == [[0, 1]]


def test_intersections_between_two_spheres():
    va, fa = sphere(2)
    vb = va + [15.0, 0, 0]
    pairs = find_intersections_between(va, fa, vb, fa)
    assert len(pairs) > 0
    assert (np.linalg.norm(va[fa[pairs[:, 0]]].mean(1) - [7.5, 0, 0], axis=1) < 8).all()
    assert len(find_intersections_between(va, fa, va + [25.0, 0, 0], fa)) == 0


def test_sphere_with_cap_pushed_through():
    out_v, out_f, res, kept_far = check_removal(*cap_pushed(18), h=0.1)
    assert res.faces_split > 0 and res.faces_removed > 0
    assert kept_far.sum() > 40


def test_fold_touching_the_convex_hull():
    # the cap comes out far below the sphere: the lowest hull vertices are on the inverted part
    v, f = cap_pushed(26)
    assert v[:, 2].argmin() in np.flatnonzero(np.abs(v[:, 2] + 20) < 1.0) or v[:, 2].min() < -15
    out_v, out_f, res, _ = check_removal(v, f, h=0.1)
    assert out_v[:, 2].min() > -10.5  # the inverted lump is gone
    assert res.seed_face >= 0


def test_two_overlapping_lobes_are_merged():
    out_v, out_f, res, _ = check_removal(*bent_tube(), h=0.1)
    assert res.shells == 1


def test_thin_fold():
    v, f = sphere(3)
    v[:, 2] *= 0.2
    v[v[:, 2] > 1.5, 2] -= 3.4
    check_removal(v, f, h=0.05)


def test_phantom_fold():
    import core.phantom as phantom

    fold = [o for o in phantom.make_phantom().objects if o.name == phantom.KNOWN["fold"]][0]
    v, f = fold.vertices, fold.faces
    assert pymeshlab_faces(v, f) > 0
    out_v, out_f, res = remove_self_intersections(v, f)
    assert res.pairs_before > 0 and res.pairs_after == 0
    assert pymeshlab_faces(out_v, out_f) == 0
    assert_closed_manifold(out_v, out_f)
    filled = res.cavity_volume
    assert res.volume_after == pytest.approx(positive_volume(v, f, 0.4) + filled, rel=0.01)
    assert filled < 1e-3 * res.volume_after


def test_surface_without_intersections_is_unchanged():
    v, f = sphere(3)
    out_v, out_f, res = remove_self_intersections(v, f)
    assert out_v is not None and np.array_equal(out_v, v) and np.array_equal(out_f, f)
    assert res.pairs_before == res.pairs_after == 0 and res.faces_removed == 0


def test_open_surface_is_closed_unless_close_holes_is_off():
    v, f = sphere(2)
    with pytest.raises(SinewError, match=r"open \(3 boundary edges\)"):
        remove_self_intersections(v, f[1:], close_holes=False)
    out_v, out_f, res = remove_self_intersections(v, f[1:])
    assert res.holes_closed == 1 and res.repair.holes_closed == 1
    assert_closed_manifold(out_v, out_f)


def test_fin_on_an_edge_is_split_off_and_dropped():
    """A fin: a third face on one edge. It is split off into its own sheet, capped onto itself
    (enclosing nothing) and dropped; the sphere comes back whole."""
    v, f = sphere(1)
    a, b = f[0, 0], f[0, 1]
    fin_tip = (v[a] + v[b]) * 0.75
    out_v, out_f, res = remove_self_intersections(np.vstack([v, fin_tip]), np.vstack([f, [[a, b, len(v)]]]))
    assert res.repair.nonmanifold_edges == 1 and res.repair.pieces_dropped == 1
    assert_closed_manifold(out_v, out_f)
    assert len(out_f) == len(f)


@settings(max_examples=8, deadline=None)
@given(depth=st.floats(14.0, 30.0), level=st.floats(3.0, 8.0), angle=st.floats(0.0, 3.1))
def test_pushed_caps_property(depth, level, angle):
    v, f = cap_pushed(depth, sub=2, level=level)
    c, s = np.cos(angle), np.sin(angle)
    v = v @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    out_v, out_f, res = remove_self_intersections(v, f)
    assert res.pairs_after == 0 and crossing_count(out_v, out_f) == 0
    assert_closed_manifold(out_v, out_f)


# ---------------------------------------------------------------------------------------------
# subtraction


def test_subtraction_matches_manifold3d():
    va, fa = sphere(3)
    vb, fb = sphere(3, 7.0)
    vb = vb + [9.0, 1.0, 0.5]
    out_v, out_f, res = subtract_by_region_growing(va, fa, vb, fb)
    assert_closed_manifold(out_v, out_f)
    assert res.pairs_before > 0

    def to_m(v, f):
        return manifold3d.Manifold(manifold3d.Mesh(vert_properties=v.astype(np.float32), tri_verts=f.astype(np.uint32)))

    expected = (to_m(va, fa) - to_m(vb, fb)).volume()
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(expected, rel=0.005)
    # nothing of the result is inside S_b
    centres = out_v[out_f].mean(axis=1)
    assert (np.linalg.norm(centres - [9.0, 1.0, 0.5], axis=1) > 7.0 - 0.2).all()


def test_subtraction_of_disjoint_and_enclosed_surfaces():
    va, fa = sphere(2)
    out_v, out_f, _ = subtract_by_region_growing(va, fa, va + [30.0, 0, 0], fa)
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(mesh.signed_volume(va, fa))
    small = sphere(2, 3.0)
    out_v, out_f, res = subtract_by_region_growing(va, fa, *small)
    assert res.shells == 2  # the enclosed surface becomes a cavity
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(mesh.signed_volume(va, fa) - mesh.signed_volume(*small))


# ---------------------------------------------------------------------------------------------
# degenerate triangles


def test_clean_degenerate_collapses_flips_and_removes_opposite_faces():
    v, f = sphere(3)
    rng = np.random.default_rng(1)
    # pull a few vertices next to a neighbour: short edges
    edges = mesh.unique_edges(f)[0][rng.choice(len(f), 12, replace=False)]
    v[edges[:, 1]] = v[edges[:, 0]] + 0.01 * (v[edges[:, 1]] - v[edges[:, 0]])
    # a cap: vertex pushed onto the middle of its opposite edge (an angle near 180 degrees)
    a, b, c = f[500]
    v[c] = 0.5 * (v[a] + v[b]) + 1e-6 * (v[c] - 0.5 * (v[a] + v[b]))
    # an opposite-face pocket: a separate two-sided triangle
    n = len(v)
    v = np.vstack([v, [[20, 0, 0], [21, 0, 0], [20, 1, 0]]])
    f = np.vstack([f, [[n, n + 1, n + 2], [n, n + 2, n + 1]]])
    out_v, out_f, res = clean_degenerate(v, f, min_edge=0.5, min_angle_deg=0.01)
    assert res.edges_collapsed >= 12 and res.opposite_faces_removed == 2
    assert_closed_manifold(out_v, out_f)
    lengths = np.linalg.norm(out_v[out_f] - out_v[np.roll(out_f, -1, axis=1)], axis=2)
    assert lengths.min() >= 0.5 or res.short_edges_left > 0
    e1 = out_v[np.roll(out_f, -1, 1)] - out_v[out_f]
    e2 = out_v[np.roll(out_f, 1, 1)] - out_v[out_f]
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(e1, e2), axis=2), (e1 * e2).sum(2)))
    ang_ok = ang.min() >= 0.01 or res.needles_left > 0
    assert ang_ok
    assert len(out_v) < len(v)


def test_clean_degenerate_in_a_region_changes_only_that_region():
    v, f = sphere(3)
    edges = mesh.unique_edges(f)[0]
    centre = v[edges].mean(axis=1)
    near_a, near_b = np.argmin(centre[:, 0]), np.argmax(centre[:, 0])  # opposite sides
    for a, b in edges[[near_a, near_b]]:
        v[b] = v[a] + 0.01 * (v[b] - v[a])
    region = v[:, 0] < v[:, 0].min() + 0.3 * np.ptp(v[:, 0])
    out_v, out_f, res = clean_degenerate(v, f, min_edge=0.05, region=region)
    assert res.edges_collapsed == 1 and res.short_edges_left == 0
    assert_closed_manifold(out_v, out_f)
    # the short edge outside the region is still there, and every face away from the region
    # comes back with the same corner positions
    lengths = np.linalg.norm(out_v[out_f] - out_v[np.roll(out_f, -1, axis=1)], axis=2)
    assert np.isclose(lengths.min(), np.linalg.norm(v[edges[near_b, 0]] - v[edges[near_b, 1]]))
    outside = ~region[f].any(axis=1)
    before = {tuple(np.round(v[t].ravel(), 9)) for t in f[outside]}
    after = {tuple(np.round(out_v[t].ravel(), 9)) for t in out_f}
    assert before <= after


def test_clean_degenerate_drops_duplicated_faces():
    v, f = sphere(2)
    out_v, out_f, res = clean_degenerate(v, np.vstack([f, f[:3]]), min_edge=0.1)
    assert res.duplicate_faces_removed == 3 and len(out_f) == len(f)
    assert_closed_manifold(out_v, out_f)


# ---------------------------------------------------------------------------------------------
# real data


def test_acetabulum_cartilage():
    v, f = read_surface(DATA / "cartilage_acetabulum_l.ply")
    assert mesh.topology(f).misoriented_edges == 3
    pairs = find_self_intersections(v, f)
    # Blender's BVHTree.overlap reports 8 ordered = 4 pairs; PyMeshLab flags 6 faces, as we do
    assert len(pairs) >= 4 and len(np.unique(pairs)) == pymeshlab_faces(v, f)
    out_v, out_f, res = remove_self_intersections(v, f)
    assert res.faces_reoriented == 1  # one face was wound the wrong way round
    assert res.pairs_after == 0 and pymeshlab_faces(out_v, out_f) == 0
    assert_closed_manifold(out_v, out_f)
    assert res.volume_after == pytest.approx(res.volume_before, rel=1e-3)
    # only the neighbourhood of the fold changed
    same = np.isin(np.round(v, 9).view([("", float)] * 3).ravel(), np.round(out_v, 9).view([("", float)] * 3).ravel())
    assert same.mean() > 0.99


def test_clean_degenerate_after_a_boolean_leaves_nothing_a_second_pass_would_collapse():
    # a boolean's cut of a fine sphere: a band of needles whose collapses make new short edges, so
    # the cleanup takes several rounds, each after the first looking only where the last changed
    # (and at the short edges it left): nothing it skipped may still be collapsible
    v, f = (np.asarray(x).view(np.ndarray) for x in sphere(4))  # edges ~0.6 mm: the cut makes the short ones

    def to_solid(v, f):
        mesh64 = manifold3d.Mesh64(vert_properties=np.ascontiguousarray(v), tri_verts=f.astype(np.uint32))
        return manifold3d.Manifold(mesh64)

    cut = (to_solid(v, f) - to_solid(v * 0.9 + [6.5, 1.3, 0.7], f)).to_mesh64()
    cv, cf = np.asarray(cut.vert_properties)[:, :3], np.asarray(cut.tri_verts, dtype=np.int64)

    def made_by_cut(u):  # vertices not in the sphere (the cut's, then their collapses' midpoints)
        return ~np.isin(u.view([("", u.dtype)] * 3).ravel(), v.view([("", v.dtype)] * 3).ravel())

    out_v, out_f, res = clean_degenerate(cv, cf, min_edge=0.5, region=made_by_cut(cv))
    assert res.edges_collapsed > 50 and res.short_edges_left > 0  # some a collapse would pinch or fold
    assert_closed_manifold(out_v, out_f)
    _, _, again = clean_degenerate(out_v, out_f, min_edge=0.5, region=made_by_cut(out_v))
    assert again.edges_collapsed == 0 and again.short_edges_left == res.short_edges_left


# ---------------------------------------------------------------------------------------------
# as the scene stores it (float32)

FAR_MM = 10000.0  # float32 steps there are ~1e-3 mm, a scan placed 10 m from the origin


def touching_once_stored():
    """A box and a tetrahedron whose tip stops 1e-4 mm above the box's (tilted) top: clean in
    float64, crossing once the coordinates are float32."""
    rng = np.random.default_rng(0)
    b = trimesh.creation.box(bounds=[[0, 0, -10], [10, 10, 0]])
    va, fa = np.asarray(b.vertices, float), np.asarray(b.faces, np.int64)
    top = va[:, 2] == 0
    va[top, 2] += rng.uniform(0, 1e-3, top.sum())
    tip = np.array([rng.uniform(2, 8), rng.uniform(2, 8), 0.0])
    tv = np.array([tip, tip + [-2, -2, 5], tip + [3, -1, 5], tip + [-1, 3, 5]])
    tf = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 3], [1, 2, 3]])
    v, f = np.vstack([va, tv]) + FAR_MM, np.vstack([fa, tf + len(va)])
    lo, hi = 0.0, 2e-3
    for _ in range(40):  # the lowest tip height without a crossing, then a little above it
        v[len(va), 2] = FAR_MM + (lo + hi) / 2
        lo, hi = ((lo + hi) / 2, hi) if len(find_self_intersections(v, f)) else (lo, (lo + hi) / 2)
    v[len(va), 2] = FAR_MM + hi + rng.uniform(0, 3e-4)
    return v, f


def box_surface(size):
    b = trimesh.creation.box(extents=[size] * 3)
    return np.asarray(b.vertices, float), np.asarray(b.faces, np.int64)


def test_crossings_that_appear_once_stored_are_removed_on_the_stored_coordinates():
    v, f = touching_once_stored()
    assert pymeshlab_faces(v, f) == 0 and len(find_self_intersections(v, f)) == 0
    assert pymeshlab_faces(mesh.as_stored(v), f) > 0  # the case: crossing once stored
    out_v, out_f, result = remove_self_intersections(v, f, stored_as=(np.eye(4), 1.0))
    assert result.crossings_once_stored > 0 and result.clean_as_stored
    assert np.array_equal(mesh.as_stored(out_v), out_v)  # returned as stored: storing changes nothing
    assert crossing_count(out_v, out_f) == 0 and len(find_self_intersections(out_v, out_f)) == 0
    # Not asked of it: PyMeshLab also flags the faces where the shells now touch. The tip poked
    # through by less than a float32 step, so the three points where it is cut off are one point
    # once stored, and the faces between them have no area (touching, not crossing).
    # storing moves the vertices by up to a float32 step (1e-3 mm here, over the box's 100 mm^2 top)
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(mesh.signed_volume(v, f), abs=0.1)
    # stored in a metre scene, the object turned and moved
    turn = trimesh.transformations.rotation_matrix(0.3, [1, 2, 3])
    turn[:3, 3] = [0.5, -2.0, 1.0]
    out_v, out_f, result = remove_self_intersections(v, f, stored_as=(turn, 1000.0))
    assert np.array_equal(mesh.as_stored(out_v, turn, 1000.0), out_v) and result.clean_as_stored
    assert crossing_count(out_v, out_f) == 0


def test_a_clean_surface_as_stored_comes_back_unchanged_and_clean():
    v, f = box_surface(10.0)
    v = mesh.as_stored(v + FAR_MM)
    out_v, out_f, result = remove_self_intersections(v, f, stored_as=(np.eye(4), 1.0))
    assert np.array_equal(out_v, v) and np.array_equal(out_f, f) and result.clean_as_stored
    assert result.crossings_once_stored == 0


def test_only_faces_of_the_known_surface_are_left_out_of_the_stored_check():
    from core.self_intersections.removal import _known_faces

    v, f = box_surface(10.0)
    # renumbered vertices, each face starting at another corner: the same faces
    order = np.random.default_rng(2).permutation(len(v))
    rank = np.argsort(order)
    assert _known_faces(v[order], np.roll(rank[f], 1, axis=1), v, f).all()
    # the diagonal between two triangles of one side turned: their corners are known, they are not
    pairs = [(i, j) for i in range(len(f)) for j in range(i + 1, len(f)) if len(np.intersect1d(f[i], f[j])) == 2]
    i, j = next((i, j) for i, j in pairs if np.allclose(mesh.face_normals(v, f[[i]]), mesh.face_normals(v, f[[j]])))
    shared = [c for c in f[i] if c in f[j]]
    ri, rj = (np.setdiff1d(f[i], shared)[0], np.setdiff1d(f[j], shared)[0])
    turned = f.copy()
    turned[i], turned[j] = [ri, rj, shared[0]], [rj, ri, shared[1]]
    known = _known_faces(v, turned, v, f)
    assert not known[[i, j]].any() and known.sum() == len(f) - 2


def test_points_are_found_by_their_bits_even_when_their_hashes_collide(monkeypatch):
    rng = np.random.default_rng(1)
    known = rng.integers(-3, 3, (500, 3)).astype(float) * 0.5  # many repeated coordinates
    points = np.vstack([known[::3], rng.random((50, 3)), [[-0.0, 0.0, 0.5]]])  # -0.0: other bits
    bits = lambda a: a.view(np.uint64)  # noqa: E731
    expected = np.array([(bits(p) == bits(known)).all(axis=1).any() for p in points])
    assert not expected[-1] and expected[:167].all()
    for hashing in (mesh._row_hash, lambda rows: rows[:, 0] * np.uint64(0)):  # real, all colliding
        monkeypatch.setattr(mesh, "_row_hash", hashing)
        found = mesh.index_in(points, known)
        assert np.array_equal(found >= 0, expected)
        assert (bits(known[found[found >= 0]]) == bits(points[found >= 0])).all()
