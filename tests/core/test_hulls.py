import numpy as np
import pytest
from scipy.spatial import ConvexHull, Delaunay

from core.errors import SinewError
from core.hulls import FLAT_THICKNESS, node_sets, object_hulls, points_inside, region_hull
from core.mesh import signed_volume, topology


def sphere_points(n, radius=20.0, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


def inside_by_delaunay(hull_vertices, points):
    """Independent containment test: Qhull's Delaunay tets of the hull vertices."""
    return Delaunay(hull_vertices).find_simplex(points) >= 0


def assert_closed_outward_convex(hv, hf):
    topo = topology(hf)
    assert topo.closed and topo.oriented and topo.components == 1
    assert signed_volume(hv, hf) > 0
    # convex with outward faces: every hull vertex lies behind every face plane
    n = np.cross(hv[hf[:, 1]] - hv[hf[:, 0]], hv[hf[:, 2]] - hv[hf[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dist = (hv @ n.T) - np.einsum("ij,ij->i", n, hv[hf[:, 0]])
    assert dist.max() < 1e-6


def test_hull_contains_its_points_and_is_a_closed_convex_solid():
    v = np.random.default_rng(1).normal(size=(400, 3)) * [30, 10, 5]
    idx = np.arange(0, 400, 3)
    hv, hf = region_hull(v, idx, grow=0.5)
    assert_closed_outward_convex(hv, hf)
    assert points_inside(hv, hf, v[idx]).all()
    assert inside_by_delaunay(hv, v[idx]).all()


def test_grown_hull_of_a_sphere_is_the_sphere_grown_by_grow():
    r, grow = 20.0, 0.5
    p = sphere_points(2000, r)
    hv, hf = region_hull(p, np.arange(len(p)), grow=grow)
    radial = np.linalg.norm(hv, axis=1)
    np.testing.assert_allclose(radial, r + grow, atol=2e-3)  # moved by grow, almost radially
    plain_v, plain_f = region_hull(p, np.arange(len(p)), grow=0.0)
    np.testing.assert_allclose(np.linalg.norm(plain_v, axis=1), r, atol=1e-9)
    vol_ratio = signed_volume(hv, hf) / signed_volume(plain_v, plain_f)
    assert vol_ratio == pytest.approx(((r + grow) / r) ** 3, rel=2e-3)


def test_grown_hull_distance_is_grow_on_an_irregular_patch():
    v = np.random.default_rng(2).normal(size=(300, 3)) * [20, 8, 3]
    grow = 0.7
    hv0, _ = region_hull(v, np.arange(300), grow=0.0)
    hv, hf = region_hull(v, np.arange(300), grow=grow)
    eq = ConvexHull(hv0).equations  # independent planes of the plain hull (outward unit normals)
    plane_dist = (hv @ eq[:, :3].T + eq[:, 3]).max(axis=1)  # <= true distance to the hull
    vertex_dist = np.linalg.norm(hv[:, None] - hv0[None], axis=2).min(axis=1)  # >= true distance
    assert vertex_dist.max() <= grow + 1e-9
    assert plane_dist.min() > 0.3 * grow  # every grown vertex is clearly outside the plain hull
    assert np.median(plane_dist) > 0.8 * grow
    assert (hv0 @ ConvexHull(hv).equations[:, :3].T + ConvexHull(hv).equations[:, 3] < 0).all()


@pytest.mark.parametrize("n", [1, 2, 3])
def test_fewer_than_four_points_give_a_small_closed_solid(n):
    v = np.array([[0.0, 0, 0], [5, 1, 0], [2, 4, 1]])[:n] + 100.0
    for grow in (0.0, 0.5):
        hv, hf = region_hull(v, np.arange(n), grow=grow)
        assert_closed_outward_convex(hv, hf)
        assert points_inside(hv, hf, v).all()
        assert np.abs(hv - v.mean(axis=0)).max() <= np.abs(v - v.mean(axis=0)).max() + FLAT_THICKNESS * 2 + grow


def test_flat_patch_is_thickened_and_grown():
    rng = np.random.default_rng(3)
    disc = np.c_[rng.uniform(-10, 10, (200, 2)), np.full(200, 50.0)]
    hv, hf = region_hull(disc, np.arange(200), grow=0.5)
    assert_closed_outward_convex(hv, hf)
    assert points_inside(hv, hf, disc).all()
    above = disc + [0, 0, 0.2]
    assert points_inside(hv, hf, above[np.abs(above[:, :2]).max(axis=1) < 8]).all()
    assert not points_inside(hv, hf, disc + [0, 0, 1.0]).any()  # further than the 0.5 mm growth


def test_points_inside_agrees_with_delaunay():
    v = np.random.default_rng(4).normal(size=(200, 3)) * 10
    hv, hf = region_hull(v, np.arange(200), grow=1.0)
    q = np.random.default_rng(5).uniform(-35, 35, (20000, 3))
    mask = points_inside(hv, hf, q)
    # exclude points within 1e-6 of the surface, where both tests may legitimately differ
    eq = ConvexHull(hv).equations
    clear = np.abs(q @ eq[:, :3].T + eq[:, 3]).min(axis=1) > 1e-6
    assert 0 < mask.sum() < len(q)
    np.testing.assert_array_equal(mask[clear], inside_by_delaunay(hv, q)[clear])


def test_bad_regions_raise_sinew_error():
    v = np.zeros((10, 3))
    with pytest.raises(SinewError, match="no vertices"):
        region_hull(v, [])
    with pytest.raises(SinewError, match="out of range"):
        region_hull(v, [3, 10])
    with pytest.raises(SinewError, match="growth"):
        region_hull(v, [1, 2, 3, 4], grow=-1)


def test_node_sets_on_a_cylinder_tet_mesh_match_an_independent_check():
    # a "phantom-like" cylinder: points on a grid inside radius 10, z 0..60, Delaunay tets
    g = np.mgrid[-10:10.1:1.25, -10:10.1:1.25, 0:60.1:1.5].reshape(3, -1).T
    nodes = g[np.hypot(g[:, 0], g[:, 1]) <= 10.0]
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)

    def ring(z, r=10.0):
        return np.c_[r * np.cos(ang), r * np.sin(ang), np.full(len(ang), z)]

    surface = np.concatenate([ring(z) for z in np.arange(0, 60.1, 2.0)])
    top = np.flatnonzero(surface[:, 2] >= 52)  # attachment: the top 8 mm of the wall
    side = np.flatnonzero((surface[:, 2] <= 10) & (surface[:, 0] > 5))  # tendon: a patch low on +x
    hulls = {
        "attachment:bone": region_hull(surface, top, grow=0.5),
        "tendon": [region_hull(surface, side, grow=0.5), region_hull(surface, top, grow=0.5)],
    }
    sets = node_sets(nodes, hulls)
    att = sets["attachment:bone"]
    assert att.dtype == np.int64 and len(att) > 0
    expected = np.flatnonzero(nodes[:, 2] >= 52 - 0.5 - 1e-9)  # the hull of the wall rings is the full disc slab
    near_edge = np.abs(nodes[:, 2] - 51.5) < 0.3
    np.testing.assert_array_equal(
        np.setdiff1d(att, np.flatnonzero(near_edge)), np.setdiff1d(expected, np.flatnonzero(near_edge))
    )
    hv, _ = hulls["attachment:bone"]
    np.testing.assert_array_equal(np.sort(att), np.flatnonzero(inside_by_delaunay(hv, nodes)))
    tendon = sets["tendon"]
    assert set(att) < set(tendon)  # the union of both regions
    low = np.setdiff1d(tendon, att)
    assert len(low) > 0 and (nodes[low, 2] <= 10.5).all() and (nodes[low, 0] > 4).all()


def test_phantom_attachment_vertices_fall_in_their_own_hulls(phantom):
    obj = phantom.get("tibialis_anterior")
    hulls = object_hulls(obj)
    assert set(hulls) == {"attachment:tibia", "tendon"}
    sets = node_sets(obj.vertices, hulls)
    assert set(obj.attachments[0].vertices) <= set(sets["attachment:tibia"])
    assert set(obj.tendons[0]) <= set(sets["tendon"])
    # the regions are local: the tendon (z < 135) and the attachment (z > 280) do not meet
    assert not set(sets["tendon"]) & set(sets["attachment:tibia"])
    assert len(sets["tendon"]) < 0.5 * len(obj.vertices)


def test_object_hulls_need_the_file_order_vertex_list(phantom):
    obj = phantom.get("soleus")
    with pytest.raises(SinewError, match="file order"):
        object_hulls(obj, vertices=obj.vertices[:-1])


def test_phantom_soleus_tet_node_sets(phantom):
    from core.tetmesh import MUSCLE_SIZING, tetrahedralize

    obj = phantom.get("soleus")
    hulls = object_hulls(obj)
    nodes, _, _ = tetrahedralize(obj.vertices, obj.faces, sizing=MUSCLE_SIZING)
    sets = node_sets(nodes, hulls)
    for att in obj.attachments:
        got = sets[f"attachment:{att.bone}"]
        assert len(got) > 0
        ((hv, _),) = hulls[f"attachment:{att.bone}"]
        np.testing.assert_array_equal(got, np.flatnonzero(inside_by_delaunay(hv, nodes)))
        # attachment vertices were taken above z = 250: their grown hull cannot reach below
        assert nodes[got, 2].min() > obj.vertices[att.vertices, 2].min() - 0.5 - 1e-9
    assert not set(sets["attachment:tibia"]) & set(sets["attachment:fibula"])


def test_a_region_smaller_than_the_tet_spacing_still_gets_its_nearest_nodes():
    grid = np.stack(np.meshgrid(*[np.arange(0.0, 10.1, 2.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    tiny = np.array([[5.0, 5.0, 5.0], [5.3, 5.0, 5.0], [5.0, 5.3, 5.0], [5.0, 5.0, 5.3]])
    hull = region_hull(tiny, np.arange(4), grow=0.1)
    assert len(node_sets(grid, {"attachment:bone": hull})["attachment:bone"]) == 0
    got = node_sets(grid, {"attachment:bone": hull}, min_nodes=3)["attachment:bone"]
    assert len(got) == 3
    distance = np.linalg.norm(grid - tiny.mean(axis=0), axis=1)
    assert distance[got].max() <= np.sort(distance)[7] + 1e-9  # corners of the grid cell around it
