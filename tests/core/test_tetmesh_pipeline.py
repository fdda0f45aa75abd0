"""Tet meshing (gmsh, the default) of every object of the real lower leg as it leaves the core
stages before it, run headless as the batch run chains them: Taubin smoothing, tendon generation
for the three muscles without a tendon, self-intersection removal, overlap removal.

Found this way: the medial gastrocnemius's tendon wall (planar rows 2 mm apart), presimplified to
needles the remesher kept, gave HXT slivers of 0.2 degrees (and minutes of work; halving the edge:
288k tets); the soleus's tendon end, thinner than the edge after the overlap stage, kept the
input's smoothed triangles and got 4.2 degrees, then 395k tets from halving the edge.
"""

from math import sqrt

import numpy as np
import pytest
from conftest import SCENES

from core.mesh import signed_volume, topology
from core.overlaps import remove_overlaps
from core.parameters import defaults
from core.self_intersections import remove_self_intersections
from core.smooth import taubin_smooth
from core.tendons import foot_top, generate_tendon
from core.tetmesh import (
    gmsh_unavailable,
    sizing_from_parameters,
    tet_boundary_faces,
    tet_element_quality,
    tet_volumes,
    tetrahedralize,
)

MANIFEST = SCENES / "vhf_lower_leg_l.json"
OBJECTS = (
    "tibia_l",
    "fibula_l",
    "talus_l",
    "calcaneus_l",
    "soleus_l",
    "gastrocnemius_medial_head_l",
    "gastrocnemius_lateral_head_l",
    "tibialis_anterior_l",
    "tibialis_posterior_l",
    "peroneus_longus_l",
    "popliteus_l",
)

pytestmark = pytest.mark.skipif(gmsh_unavailable() is not None, reason=f"gmsh: {gmsh_unavailable()}")


@pytest.fixture(scope="module")
def stages():
    """``(surfaces after the overlap stage, roles, parameters)``."""
    assert MANIFEST.exists(), "the real data in ../shared/data are missing"
    from core.dataset import load_manifest

    ds, p = load_manifest(MANIFEST), defaults()
    assert sorted(o.name for o in ds.objects) == sorted(OBJECTS)
    surfaces = {}
    for o in ds.objects:
        v, _ = taubin_smooth(
            o.vertices, o.faces, lam=p["smooth_lambda"], mu=p["smooth_mu"], iterations=p["smooth_iterations"]
        )
        surfaces[o.name] = (v, o.faces)
    generated = 0
    for o in ds.objects:
        if o.missing_tendon:
            top = foot_top(surfaces[o.missing_tendon][0], ds.superior)
            v, f, r = generate_tendon(
                *surfaces[o.name],
                foot_top_height=top,
                superior=ds.superior,
                theta_deg=p["tendon_theta"],
                row_spacing=p["tendon_row_spacing"],
                smooth_iterations=p["tendon_smooth_iterations"],
                name=o.name,
            )
            if r.status == "generated":
                surfaces[o.name], generated = (v, f), generated + 1
    assert generated == 3
    for name, (v, f) in surfaces.items():
        v, f, _ = remove_self_intersections(
            v, f, min_edge=p["degenerate_min_edge"], min_angle_deg=p["degenerate_min_angle"], name=name
        )
        surfaces[name] = (v, f)
    roles = {o.name: o.role for o in ds.objects}
    after, result = remove_overlaps(surfaces, roles, offset=p["overlap_offset"])
    assert all(result.objects[n].status not in ("removed", "failed") for n in OBJECTS)
    return {n: after.get(n, surfaces[n]) for n in OBJECTS}, roles, p


@pytest.mark.parametrize("name", OBJECTS)
def test_every_object_of_the_lower_leg_gets_tets_without_slivers(stages, name):
    surfaces, roles, p = stages
    v, f = surfaces[name]
    sizing = sizing_from_parameters(roles[name], p)
    nodes, tets, result = tetrahedralize(v, f, sizing=sizing, name=name)
    assert result.backend == "gmsh"
    assert result.inverted == 0 and (tet_volumes(nodes, tets) > 0).all()
    assert abs(result.volume_mm3 / signed_volume(v, f) - 1.0) < 0.01
    topo = topology(tet_boundary_faces(tets))
    assert topo.closed and topo.oriented
    dihedral, _ = tet_element_quality(nodes, tets)
    assert dihedral.min() > 12 and np.percentile(dihedral, 1) > 15, result.refinement
    if roles[name] != "bone":
        # about one regular tet of the cell size's edge per its volume (0.5-1 on these); halving the
        # edge everywhere would give 4-8
        regular = sizing.cell_size**3 / (6.0 * sqrt(2.0))
        assert len(tets) < 1.5 * signed_volume(v, f) / regular, result.refinement


def test_slivers_hxt_leaves_inside_a_remesh_are_removed_by_netgen_not_by_halving_the_edge(stages):
    """The whole leg's lateral gastrocnemius after the pipeline: one 1.9 degree sliver at its edge,
    which sent it to half the edge (164k tets instead of 21k). Here the lower leg's, at the edges
    near its own where HXT leaves slivers; Netgen's optimiser on the same remesh removes them."""
    from core.tetmesh import (
        THIN_MIN_DIHEDRAL_DEG,
        _gmsh_volume,
        _optimised_by_netgen,
        import_gmsh,
        remesh_surface,
        surface_edge_length,
    )

    surfaces, roles, p = stages
    name = "gastrocnemius_lateral_head_l"
    v, f = surfaces[name]
    sizing = sizing_from_parameters(roles[name], p)
    edge, _ = surface_edge_length(v, f, sizing)
    gmsh, volume = import_gmsh(), signed_volume(v, f)
    found = []
    for scale in (0.95, 0.9, 0.85, 0.8):
        u, g = remesh_surface(v, f, scale * edge, sizing.facet_distance)
        nodes, tets = _gmsh_volume(gmsh, u, g, scale * edge)
        worst = tet_element_quality(nodes, tets)[0].min()
        if worst < THIN_MIN_DIHEDRAL_DEG:
            found.append(scale)
            better = _optimised_by_netgen(gmsh, u, g, scale * edge, volume, worst)
            assert better is not None, f"Netgen did not improve on {worst:.2g} degrees at {scale} x the edge"
            _, optimised, (volumes, dihedral, _), smallest = better
            assert smallest == dihedral.min()
            assert dihedral.min() >= THIN_MIN_DIHEDRAL_DEG and abs(volumes).sum() == pytest.approx(volume, rel=0.01)
            assert len(optimised) < 1.2 * len(tets)  # the same mesh, swapped: not 8x the tets
    assert found, "HXT left no sliver at 0.8-0.95 of the edge: the case this test is for is gone"
