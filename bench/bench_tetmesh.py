"""CGAL Mesh_3 and fTetWild side by side on real surfaces of vhf_lower_leg_l (paper Table 1 sizing).

    python bench/bench_tetmesh.py [--objects soleus_l tibia_l ...] [--timeout 600]

Each run is a fresh worker process (core.tetmesh.tetrahedralize_in_subprocess), so a hang or a
crash of one mesher is a table row, not the end of the benchmark. Time is the whole call inside
the worker (surface checks, meshing, cleanup, quality), without the ~1 s process start.
"""
import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.dataset import load_manifest  # noqa: E402
from core.errors import SinewError  # noqa: E402
from core.tetmesh import sizing_for_role, tetrahedralize_in_subprocess  # noqa: E402

MANIFEST = ROOT.parent / "shared" / "data" / "scenes" / "vhf_lower_leg_l.json"
DEFAULT = ["soleus_l", "tibia_l", "fibula_l", "tibialis_anterior_l", "gastrocnemius_medial_head_l"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=DEFAULT)
    ap.add_argument("--backends", nargs="+", default=["cgal", "tetwild"])
    ap.add_argument("--timeout", type=float, default=600.0)
    args = ap.parse_args()
    ds = load_manifest(MANIFEST)
    header = (f"{'object':30s} {'role':6s} {'tris':>6s} {'backend':8s} {'in tris':>7s} {'time s':>7s} "
              f"{'tets':>7s} {'nodes':>6s} {'min dih':>7s} {'max r/e':>7s} {'vol/surf':>8s} "
              f"{'reor':>6s} {'loose':>5s}")
    print(header)
    print("-" * len(header))
    for name in args.objects:
        obj = ds.get(name)
        sizing = sizing_for_role(obj.role)
        for backend in args.backends:
            start = time.perf_counter()
            try:
                _, _, r = tetrahedralize_in_subprocess(obj.vertices, obj.faces, sizing=sizing,
                                                       backend=backend, name=name, timeout=args.timeout)
            except SinewError as err:
                print(f"{name:30s} {obj.role:6s} {len(obj.faces):6d} {backend:8s} failed after "
                      f"{time.perf_counter() - start:.0f} s: {err.message}", flush=True)
                continue
            print(f"{name:30s} {obj.role:6s} {len(obj.faces):6d} {r.backend:8s} {r.input_faces:7d} "
                  f"{r.seconds:7.1f} {r.elements:7d} {r.nodes:6d} {r.min_dihedral_deg:7.2f} "
                  f"{r.max_radius_edge:7.2f} {r.volume_mm3 / r.surface_volume_mm3:8.4f} "
                  f"{r.reoriented:6d} {r.loose_removed:5d}", flush=True)


if __name__ == "__main__":
    main()
