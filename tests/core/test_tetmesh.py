import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import SCENES, real_surface
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, Delaunay

from core.errors import SinewError
from core.mesh import signed_volume, topology
from core.phantom import swept_tube
from core.tetmesh import (
    BONE_SIZING,
    MUSCLE_SIZING,
    Sizing,
    cgal_available,
    check_tet_output,
    clean_tets,
    expected_tets,
    gmsh_unavailable,
    nonmanifold_vertices,
    sizing_for_role,
    surface_problem,
    tet_boundary_faces,
    tet_element_quality,
    tet_quality,
    tetrahedralize,
    tetrahedralize_in_subprocess,
)
from core.workers import FAULT_VARIABLE, WorkerCrash, call_in_subprocess

needs_cgal = pytest.mark.skipif(
    not cgal_available(), reason="the optional cgal package is not installed (no wheels for Python 3.13)"
)
needs_gmsh = pytest.mark.skipif(gmsh_unavailable() is not None, reason=f"gmsh: {gmsh_unavailable()}")


# --- independent checks ---------------------------------------------------------------------------


def volumes(nodes, tets):
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def face_incidence(tets):
    """Sparse tet x face incidence (faces as sorted node triples, via np.unique)."""
    tri = np.sort(
        np.concatenate([tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]], tets[:, [1, 2, 3]]]), axis=1
    )
    _, face_id = np.unique(tri, axis=0, return_inverse=True)
    owner = np.tile(np.arange(len(tets)), 4)
    return sp.csr_matrix((np.ones(len(owner)), (owner, face_id.reshape(-1))))


def face_neighbour_counts(tets):
    inc = face_incidence(tets)
    shared = np.asarray(inc.sum(axis=0)).ravel() == 2
    return np.asarray(inc[:, shared].sum(axis=1)).ravel()


def n_components(tets):
    adj = face_incidence(tets)
    return connected_components(adj @ adj.T, directed=False)[0]


def assert_clean_mesh(nodes, tets, result, surface_volume, rel=0.03):
    assert nodes.dtype == np.float64 and nodes.shape[1] == 3
    assert tets.dtype == np.int64 and tets.shape[1] == 4
    vol = volumes(nodes, tets)
    assert (vol > 0).all()
    assert face_neighbour_counts(tets).min() >= 2  # no loose tets left
    assert n_components(tets) == 1
    assert np.array_equal(np.unique(tets), np.arange(len(nodes)))  # every node used
    assert vol.sum() == pytest.approx(surface_volume, rel=rel)
    assert (result.nodes, result.elements, result.inverted) == (len(nodes), len(tets), 0)
    assert result.volume_mm3 == pytest.approx(vol.sum())
    bf = tet_boundary_faces(tets)
    topo = topology(bf)
    assert topo.closed and topo.oriented
    assert signed_volume(nodes, bf) == pytest.approx(vol.sum(), rel=1e-9)  # outward boundary


def sphere(radius=15.0, n=600, centre=(0.0, 0.0, 0.0)):
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    p = np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]
    hull = ConvexHull(p)
    f = hull.simplices.copy()
    n_f = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    flip = np.einsum("ij,ij->i", n_f, p[f[:, 0]]) < 0
    f[flip] = f[flip][:, ::-1]
    return radius * p + centre, f.astype(np.int64)


# --- sizing ---------------------------------------------------------------------------------------


def test_table_1_sizing():
    assert (
        MUSCLE_SIZING.facet_angle,
        MUSCLE_SIZING.facet_size,
        MUSCLE_SIZING.facet_distance,
        MUSCLE_SIZING.cell_radius_edge,
        MUSCLE_SIZING.cell_size,
    ) == (30, 5, 0.5, 1.25, 3)
    assert (
        BONE_SIZING.facet_angle,
        BONE_SIZING.facet_size,
        BONE_SIZING.facet_distance,
        BONE_SIZING.cell_radius_edge,
        BONE_SIZING.cell_size,
    ) == (30, 15, 0.75, 4.0, 100)
    assert sizing_for_role("bone") is BONE_SIZING
    assert all(sizing_for_role(r) is MUSCLE_SIZING for r in ("muscle", "tendon", "ligament", "cartilage"))
    with pytest.raises(SinewError):
        sizing_for_role("skin")


# --- quality and cleanup on constructed tets ------------------------------------------------------


def test_tet_quality_of_known_tets():
    corner = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    q = tet_quality(corner, np.array([[0, 1, 2, 3]]))
    assert q["min_dihedral_deg"] == pytest.approx(np.degrees(np.arccos(1 / np.sqrt(3))))
    assert q["max_radius_edge"] == pytest.approx(np.sqrt(3) / 2)
    assert q["inverted"] == 0 and q["volume_mm3"] == pytest.approx(1 / 6)
    regular = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    both = np.concatenate([corner, regular])
    q = tet_quality(both, np.array([[0, 1, 2, 3], [4, 5, 7, 6], [4, 5, 6, 7]]))
    assert q["min_dihedral_deg"] == pytest.approx(54.7356, abs=1e-3)
    assert q["inverted"] == 1  # exactly one of the two orderings of the regular tet is negative
    q = tet_quality(regular, np.array([[0, 1, 3, 2]]))
    assert q["max_radius_edge"] == pytest.approx(np.sqrt(6) / 4)
    assert q["min_dihedral_deg"] == pytest.approx(np.degrees(np.arccos(1 / 3)))


def test_clean_tets_orients_removes_loose_tets_and_small_pieces():
    rng = np.random.default_rng(0)
    grid = np.mgrid[0:6, 0:6, 0:6].reshape(3, -1).T * 2.0 + rng.uniform(-0.2, 0.2, (216, 3))
    box = Delaunay(grid).simplices
    small = Delaunay(grid[:27] * 0.2 + 100).simplices + len(grid)  # far away, tiny volume
    big2 = Delaunay(grid + [50, 0, 0]).simplices + len(grid) + 27  # far away, same volume
    nodes = np.concatenate([grid, grid[:27] * 0.2 + 100, grid + [50, 0, 0]])
    # a tet hanging on one boundary face of the box: one face neighbour -> loose
    hull = ConvexHull(grid)
    a, b, c = hull.simplices[0]
    tip = grid[[a, b, c]].mean(axis=0) + 3 * hull.equations[0, :3]
    nodes = np.concatenate([nodes, [tip]])
    tets = np.concatenate([box, small, big2, [[a, b, c, len(nodes) - 1]]])
    tets[::3] = tets[::3][:, [0, 2, 1, 3]]  # scramble orientation
    negative_in = int((volumes(nodes, tets) < 0).sum())
    out_nodes, out_tets, reoriented, loose, pieces = clean_tets(nodes, tets)
    assert reoriented == negative_in > 0
    assert (volumes(out_nodes, out_tets) > 0).all()
    assert face_neighbour_counts(out_tets).min() >= 2
    assert loose >= 1 and pieces >= 1
    assert n_components(out_tets) == 2  # box and its copy
    assert not np.isclose(out_nodes, tip).all(axis=1).any()  # loose tip node dropped
    assert not (out_nodes > 90).all(axis=1).any()  # tiny piece dropped
    assert np.array_equal(np.unique(out_tets), np.arange(len(out_nodes)))


def kuhn_box(lo, cells, size):
    """Tets of a box of ``cells`` unit cubes from corner ``lo`` on a lattice of ``size`` points per
    axis (node = lattice index, so boxes on one lattice share their nodes), six tets per cube."""
    steps = [(1, 0, 0), (0, 1, 0), (0, 0, 1)]
    tets = []
    for corner in np.ndindex(*cells):
        base = np.add(lo, corner)
        for order in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
            path = [base]
            for axis in order:
                path.append(path[-1] + steps[axis])
            tets.append([np.ravel_multi_index(tuple(q), (size,) * 3) for q in path])
    return np.array(tets)


def test_clean_tets_parts_touching_along_an_edge_leave_a_manifold_boundary():
    # the CI's fTetWild mesh of the phantom's folded gastrocnemius had such an edge
    size = 7
    nodes = np.indices((size,) * 3).reshape(3, -1).T.astype(np.float64)
    tets = np.concatenate([kuhn_box((0, 0, 0), (3, 3, 3), size), kuhn_box((3, 3, 0), (3, 3, 3), size)])
    assert topology(tet_boundary_faces(tets)).nonmanifold_edges == 3  # the shared edge x = y = 3
    out_nodes, out_tets, reoriented, loose, pieces = clean_tets(nodes, tets)
    topo = topology(tet_boundary_faces(out_tets))
    assert topo.closed and topo.oriented and topo.nonmanifold_edges == 0
    assert 0 < loose < 0.1 * len(tets) and pieces == 0
    assert volumes(out_nodes, out_tets).sum() == pytest.approx(54.0 - loose / 6)


def test_boundary_faces_of_one_tet_point_outward():
    nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    bf = tet_boundary_faces(np.array([[0, 1, 2, 3]]))
    assert len(bf) == 4 and signed_volume(nodes, bf) == pytest.approx(1 / 6)
    n = np.cross(nodes[bf[:, 1]] - nodes[bf[:, 0]], nodes[bf[:, 2]] - nodes[bf[:, 0]])
    centre_to_face = nodes[bf].mean(axis=1) - nodes.mean(axis=0)
    assert (np.einsum("ij,ij->i", n, centre_to_face) > 0).all()


# --- surface checks (no mesher needed) ------------------------------------------------------------


def test_surface_problem_names_each_defect():
    v, f = sphere(10.0, n=200)
    assert surface_problem(v, f) is None
    assert "boundary edges" in surface_problem(v, f[1:])
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert "inconsistently oriented" in surface_problem(v, flipped)
    # two spheres sharing one vertex: edge-manifold, but the shared vertex has two fans
    vb, fb = sphere(10.0, n=200, centre=(0, 0, 0))
    top = np.argmax(v[:, 2])
    vb = vb - vb[np.argmin(vb[:, 2])] + v[top]
    both_v = np.concatenate([v, vb])
    fb2 = fb + len(v)
    fb2[fb2 == np.argmin(vb[:, 2]) + len(v)] = top
    both_f = np.concatenate([f, fb2])
    assert nonmanifold_vertices(both_f) == 1 and nonmanifold_vertices(f) == 0
    assert "non-manifold vertices" in surface_problem(both_v, both_f)
    va, fa = sphere(10.0, n=200, centre=(8, 0, 0))
    assert surface_problem(np.concatenate([v, va]), np.concatenate([f, fa + len(v)])) == "intersects itself"


# --- gmsh (the default) ---------------------------------------------------------------------------

FINE = Sizing(facet_size=3.0, facet_distance=0.1, cell_radius_edge=1.25, cell_size=3.0)


@needs_gmsh
def test_gmsh_is_the_auto_choice_on_a_sphere():
    v, f = sphere(15.0)
    nodes, tets, result = tetrahedralize(v, f, sizing=FINE)
    assert result.backend == "gmsh" and result.reason == "auto: clean closed surface"
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.01)
    assert result.min_dihedral_deg > 12 and 2.0 < result.surface_edge_mm <= 3.0
    assert result.refinement == ""


@needs_gmsh
def test_gmsh_meshes_every_shell_and_keeps_a_cavity():
    va, fa = sphere(10.0, n=400)
    vb, fb = sphere(10.0, n=400, centre=(40, 0, 0))
    vc, fc = sphere(4.0, n=200, centre=(40, 0, 0))
    v = np.concatenate([va, vb, vc])
    f = np.concatenate([fa, fb + len(va), fc[:, ::-1] + len(va) + len(vb)])  # the small one a cavity
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING)
    assert result.backend == "gmsh" and n_components(tets) == 2
    expected = signed_volume(v, f)  # the cavity's inward shell counts negative
    assert volumes(nodes, tets).sum() == pytest.approx(expected, rel=0.02)
    centre = nodes[tets].mean(axis=1)
    assert not (np.linalg.norm(centre - [40, 0, 0], axis=1) < 3.5).any()  # nothing inside the cavity


@needs_gmsh
@pytest.mark.parametrize(
    "name,sizing,elements", [("soleus_l", MUSCLE_SIZING, (30000, 90000)), ("tibia_l", BONE_SIZING, (1500, 15000))]
)
def test_gmsh_real_surfaces(name, sizing, elements):
    v, f = real_surface(name)
    nodes, tets, result = tetrahedralize(v, f, sizing=sizing, name=name)
    assert result.backend == "gmsh"
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.01)
    assert elements[0] < len(tets) < elements[1]
    dihedral, _ = tet_element_quality(nodes, tets)
    assert result.min_dihedral_deg > 12 and np.percentile(dihedral, 1) > 15
    assert result.input_faces < len(f)  # remeshed coarser than the segmentation's triangles


@needs_gmsh
def test_gmsh_generated_tendon_of_the_real_medial_gastrocnemius():
    """The pipeline's stages on the real data (Taubin smoothing, tendon generation): the medial
    head's tendon wall (planar rows 2 mm apart) simplified to needles the remesher kept (0.2
    degrees), and HXT left slivers of 0.2 degrees and took minutes; halving the edge gave 288k
    tets. The remesh now starts from the input when the simplified one has such needles."""
    from core.dataset import load_manifest
    from core.parameters import defaults
    from core.smooth import taubin_smooth
    from core.tendons import foot_top, generate_tendon
    from core.tetmesh import REMESH_MIN_ANGLE_DEG, min_triangle_angle, remesh_surface

    ds, p = load_manifest(SCENES / "vhf_lower_leg_l.json"), defaults()
    smoothed = {}
    for name in ("gastrocnemius_medial_head_l", "calcaneus_l"):
        obj = ds.get(name)
        smoothed[name] = (
            taubin_smooth(
                obj.vertices, obj.faces, lam=p["smooth_lambda"], mu=p["smooth_mu"], iterations=p["smooth_iterations"]
            )[0],
            obj.faces,
        )
    v, f, tendon = generate_tendon(
        *smoothed["gastrocnemius_medial_head_l"],
        superior=ds.superior,
        foot_top_height=foot_top(smoothed["calcaneus_l"][0], ds.superior),
        theta_deg=p["tendon_theta"],
        row_spacing=p["tendon_row_spacing"],
        smooth_iterations=p["tendon_smooth_iterations"],
        name="gastrocnemius",
    )
    assert tendon.status == "generated" and surface_problem(v, f) is None
    u, g = remesh_surface(v, f, MUSCLE_SIZING.cell_size, MUSCLE_SIZING.facet_distance)
    assert min_triangle_angle(u, g) > REMESH_MIN_ANGLE_DEG
    start = time.perf_counter()
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING, name="gastrocnemius_medial_head_l")
    assert time.perf_counter() - start < 30
    assert result.backend == "gmsh" and result.refinement == ""
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.01)
    assert 20000 < len(tets) < 60000
    dihedral, _ = tet_element_quality(nodes, tets)
    assert result.min_dihedral_deg > 12 and np.percentile(dihedral, 1) > 15


@needs_gmsh
@pytest.mark.parametrize("thickness", [0.6, 0.3])
def test_gmsh_thin_slab_gets_tets_across_it(thickness):
    """A slab 24 x 16 mm and `thickness` thin at most (a cartilage after the 1 mm overlap offset):
    the soft-tissue edge (3 mm) is far thicker than it; the edge follows the thickness instead."""
    v, f = sphere(1.0, n=1200)
    v = v * [12.0, 8.0, thickness]
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING, name="cartilage")
    assert result.backend == "gmsh" and "thickness" in result.refinement
    assert result.surface_edge_mm <= 2 * thickness
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.02)
    assert result.min_dihedral_deg > 10


@needs_gmsh
def test_gmsh_real_cartilage_thinned_by_an_offset():
    """cartilage_tibia_distal_l (1.4 mm mean thickness) moved 0.4 mm inwards, cleaned by stage 4 as
    the pipeline would: it still gets tets keeping its volume."""
    from core.overlaps import raw_offset
    from core.self_intersections import remove_self_intersections

    pytest.importorskip("CGAL", reason="stage 4's splitting of intersecting faces still uses CGAL here")
    v, f = real_surface("cartilage_tibia_distal_l")
    v, f, _ = remove_self_intersections(raw_offset(v, f, -0.4), f)
    assert surface_problem(v, f) is None
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING, name="cartilage_tibia_distal_l")
    assert result.backend == "gmsh" and result.surface_edge_mm < MUSCLE_SIZING.cell_size
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.03)


@needs_gmsh
def test_gmsh_keeps_the_input_triangles_of_a_thin_plate_between_two_balls():
    """Two 10 mm balls joined by a 36 x 12 x 0.8 mm plate: the 2V/A thickness is large, so the
    3 mm muscle edge applies, and the remesher shrinks the plate to a sliver. The plate's input
    vertices are kept (or the edge halved) so the plate keeps its tets."""
    import manifold3d

    ball = manifold3d.Manifold.sphere(10.0, 96)
    solid = ball.translate([-18, 0, 0]) + ball.translate([18, 0, 0]) + manifold3d.Manifold.cube([36, 12, 0.8], True)
    mesh = solid.refine_to_length(1.0).to_mesh()
    v = np.asarray(mesh.vert_properties)[:, :3].astype(np.float64)
    f = np.asarray(mesh.tri_verts).astype(np.int64)
    assert surface_problem(v, f) is None
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING, name="dumbbell")
    assert result.backend == "gmsh" and "kept the input's" in result.refinement
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.02)
    centre = nodes[tets].mean(axis=1)
    in_plate = (np.abs(centre[:, 0]) < 6) & (np.abs(centre[:, 1]) < 5)
    assert in_plate.sum() > 50 and np.abs(centre[in_plate, 2]).max() < 0.5
    assert result.min_dihedral_deg > 5


def test_auto_without_gmsh_says_so():
    """With gmsh blocked, 'auto' still meshes a clean surface (CGAL if installed, else fTetWild)
    and the reason names what is missing."""
    import subprocess
    import sys

    root = str(__import__("pathlib").Path(__file__).resolve().parents[2])
    code = (
        f"import sys; sys.modules['gmsh'] = None; sys.path[:0] = [{root!r}, {str(Path(__file__).parent)!r}]\n"
        "from test_tetmesh import sphere\n"
        "from core.tetmesh import tetrahedralize, MUSCLE_SIZING\n"
        "v, f = sphere(8.0, n=200)\n"
        "nodes, tets, r = tetrahedralize(v, f, sizing=MUSCLE_SIZING)\n"
        "print(r.backend, len(tets), r.inverted, '|', r.reason)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    backend, count, inverted, _, reason = out.stdout.split(maxsplit=4)
    assert backend in ("cgal", "tetwild") and int(count) > 0 and inverted == "0"
    assert "gmsh unavailable (the gmsh package is not installed)" in reason


@needs_gmsh
def test_gmsh_refuses_a_surface_with_a_hole():
    v, f = sphere(15.0)
    with pytest.raises(SinewError, match="gmsh needs a clean closed surface.*boundary edges"):
        tetrahedralize(v, f[3:], backend="gmsh")


def test_gmsh_loads_from_the_layout_blender_extracts(tmp_path):
    """Blender's extension installer extracts a wheel as it is (Root-Is-Purelib: true), so gmsh.py
    sits in site-packages and its library in gmsh-<version>.data/data/lib/, where gmsh.py does not
    look: import_gmsh finds it there."""
    import subprocess
    import sys

    gmsh_spec = __import__("importlib").util.find_spec("gmsh")
    if gmsh_spec is None:
        pytest.skip("gmsh is not installed")
    import glob
    import os
    import shutil

    prefix = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(gmsh_spec.origin))))
    libraries = (
        glob.glob(os.path.join(prefix, "lib", "*gmsh*.so*"))
        + glob.glob(os.path.join(prefix, "lib", "*gmsh*.dylib"))
        + glob.glob(os.path.join(prefix, "Lib", "gmsh-*.dll"))
    )
    if not libraries:
        pytest.skip("gmsh's library is not in <prefix>/lib")
    site = tmp_path / "site-packages"
    lib = site / "gmsh-4.15.2.data" / "data" / "lib"
    lib.mkdir(parents=True)
    shutil.copy(gmsh_spec.origin, site / "gmsh.py")
    os.symlink(libraries[0], lib / os.path.basename(libraries[0]))
    root = str(__import__("pathlib").Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), root]))
    plain = subprocess.run(
        [sys.executable, "-I", "-c", (f"import sys; sys.path[:0] = {[str(site)]!r}; import gmsh; gmsh.initialize()")],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert plain.returncode != 0  # gmsh.py alone does not find it
    ours = subprocess.run(
        [
            sys.executable,
            "-I",
            "-c",
            (
                f"import sys; sys.path[:0] = {[str(site), root]!r}; "
                "from core.tetmesh import import_gmsh; g = import_gmsh(); "
                "g.initialize(); print(g.__file__, "
                "g.option.getString('General.Version'))"
            ),
        ],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert ours.returncode == 0, ours.stderr
    assert str(site) in ours.stdout and "4.15" in ours.stdout


# --- CGAL (optional) ------------------------------------------------------------------------------


@needs_cgal
def test_cgal_sphere():
    v, f = sphere(15.0)
    nodes, tets, result = tetrahedralize(v, f, sizing=FINE, backend="cgal")
    assert result.backend == "cgal" and result.reason == "requested"
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.02)
    assert result.min_dihedral_deg > 5 and result.max_radius_edge < 3
    assert np.linalg.norm(nodes, axis=1).max() < 15.0 + 1e-6  # inscribed in the input surface


@needs_cgal
def test_table_1_muscle_sizing_loses_little_volume_on_a_small_sphere():
    v, f = sphere(15.0)
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING, backend="cgal")
    # facet distance 0.5 mm on a 15 mm radius: the inscribed mesh loses a few percent, never gains
    assert 0.95 < volumes(nodes, tets).sum() / signed_volume(v, f) < 1.0


@needs_cgal
def test_cgal_cylinder_from_the_phantom_sweep():
    t = np.linspace(0, 1, 40)
    centre = np.c_[0 * t, 0 * t, 60 * t]
    v, f = swept_tube(centre, np.full((40, 2), 10.0))
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING, backend="cgal")
    assert result.reason == "requested"
    # facet distance 0.5 mm on a 10 mm radius cuts corners: ~3 % less volume, never more
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.05)
    assert result.volume_mm3 < signed_volume(v, f)


@needs_cgal
@pytest.mark.parametrize(
    "name,sizing,elements", [("soleus_l", MUSCLE_SIZING, (30000, 90000)), ("tibia_l", BONE_SIZING, (1500, 6000))]
)
def test_cgal_real_surfaces(name, sizing, elements):
    v, f = real_surface(name)
    nodes, tets, result = tetrahedralize(v, f, sizing=sizing, name=name, backend="cgal")
    assert result.backend == "cgal"
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.03)
    assert elements[0] < len(tets) < elements[1]
    assert result.min_dihedral_deg > 3
    d = result.as_dict()
    assert d["surface_volume_mm3"] == pytest.approx(signed_volume(v, f))
    assert d["sizing"]["cell_size"] == sizing.cell_size


@needs_cgal
def test_cgal_refuses_a_surface_with_a_hole():
    v, f = sphere(15.0)
    with pytest.raises(SinewError, match="boundary edges"):
        tetrahedralize(v, f[3:], backend="cgal")


def test_bad_arguments_raise_sinew_error():
    v, f = sphere(10.0, n=100)
    with pytest.raises(SinewError, match="backend"):
        tetrahedralize(v, f, backend="netgen")
    with pytest.raises(SinewError, match="unknown tetwild option"):
        tetrahedralize(v, f, backend="tetwild", tetwild_options={"speed": 11})
    with pytest.raises(SinewError, match="Sizing"):
        tetrahedralize(v, f, sizing={"cell_size": 3})
    with pytest.raises(SinewError):
        tetrahedralize(v, f[:, :2])


# --- fTetWild -------------------------------------------------------------------------------------


def test_tetwild_on_a_sphere_with_a_hole(tmp_path, monkeypatch):
    v, f = sphere(15.0, n=400)
    holed = f[4:]
    assert "boundary edges" in surface_problem(v, holed)
    monkeypatch.chdir(tmp_path)
    nodes, tets, result = tetrahedralize(v, holed, sizing=MUSCLE_SIZING)
    # fTetWild's own __tracked_surface.stl does not land in the working directory, which stays
    assert Path.cwd() == tmp_path and list(tmp_path.iterdir()) == []
    assert result.backend == "tetwild" and "boundary edges" in result.reason
    assert result.reoriented > 0  # fTetWild delivers negative tets: the fix is exercised
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.05)


def test_tetwild_on_self_intersecting_spheres_meshes_their_union():
    r, d = 12.0, 12.0
    va, fa = sphere(r, n=400)
    vb, fb = sphere(r, n=400, centre=(d, 0, 0))
    v, f = np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)])
    assert surface_problem(v, f) == "intersects itself"
    nodes, tets, result = tetrahedralize(v, f, sizing=MUSCLE_SIZING)
    assert result.backend == "tetwild"
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    union = 2 * signed_volume(va, fa) - lens * signed_volume(va, fa) / (4 / 3 * np.pi * r**3)
    assert_clean_mesh(nodes, tets, result, union, rel=0.05)


def test_a_gmsh_crash_is_followed_by_tetwild_with_auto_and_named_otherwise(monkeypatch, tmp_path):
    # a real SIGSEGV inside the worker's gmsh call (core.workers.FAULT_VARIABLE), as gmsh 4.15's
    # HXT gives on some scan-like cartilage
    monkeypatch.setenv(FAULT_VARIABLE, "gmsh")
    monkeypatch.chdir(tmp_path)  # the workers start here, as in the folder a user runs Sinew from
    v, f = sphere(12.0, n=300)
    nodes, tets, result = tetrahedralize_in_subprocess(v, f, sizing=FINE, timeout=300, name="cartilage")
    assert result.backend == "tetwild" and "crashed (SIGSEGV)" in result.reason
    assert list(tmp_path.iterdir()) == []  # neither fTetWild's tracked surface nor a crash's leftovers
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.15)
    with pytest.raises(WorkerCrash, match=r"cartilage.*crashed \(SIGSEGV: .*\(backend gmsh\)"):
        tetrahedralize_in_subprocess(v, f, sizing=FINE, backend="gmsh", timeout=300, name="cartilage")


@pytest.mark.slow
@pytest.mark.parametrize("name,sizing", [("tibia_l", BONE_SIZING), ("soleus_l", MUSCLE_SIZING)])
def test_tetwild_real_surfaces(name, sizing):
    v, f = real_surface(name)
    nodes, tets, result = tetrahedralize(v, f, sizing=sizing, backend="tetwild")
    assert result.input_faces < len(f)  # pre-simplified
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.05)


# --- worker process -------------------------------------------------------------------------------


def _hook_kill_self():
    os.kill(os.getpid(), signal.SIGKILL)


def _hook_segfault():
    os.kill(os.getpid(), signal.SIGSEGV)


def _hook_raise():
    raise SinewError("the hook refuses", stage="hook")


def _hook_sleep():
    time.sleep(60)


def _hook_double(x):
    return {"x": x * 2}


def test_worker_returns_results_and_forwards_errors():
    out = call_in_subprocess(_hook_double, stage="tetmesh", x=np.arange(3))
    np.testing.assert_array_equal(out["x"], [0, 2, 4])
    with pytest.raises(SinewError, match="the hook refuses") as err:
        call_in_subprocess(_hook_raise, stage="tetmesh", name="m")
    assert err.value.stage == "hook" and err.value.obj == "m"


@pytest.mark.parametrize("hook,signame", [(_hook_kill_self, "SIGKILL"), (_hook_segfault, "SIGSEGV")])
def test_worker_crash_becomes_sinew_error(hook, signame):
    with pytest.raises(SinewError, match=f"crashed \\({signame}: ") as err:
        call_in_subprocess(hook, stage="tetmesh", name="soleus")
    assert err.value.obj == "soleus" and err.value.stage == "tetmesh"


def test_worker_timeout_becomes_sinew_error():
    start = time.perf_counter()
    with pytest.raises(SinewError, match="stopped after 2 s"):
        call_in_subprocess(_hook_sleep, stage="tetmesh", timeout=2)
    assert time.perf_counter() - start < 20


def test_worker_cancel_event_kills_it():
    cancel = threading.Event()
    threading.Timer(0.5, cancel.set).start()
    start = time.perf_counter()
    with pytest.raises(SinewError, match="cancelled"):
        call_in_subprocess(_hook_sleep, stage="tetmesh", cancel=cancel, timeout=50)
    assert time.perf_counter() - start < 20


def test_tetrahedralize_in_subprocess_matches_in_process():
    v, f = sphere(12.0, n=300)
    nodes, tets, result = tetrahedralize_in_subprocess(v, f, sizing=FINE, timeout=120)
    assert result.backend in ("gmsh", "cgal")
    assert_clean_mesh(nodes, tets, result, signed_volume(v, f), rel=0.03)
    _, _, result2 = tetrahedralize(v, f, sizing=FINE)
    assert result.volume_mm3 == pytest.approx(result2.volume_mm3, rel=0.01)
    with pytest.raises(SinewError, match="boundary edges"):
        tetrahedralize_in_subprocess(
            v, f[2:], backend="gmsh", sizing=Sizing(facet_size=5, facet_distance=0.5, cell_radius_edge=2, cell_size=4)
        )


@pytest.mark.slow
def test_phantom_fold_goes_to_tetwild(phantom):
    obj = phantom.get("gastrocnemius")
    nodes, tets, result = tetrahedralize(obj.vertices, obj.faces, sizing=MUSCLE_SIZING, name=obj.name)
    assert result.backend == "tetwild" and "intersects itself" in result.reason
    assert_clean_mesh(nodes, tets, result, signed_volume(obj.vertices, obj.faces), rel=0.05)


# --- checks before the native mesher (issue 17) -----------------------------------------------

TETRA_V = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]])
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


@pytest.mark.parametrize(
    "scale,message",
    [
        (
            1e38,
            r"^object 'm', stage tetmesh: coordinates reach 1e\+39 mm, beyond the 1e\+06 mm a body can span: "
            r"check the surface's units$",
        ),
        (1e29, r"coordinates reach 1e\+30 mm"),
    ],
)
def test_huge_coordinates_are_refused_before_meshing(scale, message):
    with pytest.raises(SinewError, match=message):
        tetrahedralize_in_subprocess(TETRA_V * scale, TETRA_F, name="m")


def test_all_duplicate_vertices_are_refused_before_meshing():
    v, f = sphere(10.0, n=100)
    with pytest.raises(
        SinewError,
        match=r"^object 'm', stage tetmesh: the surface has 1 distinct vertex "
        r"position\(s\): it encloses no volume$",
    ):
        tetrahedralize_in_subprocess(np.zeros_like(v) + 5.0, f, name="m")
    flat = v.copy()
    flat[:, 2] = 0.0
    with pytest.raises(SinewError, match=r"the surface encloses no volume \(0 mm\^3 in a box of 19\.8 mm\)"):
        tetrahedralize_in_subprocess(flat, f, name="m")


def test_a_four_triangle_tetrahedron_is_meshed():
    nodes, tets, result = tetrahedralize_in_subprocess(TETRA_V, TETRA_F, name="m", timeout=120)
    assert len(tets) >= 1 and result.inverted == 0
    assert result.volume_mm3 == pytest.approx(1000 / 6, rel=1e-6)


def test_a_sizing_that_would_swamp_the_mesher_is_refused_with_its_name():
    v, f = sphere(20.0, n=300)
    tiny = Sizing(facet_size=0.1, facet_distance=0.01, cell_radius_edge=1.25, cell_size=0.1)
    with pytest.raises(
        SinewError,
        match=r"^object 'm', stage tetmesh: the sizing would make about 1\.9\de\+07 tets "
        r"\(3\.2\d+e\+04 mm\^3 at a 0\.2 mm edge, set by the cell size\), more than "
        r"tet_max_count = 2000000: raise muscle_cell_size, or raise tet_max_count$",
    ):
        tetrahedralize_in_subprocess(v, f, sizing=tiny, name="m", sizing_prefix="muscle")
    # the estimate is near what gmsh makes (the check must not refuse what would work)
    nodes, tets, result = tetrahedralize_in_subprocess(v, f, sizing=FINE, name="m", timeout=120)
    estimate = expected_tets(v, f, FINE)[0]
    assert 0.7 < len(tets) / estimate < 1.4


def test_tet_output_check_names_a_mesh_that_does_not_fill_its_surface():
    small, big = sphere(10.0, n=300), sphere(20.0, n=300)
    nodes, tets, result = tetrahedralize(*small, sizing=FINE)
    check_tet_output(nodes, tets, *small, result.backend)  # the mesh of this surface passes
    with pytest.raises(
        SinewError,
        match=r"^object 'm', stage tetmesh: the tets hold 4\d{3} mm\^3, the surface "
        r"3\.\d+e\+04 mm\^3 \(1[23] %, outside 75-125 %\): gmsh made a wrong mesh",
    ):
        check_tet_output(nodes, tets, *big, "gmsh", name="m")
    with pytest.raises(SinewError, match=r"gmsh left \d+ inverted tets"):
        check_tet_output(nodes, tets[:, [1, 0, 2, 3]], *small, "gmsh", name="m")


# --- the stage's own work, done once (issue 19) --------------------------------------------------


def test_vertex_normals_and_curvature_are_the_per_element_accumulations_bit_for_bit():
    """The bincount and segmented-maximum forms give np.add.at's and np.maximum.at's numbers."""
    from core.mesh import face_normals, unique_edges
    from core.tetmesh import curvature_radii, vertex_normals

    v, f = real_surface("fibula_l")
    n = face_normals(v, f, unit=False)
    summed = np.zeros_like(v)
    for k in range(3):
        np.add.at(summed, f[:, k], n)
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    normals = summed / np.where(length > 0, length, 1.0)
    assert np.array_equal(vertex_normals(v, f), normals)
    edges, _ = unique_edges(f)
    k = np.arccos(np.clip(np.einsum("ij,ij->i", normals[edges[:, 0]], normals[edges[:, 1]]), -1.0, 1.0))
    k /= np.maximum(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1), 1e-12)
    largest = np.zeros(len(v))
    np.maximum.at(largest, edges[:, 0], k)
    np.maximum.at(largest, edges[:, 1], k)
    assert np.array_equal(curvature_radii(v, f), 1.0 / np.maximum(largest[np.unique(f)], 1e-9))


@needs_gmsh
def test_pinched_edges_from_the_whole_meshs_face_pairs_match_a_fresh_sort():
    from core.tetmesh import _face_pairs, _tets_at_pinched_edges

    nodes, tets, _ = tetrahedralize(*sphere(12.0, n=300), sizing=FINE)
    face_pairs, _, at_most_two = _face_pairs(tets)
    assert at_most_two
    rng = np.random.default_rng(0)
    pinched = 0
    for fraction in (0.3, 0.6, 0.9):
        alive = rng.random(len(tets)) < fraction
        fresh = _tets_at_pinched_edges(tets, alive)
        assert np.array_equal(_tets_at_pinched_edges(tets, alive, face_pairs), fresh)
        pinched += fresh.sum()
    assert pinched > 0  # random holes do pinch edges: the comparison saw some
    # a triangle in three tets: no shortcut
    assert not _face_pairs(np.array([[0, 1, 2, 3], [0, 1, 2, 4], [0, 1, 2, 5]]))[2]


@needs_gmsh
def test_a_surface_found_free_of_self_intersections_meshes_the_same_in_a_worker():
    """``free_of_self_intersections`` skips only that check; the checks moved into the worker
    give the same mesh as meshing in this process, bit for bit, and still refuse bad input."""
    v, f = real_surface("fibula_l")
    nodes, tets, result = tetrahedralize(v, f, sizing=BONE_SIZING, name="fibula_l")
    for kwargs in ({}, {"free_of_self_intersections": True}):
        n2, t2, r2 = tetrahedralize_in_subprocess(v, f, sizing=BONE_SIZING, name="fibula_l", timeout=120, **kwargs)
        assert np.array_equal(n2, nodes) and np.array_equal(t2, tets)
        assert replace(r2, seconds=0) == replace(result, seconds=0)
    with pytest.raises(SinewError, match=r"^object 'm', stage tetmesh: gmsh needs a clean closed surface.*boundary"):
        tetrahedralize_in_subprocess(
            v, f[1:], sizing=BONE_SIZING, backend="gmsh", name="m", free_of_self_intersections=True
        )
