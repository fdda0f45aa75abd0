"""CGAL Mesh_3 and fTetWild side by side on real surfaces of vhf_lower_leg_l (paper Table 1 sizing),
and Sinew's CGAL path next to a bare CGAL Mesh_3 call (its default optimisation) as the peer.

    python bench/bench_tetmesh.py [--quick] [--objects soleus_l tibia_l ...] [--timeout 600]

Each run is a fresh worker process (core.tetmesh.tetrahedralize_in_subprocess), so a hang or a
crash of one mesher is a table row, not the end of the benchmark. Time is the whole call inside
the worker (surface checks, meshing, cleanup, quality), without the ~1 s process start.
The surfaces are the raw manifest ones (clean and closed), so both backends can run on them.
The bare call is CGAL as its manual shows it: Polyhedron_3 from an OFF file, the same criteria,
``make_mesh_3`` with default parameters (sliver perturbation and exudation, both unbounded), run
in this process and timed from reading the OFF to the Medit output; Sinew bounds both and skips
perturbation on (rigid) bones.
``--quick``: plantaris_l only (not in the manifest: read from the data folder).
"""
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SCENES, parse_args, print_table, ratio, read_real  # noqa: E402

from core.dataset import SurfaceObject, load_manifest  # noqa: E402
from core.errors import SinewError  # noqa: E402
from core.mesh import signed_volume  # noqa: E402
from core.tetmesh import read_medit, sizing_for_role, tet_quality, tetrahedralize_in_subprocess  # noqa: E402

MANIFEST = SCENES / "vhf_lower_leg_l.json"
DEFAULT = ["soleus_l", "tibia_l", "fibula_l", "tibialis_anterior_l", "gastrocnemius_medial_head_l"]


def bare_cgal(vertices, faces, sizing):
    """(seconds, tets, nodes, quality) of a plain CGAL Mesh_3 run with the given criteria."""
    from CGAL import CGAL_Mesh_3 as mesh3
    from CGAL.CGAL_Polyhedron_3 import Polyhedron_3
    with tempfile.TemporaryDirectory() as tmp:
        surface, volume = os.path.join(tmp, "surface.off"), os.path.join(tmp, "volume.mesh")
        with open(surface, "w") as fh:
            fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
            np.savetxt(fh, vertices, fmt="%.17g")
            np.savetxt(fh, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")
        start = time.perf_counter()
        domain = mesh3.Polyhedral_mesh_domain_3(Polyhedron_3(surface))
        criteria = mesh3.Default_mesh_criteria()
        criteria.facet_angle(sizing.facet_angle).facet_size(sizing.facet_size)
        criteria.facet_distance(sizing.facet_distance)
        criteria.cell_radius_edge_ratio(sizing.cell_radius_edge).cell_size(sizing.cell_size)
        mesh3.make_mesh_3(domain, criteria, mesh3.Mesh_3_parameters()).output_to_medit(volume)
        seconds = time.perf_counter() - start
        nodes, tets = read_medit(volume)
    return seconds, tets, nodes, tet_quality(nodes, tets)


def main():
    args = parse_args(__doc__, lambda ap: (
        ap.add_argument("--objects", nargs="+", default=DEFAULT),
        ap.add_argument("--backends", nargs="+", default=["cgal", "tetwild"]),
        ap.add_argument("--timeout", type=float, default=600.0)))
    if args.quick:
        objects = [SurfaceObject("plantaris_l", "muscle", *read_real("plantaris_l"))]
    else:
        ds = load_manifest(MANIFEST)
        objects = [ds.get(name) for name in args.objects]
    names = [o.name for o in objects]
    rows, seconds, quality = [], {}, {}
    for obj in objects:
        name = obj.name
        sizing = sizing_for_role(obj.role)
        for backend in args.backends:
            start = time.perf_counter()
            try:
                _, _, r = tetrahedralize_in_subprocess(obj.vertices, obj.faces, sizing=sizing,
                                                       backend=backend, name=name, timeout=args.timeout)
            except SinewError as err:
                rows.append([name, obj.role, len(obj.faces), backend, "-", time.perf_counter() - start,
                             "failed", err.message[:50], "", "", "", ""])
                continue
            seconds[name, backend] = r.seconds
            quality[name, backend] = r.min_dihedral_deg
            rows.append([name, obj.role, len(obj.faces), r.backend, r.input_faces, r.seconds, r.elements,
                         r.nodes, r.min_dihedral_deg, r.max_radius_edge, r.volume_mm3 / r.surface_volume_mm3,
                         r.reoriented])
        if "cgal" in args.backends:
            t, tets, nodes, q = bare_cgal(obj.vertices, obj.faces, sizing)
            seconds[name, "bare"], quality[name, "bare"] = t, q["min_dihedral_deg"]
            rows.append([name, obj.role, len(obj.faces), "bare cgal", len(obj.faces), t, len(tets), len(nodes),
                         q["min_dihedral_deg"], q["max_radius_edge"],
                         q["volume_mm3"] / signed_volume(obj.vertices, obj.faces), "-"])
    print_table(["object", "role", "tris", "backend", "in tris", "time s", "tets", "nodes", "min dih",
                 "max r/e", "vol/surf", "reoriented"], rows, title="tet meshing, paper Table 1 criteria")
    if "cgal" in args.backends:
        print_table(["object", "tetwild/cgal time", "bare cgal/sinew time", "min dih sinew", "min dih bare"],
                    [[n, ratio(seconds.get((n, "tetwild")), seconds.get((n, "cgal"))),
                      ratio(seconds.get((n, "bare")), seconds.get((n, "cgal"))),
                      quality.get((n, "cgal"), "-"), quality.get((n, "bare"), "-")] for n in names],
                    title="ratios (> 1: Sinew's CGAL path faster; noisy machine)")


if __name__ == "__main__":
    main()
