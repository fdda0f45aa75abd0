"""CGAL Mesh_3 and fTetWild side by side on real surfaces of vhf_lower_leg_l (paper Table 1 sizing).

    python bench/bench_tetmesh.py [--quick] [--objects soleus_l tibia_l ...] [--timeout 600]

Each run is a fresh worker process (core.tetmesh.tetrahedralize_in_subprocess), so a hang or a
crash of one mesher is a table row, not the end of the benchmark. Time is the whole call inside
the worker (surface checks, meshing, cleanup, quality), without the ~1 s process start.
The surfaces are the raw manifest ones (clean and closed), so both backends can run on them.
``--quick``: plantaris_l only (not in the manifest: read from the data folder).
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SCENES, parse_args, print_table, ratio, read_real  # noqa: E402

from core.dataset import SurfaceObject, load_manifest  # noqa: E402
from core.errors import SinewError  # noqa: E402
from core.tetmesh import sizing_for_role, tetrahedralize_in_subprocess  # noqa: E402

MANIFEST = SCENES / "vhf_lower_leg_l.json"
DEFAULT = ["soleus_l", "tibia_l", "fibula_l", "tibialis_anterior_l", "gastrocnemius_medial_head_l"]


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
    rows, seconds = [], {}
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
            rows.append([name, obj.role, len(obj.faces), r.backend, r.input_faces, r.seconds, r.elements,
                         r.nodes, r.min_dihedral_deg, r.max_radius_edge, r.volume_mm3 / r.surface_volume_mm3,
                         r.reoriented])
    print_table(["object", "role", "tris", "backend", "in tris", "time s", "tets", "nodes", "min dih",
                 "max r/e", "vol/surf", "reoriented"], rows, title="tet meshing, paper Table 1 criteria")
    if "cgal" in args.backends and "tetwild" in args.backends:
        print_table(["object", "tetwild/cgal time"],
                    [[n, ratio(seconds.get((n, "tetwild")), seconds.get((n, "cgal")))] for n in names],
                    title="ratios (> 1: CGAL, the default for clean surfaces, faster; noisy machine)")


if __name__ == "__main__":
    main()
