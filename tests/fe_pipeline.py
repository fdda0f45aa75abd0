"""The core stages chained on a real scene as the batch run chains them, headless, to an FE model:
smoothing, attachment hulls (one grown hull per connected patch, from the smoothed surface),
generated tendons (tendon and foot-attachment hulls), self-intersection removal, overlap removal,
tet meshing at a given sizing, node sets from the hulls (eq. 8), then ``core.fe_model.configure``.

``python tests/fe_pipeline.py MANIFEST OUT [params.toml]`` writes the three files and prints the
report's FE-model entries (for measuring by hand)."""

import sys
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from core import hulls as core_hulls  # noqa: E402
from core.dataset import load_manifest  # noqa: E402
from core.fe_model import FEModel, Part, configure  # noqa: E402
from core.mesh import vertex_adjacency_matrix  # noqa: E402
from core.overlaps import remove_overlaps  # noqa: E402
from core.parameters import validated  # noqa: E402
from core.self_intersections import remove_self_intersections  # noqa: E402
from core.smooth import taubin_smooth  # noqa: E402
from core.tendons import foot_top, generate_tendon  # noqa: E402
from core.tetmesh import sizing_from_parameters, tetrahedralize  # noqa: E402

SCENES = REPO.parent / "shared" / "data" / "scenes"
#: coarse sizing for solver tests (the FEBio build has only the skyline solver)
COARSE = {
    "muscle_facet_size": 10.0,
    "muscle_facet_distance": 1.5,
    "muscle_cell_size": 8.0,
    "bone_facet_size": 20.0,
    "bone_facet_distance": 2.0,
}


def patch_hulls(vertices, faces, indices, grow):
    """One grown hull per edge-connected patch of ``indices`` (as the batch's hull stage)."""
    idx = np.unique(np.asarray(indices, dtype=np.int64))
    adjacency = vertex_adjacency_matrix(faces, len(vertices))
    _, labels = connected_components(adjacency[idx][:, idx], directed=False)
    sizes = np.bincount(labels)
    return [core_hulls.region_hull(vertices, idx[labels == k], grow=grow) for k in np.flatnonzero(sizes >= 4)]


def build(manifest, params=None):
    """``(FEModel, configure record, warnings, parameters)`` of the scene ``manifest``."""
    p = validated(params)
    ds = load_manifest(Path(manifest))
    surfaces, hulls = {}, {}
    for o in ds.objects:
        v, _ = taubin_smooth(
            o.vertices, o.faces, lam=p["smooth_lambda"], mu=p["smooth_mu"], iterations=p["smooth_iterations"]
        )
        surfaces[o.name] = (v, o.faces)
        h = {}
        for att in o.attachments:
            h.setdefault(f"attachment:{att.bone}", []).extend(patch_hulls(v, o.faces, att.vertices, p["hull_grow"]))
        for tendon in o.tendons:
            h.setdefault("tendon", []).extend(patch_hulls(v, o.faces, tendon, p["hull_grow"]))
        hulls[o.name] = h
    for o in ds.objects:
        if o.missing_tendon:
            top = foot_top(surfaces[o.missing_tendon][0], ds.superior)
            v, f, r = generate_tendon(
                *surfaces[o.name],
                foot_top_height=top,
                superior=ds.superior,
                theta_deg=p["tendon_theta"],
                row_spacing=p["tendon_row_spacing"],
                end_scale=p["tendon_end_scale"],
                min_end_width=p["tendon_min_end_width"],
                smooth_iterations=p["tendon_smooth_iterations"],
                name=o.name,
            )
            if r.status == "generated":
                surfaces[o.name] = (v, f)
                hulls[o.name].setdefault("tendon", []).append(
                    core_hulls.region_hull(v, r.tendon_vertices, grow=p["hull_grow"])
                )
                hulls[o.name].setdefault(f"attachment:{o.missing_tendon}", []).append(
                    core_hulls.region_hull(v, r.foot_attachment_vertices, grow=p["hull_grow"])
                )
    for name, (v, f) in surfaces.items():
        v, f, _ = remove_self_intersections(
            v, f, min_edge=p["degenerate_min_edge"], min_angle_deg=p["degenerate_min_angle"], name=name
        )
        surfaces[name] = (v, f)
    roles = {o.name: o.role for o in ds.objects}
    after, _ = remove_overlaps(surfaces, roles, offset=p["overlap_offset"])
    parts = []
    for o in ds.objects:
        if o.name not in after:
            continue
        v, f = after[o.name]
        nodes, tets, _ = tetrahedralize(v, f, sizing=sizing_from_parameters(o.role, p), name=o.name)
        sets = (
            core_hulls.node_sets(nodes, hulls[o.name], min_nodes=core_hulls.MIN_ATTACHMENT_NODES)
            if hulls[o.name]
            else {}
        )
        parts.append(Part(o.name, o.role, nodes, tets, sets))
    model, _ = FEModel.with_superior(ds.name, parts, ds.superior).without_missing_bones()
    record, warnings = configure(model, p)
    return model, record, warnings, p


if __name__ == "__main__":
    import json
    import time

    from core.export_calculix import write_inp
    from core.export_febio import write_feb
    from core.export_vtu import write_vtu
    from core.parameters import load_toml

    out = Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    params = load_toml(sys.argv[3]) if len(sys.argv) > 3 else COARSE
    t0 = time.perf_counter()
    model, record, warnings, _ = build(sys.argv[1], params)
    print(f"built in {time.perf_counter() - t0:.1f} s")
    for write, ext in ((write_feb, "feb"), (write_inp, "inp"), (write_vtu, "vtu")):
        write(out / f"model.{ext}", model)
    print(json.dumps(record, indent=1))
    print("\n".join(warnings))
