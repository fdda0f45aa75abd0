"""Generated tendons on the real lower leg survive the overlap stage (issue 5).

Soleus and both gastrocnemius heads all get a tendon to the calcaneus; the medial head's ends
right above the soleus's. As straight prisms (the paper's extrusion, ``end_scale=1``) the medial
head's ~22 x 37 mm prism swallowed the soleus's short tendon, and the overlap stage (soleus
first, being largest) cut the soleus into two pieces and left its tendon and calcaneus
attachment empty. This runs the pipeline's stages on the real data as the batch run does:
Taubin smoothing, tendon generation (default taper), overlap removal.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from core.hulls import points_inside, region_hull
from core.mesh import topology
from core.overlaps import remove_overlaps
from core.parameters import defaults
from core.smooth import taubin_smooth
from core.tendons import END_SCALE, MIN_END_WIDTH_MM, foot_top, generate_tendon

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
LOWER_LEG = SHARED / "data" / "scenes" / "vhf_lower_leg_l.json"
MUSCLES = ("soleus_l", "gastrocnemius_medial_head_l", "gastrocnemius_lateral_head_l")
BONES = ("calcaneus_l", "tibia_l", "fibula_l", "talus_l")


@pytest.fixture(scope="module")
def pipeline():
    assert LOWER_LEG.exists(), "the real data in ../shared/data are missing"
    from core.dataset import load_manifest

    ds = load_manifest(LOWER_LEG)
    p = defaults()
    smoothed = {}
    for name in MUSCLES + BONES:
        obj = ds.get(name)
        v, _ = taubin_smooth(
            obj.vertices, obj.faces, lam=p["smooth_lambda"], mu=p["smooth_mu"], iterations=p["smooth_iterations"]
        )
        smoothed[name] = (v, obj.faces)
    top = foot_top(smoothed["calcaneus_l"][0], ds.superior)
    generated = {}
    for name in MUSCLES:
        assert ds.get(name).missing_tendon == "calcaneus_l"
        generated[name] = generate_tendon(
            *smoothed[name],
            foot_top_height=top,
            superior=ds.superior,
            theta_deg=p["tendon_theta"],
            row_spacing=p["tendon_row_spacing"],
            smooth_iterations=p["tendon_smooth_iterations"],
            name=name,
        )
    surfaces = {name: generated[name][:2] if name in generated else smoothed[name] for name in smoothed}
    roles = {name: ds.get(name).role for name in surfaces}
    assert {roles[m] for m in MUSCLES} == {"muscle"} and {roles[b] for b in BONES} == {"bone"}
    after, result = remove_overlaps(surfaces, roles, offset=p["overlap_offset"])
    return ds, top, generated, after, result


def test_tendons_are_tapered(pipeline):
    ds, top, generated, _, _ = pipeline
    s = ds.superior
    for v, f, r in generated.values():
        assert r.status == "generated" and END_SCALE <= r.end_scale <= 1.0
        loop, end = v[r.rows[0]], v[r.rows[-1]]
        across = end - np.outer(end @ s, s)
        width = np.sqrt(((across[:, None] - across[None]) ** 2).sum(axis=2)).max()
        assert width == pytest.approx(r.end_width_mm, rel=1e-9)
        loop_across = loop - np.outer(loop @ s, s)
        loop_width = np.sqrt(((loop_across[:, None] - loop_across[None]) ** 2).sum(axis=2)).max()
        assert width == pytest.approx(r.end_scale * loop_width, rel=0.1)
        assert width <= 20.0  # tendon-sized, not the muscle's ~40 mm cross-section
        # tapered by END_SCALE unless that would be narrower than the minimum end width
        assert r.end_scale == pytest.approx(max(END_SCALE, min(1.0, MIN_END_WIDTH_MM / loop_width)), rel=0.1)
        assert abs((v @ s).min() - top) <= 2.0
        topo = topology(f)
        assert topo.closed and topo.oriented and topo.components == 1


def test_every_muscle_keeps_its_tendon_through_the_overlap_stage(pipeline):
    ds, top, generated, after, result = pipeline
    for name in MUSCLES:
        record = result.objects[name]
        assert record.status in ("cut", "unchanged") and record.pieces == 1, (name, record)
        v_after, f_after = after[name]
        topo = topology(f_after)
        assert topo.closed and topo.oriented and topo.components == 1, name
        v, _, r = generated[name]
        for what, indices in (("tendon", r.tendon_vertices), ("calcaneus attachment", r.foot_attachment_vertices)):
            # the same hull from the indices' own hull vertices only: region_hull's flatness test
            # takes an SVD with full matrices, (n x n) for n points, ~1 GB for the medial head
            hv, hf = region_hull(v, indices[ConvexHull(v[indices]).vertices], grow=0.5)
            inside = points_inside(hv, hf, v_after).sum()
            # the region still holds about as many surface vertices as it was made of
            assert inside >= 0.5 * len(indices), (name, what, inside, len(indices))
        assert (v_after @ ds.superior).min() - top <= 2.0 + result.offset_mm, name


def test_cut_surfaces_stay_free_of_self_intersections_in_float32(pipeline):
    """Blender stores float32 coordinates: the boolean's slivers must not cross after rounding."""
    from core.self_intersections import find_self_intersections

    _, _, _, after, result = pipeline
    for name, (v, f) in after.items():
        if result.objects[name].status == "unchanged":
            continue
        assert len(find_self_intersections(v, f)) == 0, name
        assert len(find_self_intersections(v.astype(np.float32).astype(np.float64), f)) == 0, name
