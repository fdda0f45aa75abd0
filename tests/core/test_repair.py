"""Repair of what segmentations give (issue 13): non-manifold edges/vertices, open surfaces, cuts of
the field of view, small pieces. The scan-like fixtures (tests/scanlike.py) carry the known answer,
the original surface; results are checked with PyMeshLab (self-intersections, topology) and
manifold3d (a valid closed manifold), which this project did not write."""

import manifold3d
import numpy as np
import pymeshlab
import pytest
import trimesh

from conftest import DATA, real_surface
from core import mesh
from core.errors import SinewError
from core.repair import CUT_PREFIX, cap_holes, ear_clip, repair_surface, split_nonmanifold
from core.self_intersections import remove_self_intersections

import scanlike

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data not present")


def independent_check(v, f):
    """(self-intersecting faces, non-2-manifold edges, boundary edges) by PyMeshLab; and
    manifold3d must accept the surface as a valid closed manifold."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v, float), np.asarray(f, np.int32)))
    topo = ms.get_topological_measures()
    ms.compute_selection_by_self_intersections_per_face()
    crossing = ms.current_mesh().selected_face_number()
    m = manifold3d.Manifold(
        manifold3d.Mesh(vert_properties=np.asarray(v, np.float32), tri_verts=np.asarray(f, np.uint32))
    )
    assert m.status() == manifold3d.Error.NoError
    return crossing, topo["non_two_manifold_edges"], topo["boundary_edges"]


def assert_valid(v, f):
    assert independent_check(v, f) == (0, 0, 0)
    t = mesh.topology(f)
    assert t.closed and t.oriented
    assert mesh.signed_volume(v, f) > 0


def voxel_blocks(*blocks, shape=(12, 12, 8)):
    """A mask of boxes ``(lo, hi)`` of voxel indices, all one label."""
    mask = np.zeros(shape, dtype=bool)
    for lo, hi in blocks:
        mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
    return mask


GRID = scanlike.Grid(np.zeros(3), np.array([1.0, 1.0, 4.0]), (12, 12, 8))


def test_blocks_touching_along_an_edge_and_at_a_corner_become_separate_sheets():
    """Two voxel blocks of one label meeting along one voxel edge, a third meeting one of them at
    a corner: surface nets gives edges of four faces and a pinched vertex, as segmentations do."""
    a = ((1, 1, 1), (4, 4, 3))
    b = ((4, 4, 1), (7, 7, 3))  # meets a along the vertical edge x = y = 4
    c = ((7, 7, 3), (10, 10, 5))  # meets b at the corner (7, 7, 3)
    v, f = scanlike.surface_nets(voxel_blocks(a, b, c), GRID)
    topo = mesh.topology(f)
    assert topo.nonmanifold_edges > 0
    # PyMeshLab sees the same defect
    assert _pymeshlab_topology(v, f)["non_two_manifold_edges"] == topo.nonmanifold_edges
    out_v, out_f, res = remove_self_intersections(v, f, min_piece_volume=10.0)
    assert res.repair.nonmanifold_edges == topo.nonmanifold_edges
    assert res.repair.vertices_split >= 3
    assert res.repair.pieces_dropped == 0 and mesh.topology(out_f).components == 3
    assert_valid(out_v, out_f)
    # the divergence theorem still measures the non-manifold input: the split moved ~0.01 mm
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(mesh.signed_volume(v, f), rel=2e-3)


def _pymeshlab_topology(v, f):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v, float), np.asarray(f, np.int32)))
    return ms.get_topological_measures()


def test_split_keeps_a_manifold_surface_untouched():
    s = trimesh.creation.icosphere(3)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    out_v, out_f, edges, verts, removed = split_nonmanifold(v, f)
    assert (edges, verts, removed) == (0, 0, 0) and out_v is v and np.array_equal(out_f, f)


def sphere(subdivisions=4, radius=10.0):
    s = trimesh.creation.icosphere(subdivisions, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_holes_touching_at_a_vertex_are_both_closed():
    v, f = sphere(3)
    apex = int(np.argmax(v[:, 2]))
    ring = np.flatnonzero((f == apex).any(axis=1))
    # drop two faces around the top vertex that share only that vertex: two loops touching there
    drop = [ring[0]]
    drop += [r for r in ring[1:] if len(set(f[r]) & set(f[ring[0]])) == 1][:1]
    keep = np.setdiff1d(np.arange(len(f)), drop)
    with pytest.raises(SinewError, match="open"):
        remove_self_intersections(v, f[keep], close_holes=False)
    out_v, out_f, res = remove_self_intersections(v, f[keep])
    # the pinch is split, which opens the figure eight of the two loops into one simple loop
    assert res.repair.vertices_split == 1 and res.repair.holes_closed == 1
    assert_valid(out_v, out_f)
    assert mesh.signed_volume(out_v, out_f) == pytest.approx(mesh.signed_volume(v, f), rel=1e-3)


def test_non_planar_non_convex_hole_is_closed_without_crossings():
    """A saddle-shaped, star-like hole: a fan from its centroid would cross the surface."""
    v, f = sphere(5)
    theta = np.arctan2(v[:, 1], v[:, 0])
    star = 4.0 + 2.5 * np.cos(5 * theta)  # non-convex outline
    r_xy = np.hypot(v[:, 0], v[:, 1])
    saddle = v[:, 2] > 6.0 + 1.5 * np.sin(2 * theta)  # non-planar rim
    cut = (saddle & (r_xy < star + 1.0))[f].all(axis=1)
    out_v, out_f, res = remove_self_intersections(v, f[~cut])
    assert res.repair.holes_closed == 1
    assert_valid(out_v, out_f)
    # the cap is inside the sphere's hull: the volume is at most the sphere's
    assert mesh.signed_volume(out_v, out_f) < mesh.signed_volume(v, f)


def test_ear_clip_of_a_comb_covers_its_area():
    """A comb (deeply non-convex): n - 2 triangles, counter-clockwise, exactly the comb's area."""
    top = [(x, 5.0 if i % 2 else 1.0) for i, x in enumerate(np.arange(0, 11.0))]
    poly = np.array([(0.0, 0.0), (10.0, 0.0), *top[::-1]])
    tri = ear_clip(poly)
    assert len(tri) == len(poly) - 2
    a = poly[tri]
    e1, e2 = a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]
    cross = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
    assert (cross > 0).all()
    shoelace = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    assert cross.sum() / 2 == pytest.approx(shoelace)


def test_planar_cut_is_a_named_region_and_a_pinhole_is_not():
    v, f = sphere(4)
    centroid = v[f].mean(axis=1)
    top = centroid[:, 2] > 6.0
    pin = np.flatnonzero(centroid[:, 2] < -9.9)[:1]  # one triangle: a pinhole
    keep = ~top
    keep[pin] = False
    res = cap_holes(v, f[keep])[2]
    assert res.holes_closed == 2
    assert [c.name for c in res.cuts] == [CUT_PREFIX + "1"]
    cut = res.cuts[0]
    assert cut.normal[2] == pytest.approx(1.0, abs=0.05)  # outward: up
    assert cut.rim[:, 2].min() > 5.0
    # the cap's area is the area of its rim's polygon, about pi r^2 at the cut height
    r = np.hypot(cut.rim[:, 0], cut.rim[:, 1]).mean()
    assert cut.area == pytest.approx(np.pi * r * r, rel=0.05)


def test_small_pieces_are_dropped_and_large_ones_kept():
    big_v, big_f = sphere(3, 10.0)
    small_v, small_f = sphere(1, 1.0)  # 4 mm^3
    other_v, other_f = sphere(2, 5.0)  # 520 mm^3: a second real piece
    v = np.vstack([big_v, small_v + 30, other_v - 30])
    f = np.vstack([big_f, small_f + len(big_v), other_f + len(big_v) + len(small_v)])
    _, out_f, res, _ = repair_surface(v, f, min_piece_volume=10.0)
    assert res.pieces_dropped == 1 and res.pieces_kept == 2
    assert res.volume_dropped == pytest.approx(mesh.signed_volume(small_v, small_f))
    assert len(out_f) == len(big_f) + len(other_f)
    assert "dropped 1 small pieces" in " ".join(res.report_lines())


def test_sheet_without_volume_is_one_clear_line():
    v = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    with pytest.raises(SinewError, match="encloses no volume") as err:
        remove_self_intersections(v, np.array([[0, 1, 2]]), name="flat")
    assert "flat" in str(err.value) and "\n" not in str(err.value)


# ----------------------------------------------------------------------------------------------
# scan-like real data


@needs_data
def test_scanlike_fixture_is_a_faithful_segmentation():
    """The fixture itself: voxelised volumes close to the originals, staircase, touching sheets."""
    names = ("fibula_l", "popliteus_l")
    s = scanlike.scan_like({n: real_surface(n) for n in names}, specks=2, touching=2)
    for n in names:
        v, f = s.surfaces[n]
        topo = mesh.topology(f)
        assert topo.boundary_edges == 0 and topo.nonmanifold_edges >= s.touching[n] > 0
        assert topo.components == 1 + s.specks[n]
        assert mesh.signed_volume(v, f) == pytest.approx(mesh.signed_volume(*real_surface(n)), rel=0.03)
        # a 1 x 1 x 4 mm staircase: the extracted surface is within a voxel of the original
        mean, p95 = scanlike.distances(v, f, *real_surface(n))
        assert mean < 1.0 and p95 < 2.0


@needs_data
def test_scanlike_cut_leg_is_repaired_close_to_the_original():
    """Tibia, fibula and two muscles of the lower leg, 1 x 1 x 4 mm, cut through the shafts by the
    field of view, with touching sheets and specks: each comes back closed, oriented, free of
    self-intersections (PyMeshLab, manifold3d), near the original, with its cuts named."""
    names = ("tibia_l", "fibula_l", "tibialis_anterior_l", "popliteus_l")
    z_min, z_max = 250.0, 460.0
    originals = {n: real_surface(n) for n in names}
    s = scanlike.scan_like(originals, z_min=z_min, z_max=z_max, specks=2, touching=2)
    for n in names:
        v, f = s.surfaces[n]
        assert mesh.topology(f).boundary_edges > 0  # open at the field of view
        with pytest.raises(SinewError, match=r"open \(\d+ boundary edges\)"):
            remove_self_intersections(v, f, close_holes=False, name=n)
        out_v, out_f, res = remove_self_intersections(v, f, min_piece_volume=10.0, name=n)
        assert_valid(out_v, out_f)
        assert mesh.topology(out_f).components == 1
        assert res.repair.nonmanifold_edges >= s.touching[n]
        assert res.repair.pieces_dropped >= s.specks[n]
        # one cut per plane of the field of view that passes through the structure
        lo, hi = originals[n][0][:, 2].min(), originals[n][0][:, 2].max()
        assert len(res.repair.cuts) == sum(lo < z < hi for z in (z_min, z_max))
        for c in res.repair.cuts:
            assert np.ptp(c.rim[:, 2]) < 1e-6 and c.rim[0, 2] in (z_min, z_max)
        mean, p95 = scanlike.distances(out_v, out_f, *originals[n], z_range=(z_min, z_max))
        kept = mesh.signed_volume(out_v, out_f) / scanlike.volume_in_slab(*originals[n], z_min, z_max)
        print(
            f"{n}: distance mean {mean:.3f} mm, p95 {p95:.3f} mm, volume kept {kept:.4f}, "
            f"{'; '.join(res.repair.report_lines())}"
        )
        assert mean < 0.4 and p95 < 1.0
        assert 0.97 < kept < 1.01


Z_CUT = 460.0


@pytest.fixture(scope="module")
def cut_model(tmp_path_factory):
    """A scan-like popliteus cut by the field of view at Z_CUT, repaired and tet-meshed; its cap's
    region cut:1 as node set (grown hull of the cap's rim, eq. 8, as for attachments); exported
    to .inp and .feb. Returns (folder, tet nodes, node sets)."""
    from core.export_calculix import write_inp
    from core.export_febio import write_feb
    from core.fe_model import FEModel, Part
    from core.hulls import node_sets, region_hull
    from core.tetmesh import Sizing, tetrahedralize
    from tests.core.test_export import box_tets

    if not DATA.is_dir():
        pytest.skip("../shared/data not present")
    s = scanlike.scan_like({"popliteus_l": real_surface("popliteus_l")}, z_max=Z_CUT)
    v, f, res = remove_self_intersections(*s.surfaces["popliteus_l"], name="popliteus_l")
    cut = res.repair.cuts
    assert [c.name for c in cut] == ["cut:1"]
    hulls = {"cut:1": [region_hull(cut[0].rim, np.arange(len(cut[0].rim)), grow=0.5)]}
    coarse = Sizing(facet_size=6.0, facet_distance=1.0, cell_radius_edge=2.0, cell_size=6.0)
    nodes, tets, _ = tetrahedralize(v, f, sizing=coarse, name="popliteus_l")
    low = np.flatnonzero(nodes[:, 2] < nodes[:, 2].min() + 4.0)
    sets = node_sets(nodes, hulls, min_nodes=3) | {"attachment:tibia_l": low}
    bone_n, bone_t = box_tets((2, 2, 2), (20.0, 20.0, 10.0), nodes.min(axis=0) - (0, 0, 30))
    model = FEModel("cut", [Part("tibia_l", "bone", bone_n, bone_t), Part("popliteus_l", "muscle", nodes, tets, sets)])
    assert model.constraint_problems() == {}
    folder = tmp_path_factory.mktemp("cut")
    write_inp(folder / "cut.inp", model)
    write_feb(folder / "cut.feb", model)
    return folder, nodes, sets


def test_cut_region_holds_the_nodes_on_the_cut(cut_model):
    _, nodes, sets = cut_model
    # the mesher's volume-keeping offset may move the flat cap off the cut by a fraction of the
    # facet distance (gmsh: 0.07 mm); the cap stays flat, at the top of the mesh
    top = nodes[:, 2].max()
    assert abs(top - Z_CUT) < 0.25
    on_cut = np.flatnonzero(np.abs(nodes[:, 2] - top) < 1e-6)
    assert len(on_cut) >= 10 and set(on_cut) <= set(sets["cut:1"])
    assert np.abs(nodes[sets["cut:1"], 2] - Z_CUT).max() <= 0.5 + 1e-3  # within the hull's growth


def test_cut_region_reaches_the_inp_and_ccx_solves(cut_model):
    from tests.core.test_export import inp_model, run_ccx

    folder, _, sets = cut_model
    inp_nodes, _, _, nsets, _ = inp_model(folder / "cut.inp")
    cut_set = nsets["POPLITEUS_L_CUT_1"]
    assert len(cut_set) == len(sets["cut:1"])
    assert all(abs(inp_nodes[k][2] - Z_CUT) <= 0.5 + 1e-3 for k in cut_set)
    proc = run_ccx(folder, "cut")
    assert proc.returncode == 0 and "*ERROR" not in proc.stdout, (proc.stdout + proc.stderr)[-2000:]


def test_cut_region_in_the_inp_read_by_meshio(cut_model):
    meshio = pytest.importorskip("meshio")
    folder, _, sets = cut_model
    m = meshio.read(folder / "cut.inp")
    cut_set = m.point_sets["POPLITEUS_L_CUT_1"]
    assert len(cut_set) == len(sets["cut:1"])
    assert np.abs(m.points[cut_set, 2] - Z_CUT).max() <= 0.5 + 1e-3


def test_cut_region_reaches_the_feb_as_node_set_and_surface(cut_model):
    import xml.etree.ElementTree as ET

    folder, _, sets = cut_model
    root = ET.parse(folder / "cut.feb").getroot()
    feb_nodes = {int(n.get("id")): np.array([float(x) for x in n.text.split(",")]) for n in root.iter("node")}
    feb_set = [el for el in root.iter("NodeSet") if el.get("name") == "popliteus_l_cut_1"]
    assert len(feb_set) == 1
    assert len([t for t in feb_set[0].text.replace(",", " ").split()]) == len(sets["cut:1"])
    surface = [el for el in root.iter("Surface") if el.get("name") == "popliteus_l_cut_1_surface"]
    assert len(surface) == 1
    facets = np.array([[int(x) for x in t.text.split(",")] for t in surface[0].iter("tri3")])
    pts = np.array([[feb_nodes[k] for k in row] for row in facets])
    assert len(facets) >= 10 and np.abs(pts[:, :, 2] - Z_CUT).max() < 0.5
    top = pts[:, :, 2].max()
    assert abs(top - Z_CUT) < 0.25  # the cap, within the mesher's offset
    assert np.median(np.abs(pts[:, :, 2] - top)) < 1e-6  # the cap's facets, one plane
    normal = np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0])
    assert (normal[:, 2] > 0).all()  # outward: up, off the cut


@needs_data
def test_thin_scanlike_structures_are_repaired():
    """Cartilage and a ligament a few voxels thick: surface nets gives dozens of edges of four faces
    and fans that touch themselves; each comes back a valid closed surface near the original."""
    names = ("cartilage_patella_l", "ligament_mcl_l")
    originals = {n: real_surface(n) for n in names}
    s = scanlike.scan_like(originals, specks=1)
    for n in names:
        v, f = s.surfaces[n]
        assert mesh.topology(f).nonmanifold_edges > 0
        out_v, out_f, res = remove_self_intersections(v, f, min_piece_volume=10.0, name=n)
        assert_valid(out_v, out_f)
        mean, p95 = scanlike.distances(out_v, out_f, *originals[n])
        kept = mesh.signed_volume(out_v, out_f) / mesh.signed_volume(*originals[n])
        # the repair's own share: against the (non-manifold) input's divergence-theorem volume
        kept_by_repair = mesh.signed_volume(out_v, out_f) / mesh.signed_volume(v, f)
        print(
            f"{n}: distance mean {mean:.3f} mm, p95 {p95:.3f} mm, volume kept {kept:.3f} of the "
            f"original, {kept_by_repair:.4f} of the scan's; " + "; ".join(res.repair.report_lines())
        )
        assert mean < 0.5 and p95 < 1.5
        assert 0.85 < kept < 1.1  # thin at 4 mm slices: the segmentation itself loses ~10 %
        assert 0.99 < kept_by_repair < 1.01


@needs_data
def test_tendon_stage_repairs_an_open_muscle_first():
    """A muscle cut at the top by the field of view and missing its tendon: the tendon stage
    repairs it first (as stage 4 would) and hands back the cut's rim."""
    from core.tendons import repair_and_generate_tendon

    v0, f0 = real_surface("gastrocnemius_lateral_head_l")
    s = scanlike.scan_like({"g": (v0, f0)}, z_max=480.0)
    v, f = s.surfaces["g"]
    out_v, out_f, result, repaired = repair_and_generate_tendon(
        v, f, repair_options={"min_piece_volume": 10.0}, foot_top_height=150.0, superior=np.array([0.0, 0.0, 1.0])
    )
    assert result.status == "generated" and repaired.holes_closed == 1
    assert [c.name for c in repaired.cuts] == ["cut:1"]
    assert np.ptp(repaired.cuts[0].rim[:, 2]) < 1e-6
    assert mesh.topology(out_f).closed and out_v[:, 2].min() < 151.0
