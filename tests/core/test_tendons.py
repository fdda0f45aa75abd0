"""Tendon generation (paper 3.4): constructed muscles, the phantom and the real lower leg.

Self-intersections are checked independently of Sinew's own detector: PyMeshLab's per-face
self-intersection selection (wheels for Python 3.11 and 3.13, where CGAL has none) finds the
candidates; its floating-point test also flags faces that only come close (MeshLab issue 50,
seen here on tapered tendons), so each flagged pair is confirmed with an exact edge-triangle test.
"""

from fractions import Fraction
from itertools import combinations
from pathlib import Path

import numpy as np
import pymeshlab
import pytest

from core.errors import SinewError
from core.mesh import signed_volume, topology
from core.tendons import END_SCALE, bottom_region, foot_top, generate_tendon, superior_from_tibia

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
LOWER_LEG = SHARED / "data" / "scenes" / "vhf_lower_leg_l.json"
Z = np.array([0.0, 0.0, 1.0])


def _orient3d(a, b, c, d):
    """Exact sign of the volume of tetrahedron (a, b, c, d)."""
    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = ([Fraction(x) - Fraction(y) for x, y in zip(p, d)] for p in (a, b, c))
    det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
    return (det > 0) - (det < 0)


def _edge_meets_triangle(p, q, tri):
    """Does segment p-q meet the closed triangle (not coplanar with it)?"""
    sp, sq = _orient3d(*tri, p), _orient3d(*tri, q)
    if sp * sq > 0 or sp == sq == 0:
        return False
    sides = [_orient3d(p, q, tri[k], tri[(k + 1) % 3]) for k in range(3)]
    return min(sides) >= 0 or max(sides) <= 0


def self_intersecting_pairs(v, f):
    """Pairs of faces without a common vertex that intersect: PyMeshLab's candidates, confirmed
    exactly (an edge of one meets the other triangle)."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int32)))
    assert ms.current_mesh().face_number() == len(f)
    ms.compute_selection_by_self_intersections_per_face()
    flagged = np.flatnonzero(ms.current_mesh().face_selection_array())
    pairs = 0
    for i, j in combinations(flagged.tolist(), 2):
        if set(f[i]) & set(f[j]):
            continue
        ti, tj = v[f[i]].tolist(), v[f[j]].tolist()
        pairs += any(_edge_meets_triangle(a, b, tj) for a, b in zip(ti, ti[1:] + ti[:1])) or any(
            _edge_meets_triangle(a, b, ti) for a, b in zip(tj, tj[1:] + tj[:1])
        )
    return pairs


def revolved(profile, segments=32):
    """Closed surface of revolution about z: ``profile`` (k, 2) of (radius, z) from the bottom
    pole to the top pole, both poles excluded. Outward faces."""
    profile = np.asarray(profile, dtype=float)
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    rings = np.stack(
        [profile[:, :1] * np.cos(phi), profile[:, :1] * np.sin(phi), np.repeat(profile[:, 1:], segments, axis=1)],
        axis=2,
    )
    bottom = [0, 0, profile[0, 1] - 0.5 * abs(profile[1, 1] - profile[0, 1]) - 1e-9]
    top = [0, 0, profile[-1, 1] + 0.5 * abs(profile[-1, 1] - profile[-2, 1]) + 1e-9]
    v = np.vstack([rings.reshape(-1, 3), bottom, top])
    k, s = len(profile), segments
    idx = np.arange(k * s).reshape(k, s)
    a, b, c, d = idx[:-1], np.roll(idx[:-1], -1, 1), idx[1:], np.roll(idx[1:], -1, 1)
    quads = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    cap0 = np.stack([np.full(s, k * s), np.roll(idx[0], -1), idx[0]], -1)
    cap1 = np.stack([np.full(s, k * s + 1), idx[-1], np.roll(idx[-1], -1)], -1)
    f = np.concatenate([quads, cap0, cap1]).astype(np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f


def capsule_muscle(bottom_z=60.0, radius=10.0, length=80.0, seed=0):
    """Ellipsoid-ended muscle belly, slightly noisy, lowest point near ``bottom_z``."""
    t = np.linspace(0.02, 0.98, 30)
    z = bottom_z + t * length
    r = radius * np.sqrt(np.clip(1 - (2 * t - 1) ** 2, 0, None)) + 1.0
    v, f = revolved(np.stack([r, z], 1))
    v += np.random.default_rng(seed).normal(0, 0.05, v.shape)
    return v, f


def dimpled_muscle(bottom_z=60.0):
    """A bottom with a deep dimple: lowest on a ring; the dimple's walls are steeper than 60°,
    its ceiling faces down, so the grown region has the ceiling as an island."""
    profile = [
        (3.0, bottom_z + 10.0),
        (3.5, bottom_z + 6.0),
        (4.0, bottom_z + 2.0),
        (6.0, bottom_z),
        (9.0, bottom_z + 0.5),
        (10.0, bottom_z + 4.0),
    ]
    profile += [(10.0, bottom_z + 4.0 + 3.0 * i) for i in range(1, 20)]
    return revolved(profile, segments=36)


def test_the_independent_check_sees_a_fold():
    """The self-intersection check is not vacuous: a band of a capsule pushed through its
    opposite wall is found, the clean capsule is not."""
    v, f = capsule_muscle()
    assert self_intersecting_pairs(v, f) == 0
    band = (np.abs(v[:, 2] - 100.0) < 3.0) & (v[:, 0] > 0)
    v = v.copy()
    v[band, 0] -= 25.0
    assert self_intersecting_pairs(v, f) > 0


def diameter(points, superior):
    """Largest distance between two points across ``superior`` (brute force)."""
    p = points - np.outer(points @ superior, superior)
    return float(np.sqrt(((p[:, None] - p[None]) ** 2).sum(axis=2).max()))


def loop_centroid(points, superior):
    """Area centroid of a planar loop in the transverse plane (shoelace in a 2-D basis)."""
    e1 = np.cross(superior, [1.0, 0, 0] if abs(superior[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(superior, e1)
    x, y = points @ e1, points @ e2
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    cx = ((x + np.roll(x, -1)) * cross).sum() / (3 * cross.sum())
    cy = ((y + np.roll(y, -1)) * cross).sum() / (3 * cross.sum())
    return cx * e1 + cy * e2 + (points @ superior).mean() * superior


def check_generated(v0, f0, v, f, r, top, superior):
    n = len(v0)
    topo = topology(f)
    assert topo.closed and topo.oriented and topo.components == 1
    assert signed_volume(v, f) > signed_volume(v0, f0)
    h = v @ superior
    assert abs(h.min() - top) <= 2.0
    untouched = np.setdiff1d(np.arange(n), r.tendon_vertices)
    np.testing.assert_array_equal(v[untouched], v0[untouched])
    kept_faces = np.setdiff1d(np.arange(len(f0)), np.concatenate([r.bottom_faces, r.split_faces]))
    np.testing.assert_array_equal(f[kept_faces], f0[kept_faces])
    # rows: every row is one loop, consecutive rows 2 mm apart along superior within 10 %
    rows = np.asarray(r.rows)
    assert rows.ndim == 2 and len(rows) >= 2
    spacing = -np.diff(v[rows] @ superior, axis=0)
    assert np.all(np.abs(spacing - 2.0) <= 0.2)
    # the foot attachment is the lowest part, all new or moved, within reach of the foot
    att = r.foot_attachment_vertices
    assert len(att) >= 3 and np.isin(att, r.tendon_vertices).all()
    assert np.all(h[att] - top <= 2.0 + 1e-9)
    # the taper: the end is end_scale times as wide as the loop (1000 Taubin iterations shrink a
    # thin tube's free end by up to ~20 %, the straight prism's too)
    assert r.end_width_mm == pytest.approx(diameter(v[rows[-1]], superior), rel=1e-9)
    assert r.end_width_mm == pytest.approx(r.end_scale * diameter(v[rows[0]], superior), rel=0.25)
    assert self_intersecting_pairs(v, f) == 0


def volume_below(v, f, height):
    """Volume of the solid ``(v, f)`` below the plane z = ``height`` (manifold3d's trim)."""
    import manifold3d as m3

    solid = m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(v), tri_verts=f.astype(np.uint32)))
    return solid.trim_by_plane([0.0, 0.0, -1.0], -height).volume()


@pytest.mark.parametrize("theta", [45.0, 60.0])
@pytest.mark.parametrize("end_scale", [1.0, END_SCALE])
def test_capsule_above_box_foot(theta, end_scale):
    v0, f0 = capsule_muscle()
    foot = np.array([[x, y, z] for x in (-30, 30) for y in (-20, 20) for z in (-40, 5.0)])
    top = foot_top(foot, Z)
    assert top == 5.0
    v, f, r = generate_tendon(
        v0, f0, foot_top_height=top, superior=Z, theta_deg=theta, end_scale=end_scale, min_end_width=0.0
    )
    assert r.status == "generated" and r.end_scale == end_scale
    check_generated(v0, f0, v, f, r, top, Z)
    # the added volume (smoothing aside): the loop's cross-section swept over the drop, its area
    # scaled by σ² with σ going linearly from 1 to end_scale, minus what the cap lost by its
    # transverse scaling (its volume times 1 - end_scale²)
    loop = v[r.rows[0]]
    x, y = loop[:, 0], loop[:, 1]
    area = 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    wall = area * r.moved_mm * (1 + end_scale + end_scale**2) / 3
    cap = volume_below(v0, f0, r.cut_height_mm)
    added = signed_volume(v, f) - signed_volume(v0, f0)
    assert added == pytest.approx(wall - (1 - end_scale**2) * cap, rel=0.15)
    assert r.moved_mm == pytest.approx(v0[:, 2].min() - top)
    d = r.as_dict()
    assert d["status"] == "generated" and d["rows"] == len(r.rows)
    assert abs(d["gap_to_bone_mm"]) <= 2.0


@pytest.mark.parametrize("end_scale", [1.0, 0.7, END_SCALE, 0.1])
def test_taper_scales_rows_and_cap_about_the_loop_centroid(end_scale):
    v0, f0 = dimpled_muscle()  # its loop is not centred on the z axis after this shift
    v0 = v0 * [1.0, 0.6, 1.0] + [3.0, -2.0, 0.0]
    v, f, r = generate_tendon(
        v0, f0, foot_top_height=10.0, superior=Z, end_scale=end_scale, min_end_width=0.0, smooth_iterations=0
    )
    rows = v[r.rows]
    n = len(rows) - 1
    centre = loop_centroid(rows[0], Z)
    across = (rows[0] - centre)[:, :2]
    sigma = 1 - (1 - end_scale) * np.arange(n + 1) / n
    np.testing.assert_allclose(rows[..., :2] - centre[:2], sigma[:, None, None] * across, atol=1e-9)
    heights = rows[0, 0, 2] - r.moved_mm * np.arange(n + 1) / n
    np.testing.assert_allclose(rows[..., 2] - heights[:, None], 0.0, atol=1e-9)
    # the moved part: down by the drop, across scaled by end_scale about the same centre; it
    # includes the points where the cut crosses the dimple's walls, so compared with the straight
    # extrusion (same topology) rather than with the input
    moved = np.setdiff1d(np.unique(f[r.bottom_faces]), r.rows[-1])
    straight, f_straight, _ = generate_tendon(
        v0, f0, foot_top_height=10.0, superior=Z, end_scale=1.0, min_end_width=0.0, smooth_iterations=0
    )
    np.testing.assert_array_equal(f, f_straight)
    np.testing.assert_allclose(v[moved, 2], straight[moved, 2], atol=1e-9)
    np.testing.assert_allclose(v[moved, :2] - centre[:2], end_scale * (straight[moved, :2] - centre[:2]), atol=1e-9)
    inputs = moved[moved < len(v0)]
    assert len(inputs) > 10
    np.testing.assert_allclose(straight[inputs], v0[inputs] - [0, 0, r.moved_mm], atol=1e-9)
    assert r.end_width_mm == pytest.approx(end_scale * diameter(rows[0], Z), rel=1e-9)
    assert v[:, 2].min() == pytest.approx(10.0, abs=1e-9)
    topo = topology(f)
    assert topo.closed and topo.oriented and self_intersecting_pairs(v, f) == 0
    if end_scale == 1.0:  # the paper's straight extrusion: every row a translated copy of the loop
        np.testing.assert_array_equal(rows[..., :2], np.broadcast_to(rows[0, :, :2], rows[..., :2].shape))


def test_bottom_region_is_the_papers_growth():
    from core.mesh import face_components, face_normals

    v0, f0 = capsule_muscle()
    region = bottom_region(v0, f0, Z, 60.0)
    lowest = int(np.argmin(v0[:, 2]))
    seeds = (f0 == lowest).any(axis=1)
    assert region[seeds].all()
    steep = face_normals(v0, f0) @ -Z <= np.cos(np.radians(60.0))
    assert not (region & steep & ~seeds).any()
    assert face_components(f0[region])[0] == 1
    assert region.sum() < bottom_region(v0, f0, Z, 80.0).sum()


def test_any_superior_axis_gives_the_rotated_result():
    v0, f0 = capsule_muscle()
    v, f, r = generate_tendon(v0, f0, foot_top_height=5.0, superior=Z)
    angle = np.radians(50)
    rot = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    rot = rot @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    vr, fr, rr = generate_tendon(v0 @ rot.T, f0, foot_top_height=5.0, superior=rot @ Z)
    np.testing.assert_array_equal(fr, f)
    np.testing.assert_allclose(vr, v @ rot.T, atol=1e-6)
    np.testing.assert_array_equal(rr.foot_attachment_vertices, r.foot_attachment_vertices)


def test_muscle_already_reaching_the_foot_is_returned_unchanged():
    v0, f0 = capsule_muscle(bottom_z=60.0)
    v, f, r = generate_tendon(v0, f0, foot_top_height=70.0, superior=Z)
    assert r.status == "already_reaches"
    assert r.gap_to_bone_mm < 0
    np.testing.assert_array_equal(v, v0)
    np.testing.assert_array_equal(f, f0)
    assert len(r.tendon_vertices) == 0 and len(r.foot_attachment_vertices) == 0
    assert r.as_dict()["status"] == "already_reaches"


def test_concave_bottom_region_is_made_a_disk():
    v0, f0 = dimpled_muscle()
    v, f, r = generate_tendon(v0, f0, foot_top_height=10.0, superior=Z)
    assert r.islands_absorbed > 0  # the dimple's ceiling, enclosed by the moving ring
    check_generated(v0, f0, v, f, r, 10.0, Z)
    part = f[r.bottom_faces]
    t = topology(part)
    n_e = (3 * len(part) + t.boundary_edges) // 2
    assert t.components == 1 and len(np.unique(part)) - n_e + len(part) == 1  # a disk


def test_bad_input_raises_sinew_error():
    v0, f0 = capsule_muscle()
    with pytest.raises(SinewError, match="closed"):
        generate_tendon(v0, f0[1:], foot_top_height=5.0, superior=Z)
    with pytest.raises(SinewError, match="θ"):
        generate_tendon(v0, f0, foot_top_height=5.0, superior=Z, theta_deg=95)
    with pytest.raises(SinewError, match="superior"):
        generate_tendon(v0, f0, foot_top_height=5.0, superior=[0, 0, 0])
    for bad in (0.0, -0.2, 1.5, float("nan")):
        with pytest.raises(SinewError, match="end scale"):
            generate_tendon(v0, f0, foot_top_height=5.0, superior=Z, end_scale=bad)


def test_other_shells_are_left_alone():
    low, f_low = capsule_muscle(bottom_z=60.0)
    high, f_high = capsule_muscle(bottom_z=100.0, radius=4.0, length=20.0)
    high += [40.0, 0.0, 0.0]
    v0, f0 = np.vstack([low, high]), np.vstack([f_low, f_high + len(low)])
    v, f, r = generate_tendon(v0, f0, foot_top_height=5.0, superior=Z)
    np.testing.assert_array_equal(v[len(low) : len(v0)], high)
    tv = r.tendon_vertices
    assert not ((tv >= len(low)) & (tv < len(v0))).any()
    assert topology(f).components == 2 and self_intersecting_pairs(v, f) == 0


def test_superior_from_tibia_points_to_the_plateau():
    from core.phantom import make_phantom

    tibia = make_phantom().get("tibia").vertices
    assert superior_from_tibia(tibia) @ Z > 0.99
    assert superior_from_tibia(tibia * [1, 1, -1]) @ Z < -0.99


def test_phantom_soleus_reaches_the_foot():
    from core.phantom import KNOWN, make_phantom

    ds = make_phantom()
    muscle, bone = KNOWN["missing_tendon"]
    obj = ds.get(muscle)
    assert obj.missing_tendon == bone
    top = foot_top(ds.get(bone).vertices, ds.superior)
    v, f, r = generate_tendon(obj.vertices, obj.faces, foot_top_height=top, superior=ds.superior)
    check_generated(obj.vertices, obj.faces, v, f, r, top, ds.superior)
    assert r.length_mm == pytest.approx(obj.vertices[:, 2].min() - top, rel=0.1)
    for att in obj.attachments:  # the proximal attachments are far from the bottom: untouched
        np.testing.assert_array_equal(v[att.vertices], obj.vertices[att.vertices])


@pytest.fixture(scope="module")
def lower_leg():
    assert LOWER_LEG.exists(), "the real data in ../shared/data are missing"
    from core.dataset import load_manifest

    return load_manifest(LOWER_LEG)


def test_superior_from_real_tibia(lower_leg):
    axis = superior_from_tibia(lower_leg.get("tibia_l").vertices)
    assert axis @ lower_leg.superior > 0.95


@pytest.mark.parametrize("muscle", ["soleus_l", "gastrocnemius_medial_head_l", "gastrocnemius_lateral_head_l"])
def test_real_muscles_reach_the_calcaneus(lower_leg, muscle):
    obj = lower_leg.get(muscle)
    assert obj.missing_tendon == "calcaneus_l"
    calcaneus = lower_leg.get("calcaneus_l")
    top = float((calcaneus.vertices @ lower_leg.superior).max())
    v, f, r = generate_tendon(
        obj.vertices,
        obj.faces,
        foot_top_height=foot_top(calcaneus.vertices, lower_leg.superior),
        superior=lower_leg.superior,
    )
    assert r.status == "generated" and r.moved_mm > 35
    check_generated(obj.vertices, obj.faces, v, f, r, top, lower_leg.superior)
    for att in obj.attachments:
        np.testing.assert_array_equal(v[att.vertices], obj.vertices[att.vertices])


def test_taper_stops_at_the_minimum_end_width():
    v0, f0 = capsule_muscle()
    foot = np.array([[x, y, z] for x in (-30, 30) for y in (-20, 20) for z in (-40, 5.0)])
    top = foot_top(foot, Z)
    v1, _, free = generate_tendon(v0, f0, foot_top_height=top, superior=Z, end_scale=1.0)
    loop_width = diameter(v1[free.rows[0]], Z)
    v, f, r = generate_tendon(v0, f0, foot_top_height=top, superior=Z, end_scale=0.1, min_end_width=0.5 * loop_width)
    assert r.end_scale == pytest.approx(0.5, rel=0.05)
    assert r.end_width_mm == pytest.approx(0.5 * loop_width, rel=0.25)
    assert topology(f).closed and self_intersecting_pairs(v, f) == 0
