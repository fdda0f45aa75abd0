"""Tet meshers side by side on real surfaces of vhf_lower_leg_l, paper Table 1 sizing per role.

    python bench/bench_tetmesh.py [--quick] [--objects soleus_l tibia_l ...] [--backends gmsh cgal tetwild]
                                  [--peers gmsh-as-given tetgen tetgen-remeshed] [--timeout 600]

Rows:
- ``gmsh`` (Sinew's default), ``cgal`` (CGAL Mesh_3, when the optional cgal package is installed)
  and ``tetwild`` (fTetWild): Sinew's paths through ``core.tetmesh.tetrahedralize_in_subprocess``,
  each in a fresh worker process, so a hang or a crash is a table row; time is the whole call
  inside the worker (surface checks, remeshing, meshing, cleanup, quality) without process start.
- peers, run in this process and timed from the surface to the tets: ``gmsh-as-given`` (gmsh HXT
  on the segmentation's own triangles, no remeshing), ``tetgen`` (TetGen 1.6 through ``tetgen``,
  quality switch: radius-edge 1.5, min dihedral 10, max volume of a regular tet of edge cell size,
  on the input triangles) and ``tetgen-remeshed`` (TetGen with the same switches on Sinew's
  remeshed surface: the 3-D mesher alone compared with HXT).
Columns: min and 1st-percentile dihedral angle (degrees), tets, volume of the tets / volume of the
input surface. Ratios are candidate time / gmsh time (> 1: gmsh faster).
``--quick``: plantaris_l only (not in the manifest: read from the data folder), Sinew's gmsh and
cgal paths only, so the smoke test stays fast.
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SCENES, parse_args, print_table, ratio, read_real  # noqa: E402

from core.dataset import SurfaceObject, load_manifest  # noqa: E402
from core.errors import SinewError  # noqa: E402
from core.mesh import signed_volume  # noqa: E402
from core.tetmesh import (
    cgal_available,
    clean_tets,
    import_gmsh,
    remesh_surface,
    sizing_for_role,  # noqa: E402
    surface_edge_length,
    tet_element_quality,
    tet_quality,
    tetrahedralize_in_subprocess,
)

MANIFEST = SCENES / "vhf_lower_leg_l.json"
DEFAULT = ["soleus_l", "tibia_l", "fibula_l", "tibialis_anterior_l", "gastrocnemius_medial_head_l"]
PEERS = ("gmsh-as-given", "tetgen", "tetgen-remeshed")


def gmsh_as_given(vertices, faces, sizing):
    from core.tetmesh import _gmsh_volume

    return _gmsh_volume(import_gmsh(), vertices, faces, sizing.cell_size)


def tetgen_run(vertices, faces, sizing):
    import tetgen

    edge = min(sizing.cell_size, 2.0 * sizing.facet_size)
    nodes, tets, _, _ = tetgen.TetGen(vertices, faces.astype(np.int32)).tetrahedralize(
        quality=True, minratio=1.5, mindihedral=10.0, maxvolume=edge**3 / (6 * np.sqrt(2)), quiet=True
    )
    return nodes, tets


def tetgen_remeshed(vertices, faces, sizing):
    edge, _ = surface_edge_length(vertices, faces, sizing)
    v, f = remesh_surface(vertices, faces, edge, sizing.facet_distance)
    return tetgen_run(v, f, sizing)


PEER_RUNS = {"gmsh-as-given": gmsh_as_given, "tetgen": tetgen_run, "tetgen-remeshed": tetgen_remeshed}


def peer_row(name, role, vertices, faces, sizing, peer):
    start = time.perf_counter()
    nodes, tets = PEER_RUNS[peer](vertices, faces, sizing)
    nodes, tets, *_ = clean_tets(nodes, tets)
    seconds = time.perf_counter() - start
    q = tet_quality(nodes, tets)
    p1 = float(np.percentile(tet_element_quality(nodes, tets)[0], 1))
    return seconds, [
        name,
        role,
        len(faces),
        peer,
        "-",
        seconds,
        len(tets),
        q["min_dihedral_deg"],
        p1,
        q["volume_mm3"] / signed_volume(vertices, faces),
    ]


def main():
    args = parse_args(
        __doc__,
        lambda ap: (
            ap.add_argument("--objects", nargs="+", default=DEFAULT),
            ap.add_argument("--backends", nargs="+", default=["gmsh", "cgal", "tetwild"]),
            ap.add_argument("--peers", nargs="*", default=list(PEERS)),
            ap.add_argument("--timeout", type=float, default=600.0),
        ),
    )
    if args.quick:
        objects = [SurfaceObject("plantaris_l", "muscle", *read_real("plantaris_l"))]
        args.backends, args.peers = ["gmsh", "cgal"], []
    else:
        ds = load_manifest(MANIFEST)
        objects = [ds.get(name) for name in args.objects]
    backends = [b for b in args.backends if b != "cgal" or cgal_available()]
    runs = backends + list(args.peers)
    rows, seconds, minimum = [], {}, {}
    for obj in objects:
        name, sizing = obj.name, sizing_for_role(obj.role)
        for backend in backends:
            start = time.perf_counter()
            try:
                nodes, tets, r = tetrahedralize_in_subprocess(
                    obj.vertices, obj.faces, sizing=sizing, backend=backend, name=name, timeout=args.timeout
                )
            except SinewError as err:
                rows.append(
                    [
                        name,
                        obj.role,
                        len(obj.faces),
                        backend,
                        "-",
                        time.perf_counter() - start,
                        "failed",
                        err.message[:50],
                        "",
                        "",
                    ]
                )
                continue
            p1 = float(np.percentile(tet_element_quality(nodes, tets)[0], 1))
            seconds[name, backend], minimum[name, backend] = r.seconds, r.min_dihedral_deg
            rows.append(
                [
                    name,
                    obj.role,
                    len(obj.faces),
                    r.backend,
                    r.input_faces,
                    r.seconds,
                    r.elements,
                    r.min_dihedral_deg,
                    p1,
                    r.volume_mm3 / r.surface_volume_mm3,
                ]
            )
        for peer in args.peers:
            try:
                t, row = peer_row(name, obj.role, obj.vertices, obj.faces, sizing, peer)
            except Exception as err:  # noqa: BLE001 -- a peer's failure is a row, not the end of the run
                rows.append([name, obj.role, len(obj.faces), peer, "-", "-", "failed", str(err)[:50], "", ""])
                continue
            seconds[name, peer], minimum[name, peer] = t, row[7]
            rows.append(row)
    print_table(
        ["object", "role", "tris", "mesher", "meshed tris", "time s", "tets", "min dih", "1% dih", "vol/surf"],
        rows,
        title="tet meshing, paper Table 1 sizing per role",
    )
    others = [r for r in runs if r != "gmsh"]
    print_table(
        ["object"] + [f"{r}/gmsh time" for r in others] + [f"min dih {r}" for r in runs],
        [
            [n]
            + [ratio(seconds.get((n, r)), seconds.get((n, "gmsh"))) for r in others]
            + [minimum.get((n, r), "-") for r in runs]
            for n in [o.name for o in objects]
        ],
        title="ratios (> 1: gmsh faster; noisy machine)",
    )


if __name__ == "__main__":
    main()
